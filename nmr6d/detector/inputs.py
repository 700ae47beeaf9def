"""Pre-processing: the data image to the network's input (top rows cropped, resized, zero-padded
to a multiple of 32; :class:`InputTransform`) and the intrinsics that follow. Pixels corner-
origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from nmr6d.geometry import Intrinsics

from .config import DetectorConfig


@dataclass(frozen=True)
class InputTransform:
    """Map between a data image (``image_width x image_height`` px) and the network input.

    Network px = (data px - (0, top)) * scale. ``width x height`` is the resized crop,
    ``pad_width x pad_height`` the padded tensor size.
    """

    image_width: int
    image_height: int
    top: int
    scale: float
    width: int
    height: int
    pad_width: int
    pad_height: int

    def boxes_to_net(self, boxes: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Boxes (..., 4) data px -> network px."""
        off = [0.0, float(self.top), 0.0, float(self.top)]
        if isinstance(boxes, torch.Tensor):
            return (boxes - boxes.new_tensor(off)) * self.scale
        return (np.asarray(boxes, dtype=np.float64) - np.array(off)) * self.scale

    def boxes_to_image(self, boxes: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Boxes (..., 4) network px -> data px."""
        off = [0.0, float(self.top), 0.0, float(self.top)]
        if isinstance(boxes, torch.Tensor):
            return boxes / self.scale + boxes.new_tensor(off)
        return np.asarray(boxes, dtype=np.float64) / self.scale + np.array(off)


def input_transform(cfg: DetectorConfig, image_width: int, image_height: int) -> InputTransform:
    """The :class:`InputTransform` of ``cfg`` for a data image of the given size (px)."""
    top = int(round(cfg.crop_top_frac * image_height))
    w = max(1, int(round(image_width * cfg.input_scale)))
    h = max(1, int(round((image_height - top) * cfg.input_scale)))
    m = cfg.pad_multiple
    return InputTransform(int(image_width), int(image_height), top, float(cfg.input_scale), w, h,
                          -(-w // m) * m, -(-h // m) * m)


def net_intrinsics(K: Intrinsics, tf: InputTransform) -> Intrinsics:
    """Intrinsics of the network input (crop by ``tf.top`` rows, then scale; px)."""
    Kc = K.crop(0, tf.top, K.width, K.height - tf.top)
    return Intrinsics(Kc.fx * tf.scale, Kc.fy * tf.scale, Kc.cx * tf.scale, Kc.cy * tf.scale,
                      tf.width, tf.height)


def _resize(a: np.ndarray, w: int, h: int, nearest: bool) -> np.ndarray:
    import cv2

    if a.shape[1] == w and a.shape[0] == h:
        return a
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return cv2.resize(a, (w, h), interpolation=interp)


def _whole_factor(scale: float) -> int | None:
    """k when ``scale`` is 1 / k for a whole k > 1 (to 1e-9), else None."""
    k = round(1.0 / scale)
    return k if k > 1 and abs(k * scale - 1.0) < 1e-9 else None


def prepare_array(a: np.ndarray, tf: InputTransform, nearest: bool = False) -> np.ndarray:
    """Crop / resize / zero-pad a data-resolution array (H, W[, C]) to the network input.

    A shrink by a whole factor k (e.g. full-resolution frames for a quarter-scale detector)
    averages exact k x k blocks: the crop is first padded (its last row / column repeated) or
    cut to k times the network size, so network px = data px * scale holds exactly, as for an
    image downscaled by k beforehand."""
    a = np.asarray(a)[tf.top:]
    k = _whole_factor(tf.scale)
    if k is not None:
        a = a[:k * tf.height, :k * tf.width]
        ph, pw = k * tf.height - a.shape[0], k * tf.width - a.shape[1]
        if ph or pw:
            a = np.pad(a, [(0, ph), (0, pw)] + [(0, 0)] * (a.ndim - 2), mode="edge")
    a = _resize(a, tf.width, tf.height, nearest)
    pad = [(0, tf.pad_height - tf.height), (0, tf.pad_width - tf.width)] + [(0, 0)] * (a.ndim - 2)
    return np.pad(a, pad)


def prepare_image(image: np.ndarray, cfg: DetectorConfig) -> tuple[torch.Tensor, InputTransform]:
    """RGB uint8 (H, W, 3) data image -> (uint8 tensor (3, Hp, Wp) for the network, transform)."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) RGB, got shape {image.shape}")
    tf = input_transform(cfg, image.shape[1], image.shape[0])
    x = prepare_array(image, tf, nearest=False)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1))), tf
