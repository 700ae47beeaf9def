"""The Neural 6-DoF Mesh Refiner (NMR, paper Sec. "Neural 6-DoF Mesh Refiner"): move each
car's translation (and, with ``rotation``, its rotation) until its rendered soft silhouette
matches its 2-D mask (loss ``-IoU``), all cars of an image together.

A step: each car's ROI window follows its current pose (:mod:`.windows`); one batched soft
render of all windows gives the silhouettes and, as a by-product, each car's hard mask (its
IoU drives keep-best and the stop rule); the soft IoU's gradient moves the cars still refining
(:mod:`.optim`). A final check at the masks' native resolution returns the start pose unless
the chosen one is strictly better, so ``iou_best >= iou_start`` always. docs/refiner.md has the
details and the measurements behind the settings.

Poses: ``v_cam = R @ v + t``, vertices (N, 3) metres in each model's pose frame, t metres in
the camera frame (OpenCV: x right, y down, z forward), ``R = so3_exp(omega) @ R0`` (omega rad,
a left increment about the car's own origin, camera axes). Masks and ``K``: the image frame
(px, corner origin).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nmr6d.geometry import Intrinsics, so3_exp
from nmr6d.render import MeshBatch, SoftRasterizer, ViewSet

from .optim import SGD, Adam, Rprop, TranslationPrior, make_optimizer
from .types import (
    COARSE_SCALE,
    R_BEHIND,
    R_CONVERGED,
    R_INVALID,
    R_MAX_ITER,
    R_NO_GAIN,
    R_SMALL_MASK,
    R_STOP_IOU,
    REFINED,
    SKIPPED,
    UNCHANGED,
    CarInput,
    RefineConfig,
    RefineResult,
)
from .windows import (
    CoverCache,
    compact,
    hard_ious,
    image_sizes,
    make_window,
    max_window_scale,
    native_ious,
    projected_box,
    targets,
    union_mask_box,
)


def _rotations(R0: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """so3_exp(omega) @ R0 (B, 3, 3); R0 itself when omega is all zero (rotation fixed)."""
    if not np.any(omega):
        return R0
    return so3_exp(omega) @ R0


@dataclass
class _Image:
    """One image's refinement problem: its cars (masks compacted), their start poses R0 (B, 3,
    3) and t0 (B, 3) m, packed meshes, union mask boxes (px) and sizes on the image (px)."""

    cars: list[CarInput]
    K: Intrinsics
    cfg: RefineConfig
    R0: np.ndarray
    t0: np.ndarray
    mesh: MeshBatch
    mboxes: list
    sizes: np.ndarray
    groups: np.ndarray | None
    renders: CoverCache | None = None

    @staticmethod
    def of(cars: list[CarInput], K: Intrinsics, cfg: RefineConfig,
           groups: np.ndarray | None, renders: CoverCache | None = None) -> _Image:
        cars = [compact(c) for c in cars]
        mboxes = [union_mask_box(c) for c in cars]
        sizes = image_sizes(cars, K, mboxes, cfg.raster.znear)
        return _Image(cars, K, cfg, np.stack([c.R for c in cars]), np.stack([c.t for c in cars]),
                      MeshBatch.pack([(c.vertices, c.faces) for c in cars]), mboxes, sizes,
                      groups, renders)

    def native_ious(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Native hard IoUs at poses R, t (as :func:`.windows.native_ious`), occlusion weights
        by the start depths, coverages through the image's :class:`CoverCache` (if any)."""
        r = self.cfg.raster
        return native_ious(self.cars, self.K, R, t, self.mesh, self.cfg.occlusion,
                           self.t0[:, 2], r.znear, r.threads, r.device, self.mboxes,
                           self.groups, self.renders)


@dataclass
class _Track:
    """Per car, what the steps saw: the best pose by the keep-best objective (hard IoU, less
    the prior), its step, the IoU and translation before each step, the steps taken, whether
    the car still refines, and why it stopped."""

    best_t: np.ndarray
    best_omega: np.ndarray
    active: np.ndarray
    reason: list[str]
    best_obj: np.ndarray = field(init=False)
    best_it: np.ndarray = field(init=False)
    history: list[list[float]] = field(init=False)
    t_hist: list[list[np.ndarray]] = field(init=False)
    steps: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        B = len(self.best_t)
        self.best_obj = np.full(B, -np.inf)
        self.best_it = np.zeros(B, int)
        self.history = [[] for _ in range(B)]
        self.t_hist = [[] for _ in range(B)]
        self.steps = np.zeros(B, int)

    def see(self, it: int, t: np.ndarray, omega: np.ndarray, ious: np.ndarray,
            obj: np.ndarray, cfg: RefineConfig) -> None:
        """Record step ``it``'s pose and hard IoUs; stop the cars past stop_iou or the budget.
        A coarse step's (``cfg.coarse_steps``) IoUs are recorded only: measured at another
        resolution, they are not compared with the others."""
        for i in np.flatnonzero(self.active):
            self.history[i].append(float(ious[i]))
            self.t_hist[i].append(t[i].copy())
            if it < cfg.coarse_steps:
                continue
            if obj[i] > self.best_obj[i]:
                self.best_obj[i], self.best_it[i] = obj[i], it
                self.best_t[i], self.best_omega[i] = t[i], omega[i]
            if ious[i] > cfg.stop_iou:
                self.active[i], self.reason[i] = False, R_STOP_IOU
            elif it == cfg.iterations:
                self.active[i], self.reason[i] = False, R_MAX_ITER
            elif (cfg.stop_patience is not None
                  and it - max(self.best_it[i], cfg.anneal_end()) >= cfg.stop_patience):
                self.active[i], self.reason[i] = False, R_CONVERGED


