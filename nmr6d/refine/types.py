"""What the refiner takes and gives: :class:`CarInput`, :class:`RefineConfig` (its settings,
the paper's by default) and :class:`RefineResult`, with the status and reason codes.

Poses: ``v_cam = R @ v + t``, vertices (N, 3) metres in the model's pose frame, t metres in the
camera frame (OpenCV: x right, y down, z forward); masks and boxes in the image frame (px,
corner origin). docs/refiner.md says what each setting does and how it was chosen.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nmr6d.render import RasterSettings

OPTIMIZERS = ("sgd", "rprop", "adam")

# Status and reason codes of a RefineResult.
REFINED, UNCHANGED, SKIPPED = "refined", "unchanged", "skipped"
R_STOP_IOU = "stop_iou"  # the hard IoU exceeded stop_iou
R_MAX_ITER = "max_iterations"  # the iteration budget ran out
R_INVALID = "invalid_pose"  # an iterate went non-finite or behind znear; stopped there
R_CONVERGED = "converged"  # no keep-best gain for stop_patience steps, or rprop's steps shrank
R_NO_GAIN = "no_improvement"  # no pose beat the start in the native check
R_SMALL_MASK = "mask_too_small"
R_BEHIND = "behind_camera"


def as_mask(mask: np.ndarray, name: str = "mask") -> np.ndarray:
    """A 2-D mask as the refiner takes it: bool, or float in [0, 1] (a fraction of each pixel).

    Accepted: bool; integers 0/1 (kept); integers 0/255 (an 8-bit image: converted to bool,
    255 = car); floats in [0, 1]. Anything else (other value ranges, NaN, not 2-D) is a
    ValueError naming ``name``."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (H, W) array, got shape {m.shape}")
    if m.dtype == bool or m.size == 0:
        return m
    if np.issubdtype(m.dtype, np.integer):
        lo, hi = int(m.min()), int(m.max())
        if lo >= 0 and hi <= 1:
            return m
        if lo >= 0 and hi == 255 and np.all((m == 0) | (m == 255)):
            return m == 255
        raise ValueError(f"{name}: integer masks must hold 0/1 or 0/255, got values "
                         f"{lo}..{hi}")
    if np.issubdtype(m.dtype, np.floating):
        if not np.all(np.isfinite(m)):
            raise ValueError(f"{name} holds NaN or inf")
        if m.min() < 0 or m.max() > 1:
            raise ValueError(f"{name}: float masks must lie in [0, 1], got "
                             f"{float(m.min()):g}..{float(m.max()):g}")
        return m
    raise ValueError(f"{name} must be bool, integer or float, got {m.dtype}")


@dataclass
class CarInput:
    """One car to refine.

    vertices (N, 3) metres, pose frame (``CarModel.pose_vertices()``); faces (M, 3) int, zero-based;
    R (3, 3) rotation and t (3,) metres: camera-frame pose (``v_cam = R @ v + t``);
    mask (H, W) bool or float in [0, 1]: the car's 2-D mask in the image frame (pixel (row j,
    col i) of the array is image pixel (i + mask_origin[0], j + mask_origin[1]); by default the
    whole image, origin (0, 0)); box (u0, v0, u1, v1) px corner-origin, the detector's 2-D box
    (None: the mask's bounding box); model_id: for bookkeeping only.
    """

    vertices: np.ndarray
    faces: np.ndarray
    R: np.ndarray
    t: np.ndarray
    mask: np.ndarray
    box: tuple[float, float, float, float] | None = None
    model_id: int | None = None
    mask_origin: tuple[int, int] = (0, 0)

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.faces = np.asarray(self.faces)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        self.mask = as_mask(self.mask, "mask")
        v, f = self.vertices, self.faces
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or not np.all(np.isfinite(v)):
            raise ValueError(f"CarInput: vertices must be a non-empty, finite (N, 3) array, "
                             f"got shape {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or f.dtype.kind not in "iu":
            raise ValueError(f"CarInput: faces must be a non-empty (M, 3) integer array, got "
                             f"shape {f.shape} of {f.dtype}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"CarInput: faces index vertices 0..{len(v) - 1}, got indices "
                             f"{int(f.min())}..{int(f.max())}")
        if not (np.all(np.isfinite(self.R)) and np.all(np.isfinite(self.t))):
            raise ValueError("CarInput: R and t must be finite")
        if self.box is not None:
            b = tuple(float(x) for x in self.box)
            if len(b) != 4 or not all(math.isfinite(x) for x in b) or b[2] < b[0] or b[3] < b[1]:
                raise ValueError(f"box must be finite (u0, v0, u1, v1) with u1 >= u0, v1 >= v0, "
                                 f"got {self.box!r}")
            self.box = b
        self.mask_origin = (int(self.mask_origin[0]), int(self.mask_origin[1]))


COARSE_SCALE = 0.5
"""The window scale of a coarse step, as a fraction of the normal one
(``RefineConfig(coarse_steps=...)``)."""

RECOMMENDED_SIGMA_FINAL = 0.05
"""Window px^2: where our optimisers' (rprop, adam) sigma annealing ends
(``RefineConfig(sigma_final=...)``; docs/refiner.md, "Soft edge and depth bias")."""

RECOMMENDED_SIGMA_STEPS = 10
"""Steps over which our optimisers anneal sigma (``RefineConfig(sigma_steps=...)``), chosen on
the validation set (docs/refiner.md)."""

RECOMMENDED_PRIOR_WEIGHT = 0.04
"""The translation prior's weight for our optimisers (``RefineConfig(prior_weight=...)``;
docs/refiner.md, "Translation prior")."""


def ours_settings(optimizer: str) -> dict[str, float]:
    """The settings our optimisers add to the paper's (the sigma annealing), as RefineConfig
    keywords; none for the paper's "sgd"."""
    if optimizer == "sgd":
        return {}
    return {"sigma_final": RECOMMENDED_SIGMA_FINAL, "sigma_steps": RECOMMENDED_SIGMA_STEPS}


def refine_to_json(refine: Mapping[str, Any]) -> dict[str, Any]:
    """:class:`RefineConfig` keywords as JSON holds them (tuples as lists)."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dict(refine).items()}


def refine_from_json(refine: Mapping[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`refine_to_json` (lists back to tuples, as RefineConfig takes them)."""
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in dict(refine).items()}


