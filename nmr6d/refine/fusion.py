"""Fusion (ours, beside the paper): the refined translation and the detector's start, weighted
by how far each was off on a validation split.

On detector output the refiner fits the mesh the detector picked (mostly not the car's) to a
mask that is slightly off, so its translation is noisy, in depth above all; the detector's own
translation (after GSI) is noisy too, and the two errors are only partly correlated. Fusion
returns, per image-aligned coordinate q = (u_c / S, v_c / S, ln z) (the refiner's, u_c, v_c
the projected translation in px, z the depth in metres), ``q0 + w (q_fit - q0)``: w = 1 keeps
the refined coordinate, w = 0 the start. The weights (3,) per car size bin are the ones that
minimise the squared error of the fused coordinate on a validation split (:func:`fit_fusion`,
``experiments/calibrate_fusion.py``), clipped to [0, 1]: the inverse-variance weighting of two
correlated estimates, measured instead of assumed. A calibration holds for the refiner
settings it was measured with (they are stored in it; ``nmr6d refine --fusion FILE`` refuses
other settings).

S, the car's size, is the long side of its detection box (px); fusing in q or in pixels is the
same, S only picks the bin. Rotations are not fused (the refined one is kept).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nmr6d.detections import S_REFINED, DetectionRecord, ImageDetections
from nmr6d.fsutil import atomic_write_text
from nmr6d.geometry import Intrinsics

from .optim import ImageCoords
from .prior import check_bins, quantile_edges, read_calibration, size_bin
from .records import car_input
from .types import RefineConfig, refine_from_json, refine_to_json
from .windows import native_ious, working_factor

FORMAT = "nmr6d-fusion-calibration"


@dataclass(frozen=True)
class FusionCalibration:
    """Per size bin (detection box long side, px; bins as :func:`.prior.size_bin`) the weight
    (3,) of the refined coordinate in q = (u_c / S, v_c / S, ln z), in [0, 1], and the cars it
    was measured on; ``refine``: the refiner settings (RefineConfig keywords) it holds for."""

    edges: tuple[float, ...]
    weight: tuple[tuple[float, float, float], ...]
    counts: tuple[int, ...]
    refine: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_bins("FusionCalibration", self.edges, self.weight, self.counts, "weight")
        if not all(len(w) == 3 and all(math.isfinite(x) and 0.0 <= x <= 1.0 for x in w)
                   for w in self.weight):
            raise ValueError(f"FusionCalibration: weights must be 3 numbers in [0, 1] each, "
                             f"got {self.weight}")
        RefineConfig(**refine_from_json(self.refine))  # settings the refiner knows

    def weight_for(self, sizes: np.ndarray) -> np.ndarray:
        """(B, 3) the weights of cars of box sizes (B,) px."""
        return np.asarray(self.weight, np.float64)[size_bin(self.edges, sizes)]

    def holds_for(self, config: RefineConfig) -> bool:
        """Whether it was measured with the refiner settings ``config``."""
        return RefineConfig(**refine_from_json(self.refine)) == config

    def to_json(self) -> dict:
        return {"format": FORMAT, "edges_px": list(self.edges),
                "weight_q": [list(w) for w in self.weight], "counts": list(self.counts),
                "refine": refine_to_json(self.refine)}

    def save(self, path: str | os.PathLike) -> Path:
        return atomic_write_text(path, json.dumps(self.to_json(), indent=1) + "\n")

    @staticmethod
    def load(path: str | os.PathLike) -> FusionCalibration:
        """Read a saved calibration; ValueError naming the file and what is wrong."""
        return read_calibration(path, FORMAT, "fusion calibration",
                                lambda d: FusionCalibration(
                                    tuple(float(e) for e in d["edges_px"]),
                                    tuple(tuple(float(x) for x in w) for w in d["weight_q"]),
                                    tuple(int(c) for c in d["counts"]),
                                    refine_from_json(d.get("refine", {}))))


def fit_fusion(r_start: np.ndarray, r_fit: np.ndarray, sizes: np.ndarray, bins: int = 3,
               refine: Mapping[str, Any] | None = None) -> FusionCalibration:
    """The weights that minimise, per size bin (quantiles of ``sizes`` px) and coordinate,
    ``sum((r_start + w (r_fit - r_start))^2)``: ``w = sum(r0 (r0 - rf)) / sum((r0 - rf)^2)``,
    clipped to [0, 1] (1 where the fit never moved). r_start, r_fit (N, 3): the q residuals
    (estimate - truth, :func:`.prior.q_residuals`) of the start and the refined translation of
    the same N cars."""
    r0, rf = np.asarray(r_start, np.float64), np.asarray(r_fit, np.float64)
    s = np.asarray(sizes, np.float64)
    if r0.shape != rf.shape or r0.ndim != 2 or r0.shape[1] != 3 or len(s) != len(r0) \
            or len(r0) < bins:
        raise ValueError(f"fit_fusion: need (N, 3) residuals twice and N sizes, N >= {bins}; "
                         f"got {r0.shape}, {rf.shape} and {s.shape}")
    edges = quantile_edges(s, bins)
    k = size_bin(edges, s)
    weights, counts = [], []
    for b in range(len(edges) + 1):
        d = r0[k == b] - rf[k == b]
        den = (d**2).sum(0)
        w = np.where(den > 0, (r0[k == b] * d).sum(0) / np.where(den > 0, den, 1.0), 1.0)
        weights.append(tuple(float(x) for x in np.clip(w, 0.0, 1.0)))
        counts.append(int((k == b).sum()))
    return FusionCalibration(tuple(float(e) for e in edges), tuple(weights), tuple(counts),
                             dict(refine or {}))


def fuse_translation(K: Intrinsics, sizes: np.ndarray, t_start: np.ndarray, t_fit: np.ndarray,
                     weight: np.ndarray) -> np.ndarray:
    """(B, 3) metres: ``q0 + weight (q_fit - q0)`` in q = (u_c / S, v_c / S, ln z) of the start
    and refined translations t_start, t_fit (B, 3) m (camera frame, z > 0) of cars of sizes
    (B,) px, weight (B, 3)."""
    coords = ImageCoords(K, np.asarray(sizes, np.float64))
    q0 = coords.to_q(np.asarray(t_start, np.float64))
    qf = coords.to_q(np.asarray(t_fit, np.float64))
    return coords.from_q(q0 + np.asarray(weight, np.float64) * (qf - q0))


def box_size(d: DetectionRecord) -> float:
    """The long side (px, data-image frame) of a detection's box."""
    u0, v0, u1, v1 = d.box
    return float(max(u1 - u0, v1 - v0))


