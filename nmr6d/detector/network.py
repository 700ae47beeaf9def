"""The network: the ResNet-like backbone with its FPN-style path, the CenterNet-style dense head,
the RoI heads (mask, sub-class, rotation, translation) and :class:`DualHeadsDetector`, with the
decoding of centres, boxes and pasted masks (image px, corner origin).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from nmr6d.detections import TOP_MODELS

from .config import DetectorConfig
from .identity import IdentityHead, identity_features
from .pose import box_features, box_world, decode_dims, decode_rotation, decode_translation
from .roi import roi_align, rois_from_boxes

TOP_K_CLASSES = TOP_MODELS  # sub-class candidates kept per detection (detections.json top_models)
_MEAN = 0.45 * 255.0
_STD = 0.25 * 255.0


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
            p = _add_upsampled(lat(c), p)
        return c1, self.smooth(p)


def _add_upsampled(fine: torch.Tensor, coarse: torch.Tensor) -> torch.Tensor:
    """``fine + F.interpolate(coarse, size=fine.shape[-2:], mode="nearest")``; when ``fine`` is
    exactly twice ``coarse`` (the padded input's usual case) added in place into ``fine``
    without building the upsampled map (nearest at 2x repeats each cell 2 x 2: the same sums).
    In place only without autograd (``fine`` is a fresh conv output, needed by no backward)."""
    B, C, h, w = coarse.shape
    if (fine.shape[-2:] == (2 * h, 2 * w) and not torch.is_grad_enabled()
            and fine.dtype == coarse.dtype):
        fine.view(B, C, h, 2, w, 2).add_(coarse[:, :, :, None, :, None])
        return fine
    return fine + F.interpolate(coarse, size=fine.shape[-2:], mode="nearest")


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
    frame, translation parameters (K, 3), mask logits (K, M, M), world-unit boxes (K, 4), and
    the dimensions head's log(dims / DIMS_PRIOR) (K, 3) (None without the head)."""

    cls_logits: torch.Tensor
    quat: torch.Tensor
    trans: torch.Tensor
    mask_logits: torch.Tensor
    box_world: torch.Tensor
    log_dims: torch.Tensor | None = None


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
        self.dims: nn.Module | None = None
        if cfg.dims_head:  # sees what the translation head sees: the size is tied to the depth
            self.dims = nn.Sequential(nn.Linear(cfg.pose_fc + 6, cfg.pose_fc // 2),
                                      nn.ReLU(inplace=True), nn.Linear(cfg.pose_fc // 2, 3))
            nn.init.normal_(self.dims[-1].weight, std=0.01)
            nn.init.zeros_(self.dims[-1].bias)
        self.identity: IdentityHead | None = IdentityHead(cfg) if cfg.identity_head else None

    def features(self, dense: DenseOutput, rois: torch.Tensor) -> torch.Tensor:
        """The RoI features (K, fpn_channels + widths[0], roi_size, roi_size) of ``rois``."""
        cfg = self.cfg
        st = dense.stride
        return torch.cat([
            roi_align(dense.p2, rois, cfg.roi_size, 1.0 / st, cfg.sampling_ratio),
            roi_align(dense.c1, rois, cfg.roi_size, 2.0 / st, cfg.sampling_ratio)], 1)

    def mask_logits(self, dense: DenseOutput, rois: torch.Tensor) -> torch.Tensor:
        """The mask head alone: logits (K, M, M) of ``rois``, equal to ``forward``'s."""
        return self.mask(self.features(dense, rois))[:, 0]

    def shared(self, dense: DenseOutput, rois: torch.Tensor, K: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """What the output layers read: mask logits (K, M, M), the 6-DoF head's FC features
        (K, pose_fc), the world-unit boxes (K, 4) and their features (K, 6) (the identity
        head's training cache reads the same, :mod:`nmr6d.train.identity`)."""
        f = self.features(dense, rois)
        mask = self.mask(f)[:, 0]
        h = self.pose_fc(self.pose_conv(f).flatten(1))
        bw = box_world(rois[:, 1:].to(f.dtype), K.to(f.dtype))
        return mask, h, bw, box_features(bw)

    def forward(self, dense: DenseOutput, rois: torch.Tensor, K: torch.Tensor) -> RoIOutput:
        """rois (K, 5) (batch, u0, v0, u1, v1) network px; K (K, 4) per-RoI (fx, fy, cx, cy)."""
        mask, h, bw, bf = self.shared(dense, rois, K)
        hb = torch.cat([h, bf], 1)
        log_dims = None if self.dims is None else self.dims(hb)
        return RoIOutput(self.class_logits(dense, rois, mask, h, bf), self.rot(h), self.trans(hb),
                         mask, bw, log_dims)

    def class_logits(self, dense: DenseOutput, rois: torch.Tensor, mask: torch.Tensor,
                     h: torch.Tensor, bf: torch.Tensor) -> torch.Tensor:
        """The sub-class logits (K, num_classes): the identity head's when the model has one
        (it reads the finer RoI, the mask logits, the 6-DoF features and the box features
        ``bf``), else ``cls(h)``."""
        if self.identity is None:
            return self.cls(h)
        feats = identity_features(dense.p2, dense.c1, rois, self.cfg, dense.stride)
        return self.identity(feats, mask, h, bf)


class DualHeadsDetector(nn.Module):
    """Backbone + CenterNet detector + RoI heads (instance segmentation and 6-DoF).

    ``forward(images)`` -> :class:`DenseOutput` (images (B, 3, Hp, Wp), uint8 or float in
    [0, 255], network input from :func:`prepare_image`); ``roi_heads(dense, rois, K)`` ->
    :class:`RoIOutput`; :meth:`detect` does both and decodes.
    """

    # the memory format the normalised input is put in (channels-last for a model whose weights
    # are, :func:`nmr6d.detector.inference.inference_model`)
    input_memory_format: torch.memory_format = torch.contiguous_format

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
        x = ((images.float() - _MEAN) / _STD).contiguous(memory_format=self.input_memory_format)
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
        dims = None if out.log_dims is None else decode_dims(out.log_dims)
        res = []
        start = 0
        for i in range(B):
            n = len(boxes[i])
            sl = slice(start, start + n)
            start += n
            top_p, top_i = prob[sl].topk(min(TOP_K_CLASSES, prob.shape[-1]), -1)
            res.append(Detections(boxes[i], scores[i], top_i[:, 0], top_p[:, 0],
                                  q[sl], t[sl], out.mask_logits[sl].sigmoid(), top_i, top_p,
                                  None if dims is None else dims[sl]))
        return res

    def _refine_boxes(self, dense: DenseOutput, boxes: list[torch.Tensor], K: torch.Tensor,
                      sizes: Sequence[tuple[int, int]]) -> list[torch.Tensor]:
        """One mask-box pass (see ``DetectorConfig.box_refine``); boxes per image, network px."""
        grown = [grow_boxes(b, self.cfg.box_refine_grow, sizes[i]) for i, b in enumerate(boxes)]
        # only the masks are used: the pose heads' work on the grown boxes would be thrown away
        masks = self.roi_heads.mask_logits(dense, rois_from_boxes(grown)) > 0.0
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
    (the first column is model_ids / class_probs); dims (n, 3) the dimensions head's car size
    (width x, height y, length z of the car's bounding box in its own frame, metres; None
    without the head).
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
    dims: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


def decode_centers(dense: DenseOutput, sizes: Sequence[tuple[int, int]], threshold: float,
                   max_detections: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Heatmap peaks -> per-image boxes (n, 4) network px and scores (n,), best first."""
    st = dense.stride
    hm = dense.heatmap.contiguous().sigmoid()  # a channel slice: max_pool2d is slow on it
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