@dataclass(frozen=True)
class RefineConfig:
    """Refiner settings; the defaults are the paper's (docs/refiner.md says what each does).

    * optimizer: "sgd" (paper) | "rprop" | "adam"; lr: SGD step, metres per unit of dIoU/dm;
      lr_rot: SGD step for omega, rad per unit of dIoU/drad; adaptive_step /
      adaptive_step_rot: rprop's initial step or Adam's lr in the image-aligned coordinates
      (a fraction of the car's size or depth) and for omega (rad).
    * iterations: gradient steps at most; stop_iou: stop once the hard IoU exceeds it (in
      (0, 1]; 1 never stops early);
      rotation: also refine the so(3) increment omega (the paper's "NMR w. R").
    * roi_max_px: a window's long side cap (window px); roi_margin: margin as a fraction of
      the union box's long side, at least roi_margin_px (image px); min_mask_pixels: masks with
      fewer pixels (> 0.5; counted at the refiner's resolution, quarter scale for finer
      frames, :func:`nmr6d.refine.windows.max_window_scale`) are skipped; occlusion: leave
      out target pixels that nearer cars' given masks cover.
    * raster: the rasterisers' :class:`~nmr6d.render.RasterSettings` (sigma in window px^2 at
      the first step, eps, znear in metres, threads, dtype, device).
    * sigma_final: when set, sigma anneals geometrically from ``raster.sigma`` to it over the
      first ``sigma_steps`` steps (default: all), then stays.
    * depth_search: when > 0, the steps start from the best of ``depth_search_steps``
      translations t0 * s, ln s evenly spaced in [-depth_search, +depth_search].
    * prior_weight: when > 0 (rprop / adam), the steps, keep-best and the depth search maximise
      ``IoU - prior_weight / 2 * sum(((q - q0) / prior_sigma)^2)``, q the image-aligned
      coordinates (u_c / S, v_c / S, ln z), q0 the given translation's.
    * stop_patience: when set, a car stops (reason "converged") once its keep-best objective
      has not improved for that many steps, counted from the end of the sigma annealing at
      the earliest (:meth:`anneal_end`); stop_step: when set, an rprop car stops once every
      one of its step sizes is below ``stop_step`` times its initial step (sgd and adam have
      no step sizes of their own: ignored).
    * coarse_steps: the first that many gradient steps render their windows at
      :data:`COARSE_SCALE` (half) the window scale, the rest at the normal one (0: off; at
      most ``iterations``). sigma stays in window px^2 (so a coarse step's soft edge is wider
      in image px); a coarse step's hard IoU, measured at half the resolution, is recorded in
      ``history`` but neither competes for keep-best nor stops a car (stop_iou,
      stop_patience): those compare IoUs at one resolution.
    """

    optimizer: str = "sgd"
    lr: float = 0.05
    iterations: int = 20
    stop_iou: float = 0.95
    rotation: bool = False
    lr_rot: float = 0.05
    adaptive_step: float = 0.02
    adaptive_step_rot: float = 0.01
    roi_max_px: int = 128
    roi_margin: float = 0.1
    roi_margin_px: float = 4.0
    min_mask_pixels: int = 20
    occlusion: bool = False
    sigma_final: float | None = None
    sigma_steps: int | None = None
    depth_search: float = 0.0
    depth_search_steps: int = 13
    prior_weight: float = 0.0
    prior_sigma: tuple[float, float, float] = (0.1, 0.1, 0.07)
    stop_patience: int | None = None
    stop_step: float | None = None
    coarse_steps: int = 0
    raster: RasterSettings = RasterSettings()

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if not isinstance(self.raster, RasterSettings):
            raise ValueError(f"raster must be a RasterSettings, got {type(self.raster).__name__}")
        for name in ("lr", "lr_rot", "adaptive_step", "adaptive_step_rot"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
        if not (math.isfinite(self.stop_iou) and 0.0 < self.stop_iou <= 1.0):
            raise ValueError(f"stop_iou must lie in (0, 1], got {self.stop_iou!r}")
        if self.iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {self.iterations}")
        if self.roi_max_px < 8:
            raise ValueError(f"roi_max_px must be >= 8, got {self.roi_max_px}")
        if not (self.roi_margin >= 0 and self.roi_margin_px >= 0):
            raise ValueError("roi margins must be >= 0")
        if not (math.isfinite(self.depth_search) and 0.0 <= self.depth_search < 1.0):
            raise ValueError(f"depth_search must lie in [0, 1), got {self.depth_search!r}")
        if self.sigma_steps is not None and self.sigma_steps < 1:
            raise ValueError(f"sigma_steps must be >= 1 or None, got {self.sigma_steps!r}")
        if not (math.isfinite(self.prior_weight) and self.prior_weight >= 0):
            raise ValueError(f"prior_weight must be >= 0, got {self.prior_weight!r}")
        if self.prior_weight > 0 and self.optimizer == "sgd":
            raise ValueError("prior_weight applies to the rprop / adam steps (q coordinates), "
                             "not to the paper's sgd")
        if len(self.prior_sigma) != 3 or not all(math.isfinite(x) and x > 0
                                                 for x in self.prior_sigma):
            raise ValueError(f"prior_sigma must be 3 positive values, got {self.prior_sigma!r}")
        if self.depth_search_steps < 2:
            raise ValueError(f"depth_search_steps must be >= 2, got {self.depth_search_steps}")
        if self.stop_patience is not None and (isinstance(self.stop_patience, bool)
                                               or int(self.stop_patience) != self.stop_patience
                                               or self.stop_patience < 1):
            raise ValueError(f"stop_patience must be an integer >= 1 or None, got "
                             f"{self.stop_patience!r}")
        v = self.coarse_steps
        if isinstance(v, bool) or int(v) != v or not 0 <= v <= self.iterations:
            raise ValueError(f"coarse_steps must be an integer in [0, iterations = "
                             f"{self.iterations}], got {v!r}")
        v = self.stop_step
        if v is not None and not (math.isfinite(v) and 0 < v < 1):
            raise ValueError(f"stop_step must lie in (0, 1) or be None, got {v!r}")
        v = self.sigma_final
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ValueError(f"sigma_final must be positive and finite (window px^2), got {v!r}")

    def anneal_end(self) -> int:
        """The step (0-based) at which sigma reaches ``sigma_final`` (0 without annealing):
        stop_patience counts from there at the earliest, since the steps' landscape changes
        while sigma shrinks."""
        if self.sigma_final is None:
            return 0
        n = self.iterations if self.sigma_steps is None else min(self.sigma_steps,
                                                                  self.iterations)
        return max(n - 1, 0)

    def sigma_at(self, step: int) -> float:
        """sigma (window px^2) of gradient step ``step`` (0-based): constant, or geometric
        from ``sigma`` to ``sigma_final`` over the first ``sigma_steps`` (default: all
        ``iterations``) steps, then ``sigma_final``."""
        n = self.iterations if self.sigma_steps is None else min(self.sigma_steps,
                                                                  self.iterations)
        sigma = self.raster.sigma
        if self.sigma_final is None or n <= 1:
            return sigma if self.sigma_final is None else self.sigma_final
        f = min(1.0, max(0.0, step / (n - 1)))
        return sigma * (self.sigma_final / sigma) ** f


@dataclass
class RefineResult:
    """Outcome for one car.

    t (3,) metres and R (3, 3): the returned camera-frame pose (R = so3_exp(omega) @ R0; equal
    to R0 unless ``rotation``); omega (3,) rad; iou_start / iou_best: hard mask IoU of the start
    and the returned pose at the mask's native resolution (occlusion-weighted when enabled);
    iterations: gradient steps taken; history: hard IoU (in that step's ROI window) of the pose
    before each step, then of the last iterate (len iterations + 1; empty when skipped);
    t_history: the translations (3,) m at which ``history`` was measured; best_iteration:
    index into history of the chosen pose (0 when the start is returned); status: "refined" |
    "unchanged" | "skipped"; reason: why it stopped or was skipped (module constants R_*);
    depth_scale: the factor s the depth search applied to t0 before the gradient steps (1 when
    off).
    """

    t: np.ndarray
    R: np.ndarray
    omega: np.ndarray
    iou_start: float
    iou_best: float
    iterations: int
    history: list[float] = field(default_factory=list)
    t_history: list[np.ndarray] = field(default_factory=list)
    best_iteration: int = 0
    status: str = UNCHANGED
    reason: str = ""
    depth_scale: float = 1.0

