"""The Dual Heads Base Model (paper Sec. "Dual Heads Base Model"), in plain torch.

Architecture (see ``docs/detector.md`` for why)
------------------------------------------------
* Backbone: a small ResNet-like network (random init; BasicBlocks) with strides 2, 4, 8, 16, 32
  and an FPN-style top-down path merged at stride 4 (``p2``). The stride-2 stem output (``c1``)
  is kept for the RoI heads.
* 2-D detector: CenterNet-style, anchor-free. At stride 4: a centre heatmap (one class, "car"),
  the log box size and the sub-cell centre offset. Peaks of the heatmap (3x3 max-pool NMS) are
  the detections; their heatmap value is the score.
* RoIAlign (:func:`roi_align`), written with ``torch.nn.functional.grid_sample``, torchvision's
  ``aligned=True`` semantics, fixed ``sampling_ratio``. Each RoI samples ``p2`` (stride 4) and
  ``c1`` (stride 2) at ``roi_size x roi_size`` (14 x 14).
* Instance-segmentation head: box + score (from the detector) and a ``mask_size x mask_size``
  (28 x 28) mask per car, in the box's own frame (Mask R-CNN style).
* 6-DoF head: (i) from the RoI feature alone, the sub-class (car model id, 79 logits) and a unit
  quaternion; (ii) from the RoI feature concatenated with the box in world units
  ``((u - cx) / fx, (v - cy) / fy, w / fx, h / fy)`` (plus the logs of the last two), the
  translation (as 6D-VNet and the paper do).

Frames, units, parameterisations
--------------------------------
* Pixels are corner-origin (pixel (col i, row j) has its centre at (i + 0.5, j + 0.5)), as in
  :mod:`nmr6d.geometry`. Boxes are ``(u0, v0, u1, v1)`` px. The network sees the data image with
  the top ``crop_top_frac`` of its rows removed (no cars there; the paper crops them too),
  resized by ``input_scale`` and zero-padded right / bottom to a multiple of 32
  (:class:`InputTransform`); intrinsics follow (:func:`net_intrinsics`).
* Rotation: unit quaternions (w, x, y, z), scalar first, of R = Rz(c) Ry(b) Rx(a) (camera frame,
  OpenCV). With ``rotation_frame="allocentric"`` (default) the head predicts the rotation
  relative to the viewing ray through the RoI box centre, ``R_allo = R_ray^T R`` with ``R_ray``
  the smallest rotation taking the optical axis (0, 0, 1) to that ray: a crop looks the same for
  the same allocentric rotation wherever it is in the image. Outputs are converted back
  (``R = R_ray R_allo``). ``"egocentric"`` regresses R directly (6D-VNet).
  The loss is sign-invariant: ``min(|q - q*|_1, |q + q*|_1)``.
* Translation t = (x, y, z) metres, camera frame. ``trans_param="ray_logz"`` (default) regresses
  ``((x/z - uc) / bw, (y/z - vc) / bh, log z - log(H0 / bh))`` with (uc, vc, bw, bh) the box in
  world units and ``H0 = 1.5`` m a prior car height; ``"direct"`` regresses ``t / 10``.
  :func:`decode_translation` inverts either.

Losses (:class:`DetectorLoss`)
------------------------------
``L = L_det + L_inst``. ``L_det``: the CenterNet penalty-reduced focal loss on the heatmap
(normalised by the number of cars), L1 on the log size and on the offset, binary cross-entropy on
the 28 x 28 masks. ``L_inst = sum_k (exp(-s_k) L_k + s_k)``, k in (shape, rot, trans), s_k =
log sigma_k^2 learned (:class:`UncertaintyWeights`), initialised so the weights exp(-s_k) start
at 1, 8, 2 (the paper); ``learn=False`` keeps them fixed at those values ("w/o BWL").
L_shape: cross-entropy over the 79 ids; L_rot: the sign-invariant L1 above; L_trans: smooth L1
on the translation parameters. During training the RoI heads run on the ground-truth boxes,
randomly jittered (so they see boxes like the detector's); at inference on the detections.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from nmr6d.geometry import KAGGLE_HEIGHT, KAGGLE_TOP_CROP, Intrinsics

NUM_CLASSES = 79
TOP_K_CLASSES = 5  # sub-class candidates kept per detection (detections.json top_models)
INST_NAMES = ("shape", "rot", "trans")
PAPER_INIT_WEIGHTS = (1.0, 8.0, 2.0)
LOG_VAR_RANGE = (-10.0, 10.0)  # clamp of s = log sigma^2: weights exp(-s) in [4.5e-5, 2.2e4]
_MEAN = 0.45 * 255.0
_STD = 0.25 * 255.0

# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DetectorConfig:
    """Architecture and pre-processing of the detector (stored in every checkpoint).

    Attributes:
        widths: channels of the stem (stride 2) and the four stages (strides 4, 8, 16, 32).
        blocks: BasicBlocks per stage (strides 4 .. 32).
        fpn_channels: channels of the merged stride-4 map ``p2``.
        head_channels: channels of the shared centre-head conv.
        roi_size: RoIAlign output (roi_size x roi_size); the mask is ``2 * roi_size`` square.
        sampling_ratio: RoIAlign samples per bin along each axis (fixed, >= 1).
        mask_channels: channels of the mask head.
        pose_channels: channels of the pose head's convs; ``pose_fc``: its FC width.
        num_classes: sub-classes (car model ids 0..78).
        rotation_frame: "allocentric" (default) or "egocentric" (see module docs).
        trans_param: "ray_logz" (default) or "direct" (see module docs).
        prior_height: H0 in metres for "ray_logz".
        crop_top_frac: fraction of the image rows cut at the top (1480 / 2710 for Kaggle).
        input_scale: network pixels per data-image pixel.
        pad_multiple: network input padded to a multiple of this (the total stride).
        max_detections: peaks kept per image; ``score_threshold``: minimum score kept.
        box_refine: mask-box refinement passes at inference (0: the regressed boxes as they
            are); each pass runs the mask head on the box grown by ``box_refine_grow`` (about
            its centre) and replaces the box by the tight box of that mask (> 0.5), so a box
            regressed too small or too large (occluded cars) snaps to the car's visible pixels.
    """

    widths: tuple[int, ...] = (16, 32, 64, 96, 128)
    blocks: tuple[int, ...] = (1, 1, 1, 1)
    fpn_channels: int = 64
    head_channels: int = 48
    roi_size: int = 14
    sampling_ratio: int = 2
    mask_channels: int = 48
    pose_channels: int = 64
    pose_fc: int = 256
    num_classes: int = NUM_CLASSES
    rotation_frame: str = "allocentric"
    trans_param: str = "ray_logz"
    prior_height: float = 1.5
    crop_top_frac: float = KAGGLE_TOP_CROP / KAGGLE_HEIGHT
    input_scale: float = 1.0
    pad_multiple: int = 32
    max_detections: int = 100
    score_threshold: float = 0.3
    box_refine: int = 1
    box_refine_grow: float = 1.25

    def __post_init__(self) -> None:
        if len(self.widths) != 5 or len(self.blocks) != 4:
            raise ValueError("widths needs 5 entries (stem + 4 stages), blocks 4")
        if self.rotation_frame not in ("allocentric", "egocentric"):
            raise ValueError(f"rotation_frame must be 'allocentric' or 'egocentric', "
                             f"got {self.rotation_frame!r}")
        if self.trans_param not in ("ray_logz", "direct"):
            raise ValueError(f"trans_param must be 'ray_logz' or 'direct', "
                             f"got {self.trans_param!r}")
        if self.sampling_ratio < 1:
            raise ValueError(f"sampling_ratio must be >= 1, got {self.sampling_ratio}")
        if not (0.0 <= self.crop_top_frac < 1.0) or not (self.input_scale > 0):
            raise ValueError("crop_top_frac must lie in [0, 1) and input_scale be > 0")
        if self.box_refine < 0 or not (self.box_refine_grow >= 1.0):
            raise ValueError(f"box_refine must be >= 0 and box_refine_grow >= 1, got "
                             f"{self.box_refine} and {self.box_refine_grow}")

    @property
    def mask_size(self) -> int:
        """Side of the predicted RoI masks (2 * roi_size)."""
        return 2 * self.roi_size

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> DetectorConfig:
        names = {f.name for f in fields(DetectorConfig)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown detector config keys {unknown}")
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
        return DetectorConfig(**kw)

    @staticmethod
    def tiny(**kw: Any) -> DetectorConfig:
        """A very small model for tests (seconds on a CPU)."""
        base = dict(widths=(8, 8, 16, 16, 16), blocks=(1, 1, 1, 1), fpn_channels=16,
                    head_channels=16, roi_size=7, mask_channels=16, pose_channels=16, pose_fc=32)
        base.update(kw)
        return DetectorConfig(**base)


# --------------------------------------------------------------------------------------------
# Pre-processing: data image -> network input
# --------------------------------------------------------------------------------------------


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


def prepare_array(a: np.ndarray, tf: InputTransform, nearest: bool = False) -> np.ndarray:
    """Crop / resize / zero-pad a data-resolution array (H, W[, C]) to the network input."""
    a = np.asarray(a)[tf.top:]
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


# --------------------------------------------------------------------------------------------
# RoIAlign with grid_sample
# --------------------------------------------------------------------------------------------


def roi_align(features: torch.Tensor, rois: torch.Tensor, output_size: int | tuple[int, int],
              spatial_scale: float, sampling_ratio: int = 2, aligned: bool = True) -> torch.Tensor:
    """RoIAlign (torchvision semantics, fixed ``sampling_ratio``) built on ``grid_sample``.

    Args:
        features: (N, C, H, W).
        rois: (K, 5) rows ``(batch_index, x1, y1, x2, y2)`` in input-image px (corner-origin).
        output_size: (ph, pw) or an int.
        spatial_scale: feature cells per input px (1 / stride).
        sampling_ratio: bilinear samples per bin along each axis (>= 1), averaged.
        aligned: torchvision's ``aligned=True``: the box is shifted by -0.5 feature cells so
            feature cell i (centre at input px (i + 0.5) / spatial_scale) sits at coordinate i;
            ``False``: the legacy version (no shift, box size at least 1 cell).

    Returns (K, C, ph, pw). As torchvision, a sample at feature coordinate y (x alike) is 0 when
    ``y < -1`` or ``y > H`` and otherwise reads the bilinear interpolation with y clamped to
    [0, H - 1] (``padding_mode="border"`` plus a validity mask). Differentiable in ``features``.
    """
    ph, pw = (output_size, output_size) if isinstance(output_size, int) else output_size
    s = int(sampling_ratio)
    if s < 1:
        raise ValueError(f"sampling_ratio must be >= 1 (adaptive 0 is not supported), got {s}")
    N, C, H, W = features.shape
    if rois.numel() == 0:
        return features.new_zeros((0, C, ph, pw)) + 0.0 * features.sum()
    if rois.ndim != 2 or rois.shape[1] != 5:
        raise ValueError(f"rois must be (K, 5) (batch, x1, y1, x2, y2), got {tuple(rois.shape)}")
    rois = rois.to(features.dtype)
    off = 0.5 if aligned else 0.0
    x1 = rois[:, 1] * spatial_scale - off
    y1 = rois[:, 2] * spatial_scale - off
    rw = rois[:, 3] * spatial_scale - off - x1
    rh = rois[:, 4] * spatial_scale - off - y1
    if not aligned:
        rw, rh = rw.clamp_min(1.0), rh.clamp_min(1.0)
    ix = (torch.arange(pw * s, dtype=features.dtype, device=features.device) + 0.5) / s
    iy = (torch.arange(ph * s, dtype=features.dtype, device=features.device) + 0.5) / s
    xs = x1[:, None] + ix[None] * (rw / pw)[:, None]  # (K, pw*s) feature coordinates
    ys = y1[:, None] + iy[None] * (rh / ph)[:, None]  # (K, ph*s)
    valid = (((ys >= -1) & (ys <= H)).to(features.dtype)[:, :, None]
             * ((xs >= -1) & (xs <= W)).to(features.dtype)[:, None, :])  # (K, ph*s, pw*s)
    gx = (2.0 * xs + 1.0) / W - 1.0  # align_corners=False: index i <-> (2 i + 1) / W - 1
    gy = (2.0 * ys + 1.0) / H - 1.0
    grid = torch.stack(torch.broadcast_tensors(gx[:, None, :], gy[:, :, None]), -1)
    bidx = rois[:, 0].long()
    per_image = features.unbind(0)  # (slicing would make each backward fill a full-size grad)
    pieces = []
    for b in torch.unique(bidx).tolist():
        sel = torch.nonzero(bidx == b).flatten()
        g = grid[sel].reshape(1, -1, pw * s, 2)  # RoIs of image b stacked along the rows
        v = F.grid_sample(per_image[b][None], g, mode="bilinear", padding_mode="border",
                          align_corners=False)  # (1, C, n*ph*s, pw*s)
        pieces.append((sel, v.reshape(C, len(sel), ph * s, pw * s).transpose(0, 1)))
    if len(pieces) == 1 and len(pieces[0][0]) == rois.shape[0]:
        sel, v = pieces[0]
        out = v.index_select(0, torch.argsort(sel))
    else:
        order = torch.cat([p[0] for p in pieces])
        out = torch.cat([p[1] for p in pieces]).index_select(0, torch.argsort(order))
    out = out * valid[:, None]
    if s > 1:
        out = F.avg_pool2d(out, s)
    return out


def rois_from_boxes(boxes: Sequence[torch.Tensor]) -> torch.Tensor:
    """List of per-image boxes (n_b, 4) -> (K, 5) RoIs with the batch index first."""
    rows = [torch.cat([b.new_full((len(b), 1), float(i)), b], 1) for i, b in enumerate(boxes)]
    return torch.cat(rows) if rows else torch.zeros((0, 5))


# --------------------------------------------------------------------------------------------
# Rotation / translation parameterisations (torch)
# --------------------------------------------------------------------------------------------


def quat_mul(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Hamilton product of (..., 4) quaternions (w, x, y, z): R(p q) = R(p) R(q)."""
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack([pw * qw - px * qx - py * qy - pz * qz,
                        pw * qx + px * qw + py * qz - pz * qy,
                        pw * qy - px * qz + py * qw + pz * qx,
                        pw * qz + px * qy - py * qx + pz * qw], -1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (the inverse of a unit quaternion), (..., 4)."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def canonical_quat(q: torch.Tensor) -> torch.Tensor:
    """Normalise (..., 4) quaternions and flip them to w >= 0."""
    q = F.normalize(q, dim=-1)
    return torch.where(q[..., :1] < 0, -q, q)


def ray_quat(uv_world: torch.Tensor) -> torch.Tensor:
    """Quaternion (..., 4) of R_ray: the smallest rotation taking the optical axis (0, 0, 1) to
    the ray (u', v', 1) through the normalised image point ``uv_world`` (..., 2) =
    ((u - cx) / fx, (v - cy) / fy)."""
    d = F.normalize(torch.cat([uv_world, torch.ones_like(uv_world[..., :1])], -1), dim=-1)
    q = torch.stack([1.0 + d[..., 2], -d[..., 1], d[..., 0], torch.zeros_like(d[..., 0])], -1)
    return F.normalize(q, dim=-1)


def box_world(boxes: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Boxes (n, 4) px and per-box intrinsics (n, 4) = (fx, fy, cx, cy) px -> (n, 4) world units
    ``((u - cx) / fx, (v - cy) / fy, w / fx, h / fy)`` with (u, v) the box centre."""
    fx, fy, cx, cy = K.unbind(-1)
    u = 0.5 * (boxes[:, 0] + boxes[:, 2])
    v = 0.5 * (boxes[:, 1] + boxes[:, 3])
    w = (boxes[:, 2] - boxes[:, 0]).clamp_min(1e-3)
    h = (boxes[:, 3] - boxes[:, 1]).clamp_min(1e-3)
    return torch.stack([(u - cx) / fx, (v - cy) / fy, w / fx, h / fy], -1)


def box_features(bw: torch.Tensor) -> torch.Tensor:
    """The box input of the translation head: (n, 6) = world-unit box (n, 4) and the logs of its
    width and height (shifted to about unit range)."""
    return torch.cat([bw, 0.25 * torch.log(bw[:, 2:4]) + 1.0], -1)


def encode_translation(t: torch.Tensor, bw: torch.Tensor, cfg: DetectorConfig) -> torch.Tensor:
    """Translation (n, 3) metres, camera frame -> regression target (n, 3) (module docs)."""
    if cfg.trans_param == "direct":
        return t / 10.0
    z = t[:, 2].clamp_min(1e-3)
    return torch.stack([(t[:, 0] / z - bw[:, 0]) / bw[:, 2], (t[:, 1] / z - bw[:, 1]) / bw[:, 3],
                        torch.log(z) - torch.log(cfg.prior_height / bw[:, 3])], -1)


def decode_translation(p: torch.Tensor, bw: torch.Tensor, cfg: DetectorConfig) -> torch.Tensor:
    """Inverse of :func:`encode_translation`: (n, 3) parameters -> t (n, 3) metres."""
    if cfg.trans_param == "direct":
        return p * 10.0
    z = torch.exp(p[:, 2].clamp(-6.0, 6.0)) * cfg.prior_height / bw[:, 3]
    return torch.stack([z * (bw[:, 0] + p[:, 0] * bw[:, 2]), z * (bw[:, 1] + p[:, 1] * bw[:, 3]),
                        z], -1)


def encode_rotation(q_ego: torch.Tensor, bw: torch.Tensor, cfg: DetectorConfig) -> torch.Tensor:
    """Camera-frame (egocentric) unit quaternions (n, 4) -> the head's target frame."""
    if cfg.rotation_frame == "egocentric":
        return canonical_quat(q_ego)
    return canonical_quat(quat_mul(quat_conj(ray_quat(bw[:, :2])), q_ego))


def decode_rotation(q: torch.Tensor, bw: torch.Tensor, cfg: DetectorConfig) -> torch.Tensor:
    """The head's quaternions (n, 4) -> camera-frame unit quaternions (n, 4), w >= 0."""
    q = F.normalize(q, dim=-1)
    if cfg.rotation_frame == "egocentric":
        return canonical_quat(q)
    return canonical_quat(quat_mul(ray_quat(bw[:, :2]), q))


# --------------------------------------------------------------------------------------------
# Network
# --------------------------------------------------------------------------------------------


def _cbr(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class BasicBlock(nn.Module):
    """ResNet BasicBlock: two 3x3 conv-BN, identity (or 1x1 strided) shortcut, ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.stride = stride
        self.short = None
        if stride != 1 or cin != cout:
            # The 1x1 strided shortcut as a stride-1 1x1 conv of x[..., ::stride, ::stride] (the
            # same map, the same parameters): torch's oneDNN 1x1 backward-weights kernel for a
            # stride > 1 on channels_last input with fewer than 16 input channels writes past
            # its workspace (heap corruption; uxlfoundation/oneDNN#6035).
            self.short = nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False),
                                       nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        s = self.stride
        return F.relu(y + (x if self.short is None else self.short(x[:, :, ::s, ::s])),
                      inplace=True)


class Backbone(nn.Module):
    """Small ResNet-like backbone + top-down merge: image -> (c1 stride 2, p2 stride 4)."""

    def __init__(self, cfg: DetectorConfig) -> None:
        super().__init__()
        w0, w1, w2, w3, w4 = cfg.widths
        self.stem = _cbr(3, w0, 2)
        self.layer1 = nn.Sequential(_cbr(w0, w1, 2), *[BasicBlock(w1, w1)
                                                       for _ in range(cfg.blocks[0])])
        layers = []
        for cin, cout, nb in ((w1, w2, cfg.blocks[1]), (w2, w3, cfg.blocks[2]),
                              (w3, w4, cfg.blocks[3])):
            layers.append(nn.Sequential(BasicBlock(cin, cout, 2),
                                        *[BasicBlock(cout, cout) for _ in range(nb - 1)]))
        self.layer2, self.layer3, self.layer4 = layers
        f = cfg.fpn_channels
        self.lat = nn.ModuleList([nn.Conv2d(c, f, 1) for c in (w1, w2, w3, w4)])
        self.smooth = _cbr(f, f)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c1 = self.stem(x)
        c2 = self.layer1(c1)
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        p = self.lat[3](c5)
        for lat, c in ((self.lat[2], c4), (self.lat[1], c3), (self.lat[0], c2)):
            p = lat(c) + F.interpolate(p, size=c.shape[-2:], mode="nearest")
        return c1, self.smooth(p)


@dataclass
class DenseOutput:
    """Dense outputs for a batch: heatmap logits (B, 1, h, w), log size (B, 2, h, w) (log of
    box w, h in stride-4 cells), centre offset (B, 2, h, w) (cells), and the features."""

    heatmap: torch.Tensor
    size: torch.Tensor
    offset: torch.Tensor
    c1: torch.Tensor
    p2: torch.Tensor
    stride: int = 4


@dataclass
class RoIOutput:
    """RoI-head outputs for K boxes: class logits (K, 79), raw quaternions (K, 4) in the head's
    frame, translation parameters (K, 3), mask logits (K, M, M), world-unit boxes (K, 4)."""

    cls_logits: torch.Tensor
    quat: torch.Tensor
    trans: torch.Tensor
    mask_logits: torch.Tensor
    box_world: torch.Tensor


class RoIHeads(nn.Module):
    """The two RoI heads: instance mask, and 6-DoF (sub-class + quaternion | translation)."""

    def __init__(self, cfg: DetectorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        cin = cfg.fpn_channels + cfg.widths[0]
        m = cfg.mask_channels
        self.mask = nn.Sequential(
            nn.Conv2d(cin, m, 3, 1, 1), nn.ReLU(inplace=True),
            nn.Conv2d(m, m, 3, 1, 1), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(m, m // 2, 2, 2), nn.ReLU(inplace=True),
            nn.Conv2d(m // 2, m // 2, 3, 1, 1), nn.ReLU(inplace=True),
            nn.Conv2d(m // 2, 1, 1))
        p = cfg.pose_channels
        half = (cfg.roi_size + 1) // 2
        self.pose_conv = nn.Sequential(
            nn.Conv2d(cin, p, 3, 2, 1), nn.ReLU(inplace=True),
            nn.Conv2d(p, p, 3, 1, 1), nn.ReLU(inplace=True))
        self.pose_fc = nn.Sequential(
            nn.Linear(p * half * half, cfg.pose_fc), nn.ReLU(inplace=True),
            nn.Linear(cfg.pose_fc, cfg.pose_fc), nn.ReLU(inplace=True))
        self.cls = nn.Linear(cfg.pose_fc, cfg.num_classes)
        self.rot = nn.Linear(cfg.pose_fc, 4)
        self.trans = nn.Sequential(nn.Linear(cfg.pose_fc + 6, cfg.pose_fc // 2),
                                   nn.ReLU(inplace=True), nn.Linear(cfg.pose_fc // 2, 3))
        nn.init.normal_(self.rot.weight, std=0.01)
        nn.init.normal_(self.trans[-1].weight, std=0.01)
        nn.init.zeros_(self.trans[-1].bias)

    def forward(self, dense: DenseOutput, rois: torch.Tensor, K: torch.Tensor) -> RoIOutput:
        """rois (K, 5) (batch, u0, v0, u1, v1) network px; K (K, 4) per-RoI (fx, fy, cx, cy)."""
        cfg = self.cfg
        st = dense.stride
        f = torch.cat([
            roi_align(dense.p2, rois, cfg.roi_size, 1.0 / st, cfg.sampling_ratio),
            roi_align(dense.c1, rois, cfg.roi_size, 2.0 / st, cfg.sampling_ratio)], 1)
        mask = self.mask(f)[:, 0]
        h = self.pose_fc(self.pose_conv(f).flatten(1))
        bw = box_world(rois[:, 1:].to(f.dtype), K.to(f.dtype))
        trans = self.trans(torch.cat([h, box_features(bw)], 1))
        return RoIOutput(self.cls(h), self.rot(h), trans, mask, bw)


class DualHeadsDetector(nn.Module):
    """Backbone + CenterNet detector + RoI heads (instance segmentation and 6-DoF).

    ``forward(images)`` -> :class:`DenseOutput` (images (B, 3, Hp, Wp), uint8 or float in
    [0, 255], network input from :func:`prepare_image`); ``roi_heads(dense, rois, K)`` ->
    :class:`RoIOutput`; :meth:`detect` does both and decodes.
    """

    def __init__(self, cfg: DetectorConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or DetectorConfig()
        c = self.cfg
        self.backbone = Backbone(c)
        self.center = nn.Sequential(nn.Conv2d(c.fpn_channels, c.head_channels, 3, 1, 1),
                                    nn.ReLU(inplace=True), nn.Conv2d(c.head_channels, 5, 1))
        nn.init.normal_(self.center[-1].weight, std=0.01)
        with torch.no_grad():
            self.center[-1].bias.copy_(torch.tensor([-2.19, 1.0, 1.0, 0.0, 0.0]))
        self.roi_heads = RoIHeads(c)

    def forward(self, images: torch.Tensor) -> DenseOutput:
        x = (images.float() - _MEAN) / _STD
        c1, p2 = self.backbone(x)
        o = self.center(p2)
        return DenseOutput(o[:, :1], o[:, 1:3], o[:, 3:5], c1, p2, 4)

    @torch.no_grad()
    def detect(self, images: torch.Tensor, K: torch.Tensor, valid_size: Sequence[tuple[int, int]]
               | None = None, score_threshold: float | None = None,
               max_detections: int | None = None) -> list[Detections]:
        """Detect cars in a batch of network inputs.

        Args:
            images: (B, 3, Hp, Wp) network inputs.
            K: (B, 4) network-input intrinsics (fx, fy, cx, cy) px.
            valid_size: per image (width, height) of the unpadded input; boxes are clipped to
                it and peaks outside it dropped (default: the full tensor).
            score_threshold / max_detections: defaults from the config.

        Returns one :class:`Detections` per image, in network px.
        """
        cfg = self.cfg
        thr = cfg.score_threshold if score_threshold is None else score_threshold
        kmax = cfg.max_detections if max_detections is None else max_detections
        dense = self(images)
        B = images.shape[0]
        sizes = valid_size or [(images.shape[-1], images.shape[-2])] * B
        boxes, scores = decode_centers(dense, sizes, thr, kmax)
        Kr = torch.cat([K[i:i + 1].expand(len(b), 4) for i, b in enumerate(boxes)]) if B else K
        for _ in range(cfg.box_refine):
            boxes = self._refine_boxes(dense, boxes, Kr.float(), sizes)
        out = self.roi_heads(dense, rois_from_boxes(boxes), Kr.float())
        q = decode_rotation(out.quat, out.box_world, cfg)
        t = decode_translation(out.trans, out.box_world, cfg)
        prob = out.cls_logits.softmax(-1)
        res = []
        start = 0
        for i in range(B):
            n = len(boxes[i])
            sl = slice(start, start + n)
            start += n
            top_p, top_i = prob[sl].topk(min(TOP_K_CLASSES, prob.shape[-1]), -1)
            res.append(Detections(boxes[i], scores[i], top_i[:, 0], top_p[:, 0],
                                  q[sl], t[sl], out.mask_logits[sl].sigmoid(), top_i, top_p))
        return res

    def _refine_boxes(self, dense: DenseOutput, boxes: list[torch.Tensor], K: torch.Tensor,
                      sizes: Sequence[tuple[int, int]]) -> list[torch.Tensor]:
        """One mask-box pass (see ``DetectorConfig.box_refine``); boxes per image, network px."""
        grown = [grow_boxes(b, self.cfg.box_refine_grow, sizes[i]) for i, b in enumerate(boxes)]
        masks = self.roi_heads(dense, rois_from_boxes(grown), K).mask_logits > 0.0
        tight = mask_boxes(masks, torch.cat(grown) if grown else torch.zeros((0, 4)))
        keep = masks.flatten(1).any(1)
        out, start = [], 0
        for b in boxes:
            sl = slice(start, start + len(b))
            start += len(b)
            out.append(torch.where(keep[sl, None], tight[sl], b))
        return out


def grow_boxes(boxes: torch.Tensor, factor: float, size: tuple[int, int]) -> torch.Tensor:
    """Boxes (n, 4) px scaled by ``factor`` about their centres, clipped to ``size`` (W, H)."""
    c = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    half = 0.5 * factor * (boxes[:, 2:] - boxes[:, :2])
    lo = torch.maximum(c - half, torch.zeros(2))
    hi = torch.minimum(c + half, torch.tensor([float(size[0]), float(size[1])]))
    return torch.cat([lo, hi], 1)


def mask_boxes(masks: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Tight boxes (n, 4) px of RoI masks (n, M, M) bool in the frames of ``boxes`` (n, 4):
    mask cell (i, j) covers the box's (j, i)-th 1/M x 1/M cell (an empty mask gives the box
    itself)."""
    n, M = masks.shape[0], masks.shape[-1]
    if n == 0:
        return boxes.clone()
    cols, rows = masks.any(1), masks.any(2)  # (n, M): any mask pixel in column / row
    idx = torch.arange(M)
    big = torch.full((n, M), M)

    def span(occ: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        first = torch.where(occ, idx, big).amin(1)
        last = torch.where(occ, idx, -1).amax(1) + 1
        empty = ~occ.any(1)
        return (torch.where(empty, 0, first).float() / M,
                torch.where(empty, M, last).float() / M)

    x0, x1 = span(cols)
    y0, y1 = span(rows)
    w, h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    return torch.stack([boxes[:, 0] + x0 * w, boxes[:, 1] + y0 * h,
                        boxes[:, 0] + x1 * w, boxes[:, 1] + y1 * h], 1)


@dataclass
class Detections:
    """Detections of one image (tensors, network px unless mapped back).

    boxes (n, 4) (u0, v0, u1, v1) px; scores (n,) heatmap peak in [0, 1]; model_ids (n,) int64
    (0..78); class_probs (n,) the softmax probability of that id; quats (n, 4) unit (w, x, y, z),
    w >= 0, camera frame; t (n, 3) metres, camera frame; masks (n, M, M) probabilities in the
    box's frame (M = 28 by default: mask pixel (i, j) covers the box's (j, i)-th 1/M x 1/M cell);
    top_ids / top_probs (n, k): the k = ``TOP_K_CLASSES`` most probable sub-classes, best first
    (the first column is model_ids / class_probs).
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    model_ids: torch.Tensor
    class_probs: torch.Tensor
    quats: torch.Tensor
    t: torch.Tensor
    masks: torch.Tensor
    top_ids: torch.Tensor | None = None
    top_probs: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


def decode_centers(dense: DenseOutput, sizes: Sequence[tuple[int, int]], threshold: float,
                   max_detections: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Heatmap peaks -> per-image boxes (n, 4) network px and scores (n,), best first."""
    st = dense.stride
    hm = dense.heatmap.sigmoid()
    peak = (F.max_pool2d(hm, 3, 1, 1) == hm) & (hm >= threshold)
    B, _, h, w = hm.shape
    boxes, scores = [], []
    for b in range(B):
        W, H = sizes[b]
        pk = peak[b, 0].clone()
        pk[:, int(math.ceil(W / st)):] = False
        pk[int(math.ceil(H / st)):, :] = False
        ys, xs = torch.nonzero(pk, as_tuple=True)
        sc = hm[b, 0, ys, xs]
        order = torch.argsort(sc, descending=True, stable=True)[:max_detections]
        ys, xs, sc = ys[order], xs[order], sc[order]
        cx = (xs.float() + dense.offset[b, 0, ys, xs]) * st
        cy = (ys.float() + dense.offset[b, 1, ys, xs]) * st
        bw = torch.exp(dense.size[b, 0, ys, xs].clamp(-4, 8)) * st
        bh = torch.exp(dense.size[b, 1, ys, xs].clamp(-4, 8)) * st
        bx = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], -1)
        bx = torch.stack([bx[:, 0].clamp(0, W), bx[:, 1].clamp(0, H), bx[:, 2].clamp(0, W),
                          bx[:, 3].clamp(0, H)], -1)
        keep = ((bx[:, 2] - bx[:, 0]) > 0.5) & ((bx[:, 3] - bx[:, 1]) > 0.5)
        boxes.append(bx[keep])
        scores.append(sc[keep])
    return boxes, scores


def paste_mask(mask: torch.Tensor, box: Sequence[float], width: int, height: int,
               threshold: float | None = 0.5) -> tuple[torch.Tensor, tuple[int, int]]:
    """Paste an (M, M) RoI mask (probabilities) into the image pixels its box covers.

    Returns (window, (u0, v0)): the (h, w) window of whole image pixels [u0, u1) x [v0, v1)
    covering the box (clipped to the ``width x height`` image), holding the mask bilinearly
    sampled at each pixel centre (pixel (i, j) centre at (i + 0.5, j + 0.5)), thresholded to
    bool when ``threshold`` is given. An empty window for a box outside the image.
    """
    u0, v0, u1, v1 = (float(x) for x in box)
    iu0, iv0 = max(0, int(math.floor(u0))), max(0, int(math.floor(v0)))
    iu1, iv1 = min(int(width), int(math.ceil(u1))), min(int(height), int(math.ceil(v1)))
    if iu1 <= iu0 or iv1 <= iv0:
        out = torch.zeros((0, 0))
        return (out > 0 if threshold is not None else out), (iu0, iv0)
    bw, bh = max(u1 - u0, 1e-6), max(v1 - v0, 1e-6)
    gx = 2.0 * (torch.arange(iu0, iu1, dtype=torch.float32) + 0.5 - u0) / bw - 1.0
    gy = 2.0 * (torch.arange(iv0, iv1, dtype=torch.float32) + 0.5 - v0) / bh - 1.0
    grid = torch.stack(torch.broadcast_tensors(gx[None, :], gy[:, None]), -1)[None]
    win = F.grid_sample(mask.float()[None, None], grid, mode="bilinear", padding_mode="border",
                        align_corners=False)[0, 0]
    return (win >= threshold if threshold is not None else win), (iu0, iv0)


# --------------------------------------------------------------------------------------------
# Targets and losses
# --------------------------------------------------------------------------------------------


@dataclass
class Targets:
    """Ground truth of one image at network resolution.

    boxes (n, 4) network px (visible-pixel boxes); model_ids (n,) int64; quats (n, 4) unit
    (w, x, y, z), camera frame; t (n, 3) metres, camera frame; masks (n, Hp, Wp) bool visible
    instance masks; ignore (Hp, Wp) bool: pixels whose detections are neither rewarded nor
    penalised (ignore regions, unlabelled or too small cars, padding); K (4,) network
    intrinsics (fx, fy, cx, cy) px.
    """

    boxes: torch.Tensor
    model_ids: torch.Tensor
    quats: torch.Tensor
    t: torch.Tensor
    masks: torch.Tensor
    ignore: torch.Tensor
    K: torch.Tensor


def heatmap_targets(targets: Sequence[Targets], shape: tuple[int, int], stride: int,
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor,
                               torch.Tensor]:
    """Dense CenterNet targets: (heatmap (B, 1, h, w), weight (B, 1, h, w), positive indices
    (P, 3) (b, y, x), log size (P, 2), offset (P, 2)).

    Elliptic Gaussians (sigma = 0.54 * side / 6 cells, at least 0.5) centred on the box centre's
    cell; heatmap weight 0 on ignored pixels (any ignored pixel in the cell) except at peaks.
    """
    h, w = shape
    B = len(targets)
    hm = torch.zeros((B, 1, h, w))
    wt = torch.ones((B, 1, h, w))
    ys_g = torch.arange(h, dtype=torch.float32)[:, None]
    xs_g = torch.arange(w, dtype=torch.float32)[None, :]
    idx, size, off = [], [], []
    for b, tg in enumerate(targets):
        ig = tg.ignore.detach().cpu().float()[None, None]
        if ig.shape[-2] != h * stride or ig.shape[-1] != w * stride:
            ig = F.interpolate(ig, size=(h * stride, w * stride), mode="nearest")
        wt[b] = 1.0 - F.max_pool2d(ig, stride)[0]
        for box in tg.boxes.detach().cpu().float():
            cx, cy = (box[0] + box[2]) / (2 * stride), (box[1] + box[3]) / (2 * stride)
            bw, bh = (box[2] - box[0]) / stride, (box[3] - box[1]) / stride
            ix, iy = int(cx.clamp(0, w - 1e-3)), int(cy.clamp(0, h - 1e-3))
            sx, sy = max(0.5, 0.54 * float(bw) / 6), max(0.5, 0.54 * float(bh) / 6)
            g = torch.exp(-((xs_g - ix) ** 2 / (2 * sx * sx) + (ys_g - iy) ** 2 / (2 * sy * sy)))
            hm[b, 0] = torch.maximum(hm[b, 0], g)
            wt[b, 0, iy, ix] = 1.0
            idx.append((b, iy, ix))
            size.append(torch.log(torch.stack([bw, bh]).clamp_min(0.25)))
            off.append(torch.stack([cx - ix, cy - iy]))
    P = len(idx)
    return (hm, wt, torch.tensor(idx, dtype=torch.long).reshape(P, 3),
            torch.stack(size) if P else torch.zeros((0, 2)),
            torch.stack(off) if P else torch.zeros((0, 2)))


def focal_loss(logits: torch.Tensor, gt: torch.Tensor, weight: torch.Tensor,
               n_pos: int) -> torch.Tensor:
    """CenterNet's penalty-reduced pixel-wise focal loss (alpha 2, beta 4), / max(1, n_pos)."""
    p = logits.sigmoid().clamp(1e-4, 1 - 1e-4)
    pos = gt >= 1.0 - 1e-6
    log_p = F.logsigmoid(logits)
    log_1p = F.logsigmoid(-logits)
    lp = -((1 - p) ** 2) * log_p * pos
    ln = -((1 - gt) ** 4) * p ** 2 * log_1p * (~pos)
    return ((lp + ln) * weight).sum() / max(1, n_pos)


def jitter_boxes(boxes: torch.Tensor, gen: torch.Generator, shift: float = 0.08,
                 scale: float = 0.10) -> torch.Tensor:
    """Randomly jittered copies of boxes (n, 4): centre moved by N(0, shift * side), each side
    scaled by exp(N(0, scale))."""
    n = boxes.shape[0]
    r = torch.randn((n, 4), generator=gen).to(boxes.device)
    w, h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    cx = 0.5 * (boxes[:, 0] + boxes[:, 2]) + r[:, 0] * shift * w
    cy = 0.5 * (boxes[:, 1] + boxes[:, 3]) + r[:, 1] * shift * h
    w2, h2 = 0.5 * w * torch.exp(r[:, 2] * scale), 0.5 * h * torch.exp(r[:, 3] * scale)
    return torch.stack([cx - w2, cy - h2, cx + w2, cy + h2], -1)


class UncertaintyWeights(nn.Module):
    """Homoscedastic (Bayesian) task weighting (Kendall et al.; paper eq. L_inst).

    ``L = sum_k exp(-s_k) L_k + s_k`` with s_k = log sigma_k^2 learned, k = shape, rot, trans;
    initialised to ``-log(init)`` so the weights ``exp(-s_k) = 1 / sigma_k^2`` start at ``init``
    (1, 8, 2). s is clamped to :data:`LOG_VAR_RANGE` in the forward, so the weights always lie in
    [4.5e-5, 2.2e4] (positive, finite). ``learn=False``: ``L = sum_k init_k L_k`` (fixed).
    """

    def __init__(self, init: Sequence[float] = PAPER_INIT_WEIGHTS, learn: bool = True) -> None:
        super().__init__()
        s0 = -torch.log(torch.tensor([float(x) for x in init]))
        if not torch.all(torch.isfinite(s0)):
            raise ValueError(f"initial weights must be positive and finite, got {init!r}")
        self.learn = bool(learn)
        if self.learn:
            self.log_var = nn.Parameter(s0)
        else:
            self.register_buffer("log_var", s0)

    def clamped(self) -> torch.Tensor:
        return self.log_var.clamp(*LOG_VAR_RANGE)

    def weights(self) -> torch.Tensor:
        """Current weights exp(-s) = 1 / sigma^2, (3,), detached."""
        return torch.exp(-self.clamped()).detach()

    def forward(self, losses: torch.Tensor) -> torch.Tensor:
        s = self.clamped()
        if self.learn:
            return (torch.exp(-s) * losses + s).sum()
        return (torch.exp(-s) * losses).sum()


@dataclass
class LossOutput:
    """Total loss and its parts (floats, detached) for logging."""

    total: torch.Tensor
    parts: dict[str, float] = field(default_factory=dict)


class DetectorLoss(nn.Module):
    """``L = L_det + L_inst`` (module docs). Holds the learned log-variances."""

    def __init__(self, cfg: DetectorConfig, bayesian: bool = True,
                 init_weights: Sequence[float] = PAPER_INIT_WEIGHTS, size_weight: float = 1.0,
                 offset_weight: float = 1.0, mask_weight: float = 1.0,
                 shape_targets: torch.Tensor | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        # (num_classes, num_classes) soft sub-class labels, row = true class (None: one-hot)
        self.register_buffer("shape_targets", shape_targets, persistent=False)
        self.inst = UncertaintyWeights(init_weights, learn=bayesian)
        self.size_weight, self.offset_weight, self.mask_weight = (size_weight, offset_weight,
                                                                  mask_weight)

    def forward(self, model: DualHeadsDetector, images: torch.Tensor, targets: Sequence[Targets],
                gen: torch.Generator, jitter: bool = True) -> LossOutput:
        """Run ``model`` on ``images`` (B, 3, Hp, Wp) and return the loss against ``targets``.

        ``gen`` drives the box jitter (deterministic for a seeded generator)."""
        cfg = self.cfg
        dense = model(images)
        dev = dense.heatmap.device
        h, w = dense.heatmap.shape[-2:]
        hm, wt, idx, size_t, off_t = (x.to(dev) for x in heatmap_targets(targets, (h, w),
                                                                          dense.stride))
        n_pos = idx.shape[0]
        l_hm = focal_loss(dense.heatmap, hm, wt, n_pos)
        if n_pos:
            b, y, x = idx.unbind(1)
            l_size = F.l1_loss(dense.size[b, :, y, x], size_t)
            l_off = F.l1_loss(dense.offset[b, :, y, x], off_t)
        else:
            l_size = dense.size.sum() * 0.0
            l_off = dense.offset.sum() * 0.0
        # RoI heads on (jittered) ground-truth boxes.
        boxes = [(jitter_boxes(t.boxes.float(), gen) if jitter else t.boxes.float())
                 for t in targets]
        rois = rois_from_boxes(boxes)
        Kr = torch.cat([t.K.float()[None].expand(len(t.boxes), 4) for t in targets])
        out = model.roi_heads(dense, rois, Kr)
        n = rois.shape[0]
        if n:
            masks = torch.cat([t.masks for t in targets]).float()[:, None]
            mrois = torch.cat([torch.arange(n, dtype=rois.dtype, device=rois.device)[:, None],
                               rois[:, 1:]], 1)
            m_t = roi_align(masks, mrois, cfg.mask_size, 1.0, cfg.sampling_ratio)[:, 0] >= 0.5
            l_mask = F.binary_cross_entropy_with_logits(out.mask_logits, m_t.float())
            labels = torch.cat([t.model_ids for t in targets]).long()
            if self.shape_targets is None:
                l_shape = F.cross_entropy(out.cls_logits, labels)
            else:  # cross entropy against the soft labels of the true classes
                l_shape = -(self.shape_targets[labels]
                            * F.log_softmax(out.cls_logits, -1)).sum(-1).mean()
            q_t = encode_rotation(torch.cat([t.quats for t in targets]).float(), out.box_world,
                                  cfg)
            q = F.normalize(out.quat, dim=-1)
            l_rot = torch.minimum((q - q_t).abs().sum(-1), (q + q_t).abs().sum(-1)).mean()
            tr_t = encode_translation(torch.cat([t.t for t in targets]).float(), out.box_world,
                                      cfg)
            l_trans = F.smooth_l1_loss(out.trans, tr_t, beta=0.05, reduction="none").sum(-1).mean()
        else:  # keep every parameter in the graph (DistributedDataParallel needs it)
            zero = (out.mask_logits.sum() + out.cls_logits.sum() + out.quat.sum()
                    + out.trans.sum()) * 0.0
            l_mask = l_shape = l_rot = l_trans = zero
        inst = torch.stack([l_shape, l_rot, l_trans])
        l_inst = self.inst(inst)
        l_det = (l_hm + self.size_weight * l_size + self.offset_weight * l_off
                 + self.mask_weight * l_mask)
        total = l_det + l_inst
        wts = self.inst.weights()
        parts = {"loss": float(total.detach()), "heatmap": float(l_hm.detach()),
                 "size": float(l_size.detach()), "offset": float(l_off.detach()),
                 "mask": float(l_mask.detach()), "shape": float(l_shape.detach()),
                 "rot": float(l_rot.detach()), "trans": float(l_trans.detach()),
                 "w_shape": float(wts[0]), "w_rot": float(wts[1]), "w_trans": float(wts[2]),
                 "n_rois": float(n)}
        return LossOutput(total, parts)


class TrainModule(nn.Module):
    """Detector and loss in one module (what DistributedDataParallel wraps): ``forward`` returns
    the :class:`LossOutput`."""

    def __init__(self, model: DualHeadsDetector, loss: DetectorLoss) -> None:
        super().__init__()
        self.model = model
        self.loss = loss

    def forward(self, images: torch.Tensor, targets: Sequence[Targets], gen: torch.Generator,
                jitter: bool = True) -> LossOutput:
        return self.loss(self.model, images, targets, gen, jitter)


__all__ = [
    "INST_NAMES", "NUM_CLASSES", "PAPER_INIT_WEIGHTS", "DenseOutput", "DetectorConfig",
    "DetectorLoss", "Detections", "DualHeadsDetector", "InputTransform", "LossOutput",
    "RoIOutput", "Targets", "TrainModule", "UncertaintyWeights", "box_world", "canonical_quat",
    "decode_centers", "decode_rotation", "decode_translation", "encode_rotation",
    "encode_translation", "focal_loss", "heatmap_targets", "input_transform", "jitter_boxes",
    "net_intrinsics", "paste_mask", "prepare_array", "prepare_image", "quat_conj", "quat_mul",
    "ray_quat", "roi_align", "rois_from_boxes",
]
