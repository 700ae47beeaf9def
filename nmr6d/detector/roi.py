"""RoIAlign written with ``torch.nn.functional.grid_sample`` (torchvision's ``aligned=True``
semantics, fixed sampling ratio), and the (batch index, box) RoI layout. Boxes (u0, v0, u1, v1)
in feature-map input px.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F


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
        # one image: sel is 0..K-1 (nonzero lists in order), no reorder (the copy would be of
        # the largest tensor here)
        out = pieces[0][1]
    else:
        order = torch.cat([p[0] for p in pieces])
        out = torch.cat([p[1] for p in pieces]).index_select(0, torch.argsort(order))
    if not bool(valid.all()):  # (times 1 changes nothing: most RoIs lie inside the map)
        out = out * valid[:, None]
    if s == 2:
        # avg_pool2d's window sum in its order, (x00 + x01) + x10 + x11, then / 4: the same
        # bits at half its time on the CPU (tests/test_detector.py)
        out = (((out[:, :, 0::2, 0::2] + out[:, :, 0::2, 1::2]) + out[:, :, 1::2, 0::2])
               + out[:, :, 1::2, 1::2]) / 4
    elif s > 1:
        out = F.avg_pool2d(out, s)
    return out.contiguous()


def rois_from_boxes(boxes: Sequence[torch.Tensor]) -> torch.Tensor:
    """List of per-image boxes (n_b, 4) -> (K, 5) RoIs with the batch index first."""
    rows = [torch.cat([b.new_full((len(b), 1), float(i)), b], 1) for i, b in enumerate(boxes)]
    return torch.cat(rows) if rows else torch.zeros((0, 5))
