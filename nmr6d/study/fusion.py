"""Measuring the fusion's weights (:mod:`nmr6d.refine.fusion`) on a labelled split, and the
2-fold cross-fit that scores a setting with fusion on the split it is measured on without
scoring a weight on the cars it was fitted to.

Translations in metres, camera frame; residuals in the refiner's q = (u_c / S, v_c / S, ln z),
S the detection box's long side (px).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from nmr6d.detections import ImageDetections
from nmr6d.gt_detections import match_ground_truth
from nmr6d.refine.fusion import (
    FusionCalibration,
    bin_size,
    box_size,
    fit_fusion,
    fuse_detections,
)
from nmr6d.refine.prior import q_residuals


def residuals(ds: Any, start: Mapping[str, ImageDetections],
              refined: Mapping[str, ImageDetections], ids: Sequence[str]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For the detections of images ``ids`` matched to a labelled car by mask
    (:func:`match_ground_truth`), the q residuals (N, 3) of the start and of the refined
    translation, and their bin sizes (N,) px (:func:`nmr6d.refine.fusion.bin_size`).
    ``refined`` holds the same detections as ``start``, in the same order (a refine stage's
    output of that input)."""
    r0, rf, sizes = [], [], []
    for iid in ids:
        a, b = start[iid], refined[iid]
        if len(a.detections) != len(b.detections):
            raise ValueError(f"image {iid}: {len(a.detections)} start detections but "
                             f"{len(b.detections)} refined ones")
        labels = ds.labels[iid]
        pairs = [(d0, d, labels[k].translation) for d0, d, k in
                 zip(a.detections, b.detections, match_ground_truth(ds, iid, b), strict=True)
                 if k is not None]
        if not pairs:
            continue
        s = np.array([box_size(d0) for d0, _, _ in pairs])
        t_true = np.stack([t for _, _, t in pairs])
        r0.append(q_residuals(a.intrinsics, s, np.stack([d0.t for d0, _, _ in pairs]), t_true))
        rf.append(q_residuals(a.intrinsics, s, np.stack([d.t for _, d, _ in pairs]), t_true))
        sizes.append(np.array([bin_size(d0, a.intrinsics) for d0, _, _ in pairs]))
    if not r0:
        raise ValueError("no detection matched a labelled car")
    return np.concatenate(r0), np.concatenate(rf), np.concatenate(sizes)


def calibrate(ds: Any, start: Mapping[str, ImageDetections],
              refined: Mapping[str, ImageDetections], refine: Mapping[str, Any],
              ids: Sequence[str] | None = None, bins: int = 3) -> FusionCalibration:
    """The fusion weights measured on images ``ids`` (default: all of ``refined``) for the
    refiner settings ``refine`` (RefineConfig keywords) that made ``refined`` from ``start``."""
    r0, rf, s = residuals(ds, start, refined, sorted(refined) if ids is None else ids)
    return fit_fusion(r0, rf, s, bins, refine)


def fuse(start: Mapping[str, ImageDetections], refined: Mapping[str, ImageDetections],
         cal: FusionCalibration, models: Mapping[int, Any],
         ids: Sequence[str] | None = None) -> dict[str, ImageDetections]:
    """``refined`` (images ``ids``, default all) fused with ``start`` by ``cal`` (what
    ``nmr6d refine --fusion`` gives when it refines ``start`` with GSI off)."""
    ids = sorted(refined) if ids is None else ids
    return {i: fuse_detections(refined[i], [d.t for d in start[i].detections], cal, models)
            for i in ids}


def cross_fitted(ds: Any, start: Mapping[str, ImageDetections],
                 refined: Mapping[str, ImageDetections], refine: Mapping[str, Any],
                 models: Mapping[int, Any], bins: int = 3) -> dict[str, ImageDetections]:
    """``refined`` fused with weights measured on the other half of the images (the image
    ids in sorted order, alternately in one half and the other), so that no car is fused
    with weights it helped fit."""
    ids = sorted(refined)
    halves = (ids[0::2], ids[1::2])
    out: dict[str, ImageDetections] = {}
    for k in (0, 1):
        cal = calibrate(ds, start, refined, refine, halves[1 - k], bins)
        out.update(fuse(start, refined, cal, models, halves[k]))
    return {i: out[i] for i in refined}
