"""One training image and its targets at network resolution (:func:`load_sample`) and a batch
of them (:func:`collate`).

The masks of ``train_instances/<id>.png`` give the visible boxes and the mask targets. Cars
with fewer than ``min_pixels`` visible pixels (data resolution) are not trained on; their boxes
and the ignore masks are "don't care" for the heatmap.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from nmr6d.geometry import euler_to_quat

if TYPE_CHECKING:  # torch and the detector load where a sample is built
    import torch

    from nmr6d.data import KaggleDataset
    from nmr6d.detector import DetectorConfig, InputTransform, Targets


@dataclass
class Sample:
    """One training image at network resolution: uint8 (3, Hp, Wp) input, its targets, the
    input transform and the data-resolution visible pixel count of each target car."""

    image_id: str
    image: torch.Tensor
    targets: Targets
    transform: InputTransform
    visible_pixels: np.ndarray


def model_dims(models: Mapping[int, Any]) -> dict[int, np.ndarray]:
    """Each model's size (width x, height y, length z of its mesh's bounding box; metres): the
    dimensions head's targets."""
    return {int(k): np.asarray(m.dimensions(), np.float64) for k, m in models.items()}


def load_sample(ds: KaggleDataset, image_id: str, cfg: DetectorConfig,
                min_pixels: int = 20, dims_of: Mapping[int, np.ndarray] | None = None,
                ) -> Sample:
    """Image, instance masks and labels of ``image_id`` -> a :class:`Sample`. ``dims_of``
    (model id -> size, :func:`model_dims`): the targets carry the cars' sizes (ValueError
    naming the image and the model when one has no mesh).

    Raises FileNotFoundError naming the instance PNG when the folder has none (training needs
    the per-car masks of a synthetic set).
    """
    import torch

    from nmr6d.detector import Targets, net_intrinsics, prepare_array, prepare_image

    img = ds.load_image(image_id)
    H, W = img.shape[:2]
    x, tf = prepare_image(img, cfg)
    K = net_intrinsics(ds.intrinsics((W, H)), tf)
    inst = ds.instance_mask(image_id)
    if inst is None:
        raise FileNotFoundError(f"{ds.instance_path(image_id)}: instance mask not found "
                                "(training needs train_instances/<id>.png: run nmr6d prepare "
                                f"--data {ds.root})")
    if inst.shape != (H, W):
        raise ValueError(f"{ds.instance_path(image_id)}: size {inst.shape[::-1]} differs from "
                         f"the image's {W}x{H}")
    ign = ds.ignore_mask(image_id)
    ign = np.zeros((H, W), bool) if ign is None else ign
    inst_n = prepare_array(inst, tf, nearest=True)
    ign_n = prepare_array(ign.astype(np.uint8), tf, nearest=True).astype(bool)
    ign_n[tf.height:, :] = True
    ign_n[:, tf.width:] = True
    cars = ds.labels[image_id]
    counts = np.bincount(inst.ravel(), minlength=len(cars) + 1)
    boxes, ids, quats, ts, masks, vis = [], [], [], [], [], []
    for k, car in enumerate(cars, 1):
        m = inst_n == k
        ys, xs = np.nonzero(m)
        if counts[k] < min_pixels or len(ys) == 0:
            if len(ys):
                ign_n[ys.min():ys.max() + 1, xs.min():xs.max() + 1] = True
            continue
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
        ids.append(int(car.model_id))
        quats.append(euler_to_quat(car.angles))
        ts.append(car.translation)
        masks.append(m)
        vis.append(int(counts[k]))
    n = len(boxes)
    hp, wp = inst_n.shape
    dims = None
    if dims_of is not None:
        missing = sorted({m for m in ids if m not in dims_of})
        if missing:
            raise ValueError(f"{ds.root}: image {image_id} labels model id(s) {missing} that "
                             "car_models_json has no mesh for (the dimensions head's targets)")
        dims = torch.tensor(np.array([dims_of[m] for m in ids], np.float32).reshape(n, 3))
    tg = Targets(
        boxes=torch.tensor(np.array(boxes, dtype=np.float32).reshape(n, 4)),
        model_ids=torch.tensor(ids, dtype=torch.long),
        quats=torch.tensor(np.array(quats, dtype=np.float32).reshape(n, 4)),
        t=torch.tensor(np.array(ts, dtype=np.float32).reshape(n, 3)),
        masks=torch.from_numpy(np.array(masks, dtype=bool).reshape(n, hp, wp)),
        ignore=torch.from_numpy(ign_n),
        K=torch.tensor([K.fx, K.fy, K.cx, K.cy], dtype=torch.float32), dims=dims)
    return Sample(image_id, x, tg, tf, np.array(vis, dtype=np.int64))


def collate(samples: Sequence[Sample]) -> tuple[torch.Tensor, list[Targets]]:
    """Stack same-size samples -> (uint8 (B, 3, Hp, Wp), targets)."""
    import torch

    shapes = {tuple(s.image.shape) for s in samples}
    if len(shapes) != 1:
        raise ValueError(f"images of one batch must share their size, got {sorted(shapes)}")
    return torch.stack([s.image for s in samples]), [s.targets for s in samples]


def _targets_to(t: Targets, device: torch.device) -> Targets:
    from nmr6d.detector import Targets

    return Targets(*(None if getattr(t, f.name) is None else getattr(t, f.name).to(device)
                     for f in fields(Targets)))