def refine_image(cars: list[CarInput], K: Intrinsics, config: RefineConfig | None = None,
                 groups: np.ndarray | None = None,
                 prior_sigma: np.ndarray | None = None,
                 renders: CoverCache | None = None) -> list[RefineResult]:
    """Refine all cars of one image together (one batched soft render per step). K: the
    image's intrinsics (the masks' frame). ``groups`` (B,): entries with the same value are
    candidate meshes of one car (one mask), refined side by side and independently: for the
    occlusion weights each other car counts once (default: every entry is its own car).
    ``prior_sigma`` (B, 3): each car's translation prior scale in the image-aligned
    coordinates (e.g. :func:`nmr6d.refine.prior.measured_sigma`; default
    ``config.prior_sigma`` for all). ``renders``: a :class:`.windows.CoverCache` the native
    IoUs' hard coverages (depth search, final check) go into and come from, for the caller's
    later native IoUs of the same poses (the refine stage's binarised-mask IoUs). Returns one
    :class:`RefineResult` per entry, in order."""
    cfg = config or RefineConfig()
    B = len(cars)
    if B == 0:
        return []
    im = _Image.of(cars, K, cfg, groups, renders)
    status, reason = [""] * B, [""] * B
    active = np.ones(B, bool)
    for i, c in enumerate(im.cars):
        if im.t0[i, 2] <= cfg.raster.znear:
            status[i], reason[i], active[i] = SKIPPED, R_BEHIND, False
        elif int((c.mask > 0.5).sum()) * max_window_scale(K) ** 2 < cfg.min_mask_pixels:
            status[i], reason[i], active[i] = SKIPPED, R_SMALL_MASK, False
    ran = active.copy()
    if prior_sigma is not None and np.shape(prior_sigma) != (B, 3):
        raise ValueError(f"prior_sigma: need (B, 3) = ({B}, 3), got {np.shape(prior_sigma)}")
    optimizer, prior = make_optimizer(cfg, K, im.sizes, im.t0, prior_sigma)
    search = cfg.depth_search > 0 and active.any()
    scale = _depth_search(im, active, prior) if search else np.ones(B)
    t = im.t0 * scale[:, None]  # (exactly t0 without the search)
    track = _Track(t.copy(), np.zeros((B, 3)), active, reason)
    if active.any():
        _steps(im, t, track, optimizer, prior)
    return _final_check(im, track, ran, status, scale)