def bin_size(d: DetectionRecord, K: Intrinsics) -> float:
    """The size fusion bins by: the box's long side in the refiner's working px (the image
    shrunk by :func:`.windows.working_factor`: quarter-scale px for full-resolution frames), so
    a calibration measured at one frame resolution picks the same bin at another."""
    return box_size(d) / working_factor(K)


def fuse_detections(im: ImageDetections, t_start: Sequence[np.ndarray | None],
                    cal: FusionCalibration, models: Mapping[int, Any],
                    sized: bool = False) -> ImageDetections:
    """An image's refined detections with each moved translation fused with its start
    (``t_start`` per detection, metres, camera frame; None: not refined); each fused
    detection's ``refine.iou_after`` is its hard mesh-mask IoU against the binarised mask at
    the fused pose (``models``: id -> :class:`nmr6d.corpus.CarModel`; ``sized``: each mesh
    scaled to the detection's ``dims``, as the stage refined it). Detections the refiner
    left, or that did not move, come back as they were."""
    dets = list(im.detections)
    idx = [j for j, (d, t0) in enumerate(zip(dets, t_start, strict=True))
           if t0 is not None and d.refine.status == S_REFINED and not np.array_equal(d.t, t0)]
    if not idx:
        return im
    sizes = np.array([box_size(dets[j]) for j in idx])
    bins = np.array([bin_size(dets[j], im.intrinsics) for j in idx])
    t = fuse_translation(im.intrinsics, sizes, np.stack([t_start[j] for j in idx]),
                         np.stack([dets[j].t for j in idx]), cal.weight_for(bins))
    moved = [dets[j].with_t(t[k]) for k, j in enumerate(idx)]
    cars = [car_input(d, models[int(d.model_id)], sized) for d in moved]
    iou = native_ious(cars, im.intrinsics, np.stack([c.R for c in cars]), t)
    for k, j in enumerate(idx):
        dets[j] = dataclasses.replace(
            moved[k], refine=dataclasses.replace(moved[k].refine, iou_after=float(iou[k])))
    return im.replace_detections(dets)
