"""Geometric State Initialisation (paper Sec. "Geometric State Initialisation").

The regressed depth z0 is trusted, the regressed (x0, y0) less so: the alternative state puts the
car's origin on the ray through the centre (u_c, v_c) of its detected 2-D box,

    x0' = z0 (u_c - cx) / fx,    y0' = z0 (v_c - cy) / fy,    z0' = z0,

(pixels in the image frame, corner origin, as :class:`~nmr6d.geometry.Intrinsics`; metres in
the camera frame, OpenCV axes). Whether the new state replaces the old one is decided by the
hard mesh-mask IoU S^mm (each car's mesh rendered alone at native resolution against its mask,
:func:`nmr6d.refine.windows.native_ious`), by one of two rules:

* ``"paper"`` (default): replace when the IoU improves (strictly).
* ``"release"`` (the released code): always when z0 > ``z_always`` (28 m), never when
  z0 < ``z_never`` (10 m), otherwise when the IoU gains more than ``min_gain`` (0.05).
  z0 = 28 m or 10 m exactly falls in the middle regime.

All cars of an image are handled together: one hard render of the old states and one of the
candidates, each car in its own window (the same window for both states).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nmr6d.geometry import Intrinsics
from nmr6d.render import MeshBatch

from .types import CarInput
from .windows import mask_box, native_ious

GSI_RULES = ("paper", "release")

# Reason codes of a GSIResult.
G_IMPROVED = "iou_improved"  # paper rule, replaced
G_NOT_IMPROVED = "iou_not_improved"  # paper rule, kept
G_FAR = "far"  # release rule, z0 > z_always: replaced
G_NEAR = "near"  # release rule, z0 < z_never: kept
G_GAIN = "gain_above_threshold"  # release rule, middle regime, replaced
G_NO_GAIN = "gain_below_threshold"  # release rule, middle regime, kept
G_NO_BOX = "no_box"  # neither a box nor a non-empty mask: nothing to centre on
G_BEHIND = "behind_camera"  # z0 <= znear


@dataclass(frozen=True)
class GSIConfig:
    """rule: "paper" | "release"; z_always / z_never: metres, release rule's depth regimes;
    min_gain: release rule's IoU gain needed in between; occlusion: leave out of each car's IoU
    the pixels that nearer cars' given masks cover (as the refiner does); znear: metres."""

    rule: str = "paper"
    z_always: float = 28.0
    z_never: float = 10.0
    min_gain: float = 0.05
    occlusion: bool = False
    znear: float = 0.1

    def __post_init__(self) -> None:
        if self.rule not in GSI_RULES:
            raise ValueError(f"rule must be one of {GSI_RULES}, got {self.rule!r}")
        if not (self.z_never <= self.z_always):
            raise ValueError(f"need z_never <= z_always, got {self.z_never} > {self.z_always}")


@dataclass
class GSIResult:
    """t (3,) m: the state to use (the candidate when ``replaced``, else the old t);
    t_candidate (3,) m: the alternative state (equal to the old t when skipped); iou_old /
    iou_new: hard mesh-mask IoU of the old and the candidate state (native resolution);
    reason: a G_* code of this module."""

    t: np.ndarray
    t_candidate: np.ndarray
    replaced: bool
    iou_old: float
    iou_new: float
    reason: str


def box_centre_translation(t: np.ndarray, box: np.ndarray, K: Intrinsics) -> np.ndarray:
    """The alternative state(s): t (..., 3) m camera frame, box (..., 4) = (u0, v0, u1, v1) px
    corner-origin -> (..., 3) m with x = z (u_c - cx) / fx, y = z (v_c - cy) / fy, z kept,
    (u_c, v_c) the box centre."""
    t = np.asarray(t, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    uc = 0.5 * (box[..., 0] + box[..., 2])
    vc = 0.5 * (box[..., 1] + box[..., 3])
    z = t[..., 2]
    return np.stack([z * (uc - K.cx) / K.fx, z * (vc - K.cy) / K.fy, z], -1)


def gsi_accept(z0: float, iou_old: float, iou_new: float,
               config: GSIConfig | None = None) -> tuple[bool, str]:
    """Whether the candidate replaces the old state (z0 metres; IoUs in [0, 1]) and why."""
    cfg = config or GSIConfig()
    if cfg.rule == "paper":
        return (True, G_IMPROVED) if iou_new > iou_old else (False, G_NOT_IMPROVED)
    if z0 > cfg.z_always:
        return True, G_FAR
    if z0 < cfg.z_never:
        return False, G_NEAR
    return (True, G_GAIN) if iou_new - iou_old > cfg.min_gain else (False, G_NO_GAIN)


def geometric_state_init(cars: list[CarInput], K: Intrinsics,
                         config: GSIConfig | None = None) -> list[GSIResult]:
    """GSI for all cars of one image (K: the image's intrinsics, the masks' frame). Each car's
    box is ``car.box`` (the detector's) or, when None, its mask's bounding box. Cars with no box
    and an empty mask, or with t_z <= znear, keep their state (reason recorded)."""
    cfg = config or GSIConfig()
    B = len(cars)
    if B == 0:
        return []
    t0 = np.stack([c.t for c in cars])
    R = np.stack([c.R for c in cars])
    boxes = np.zeros((B, 4))
    skip = [""] * B
    for i, c in enumerate(cars):
        b = c.box if c.box is not None else mask_box(c.mask, c.mask_origin)
        if t0[i, 2] <= cfg.znear or not math.isfinite(t0[i, 2]):
            skip[i] = G_BEHIND
        elif b is None:
            skip[i] = G_NO_BOX
        else:
            boxes[i] = b
    cand = box_centre_translation(t0, boxes, K)
    for i in range(B):
        if skip[i]:
            cand[i] = t0[i]
    mesh = MeshBatch.pack([(c.vertices, c.faces) for c in cars])
    # both states in the same windows (one call), occlusion order by the given depths
    iou_old, iou_new = native_ious(cars, K, R, np.stack([t0, cand]), mesh, cfg.occlusion,
                                   t0[:, 2], znear=cfg.znear)
    out = []
    for i in range(B):
        if skip[i]:
            out.append(GSIResult(t0[i].copy(), cand[i].copy(), False, float(iou_old[i]),
                                 float(iou_old[i]), skip[i]))
            continue
        ok, why = gsi_accept(float(t0[i, 2]), float(iou_old[i]), float(iou_new[i]), cfg)
        out.append(GSIResult((cand[i] if ok else t0[i]).copy(), cand[i].copy(), ok,
                             float(iou_old[i]), float(iou_new[i]), why))
    return out
