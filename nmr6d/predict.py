"""Run the trained detector: ``nmr6d predict --data DIR --ckpt CKPT --out DIR``.

Outputs (in ``--out``): the stage contract of :mod:`nmr6d.detections`
(:func:`~nmr6d.detections.write_stage_outputs`): ``detections.json`` (boxes, scores, RLE masks
pasted at the data-image resolution, the top-5 sub-classes, rotation as quaternion and Kaggle
Euler angles, translation, full-resolution mask areas), the Kaggle ``submission.csv`` (every
detection with score >= the threshold, best first) and the ApolloScape ``results/`` folder.

Zero-copy hand-over to Warp: :class:`DetectionBatch` holds a batch of detections as contiguous
torch tensors and :func:`detections_to_warp` returns Warp arrays that are DLPack views of that
memory (:func:`nmr6d.render.torch.to_warp`); nothing is copied.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from nmr6d import outdir
from nmr6d.data import KaggleDataset, frame_scale, load_kaggle
from nmr6d.detections import (
    MASK_THRESHOLD,
    DetectionRecord,
    Frame,
    ImageDetections,
    image_from_json,
    image_to_json,
    quat_to_label_euler,
    with_failed,
    write_stage_outputs,
)
from nmr6d.detector import DualHeadsDetector, net_intrinsics, paste_mask, prepare_image
from nmr6d.geometry import Intrinsics
from nmr6d.provenance import data_record
from nmr6d.resolution import InputResolution, checkpoint_resolution, image_intrinsics
from nmr6d.runner import file_digest, map_images, report_failures

# --------------------------------------------------------------------------------------------
# Zero-copy hand-over to Warp
# --------------------------------------------------------------------------------------------


@dataclass
class DetectionBatch:
    """A batch of detections (of images of one size) as contiguous CPU tensors.

    image_index (N,) int32; boxes (N, 4) float32 px (u0, v0, u1, v1), data-image frame;
    scores (N,) float32; model_ids (N,) int32; quats (N, 4) float32 (w, x, y, z) camera frame;
    t (N, 3) float32 metres, camera frame; masks (N, H, W) uint8 0 / 1 in the data-image frame.
    """

    image_index: torch.Tensor
    boxes: torch.Tensor
    scores: torch.Tensor
    model_ids: torch.Tensor
    quats: torch.Tensor
    t: torch.Tensor
    masks: torch.Tensor

    def __post_init__(self) -> None:
        want = {"image_index": torch.int32, "boxes": torch.float32, "scores": torch.float32,
                "model_ids": torch.int32, "quats": torch.float32, "t": torch.float32,
                "masks": torch.uint8}
        for name, dt in want.items():
            v = getattr(self, name)
            if v.dtype != dt or not v.is_contiguous() or v.device.type != "cpu":
                setattr(self, name, v.detach().to("cpu", dt).contiguous())

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @staticmethod
    def from_records(images: Sequence[ImageDetections]) -> DetectionBatch:
        """Stack the detections of images of one size (masks decoded to full frames)."""
        sizes = {(r.width, r.height) for r in images}
        if len(sizes) > 1:
            raise ValueError(f"a DetectionBatch needs images of one size, got {sorted(sizes)}")
        W, H = sizes.pop() if sizes else (1, 1)
        dets = [(i, d) for i, r in enumerate(images) for d in r.detections]
        n = len(dets)
        masks = torch.zeros((n, H, W), dtype=torch.uint8)
        for k, (_, d) in enumerate(dets):
            masks[k] = torch.from_numpy(d.full_mask(W, H).astype(np.uint8))
        return DetectionBatch(
            torch.tensor([i for i, _ in dets], dtype=torch.int32),
            torch.tensor(np.array([d.box for _, d in dets], np.float32).reshape(n, 4)),
            torch.tensor([d.score for _, d in dets], dtype=torch.float32),
            torch.tensor([d.model_id for _, d in dets], dtype=torch.int32),
            torch.tensor(np.array([d.quat for _, d in dets], np.float32).reshape(n, 4)),
            torch.tensor(np.array([d.pose[3:] for _, d in dets], np.float32).reshape(n, 3)),
            masks)


def detections_to_warp(batch: DetectionBatch) -> dict[str, Any]:
    """Warp views (no copy, :func:`nmr6d.render.torch.to_warp`) of a :class:`DetectionBatch`.

    Keys and Warp types: image_index int32 (N,); boxes vec4 (N,) (u0, v0, u1, v1) px; scores
    float32 (N,); model_ids int32 (N,); quats vec4 (N,) in (w, x, y, z) order (NOT ``wp.quat``,
    which is (x, y, z, w)); t vec3 (N,) metres; masks uint8 (N, H, W). The arrays point into the
    batch's tensors: keep the batch alive while they are used.
    """
    import warp as wp

    from nmr6d.render.torch import to_warp

    return {"image_index": to_warp(batch.image_index, wp.int32),
            "boxes": to_warp(batch.boxes, wp.vec4), "scores": to_warp(batch.scores, wp.float32),
            "model_ids": to_warp(batch.model_ids, wp.int32),
            "quats": to_warp(batch.quats, wp.vec4), "t": to_warp(batch.t, wp.vec3),
            "masks": to_warp(batch.masks, wp.uint8)}


# --------------------------------------------------------------------------------------------
# Prediction
# --------------------------------------------------------------------------------------------


def predict_image(model: DualHeadsDetector, image: np.ndarray, K: Intrinsics,
                  score_threshold: float | None = None,
                  input_scale: float | None = None) -> ImageDetections:
    """Detect the cars of one RGB uint8 (H, W, 3) image with intrinsics ``K`` (its own frame).
    ``input_scale``: network px per image px (default the model config's; ``predict`` passes
    what brings the image to the checkpoint's resolution, :mod:`nmr6d.resolution`). Boxes and
    masks in the image's frame (px), areas in full-resolution px; poses in the camera frame
    (radians, metres)."""

    cfg = model.cfg
    if input_scale is not None and float(input_scale) != cfg.input_scale:
        cfg = replace(cfg, input_scale=float(input_scale))
    x, tf = prepare_image(image, cfg)
    Kn = net_intrinsics(K, tf)
    Kt = torch.tensor([[Kn.fx, Kn.fy, Kn.cx, Kn.cy]], dtype=torch.float32)
    with torch.inference_mode():
        det = model.detect(x[None], Kt, valid_size=[(tf.width, tf.height)],
                           score_threshold=score_threshold)[0]
    H, W = image.shape[:2]
    frame = Frame(frame_scale(K))
    boxes = tf.boxes_to_image(det.boxes.double()).numpy()
    recs = []
    for i in range(len(det)):
        win, origin = paste_mask(det.masks[i], boxes[i], W, H, MASK_THRESHOLD)
        q = det.quats[i].double().numpy()
        t = det.t[i].double().numpy()
        top = ([] if det.top_ids is None else
               [(int(m), float(p)) for m, p in zip(det.top_ids[i].tolist(),
                                                     det.top_probs[i].tolist(), strict=True)])
        win = win.numpy()
        recs.append(DetectionRecord(tuple(float(v) for v in boxes[i]), float(det.scores[i]),
                                    int(det.model_ids[i]), float(det.class_probs[i]), q,
                                    np.concatenate([quat_to_label_euler(q), t]),
                                    win, origin, top,
                                    float(win.sum()) * frame.area_factor(),
                                    mask_probs=det.masks[i].float().numpy(),
                                    dims=(None if det.dims is None
                                          else det.dims[i].double().numpy())))
    return ImageDetections(W, H, K.with_size(W, H), recs, frame)


def predict_dataset(model: DualHeadsDetector, ds: KaggleDataset,
                    image_ids: Sequence[str] | None = None, score_threshold: float | None = None,
                    progress: bool = True, resolution: InputResolution | None = None
                    ) -> dict[str, ImageDetections]:
    """:func:`predict_image` over the images of ``ds`` (default all), in data-set order, in
    this process (``predict`` runs the same per image, in processes or on Ray). With
    ``resolution`` (the checkpoint's, :func:`nmr6d.resolution.checkpoint_resolution`) each
    image is brought to it; without, the model config's input scale is used as it is."""
    ids = list(ds.image_ids if image_ids is None else image_ids)
    out = {}
    model.eval()
    from nmr6d.progress import progress_bar

    with progress_bar(len(ids), "predict", enabled=progress) as bar:
        for iid in ids:
            img = ds.load_image(iid)
            K = image_intrinsics(ds, (img.shape[1], img.shape[0]), ds.image_path(iid))
            scale = None if resolution is None else resolution.input_scale(K)
            out[iid] = predict_image(model, img, K, score_threshold, scale)
            bar.update(1)
    return out


@functools.lru_cache(maxsize=4)
def _cached_detector(ckpt: str, digest: str = "") -> DualHeadsDetector:
    # keyed by the checkpoint's content digest too: a retrained file is loaded again; prepared
    # for inference once per process (batch norms folded, channels-last: float rounding only)
    from nmr6d.checkpoint import load_detector
    from nmr6d.detector.inference import inference_model

    return inference_model(load_detector(ckpt))


@functools.lru_cache(maxsize=4)
def _cached_resolution(ckpt: str, digest: str = "") -> InputResolution:
    from nmr6d.checkpoint import checkpoint_file, load_checkpoint

    return checkpoint_resolution(load_checkpoint(ckpt), checkpoint_file(ckpt))


@functools.lru_cache(maxsize=4)
def _cached_dataset(data: str, part: str) -> KaggleDataset:
    return load_kaggle(data, part=part)


def predict_task(context: Mapping[str, Any], image_id: str) -> dict:
    """One image of ``predict`` (a :mod:`nmr6d.runner` task): context keys ``data``, ``part``,
    ``ckpt``, ``score_threshold``, ``camera_scale`` (network px per full-resolution px) and
    ``input_scale`` (network px per image px; None: from camera_scale) -> ``{"image":
    <detections.json image entry>}``."""
    model = _cached_detector(context["ckpt"], context["ckpt_digest"])
    ds = _cached_dataset(context["data"], context["part"])
    img = ds.load_image(image_id)
    K = image_intrinsics(ds, (img.shape[1], img.shape[0]), ds.image_path(image_id))
    scale = context.get("input_scale")
    if scale is None and context.get("camera_scale") is not None:
        scale = InputResolution(context["camera_scale"], 0.0).input_scale(K)
    r = predict_image(model, img, K, context["score_threshold"], scale)
    return {"image": image_to_json(r)}


def split_ids(ds: KaggleDataset, ckpt: str | os.PathLike, split: str) -> list[str]:
    """The images of ``ds`` in the training run's ``split`` ("val": held out, "train": trained
    on), recomputed from the checkpoint's val_fraction and seed (``KaggleDataset.split``).

    The split exists only on the folder the checkpoint was trained on (the same image ids:
    its ``data_ids`` record, or for a checkpoint without one the same folder path); on any
    other folder it would pick an arbitrary few images, none of which the detector saw, so
    that is refused (UsageError, one line with the counts)."""
    from nmr6d.checkpoint import image_ids_record, load_checkpoint
    from nmr6d.errors import UsageError

    if split not in ("train", "val"):
        raise UsageError(f"--split must be 'train' or 'val', got {split!r}")
    ck = load_checkpoint(ckpt)
    tc = ck.get("train_config", {})
    vf = float(tc.get("val_fraction", 0.0) or 0.0)
    if vf <= 0:
        raise UsageError(f"--split {split}: {ckpt} was trained without --val-fraction, so it "
                         "has no held-out images")
    train_part, val_part = ds.split(vf, int(tc.get("seed", 0)))
    picked = list((val_part if split == "val" else train_part).image_ids)
    rec, here = ck.get("data_ids"), image_ids_record(ds.image_ids)
    trained_on = str(tc.get("data", "?"))
    if isinstance(rec, dict):
        same = rec.get("sha256") == here["sha256"]
        what = f"{rec.get('n', '?')} images of {trained_on}"
    else:  # a checkpoint from before data_ids: only the path tells
        same = os.path.isdir(trained_on) and os.path.samefile(trained_on, ds.root)
        what = f"{trained_on}, whose image list it does not record"
    if not same:
        raise UsageError(
            f"--split {split}: {ckpt} was trained on another folder ({what}) than {ds.root} "
            f"({here['n']} images): its {split} split does not exist here and would pick "
            f"{len(picked)} of the {here['n']} images, all new to the detector; drop --split "
            f"to predict on all {here['n']}")
    return picked


def _ckpt_input(ckpt: Any) -> dict[str, Any]:
    from nmr6d.checkpoint import checkpoint_file

    return {"checkpoint": checkpoint_file(ckpt)}


@outdir.stage("predict", inputs={"data": None, "ckpt": _ckpt_input})
def predict(data: str | os.PathLike, ckpt: str | os.PathLike, out: str | os.PathLike, *,
            part: str = "train", split: str | None = None,
            image_ids: Sequence[str] | None = None, score_threshold: float | None = None,
            progress: bool = True, workers: int = 1, ray: str | None = None,
            input_scale: float | None = None) -> dict[str, ImageDetections]:
    """Load ``ckpt``, detect on ``data`` (per image, resumable, in ``workers`` processes or on
    Ray, :func:`nmr6d.runner.map_images`) and write the stage's outputs into ``out``
    (:func:`nmr6d.detections.write_stage_outputs`); returns the detections. Each image is
    brought to the resolution the checkpoint records (:mod:`nmr6d.resolution`: network px per
    full-resolution camera px, so full-resolution and quarter-scale frames give the same
    answer); ``input_scale`` (network px per image px) overrides it. A folder whose image size
    or intrinsics cannot be resolved is refused (UsageError naming the file). ``split``
    ("val" / "train", train part only): the training run's held-out / trained-on images
    (:func:`split_ids`). An image that fails (e.g. an unreadable or truncated file) is
    reported and gets an empty prediction. ``out`` is claimed first
    (:func:`nmr6d.outdir.stage`)."""
    from nmr6d.checkpoint import checkpoint_file

    ck_file = checkpoint_file(ckpt)
    digest = file_digest(ck_file) if ck_file.is_file() else ""
    model = _cached_detector(os.fspath(ckpt), digest)  # the checkpoint's errors surface here
    ds = _cached_dataset(os.fspath(data), part)
    if split is not None:
        if part != "train":
            from nmr6d.errors import UsageError

            raise UsageError(f"--split {split} needs --part train (test images are never split)")
        image_ids = split_ids(ds, ckpt, split)
    thr = model.cfg.score_threshold if score_threshold is None else float(score_threshold)
    ids = list(ds.image_ids if image_ids is None else image_ids)
    res_in, scale = _folder_resolution(ds, ids, ckpt, digest, input_scale)
    context = {"data": os.fspath(data), "part": part, "ckpt": os.fspath(ckpt),
               "ckpt_digest": digest, "score_threshold": thr,
               "camera_scale": res_in.camera_scale, "input_scale": input_scale}
    raw = map_images(predict_task, context, ids, stage_dir=out, workers=workers, ray=ray,
                     desc="predict", progress=progress)
    res, failed, secs = {}, {}, []
    for iid, r in raw.items():
        if "error" in r:
            failed[iid] = r["error"]
            continue
        res[iid] = image_from_json(r["image"], f"predict {iid}")
        secs.append(r.get("seconds", 0.0))
    report_failures("predict", failed)
    res = with_failed(res, ids, failed, functools.partial(_blank, ds, next(iter(res.values()),
                                                                         None)))
    write_stage_outputs(out, res, {"stage": "predict", "checkpoint": os.fspath(ckpt),
                                   "data": data_record(data, part),
                                   "score_threshold": thr, "failed": failed,
                                   "input_scale": scale, "camera_scale": res_in.camera_scale,
                                   "resolution_source": res_in.source,
                                   "seconds_per_image": float(np.mean(secs)) if secs else 0.0})
    return res


def _blank(ds: KaggleDataset, like: ImageDetections | None, image_id: str) -> ImageDetections:
    """The empty prediction of an image that failed: the size of the images that did not
    (else the camera file's frame)."""
    if like is not None:
        return like.replace_detections([])
    K = ds.camera_frame()
    return ImageDetections(K.width, K.height, K, [], Frame(frame_scale(K)))


def _folder_resolution(ds: KaggleDataset, ids: Sequence[str], ckpt: str | os.PathLike,
                       digest: str, input_scale: float | None
                       ) -> tuple[InputResolution, float | None]:
    """The checkpoint's resolution and the input scale of the folder's first image (checked
    before any work: an unresolvable size or camera is one line naming the file)."""
    import cv2

    from nmr6d.errors import UsageError

    if input_scale is not None and not float(input_scale) > 0:
        raise UsageError(f"--input-scale must be > 0, got {input_scale!r}")
    res = _cached_resolution(os.fspath(ckpt), digest)
    if input_scale is not None:
        res = InputResolution(res.camera_scale, res.crop_top_frac, "--input-scale")
    if not ids:
        return res, input_scale
    first = ds.image_path(ids[0])
    im = cv2.imread(str(first), cv2.IMREAD_UNCHANGED) if first.is_file() else None
    if im is None:  # an unreadable image is that image's failure, reported per image
        return res, input_scale
    K = image_intrinsics(ds, (im.shape[1], im.shape[0]), first)
    return res, (float(input_scale) if input_scale is not None else res.input_scale(K))


__all__ = [
    "DetectionBatch", "detections_to_warp", "predict", "predict_dataset",
    "predict_image", "predict_task",
]
