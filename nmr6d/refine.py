"""Neural 6-DoF Mesh Refiner (paper Sec. "Neural 6-DoF Mesh Refiner"): refine each car's
translation so that its rendered soft silhouette matches its 2-D mask (loss ``-IoU``).

Frames and units
----------------
* Image frame: pixels, corner origin (pixel (col i, row j) has its centre at (i + 0.5, j + 0.5)),
  the frame of the masks and of the image :class:`~nmr6d.geometry.Intrinsics` ``K``.
* Vertices (N, 3) metres in each model's pose frame (:meth:`nmr6d.corpus.CarModel.pose_vertices`);
  R (3, 3) and t (3,) metres map them to the camera frame (OpenCV, x right, y down, z forward):
  ``v_cam = R @ v + t``. With ``rotation=True`` the rotation is ``so3_exp(omega) @ R0``
  (omega radians, a left increment about the car's own origin, camera axes).

What one step does (all cars of an image together)
--------------------------------------------------
1. ROI windows. Car i renders into its own window around the union of its mask box, its given
   box and the box of its mesh projected at the *current* pose, grown by a margin
   (``max(roi_margin_px, roi_margin * long side)``) and clipped to the image. The window is
   re-derived at every step, so it follows t. Its corners are whole image pixels; its
   resolution is ``s = min(1, roi_max_px / long side)`` window pixels per image pixel (never
   upsampled; a 30 px car renders at 1:1, a 600 px car at 128 px on its long side by default);
   ``K.roi`` gives the window's intrinsics (``sx = out_w / box_w`` exactly, ``sy`` likewise).
   Pixels outside the image are never in a window (their mask is unknown, not "no car").
2. Targets. The mask is resampled into the window by exact box (area) sampling: at s = 1 this
   is exact cropping (the same numbers); at s < 1 ``cv2.resize(..., INTER_AREA)`` of the
   integer-aligned crop, i.e. each window pixel holds the fraction of its footprint the mask
   covers (a float in [0, 1]; the soft IoU takes fractional targets).
   Occlusion (``occlusion=True``): the target weight is ``1 - min(1, sum_j c_j)`` where c_j is
   the resampled coverage of the GIVEN mask of every other car j that is nearer (smaller
   START t_z, so the target does not change while the cars move, as in the final check
   below) -- pixels a nearer car is seen to cover say nothing about car i. Given masks
   (not the other cars' rendered masks) are used: they are observations, they do not move
   while the others are refined, and they do not inherit the other cars' pose errors.
3. One batched ``SoftRasterizer.forward`` over all windows (one view per car, ``inst_view =
   arange(B)``). Its by-product ``cover`` is each car's hard mask in its window (the hard
   rasteriser's coverage rule), so the hard IoU of the pose at which the gradient is taken
   comes with it (no second, z-buffered render); it drives keep-best and the stop rule
   (IoU > ``stop_iou``).
4. For the cars still refining: the soft IoU per view (Warp kernel), one backward -> dL/dt,
   dL/domega per car (L = -IoU).
5. The optimiser step (below). An iterate that is non-finite or has t_z <= znear stops the car
   (reason ``invalid_pose``); its best pose so far is kept.

Gradient scale and the learning rate (why no factor is applied)
---------------------------------------------------------------
The loss is a *ratio* of two pixel sums taken in the same window:
``IoU = sum_p w A M / sum_p w (A + M - A M)``. Rendering the window at s window pixels per image
pixel multiplies numerator and denominator alike by s^2 (each window pixel stands for 1 / s^2
image pixels), so IoU(t) and hence dIoU/dt (units 1/m) do not depend on s, up to pixel
quantisation and the soft edge (sigma is in window px^2, i.e. sigma / s^2 image px^2). A loss
that *sums* pixels (sum (A - M)^2, or the intersection alone) would scale as s^2 and need
dividing by s^2; for the IoU the correct normalisation factor is exactly 1, so lr = 0.05 is
"0.05 m per unit of dIoU/dm" at any ROI size. ``tests/test_refine.py`` checks that the SGD
displacement in metres of one car refined at 64 px and at 128 px agrees within 25 % in length
(measured: 11 %) and 0.95 in direction cosine. Coarser windows do shrink the step somewhat
(the soft edge and the area-resampled target round off the IoU's cone near its optimum); that
is a change of the function, not a constant factor, so no factor could undo it.

Soft edge and depth bias (``RefineConfig.sigma_final``)
------------------------------------------------------
The soft silhouette is fatter than the hard one: just outside the boundary the front and back
faces' edges each give D = sigmoid(-d^2 / sigma), so A = 0.5 lies about half a window pixel
outside the true silhouette at sigma = 0.5 px^2. The soft IoU's optimum therefore puts the car
slightly too far away: about +2 % in depth for a car filling a 128 px window (measured on
unoccluded synthetic cars started 7 % off in depth: median depth error +2.2 % at sigma 0.5,
+0.7 % at 0.1). A small sigma has a narrow basin, a large one a biased optimum, so
``sigma_final`` anneals sigma geometrically over the steps (e.g. 0.5 -> 0.05; with
``sigma_steps`` over the first that many steps, then held): the early steps see the wide basin,
the last ones the sharp edge (whose cut-off radius, and hence the work per step, also shrinks
with sqrt(sigma)). Our optimisers anneal over the first 10 of 20 steps
(``RECOMMENDED_SIGMA_STEPS``): on the validation set that was both more accurate (median
relative translation error 0.028 -> 0.023 for the recommended refiner; 5, 7, 10, 14 and 20
steps tried) and cheaper than annealing over all 20. Keep-best and the stop rule use the hard
IoU throughout.

Depth search (``RefineConfig.depth_search``)
-------------------------------------------
Depth is the weakly constrained direction: the IoU changes little with it, most of all for
partly hidden cars, and the gradient steps can settle in a pose of high IoU at a wrong depth.
With ``depth_search = a > 0`` the refiner first renders each car at ``t0 * s`` for
``depth_search_steps`` factors s (ln s evenly spaced in [-a, a]; scaling t moves the car along
its viewing ray, so its image position stays and only its size changes), measures the hard IoU
at the masks' native resolution (occlusion-weighted when enabled, start-depth order), and starts
the gradient steps from the best (ties to the smallest change). A 7 % regressor error calls for
a = 0.12 (13 steps: 2 % apart). The returned pose still has to beat the start in the final
check, so the guarantee below holds.

Translation prior (``RefineConfig.prior_weight``)
-------------------------------------------------
The mask says little about a car that nearer cars mostly hide: with the occlusion weights, any
pose whose silhouette covers the visible fragment and otherwise stays behind the occluders has
the same (often perfect) IoU, and the steps wander along that plateau (on the synthetic
validation set, cars less than half visible ended up to 5x further off than they started).
The given translation is itself an estimate with a known error scale (a regressor's depth is
off by about 5-10 %), so with ``prior_weight = w > 0`` the refiner maximises the posterior-like
objective ``IoU - w / 2 * sum_k ((q_k - q0_k) / prior_sigma_k)^2`` in the image-aligned
coordinates q (below), q0 the given translation's, prior_sigma = (0.1, 0.1, 0.07) by default:
10 % of the car's size sideways, 7 % in depth. The gradient steps, keep-best (hard IoU less the
penalty) and the depth search use it; the final native check is unchanged (the chosen pose
must still beat the start's hard IoU). Where the silhouette pins the pose down the IoU term
dominates; on a plateau the prior keeps the car near its estimate. w = 0.04 was chosen on the
validation set (experiments/refine_synthetic.py, ``*_p`` pipelines): larger weights pull
visible cars back toward their start.

Optimisers (``RefineConfig.optimizer``)
---------------------------------------
* ``"sgd"`` (the paper): ``t -= lr * dL/dt`` with lr = 0.05 (m^2 per unit IoU); with
  ``rotation=True`` also ``omega -= lr_rot * dL/domega``.
* ``"rprop"`` (ours, recommended): sign-based steps with a per-coordinate step size
  (iRprop-: x 1.2 while the gradient's sign holds, x 0.5 and no step on a sign change) in
  image-aligned coordinates ``q = (u_c / S, v_c / S, ln z)``: (u_c, v_c) the projection of t in
  the image (px), S the car's long side on the image (px: its mesh projected at the start
  pose, or its mask box when that is larger; the mask box of a partly hidden car would
  understate it and make its steps too short), z the depth (m). A step of 0.02 in q is
  2 % of the car's size sideways or 2 % of its depth, the same for near and far cars; moving
  ln z at fixed (u_c, v_c) scales the silhouette about its projected centre, so depth and
  image position decouple (in metres, a depth change also shifts the car on the image). The
  soft IoU is cone-like near its optimum, where sign steps with shrinking sizes converge
  geometrically while gradient steps (whose size does not shrink) oscillate.
* ``"adam"``: Adam (beta 0.9 / 0.999) in the same coordinates, lr ``adaptive_step``.
For ``rprop`` / ``adam`` the rotation increment omega (rad) uses ``adaptive_step_rot``.

Guarantees
----------
The result is the pose of the highest hard IoU seen (per-step IoU in the ROI window); a final
check then renders the start and the chosen pose at the mask's native resolution (s = 1) in a
window holding the mask and both projections, and returns the start pose unless the chosen one
is strictly better there. So ``iou_best >= iou_start`` always (both native, occlusion-weighted
when ``occlusion``), and iou_best is the car's hard IoU against its mask in the full frame.
Cars with a mask under ``min_mask_pixels`` pixels (mask > 0.5, native) or with t_z <= znear are
returned unchanged with the reason recorded; no NaN is ever returned.

The soft IoU and its gradient come from the Warp IoU kernel (``SoftRasterizer.iou_forward`` /
``iou_backward``) on the same tapes as the silhouette.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from .geometry import Intrinsics, so3_exp
from .raster import MeshBatch, RasterSettings, SoftRasterizer, ViewSet, hard_rasterize

OPTIMIZERS = ("sgd", "rprop", "adam")

# Status and reason codes of a RefineResult.
REFINED, UNCHANGED, SKIPPED = "refined", "unchanged", "skipped"
R_STOP_IOU = "stop_iou"  # the hard IoU exceeded stop_iou
R_MAX_ITER = "max_iterations"  # the iteration budget ran out
R_INVALID = "invalid_pose"  # an iterate went non-finite or behind znear; stopped there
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
        if not (np.all(np.isfinite(self.R)) and np.all(np.isfinite(self.t))):
            raise ValueError("CarInput: R and t must be finite")
        if self.box is not None:
            b = tuple(float(x) for x in self.box)
            if len(b) != 4 or not all(math.isfinite(x) for x in b) or b[2] < b[0] or b[3] < b[1]:
                raise ValueError(f"box must be finite (u0, v0, u1, v1) with u1 >= u0, v1 >= v0, "
                                 f"got {self.box!r}")
            self.box = b
        self.mask_origin = (int(self.mask_origin[0]), int(self.mask_origin[1]))


RECOMMENDED_SIGMA_FINAL = 0.05
"""Window px^2: the end of the sigma annealing our optimisers (rprop, adam) are run with in the
demo and the experiments (``RefineConfig(sigma_final=...)``; see "Soft edge and depth bias")."""

RECOMMENDED_PRIOR_WEIGHT = 0.04
"""The translation prior's weight for our optimisers (``RefineConfig(prior_weight=...)``; see
"Translation prior")."""


RECOMMENDED_SIGMA_STEPS = 10
"""Steps over which our optimisers anneal sigma (``RefineConfig(sigma_steps=...)``): chosen on
the validation set from 5-20 (experiments/refine_synthetic.py); the later steps, at the sharp
edge, are also the cheap ones."""


def ours_settings(optimizer: str) -> dict[str, float]:
    """The settings our optimisers add to the paper's (the sigma annealing), as RefineConfig
    keywords; none for the paper's "sgd"."""
    if optimizer == "sgd":
        return {}
    return {"sigma_final": RECOMMENDED_SIGMA_FINAL, "sigma_steps": RECOMMENDED_SIGMA_STEPS}


