"""Targets and losses: heatmap targets, the penalty-reduced focal loss, box jitter, the Bayesian
task weighting (:class:`UncertaintyWeights`), :class:`DetectorLoss` and the training module
that runs the heads on jittered ground-truth boxes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from .config import NUM_CLASSES, DetectorConfig
from .inputs import InputTransform, input_transform, net_intrinsics, prepare_array, prepare_image
from .network import (
    DenseOutput,
    Detections,
    DualHeadsDetector,
    RoIOutput,
    decode_centers,
    paste_mask,
)
from .pose import (
    box_world,
    canonical_quat,
    decode_rotation,
    decode_translation,
    encode_dims,
    encode_rotation,
    encode_translation,
    quat_conj,
    quat_mul,
    ray_quat,
)
from .roi import roi_align, rois_from_boxes

INST_NAMES = ("shape", "rot", "trans")
PAPER_INIT_WEIGHTS = (1.0, 8.0, 2.0)
LOG_VAR_RANGE = (-10.0, 10.0)  # clamp of s = log sigma^2: weights exp(-s) in [4.5e-5, 2.2e4]


@dataclass
class Targets:
    """Ground truth of one image at network resolution.

    boxes (n, 4) network px (visible-pixel boxes); model_ids (n,) int64; quats (n, 4) unit
    (w, x, y, z), camera frame; t (n, 3) metres, camera frame; masks (n, Hp, Wp) bool visible
    instance masks; ignore (Hp, Wp) bool: pixels whose detections are neither rewarded nor
    penalised (ignore regions, unlabelled or too small cars, padding); K (4,) network
    intrinsics (fx, fy, cx, cy) px; dims (n, 3) the cars' model sizes (width x, height y,
    length z of the mesh's bounding box, metres; None: not known, no dimensions loss).
    """

    boxes: torch.Tensor
    model_ids: torch.Tensor
    quats: torch.Tensor
    t: torch.Tensor
    masks: torch.Tensor
    ignore: torch.Tensor
    K: torch.Tensor
    dims: torch.Tensor | None = None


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
    ``fixed``: per task, keep its weight at ``init_k`` while the others are learned (the
    sub-class loss, which stays high, is otherwise weighted down: ``TrainConfig.shape_weight``).
    """

    def __init__(self, init: Sequence[float] = PAPER_INIT_WEIGHTS, learn: bool = True,
                 fixed: Sequence[bool] | None = None) -> None:
        super().__init__()
        s0 = -torch.log(torch.tensor([float(x) for x in init]))
        if not torch.all(torch.isfinite(s0)):
            raise ValueError(f"initial weights must be positive and finite, got {init!r}")
        self.learn = bool(learn)
        if self.learn:
            self.log_var = nn.Parameter(s0)
        else:
            self.register_buffer("log_var", s0)
        fx = torch.zeros(len(s0), dtype=torch.bool) if fixed is None else torch.tensor(
            [bool(x) for x in fixed])
        if fx.shape != s0.shape:
            raise ValueError(f"fixed needs one flag per task ({len(s0)}), got {fixed!r}")
        self.register_buffer("fixed", fx, persistent=False)
        self.register_buffer("init_log_var", s0.clone(), persistent=False)

    def clamped(self) -> torch.Tensor:
        s = self.log_var.clamp(*LOG_VAR_RANGE)
        return torch.where(self.fixed, self.init_log_var, s)

    def weights(self) -> torch.Tensor:
        """Current weights exp(-s) = 1 / sigma^2, (3,), detached."""
        return torch.exp(-self.clamped()).detach()

    def forward(self, losses: torch.Tensor) -> torch.Tensor:
        s = self.clamped()
        if self.learn:  # a fixed task adds no s_k (0 * log_var keeps it in the graph for DDP)
            reg = torch.where(self.fixed, 0.0 * self.log_var, s)
            return (torch.exp(-s) * losses + reg).sum()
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
                 shape_targets: torch.Tensor | None = None, dims_weight: float = 1.0,
                 shape_weight: float | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        # (num_classes, num_classes) soft sub-class labels, row = true class (None: one-hot)
        self.register_buffer("shape_targets", shape_targets, persistent=False)
        init = list(init_weights)
        if shape_weight is not None:  # the sub-class loss at a fixed weight, the others learned
            init[0] = float(shape_weight)
        self.inst = UncertaintyWeights(init, learn=bayesian,
                                       fixed=(shape_weight is not None, False, False))
        self.dims_weight = float(dims_weight)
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
            l_dims = _dims_loss(out.log_dims, targets, l_trans)
        else:  # keep every parameter in the graph (DistributedDataParallel needs it)
            zero = (out.mask_logits.sum() + out.cls_logits.sum() + out.quat.sum()
                    + out.trans.sum()
                    + (0.0 if out.log_dims is None else out.log_dims.sum())) * 0.0
            l_mask = l_shape = l_rot = l_trans = l_dims = zero
        inst = torch.stack([l_shape, l_rot, l_trans])
        l_inst = self.inst(inst)
        l_det = (l_hm + self.size_weight * l_size + self.offset_weight * l_off
                 + self.mask_weight * l_mask + self.dims_weight * l_dims)
        total = l_det + l_inst
        wts = self.inst.weights()
        parts = {"loss": float(total.detach()), "heatmap": float(l_hm.detach()),
                 "size": float(l_size.detach()), "offset": float(l_off.detach()),
                 "mask": float(l_mask.detach()), "dims": float(l_dims.detach()),
                 "shape": float(l_shape.detach()),
                 "rot": float(l_rot.detach()), "trans": float(l_trans.detach()),
                 "w_shape": float(wts[0]), "w_rot": float(wts[1]), "w_trans": float(wts[2]),
                 "n_rois": float(n)}
        return LossOutput(total, parts)


def _dims_loss(log_dims: torch.Tensor | None, targets: Sequence[Targets],
               ref: torch.Tensor) -> torch.Tensor:
    """L1 between the dimensions head's log(dims / prior) and the true models' (mean over
    cars and axes); 0 (in the graph) without the head, or when no target knows its sizes."""
    if log_dims is None:
        return ref.new_zeros(())
    if any(t.dims is None for t in targets):
        return log_dims.sum() * 0.0
    dims_t = torch.cat([t.dims for t in targets]).to(log_dims)
    return F.l1_loss(log_dims, encode_dims(dims_t))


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
