"""Per-car records of the study: the truth, the start, each pipeline's output; their errors.

:class:`CarRecord` is what the runner (:mod:`nmr6d.study.run`) fills and every summary,
benchmark, plot and the JSON's ``cars`` list read; :func:`car_errors` measures one output
against the truth. Also the finite-only statistics and the one-line error text the study
records instead of failing.
"""

from __future__ import annotations

import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nmr6d.geometry import rotation_angle_deg


@dataclass
class CarRecord:
    """One labelled car of the study: where it is (image, index), its truth (model id, t_gt
    metres, R_gt), its GT mask size (px at the data scale), visible fraction and full-resolution
    area, its start pose, its degraded mask's size and IoU with the GT one, and ``out``: per
    condition and pipeline the returned pose, IoUs and refiner history."""

    image_id: str
    image_index: int
    car_index: int
    model_id: int
    t_gt: np.ndarray
    R_gt: np.ndarray
    mask_px: int
    visible_fraction: float | None
    t_start: np.ndarray
    R_start: np.ndarray
    area: float = 0.0  # visible pixels at full resolution (train_meta), for A3DP-Abs ranges
    degraded_px: int = 0
    degraded_iou: float = float("nan")  # IoU of the degraded mask with the GT mask
    degraded_fallback: bool = False
    # condition -> pipeline -> {"t", "R", "iou_given", "iou_gt", "iterations", "reason", ...}
    out: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)


def car_errors(rec: CarRecord, o: dict[str, Any]) -> dict[str, float]:
    """Translation error |t - t*| (m), relative |t - t*| / |t*|, relative depth error and
    rotation error (degrees) of one pipeline output ``o``."""
    d = o["t"] - rec.t_gt
    return {"abs": float(np.linalg.norm(d)),
            "rel": float(np.linalg.norm(d) / max(np.linalg.norm(rec.t_gt), 1e-9)),
            "z_rel": float(abs(d[2]) / max(abs(rec.t_gt[2]), 1e-9)),
            "rot_deg": float(rotation_angle_deg(o["R"], rec.R_gt))}


def error_text(e: BaseException) -> str:
    """``Type: message at file:line`` of an exception, for the ``errors`` list."""
    tb = traceback.extract_tb(e.__traceback__)
    where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
    return f"{type(e).__name__}: {e}{where}"


def median(x: list[float] | np.ndarray) -> float:
    """Median of the finite values (NaN when there is none)."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("nan")


def mean(x: list[float] | np.ndarray) -> float:
    """Mean of the finite values (NaN when there is none)."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if x.size else float("nan")