@dataclass(frozen=True)
class RefineConfig:
    """Refiner settings (defaults: the paper's, see REFERENCE.md "The paper's own settings").

    optimizer: "sgd" (paper) | "rprop" | "adam" (module docstring); lr: SGD step in metres per
    unit of dIoU/dm; iterations: gradient steps at most; stop_iou: stop once the hard IoU
    exceeds it; rotation: also optimise the so(3) increment omega (the paper's "NMR w. R");
    lr_rot: SGD step for omega (rad per unit of dIoU/drad); adaptive_step: rprop's initial step
    / Adam's lr in the image-aligned coordinates (fraction of the car's size / of its depth);
    adaptive_step_rot: the same for omega (rad); roi_max_px: the window's long side cap (window
    px); roi_margin: margin as a fraction of the union box's long side; roi_margin_px: at least
    this margin (image px); min_mask_pixels: masks with fewer pixels (> 0.5) are skipped;
    occlusion: leave out target pixels that nearer cars' given masks cover; znear (m), sigma
    (window px^2), eps, threads, dtype, device: passed to the rasterisers; sigma_final: when
    set, sigma anneals geometrically from ``sigma`` at the first step to ``sigma_final`` at the
    last, or at step ``sigma_steps`` (then stays; module docstring, "Soft edge and depth
    bias"); depth_search: when > 0, the
    gradient steps start from the best of ``depth_search_steps`` translations t0 * s,
    ln s evenly spaced in [-depth_search, +depth_search] (module docstring, "Depth search");
    prior_weight: when > 0 (rprop / adam), the steps, keep-best and the depth search maximise
    ``IoU - prior_weight / 2 * sum(((q - q0) / prior_sigma)^2)`` instead of the IoU, q the
    image-aligned coordinates (u_c / S, v_c / S, ln z) and q0 the given translation's
    (module docstring, "Translation prior").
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
    znear: float = 0.1
    sigma: float = 0.5
    sigma_final: float | None = None
    sigma_steps: int | None = None
    depth_search: float = 0.0
    depth_search_steps: int = 13
    prior_weight: float = 0.0
    prior_sigma: tuple[float, float, float] = (0.1, 0.1, 0.07)
    eps: float = 1e-4
    threads: int = 1
    dtype: str = "float32"
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        for name in ("lr", "lr_rot", "adaptive_step", "adaptive_step_rot", "znear"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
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
        for name in ("sigma", "sigma_final"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite (window px^2), got {v!r}")

    def sigma_at(self, step: int) -> float:
        """sigma (window px^2) of gradient step ``step`` (0-based): constant, or geometric
        from ``sigma`` to ``sigma_final`` over the first ``sigma_steps`` (default: all
        ``iterations``) steps, then ``sigma_final``."""
        n = self.iterations if self.sigma_steps is None else min(self.sigma_steps,
                                                                  self.iterations)
        if self.sigma_final is None or n <= 1:
            return self.sigma if self.sigma_final is None else self.sigma_final
        f = min(1.0, max(0.0, step / (n - 1)))
        return self.sigma * (self.sigma_final / self.sigma) ** f

    def raster_settings(self) -> RasterSettings:
        return RasterSettings(sigma=self.sigma, eps=self.eps, znear=self.znear,
                              threads=self.threads, dtype=self.dtype, device=self.device)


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


# ------------------------------------------------------------------------------------------
# Windows and masks
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Window:
    """An ROI window: image pixels [u0, u1) x [v0, v1) (whole pixels, corner origin) rendered at
    out_w x out_h window pixels; K its intrinsics (``K_image.roi``)."""

    u0: int
    v0: int
    u1: int
    v1: int
    out_w: int
    out_h: int
    K: Intrinsics

    @property
    def native(self) -> bool:
        """True when the window is a plain crop (one window pixel per image pixel)."""
        return self.out_w == self.u1 - self.u0 and self.out_h == self.v1 - self.v0


def mask_box(mask: np.ndarray,
             origin: tuple[int, int] = (0, 0)) -> tuple[int, int, int, int] | None:
    """Bounding box (u0, v0, u1, v1) image px (whole pixels, u1/v1 exclusive) of mask > 0.5;
    None when empty."""
    m = np.asarray(mask) > 0.5
    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    if rows.size == 0:
        return None
    return (int(cols[0]) + origin[0], int(rows[0]) + origin[1],
            int(cols[-1]) + 1 + origin[0], int(rows[-1]) + 1 + origin[1])


def projected_box(vertices: np.ndarray, R: np.ndarray, t: np.ndarray, K: Intrinsics,
                  znear: float = 0.1) -> tuple[float, float, float, float] | None:
    """Image box (u0, v0, u1, v1) px of the vertices R @ v + t in front of znear (metres);
    None when none is."""
    # called per car and step: plain dot products, no copies (fx, fy > 0, so the box is
    # fx * min(x / z) + cx etc.)
    pc = np.dot(np.asarray(vertices, np.float64), np.ascontiguousarray(np.asarray(R).T))
    pc += np.asarray(t, np.float64)
    if not pc[:, 2].min() > znear:
        pc = pc[pc[:, 2] > znear]
        if len(pc) == 0:
            return None
    iz = 1.0 / pc[:, 2]
    u, v = pc[:, 0] * iz, pc[:, 1] * iz
    box = (K.fx * u.min() + K.cx, K.fy * v.min() + K.cy, K.fx * u.max() + K.cx,
           K.fy * v.max() + K.cy)
    if not all(math.isfinite(b) for b in box):
        return None
    return tuple(float(b) for b in box)


def make_window(boxes: list[tuple[float, float, float, float] | None], K: Intrinsics,
                max_px: int | None, margin: float = 0.1, margin_px: float = 4.0) -> Window:
    """Window around the union of ``boxes`` (image px; None entries ignored), grown by
    ``max(margin_px, margin * long side)``, rounded out to whole pixels, clipped to the image,
    at ``s = min(1, max_px / long side)`` (``max_px=None``: s = 1). With no box at all (or an
    empty clip) a 1 x 1 window at the image's top-left pixel is returned."""
    bs = [b for b in boxes if b is not None]
    if bs:
        a = np.array(bs, dtype=np.float64)
        a0, b0 = a[:, 0].min(), a[:, 1].min()
        a1, b1 = a[:, 2].max(), a[:, 3].max()
        m = max(margin_px, margin * max(a1 - a0, b1 - b0))
        # Clip in float first: projected boxes of a car near the camera can be huge.
        u0 = int(math.floor(min(max(a0 - m, 0.0), K.width)))
        v0 = int(math.floor(min(max(b0 - m, 0.0), K.height)))
        u1 = int(math.ceil(min(max(a1 + m, 0.0), K.width)))
        v1 = int(math.ceil(min(max(b1 + m, 0.0), K.height)))
    else:
        u0 = v0 = u1 = v1 = 0
    if u1 <= u0 or v1 <= v0:
        u0, v0 = min(u0, K.width - 1), min(v0, K.height - 1)
        u1, v1 = u0 + 1, v0 + 1
    bw, bh = u1 - u0, v1 - v0
    s = 1.0 if max_px is None else min(1.0, max_px / max(bw, bh))
    out_w, out_h = max(1, int(round(bw * s))), max(1, int(round(bh * s)))
    return Window(u0, v0, u1, v1, out_w, out_h, K.roi((u0, v0, u1, v1), out_w, out_h))