def _steps(im: _Image, t: np.ndarray, track: _Track, optimizer: SGD | Rprop | Adam,
           prior: TranslationPrior | None) -> None:
    """The gradient steps from translation t (B, 3) m, omega 0, recorded in ``track``."""
    cfg, K, cars, B = im.cfg, im.K, im.cars, len(im.cars)
    omega = np.zeros((B, 3))
    active = track.active
    rast = SoftRasterizer(im.mesh, cfg.raster)
    inst_view = np.arange(B)
    dummy = make_window([], K, 1)
    blank = (np.zeros((dummy.out_h, dummy.out_w), np.float32),) * 2
    cache: dict = {}  # per car its last window's targets (windows often stay put)
    for it in range(cfg.iterations + 1):
        if not active.any():
            break
        R = _rotations(im.R0, omega)
        scale = COARSE_SCALE if it < cfg.coarse_steps else 1.0
        wins = [make_window([im.mboxes[i], projected_box(cars[i].vertices, R[i], t[i], K,
                                                          cfg.raster.znear)],
                            K, cfg.roi_max_px, cfg.roi_margin, cfg.roi_margin_px, scale)
                if active[i] else dummy for i in range(B)]
        views = ViewSet([w.K for w in wins])
        masks, weights = targets(cars, wins, im.t0[:, 2], cfg.occlusion, im.mboxes,
                                 im.groups, cache)
        for i in np.flatnonzero(~active):  # a stopped car adds nothing to the IoU sums
            masks[i], weights[i] = blank
        # soft silhouettes of all windows (one view per car); the same forward gives each
        # car's hard mask (its coverage), i.e. the hard IoU of the pose the gradient is taken at
        rast.set_sigma(cfg.sigma_at(it))
        sil = rast.forward(im.R0, omega, t, views, inst_view)
        M, W = views.pack(masks, "masks"), views.pack(weights, "weights")
        ious = hard_ious(sil.cover.numpy(), M, W, views.off)
        track.see(it, t, omega, ious, ious if prior is None else ious - prior.penalty(t), cfg)
        if not active.any():
            break
        # soft IoU per window (Warp kernel), L = -IoU for the cars still refining
        gt, go = rast.iou_backward(rast.iou_forward(sil, M, W), -active.astype(np.float64))
        gt = gt.numpy().astype(np.float64)
        go = go.numpy().astype(np.float64) if cfg.rotation else np.zeros((B, 3))
        t_new, omega_new = optimizer.step(t, omega, gt, go, active)
        # (not before a car's first fine step: a coarse step's pose is never kept)
        small = (optimizer.converged(cfg.stop_step)
                 if cfg.stop_step is not None and isinstance(optimizer, Rprop)
                 and it >= cfg.coarse_steps else np.zeros(B, bool))
        for i in np.flatnonzero(active):
            track.steps[i] += 1
            if not (np.all(np.isfinite(t_new[i])) and np.all(np.isfinite(omega_new[i]))
                    and t_new[i, 2] > cfg.raster.znear):
                active[i], track.reason[i] = False, R_INVALID
                t_new[i], omega_new[i] = t[i], omega[i]
            elif small[i]:  # the steps left are too small to matter: no need to look
                active[i], track.reason[i] = False, R_CONVERGED
        t, omega = t_new, omega_new


def _final_check(im: _Image, track: _Track, ran: np.ndarray, status: list[str],
                 scale: np.ndarray) -> list[RefineResult]:
    """The results: a car keeps its best pose only when that beats the start strictly at the
    masks' native resolution (both poses in the same windows, one call)."""
    R0, t0, reason = im.R0, im.t0, track.reason
    best_t, best_omega = track.best_t, track.best_omega
    R_best = _rotations(R0, best_omega)
    changed = ran & np.any((best_t != t0) | (best_omega != 0), axis=1)
    if changed.any():
        iou0, iou1 = im.native_ious(np.stack([R0, R_best]), np.stack([t0, best_t]))
    else:
        iou0 = im.native_ious(R0, t0)
        iou1 = iou0.copy()
    out = []
    for i in range(len(t0)):
        keep = bool(changed[i] and iou1[i] > iou0[i])
        if ran[i]:
            status[i] = REFINED if keep else UNCHANGED
            if not keep and reason[i] not in (R_STOP_IOU, R_INVALID):
                reason[i] = R_NO_GAIN
        out.append(RefineResult(
            t=(best_t[i] if keep else t0[i]).copy(), R=(R_best[i] if keep else R0[i]).copy(),
            omega=(best_omega[i] if keep else np.zeros(3)).copy(),
            iou_start=float(iou0[i]), iou_best=float(iou1[i] if keep else iou0[i]),
            iterations=int(track.steps[i]), history=track.history[i],
            t_history=track.t_hist[i], best_iteration=int(track.best_it[i]) if keep else 0,
            status=status[i], reason=reason[i], depth_scale=float(scale[i])))
    return out


def _depth_search(im: _Image, active: np.ndarray, prior: TranslationPrior | None) -> np.ndarray:
    """Per car, the factor s (of ``depth_search_steps``, ln s evenly spaced in +-depth_search)
    whose translation t0 * s has the highest native hard IoU (less the translation prior when
    there is one); 1 for inactive cars and on ties with s = 1."""
    a, n = im.cfg.depth_search, im.cfg.depth_search_steps
    scales = np.exp(np.linspace(-a, a, n))
    order = np.argsort(np.abs(np.log(scales)), kind="stable")  # ties go to the smallest move
    ts = scales[order][:, None, None] * im.t0[None]
    ious = im.native_ious(im.R0, ts)
    if prior is not None:
        ious = ious - np.stack([prior.penalty(t) for t in ts])
    best = scales[order][np.argmax(ious, 0)]
    return np.where(active, best, 1.0)


def refine_car(car: CarInput, K: Intrinsics, config: RefineConfig | None = None) -> RefineResult:
    """Refine one car alone (:func:`refine_image` with one car)."""
    return refine_image([car], K, config)[0]