def resample_to_window(mask: np.ndarray, win: Window,
                       origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The mask (values in [0, 1]; pixel (j, i) is image pixel (i + origin[0], j + origin[1]))
    in the window, (out_h, out_w) float32: the exact crop of image pixels [u0, u1) x [v0, v1)
    (zero where the array does not reach), area-resampled (``cv2.INTER_AREA``: the fraction of
    each window pixel's footprint that the mask covers) when the window is not native."""
    crop = np.zeros((win.v1 - win.v0, win.u1 - win.u0), np.float32)
    h, w = mask.shape
    i0, j0 = win.u0 - origin[0], win.v0 - origin[1]
    ia, ja = max(i0, 0), max(j0, 0)
    ib, jb = min(i0 + crop.shape[1], w), min(j0 + crop.shape[0], h)
    if ib > ia and jb > ja:
        crop[ja - j0:jb - j0, ia - i0:ib - i0] = mask[ja:jb, ia:ib]
    if win.native:
        return crop
    out = cv2.resize(crop, (win.out_w, win.out_h), interpolation=cv2.INTER_AREA)
    return np.clip(out, 0.0, 1.0, out=out)  # INTER_AREA may round to 1 + 1e-7


def _boxes_overlap(w: Window, b: tuple[float, float, float, float] | None) -> bool:
    return b is not None and b[0] < w.u1 and b[2] > w.u0 and b[1] < w.v1 and b[3] > w.v0


def _targets(cars: list[CarInput], wins: list[Window], z: np.ndarray, occlusion: bool,
             mboxes: list) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per car: target mask and weight in its window (see the module docstring, step 2)."""
    masks, weights = [], []
    for i, (car, win) in enumerate(zip(cars, wins, strict=True)):
        masks.append(resample_to_window(car.mask, win, car.mask_origin))
        wgt = np.ones((win.out_h, win.out_w), np.float32)
        if occlusion:
            cover = np.zeros_like(wgt)
            for j, other in enumerate(cars):
                if j != i and z[j] < z[i] and _boxes_overlap(win, mboxes[j]):
                    cover += resample_to_window(other.mask, win, other.mask_origin)
            wgt = 1.0 - np.minimum(cover, 1.0)
        weights.append(wgt)
    return masks, weights


def _hard_ious_flat(h: np.ndarray, m: np.ndarray, w: np.ndarray, off: np.ndarray) -> np.ndarray:
    """Weighted IoU per view of a hard silhouette h (0/1) and the target m with weights w, all
    flat (n_pixels,) in views starting at ``off`` (each view non-empty)."""
    h, m, w = (np.asarray(a, np.float64) for a in (h, m, w))
    inter = np.add.reduceat(w * h * m, off)
    union = np.add.reduceat(w * (h + m - h * m), off)
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def _rotations(R0: np.ndarray, omega: np.ndarray) -> np.ndarray:
    if not np.any(omega):  # translation-only refinement: every step
        return R0
    return so3_exp(omega) @ R0


def native_ious(cars: list[CarInput], K: Intrinsics, R: np.ndarray, t: np.ndarray,
                mesh: MeshBatch | None = None, occlusion: bool = False,
                z_order: np.ndarray | None = None, znear: float = 0.1, threads: int = 1,
                device: str = "cpu",
                mboxes: list | None = None) -> np.ndarray:
    """Hard mesh-mask IoU of every car at pose (R (B, 3, 3), t (B, 3) m) at the masks' native
    resolution, in windows holding each mask and projection (equal to the full-frame IoU).
    ``t`` may also be (S, B, 3) (and ``R`` (S, B, 3, 3) or shared), S candidate poses per car:
    the result is then (S, B), with one window and one target per car for all S (as the depth
    search and the final check need).
    Each car is rendered alone (other cars do not occlude it); with ``occlusion`` the pixels
    covered by the given masks of cars nearer by ``z_order`` (default the (first) t_z) are left
    out. ``mboxes``: the cars' union mask boxes when the caller has them (default: computed).
    """
    B = len(cars)
    t = np.asarray(t, np.float64)
    T = t.reshape(-1, B, 3)
    RS = np.broadcast_to(np.asarray(R, np.float64).reshape(-1, B, 3, 3), (len(T), B, 3, 3))
    mesh = mesh or MeshBatch.pack([(c.vertices, c.faces) for c in cars])
    mboxes = mboxes if mboxes is not None else [_union_mask_box(c) for c in cars]
    wins = []
    for i, c in enumerate(cars):
        boxes = [mboxes[i]] + [projected_box(c.vertices, Rs[i], ts[i], K, znear)
                               for Rs, ts in zip(RS, T, strict=True)]
        wins.append(make_window(boxes, K, None, 0.0, 2.0))
    z = T[0, :, 2] if z_order is None else np.asarray(z_order)
    masks, weights = _targets(cars, wins, z, occlusion, mboxes)
    views = ViewSet([w.K for w in wins])
    M, W, own = views.pack(masks, "masks"), views.pack(weights, "weights"), views.pix_view()
    out = []
    for Rs, ts in zip(RS, T, strict=True):
        hr = hard_rasterize(mesh, Rs, ts, views, np.arange(B), znear=znear, threads=threads,
                            device=device)
        # car i renders alone into view i: its hard mask is where view i shows instance i
        out.append(_hard_ious_flat(views.pack(hr.instance) == own, M, W, views.off))
    return np.stack(out) if t.ndim == 3 else out[0]


def _compact(car: CarInput) -> CarInput:
    """The car with its mask cut to the float32 box of its non-zero pixels (same values, origin
    moved): each step resamples the masks, and a full-frame mask per car is large."""
    m = np.asarray(car.mask)
    rows, cols = np.flatnonzero((m > 0).any(1)), np.flatnonzero((m > 0).any(0))
    if rows.size == 0:
        crop, origin = np.zeros((1, 1), np.float32), car.mask_origin
    else:
        crop = m[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1].astype(np.float32)
        origin = (car.mask_origin[0] + int(cols[0]), car.mask_origin[1] + int(rows[0]))
    return CarInput(car.vertices, car.faces, car.R, car.t, crop, car.box, car.model_id, origin)


def _long_side(b: tuple[float, float, float, float] | None) -> float:
    return max(b[2] - b[0], b[3] - b[1], 1.0) if b is not None else 1.0


def _union_mask_box(car: CarInput) -> tuple[float, float, float, float] | None:
    mb = mask_box(car.mask, car.mask_origin)
    if car.box is None:
        return mb
    if mb is None:
        return car.box
    return (min(mb[0], car.box[0]), min(mb[1], car.box[1]), max(mb[2], car.box[2]),
            max(mb[3], car.box[3]))


# ------------------------------------------------------------------------------------------
# Optimisers
# ------------------------------------------------------------------------------------------


class _Stepper:
    """One optimiser's state for B cars. ``step`` maps (t, omega, dL/dt, dL/domega, active) to
    the next (t, omega); only active rows change."""

    def __init__(self, cfg: RefineConfig, K: Intrinsics, sizes: np.ndarray, B: int,
                 t_prior: np.ndarray):
        self.cfg, self.K, self.S = cfg, K, np.maximum(sizes, 1.0)
        self.q0 = self.to_q(t_prior)
        self.isig2 = 1.0 / np.asarray(cfg.prior_sigma, np.float64) ** 2
        self.k = 0
        n = 6 if cfg.rotation else 3
        self.m = np.zeros((B, n))
        self.v = np.zeros((B, n))
        self.prev_g = np.zeros((B, n))
        base = [cfg.adaptive_step] * 3 + [cfg.adaptive_step_rot] * 3
        self.delta = np.tile(np.array(base[:n]), (B, 1))
        self.dmax = 5.0 * self.delta
        self.dmin = 1e-4 * self.delta

    # image-aligned coordinates q = (u_c / S, v_c / S, ln z) of a translation
    def to_q(self, t: np.ndarray) -> np.ndarray:
        K = self.K
        z = np.where(t[:, 2] > 0, t[:, 2], 1.0)  # rows behind the camera are never active
        u = K.fx * t[:, 0] / z + K.cx
        v = K.fy * t[:, 1] / z + K.cy
        return np.stack([u / self.S, v / self.S, np.log(z)], 1)

    def from_q(self, q: np.ndarray) -> np.ndarray:
        K = self.K
        z = np.exp(q[:, 2])
        return np.stack([z * (q[:, 0] * self.S - K.cx) / K.fx,
                         z * (q[:, 1] * self.S - K.cy) / K.fy, z], 1)

    def grad_q(self, t: np.ndarray, gt: np.ndarray) -> np.ndarray:
        """dL/dq from dL/dt: dt/du = (z / fx, 0, 0), dt/dv = (0, z / fy, 0), dt/dln z = t."""
        K, z = self.K, t[:, 2]
        return np.stack([gt[:, 0] * z / K.fx * self.S, gt[:, 1] * z / K.fy * self.S,
                         (gt * t).sum(1)], 1)

    def prior(self, t: np.ndarray) -> np.ndarray:
        """(B,) the prior's penalty prior_weight / 2 * sum(((q - q0) / sigma)^2)."""
        dq = self.to_q(t) - self.q0
        return 0.5 * self.cfg.prior_weight * (dq**2 * self.isig2).sum(1)

    def step(self, t, omega, gt, go, active):
        cfg = self.cfg
        t, omega = t.copy(), omega.copy()
        a = active
        if cfg.optimizer == "sgd":
            t[a] -= cfg.lr * gt[a]
            if cfg.rotation:
                omega[a] -= cfg.lr_rot * go[a]
            return t, omega
        g = self.grad_q(t, gt)
        if cfg.prior_weight > 0:  # L = -IoU + prior: its gradient in q
            g = g + cfg.prior_weight * (self.to_q(t) - self.q0) * self.isig2
        if cfg.rotation:
            g = np.concatenate([g, go], 1)
        if cfg.optimizer == "adam":
            self.k += 1
            b1, b2 = 0.9, 0.999
            self.m[a] = b1 * self.m[a] + (1 - b1) * g[a]
            self.v[a] = b2 * self.v[a] + (1 - b2) * g[a] ** 2
            mh = self.m[a] / (1 - b1 ** self.k)
            vh = self.v[a] / (1 - b2 ** self.k)
            d = np.zeros_like(g)
            d[a] = self.delta[a] * mh / (np.sqrt(vh) + 1e-12)
        else:  # iRprop-
            prod = g * self.prev_g
            grow, shrink = prod > 0, prod < 0
            dl = self.delta.copy()
            dl[grow] = np.minimum(dl[grow] * 1.2, self.dmax[grow])
            dl[shrink] = np.maximum(dl[shrink] * 0.5, self.dmin[shrink])
            g = np.where(shrink, 0.0, g)
            self.delta[a], self.prev_g[a] = dl[a], g[a]
            d = np.zeros_like(g)
            d[a] = np.sign(g[a]) * dl[a]
        q = self.to_q(t) - d[:, :3]
        t[a] = self.from_q(q)[a]
        if cfg.rotation:
            omega[a] -= d[a, 3:]
        return t, omega


# ------------------------------------------------------------------------------------------
# The refiner
# ------------------------------------------------------------------------------------------


def refine_image(cars: list[CarInput], K: Intrinsics,
                 config: RefineConfig | None = None) -> list[RefineResult]:
    """Refine all cars of one image together (one batched soft render per step); see the
    module docstring. K: the image's intrinsics (the masks' frame). Returns one
    :class:`RefineResult` per car, in order."""
    cfg = config or RefineConfig()
    B = len(cars)
    if B == 0:
        return []
    cars = [_compact(c) for c in cars]
    R0 = np.stack([c.R for c in cars])
    t0 = np.stack([c.t for c in cars])
    omega0 = np.zeros((B, 3))
    mesh = MeshBatch.pack([(c.vertices, c.faces) for c in cars])
    mboxes = [_union_mask_box(c) for c in cars]
    npx = np.array([int((c.mask > 0.5).sum()) for c in cars])
    # the car's size on the image: its projected box at the start pose (a partly hidden car's
    # mask box understates it), or the mask box when that is larger
    sizes = np.array([max(_long_side(mboxes[i]),
                          _long_side(projected_box(c.vertices, c.R, c.t, K, cfg.znear)))
                      for i, c in enumerate(cars)])

    status = [""] * B
    reason = [""] * B
    active = np.ones(B, bool)
    for i in range(B):
        if t0[i, 2] <= cfg.znear:
            status[i], reason[i], active[i] = SKIPPED, R_BEHIND, False
        elif npx[i] < cfg.min_mask_pixels:
            status[i], reason[i], active[i] = SKIPPED, R_SMALL_MASK, False
    ran = active.copy()

    t, omega = t0.copy(), omega0.copy()
    stepper = _Stepper(cfg, K, sizes, B, t0)
    scale = np.ones(B)
    if cfg.depth_search > 0 and active.any():
        scale = _depth_search(cars, K, R0, t0, mesh, mboxes, active, cfg, stepper)
        t = t0 * scale[:, None]
    best_t, best_omega = t.copy(), omega0.copy()
    best_obj = np.full(B, -np.inf)  # keep-best objective: the hard IoU (- the prior)
    best_it = np.zeros(B, int)
    history: list[list[float]] = [[] for _ in range(B)]
    t_hist: list[list[np.ndarray]] = [[] for _ in range(B)]
    steps = np.zeros(B, int)
    rast = SoftRasterizer(mesh, cfg.raster_settings()) if active.any() else None
    inst_view = np.arange(B)
    dummy = make_window([], K, 1)

    for it in range(cfg.iterations + 1):
        if not active.any():
            break
        R = _rotations(R0, omega)
        wins = [make_window([mboxes[i], projected_box(cars[i].vertices, R[i], t[i], K, cfg.znear)],
                            K, cfg.roi_max_px, cfg.roi_margin, cfg.roi_margin_px)
                if active[i] else dummy for i in range(B)]
        views = ViewSet([w.K for w in wins])
        masks, weights = _targets(cars, wins, t0[:, 2], cfg.occlusion, mboxes)
        for i in range(B):
            if not active[i]:
                masks[i][:] = 0.0
                weights[i][:] = 0.0
        # soft silhouettes of all windows (one view per car); the same forward gives each
        # car's hard mask (its coverage), i.e. the hard IoU of the pose the gradient is taken at
        rast.set_sigma(cfg.sigma_at(it))
        rast.forward(R0, omega, t, views, inst_view)
        M, W = views.pack(masks, "masks"), views.pack(weights, "weights")
        ious = _hard_ious_flat(rast.cover.numpy(), M, W, views.off)
        obj = ious - stepper.prior(t) if cfg.prior_weight > 0 else ious
        for i in np.flatnonzero(active):
            history[i].append(float(ious[i]))
            t_hist[i].append(t[i].copy())
            if obj[i] > best_obj[i]:
                best_obj[i], best_it[i] = obj[i], it
                best_t[i], best_omega[i] = t[i], omega[i]
            if ious[i] > cfg.stop_iou:
                active[i], reason[i] = False, R_STOP_IOU
            elif it == cfg.iterations:
                active[i], reason[i] = False, R_MAX_ITER
        if not active.any():
            break
        # soft IoU per window (Warp kernel), L = -IoU for the cars still refining
        rast.iou_forward(M, W)
        gt, go = rast.iou_backward(-active.astype(np.float64))
        gt = gt.numpy().astype(np.float64)
        go = go.numpy().astype(np.float64) if cfg.rotation else np.zeros((B, 3))
        t_new, omega_new = stepper.step(t, omega, gt, go, active)
        for i in np.flatnonzero(active):
            steps[i] += 1
            if not (np.all(np.isfinite(t_new[i])) and np.all(np.isfinite(omega_new[i]))
                    and t_new[i, 2] > cfg.znear):
                active[i], reason[i] = False, R_INVALID
                t_new[i], omega_new[i] = t[i], omega[i]
        t, omega = t_new, omega_new

    # Final check at native resolution: the chosen pose must beat the start strictly.
    R_start, R_best = R0, _rotations(R0, best_omega)
    # Both poses in the same windows (one call), occlusion weights by the start depths.
    changed = ran & np.any((best_t != t0) | (best_omega != 0), axis=1)
    if changed.any():
        iou0, iou1 = native_ious(cars, K, np.stack([R_start, R_best]), np.stack([t0, best_t]),
                                 mesh, cfg.occlusion, t0[:, 2], cfg.znear, cfg.threads,
                                 cfg.device, mboxes)
    else:
        iou0 = native_ious(cars, K, R_start, t0, mesh, cfg.occlusion, t0[:, 2], cfg.znear,
                           cfg.threads, cfg.device, mboxes)
        iou1 = iou0.copy()
    out = []
    for i in range(B):
        keep = bool(changed[i] and iou1[i] > iou0[i])
        if ran[i]:
            status[i] = REFINED if keep else UNCHANGED
            if not keep and reason[i] not in (R_STOP_IOU, R_INVALID):
                reason[i] = R_NO_GAIN
        ti = best_t[i] if keep else t0[i]
        oi = best_omega[i] if keep else omega0[i]
        out.append(RefineResult(
            t=ti.copy(), R=(R_best[i] if keep else R0[i]).copy(), omega=oi.copy(),
            iou_start=float(iou0[i]), iou_best=float(iou1[i] if keep else iou0[i]),
            iterations=int(steps[i]), history=history[i], t_history=t_hist[i],
            best_iteration=int(best_it[i]) if keep else 0, status=status[i], reason=reason[i],
            depth_scale=float(scale[i])))
    return out


def _depth_search(cars: list[CarInput], K: Intrinsics, R0: np.ndarray, t0: np.ndarray,
                  mesh: MeshBatch, mboxes: list, active: np.ndarray, cfg: RefineConfig,
                  stepper: _Stepper) -> np.ndarray:
    """Per car, the factor s (of ``depth_search_steps``, ln s evenly spaced in +-depth_search)
    whose translation t0 * s has the highest native hard IoU (occlusion-weighted by the start
    depths when ``occlusion``; less the translation prior when ``prior_weight`` > 0); 1 for
    inactive cars and on ties with s = 1."""
    a, n = cfg.depth_search, cfg.depth_search_steps
    scales = np.exp(np.linspace(-a, a, n))
    order = np.argsort(np.abs(np.log(scales)), kind="stable")  # ties go to the smallest move
    ts = scales[order][:, None, None] * t0[None]
    ious = native_ious(cars, K, R0, ts, mesh, cfg.occlusion, t0[:, 2], cfg.znear, cfg.threads,
                       cfg.device, mboxes)
    if cfg.prior_weight > 0:
        ious = ious - np.stack([stepper.prior(t) for t in ts])
    best = scales[order][np.argmax(ious, 0)]
    return np.where(active, best, 1.0)


def refine_car(car: CarInput, K: Intrinsics, config: RefineConfig | None = None) -> RefineResult:
    """Refine one car alone (:func:`refine_image` with one car)."""
    return refine_image([car], K, config)[0]
