"""The production soft silhouette (SoftRas-style) of a :class:`~nmr6d.render.batch.MeshBatch`,
its gradient, and the soft IoU against target masks, on Warp.

A forward projects the vertices (:mod:`kernels.project`), scatters each thread's share of the
faces (``kernels.soft.scatter_rec``: a pixel's factors 1 - D multiplied, or their logs added,
one record per pair) and takes A = 1 - transmittance per pixel. It returns a
:class:`SoftOutput`; ``backward(out, grad_alpha)`` runs that call's tapes in reverse (one pass
over the pair records, the projection's adjoint, the rotations'). docs/rasteriser.md says
which adjoint is hand-written and which Warp-generated, and how each is checked.

Buffers are the rasteriser's and the next forward refills them: the arrays an output holds
(``alpha`` unless ``fresh_output``, ``cover``, the gradients) are overwritten by the next call
(copy what you keep), and a backward of an output that a later forward replaced is a
RuntimeError, not the later call's gradient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import warp as wp

import kernels
from kernels import iou as kiou
from kernels import project as kproject
from kernels import soft as ksoft
from kernels.common import sat_marks, view_layout

from .batch import (
    MeshBatch,
    ViewSet,
    check_finite,
    check_inst_view,
    check_poses,
    check_views,
    mask_values,
)
from .buffers import Pixels, Records
from .launch import Launches, Uploads, run_bands
from .settings import DTYPES, NP_DTYPES, RasterMemoryError, RasterSettings


@dataclass(frozen=True, eq=False)
class SoftCall:
    """What one forward leaves for its backward: its number (the rasteriser's buffers hold
    this call's state while it is the latest), settings, its inputs (R0 [B, 3, 3], omega
    [B, 3] rad, t [B, 3] m, inst_view [B]; for a rerun: copies of numpy inputs, so changing
    the caller's arrays in place later changes nothing; Warp arrays of omega and t as
    given), the pose arrays whose gradients the backward fills, and its tapes (projection,
    one per thread share, per-pixel pass)."""

    generation: int
    settings: RasterSettings
    requires_grad: bool
    views: ViewSet
    inputs: tuple
    t: wp.array
    omega: wp.array
    tape_proj: wp.Tape
    tapes_band: list
    tape_alpha: wp.Tape


class SoftOutput(NamedTuple):
    """One forward's result (flat per-pixel buffers, views packed: ``views.split``).

    alpha: [n_pixels] the soft silhouette A in [0, 1]. cover: [n_pixels] int32, 1 where the
    pixel centre lies inside or on an active face of an instance of its view (the hard
    coverage rule of :func:`~nmr6d.render.hard.hard_rasterize`; exact without a bound pass).
    uv: [shares, n_vertices] vec2, the projected vertices (px, corner origin); after a backward
    ``uv.grad[0]`` holds dL/duv. call: the state :meth:`SoftRasterizer.backward` reads."""

    alpha: wp.array
    cover: wp.array
    uv: wp.array
    call: SoftCall


class PoseGrad(NamedTuple):
    """dL/dt [B] vec3 (per metre) and dL/domega [B] vec3 (per radian): buffers the next
    backward overwrites."""

    t: wp.array
    omega: wp.array


class IouOutput(NamedTuple):
    """Soft IoU per view. iou, inter, union: [n_views] (buffers the next IoU overwrites);
    call: the state :meth:`SoftRasterizer.iou_backward` reads."""

    iou: wp.array
    inter: wp.array
    union: wp.array
    call: IouCall


@dataclass(frozen=True, eq=False)
class IouCall:
    """One :meth:`SoftRasterizer.iou_forward`: its number, the silhouette it compared, its
    tape (Warp's generated adjoints of the IoU kernels)."""

    generation: int
    out: SoftOutput
    tape: wp.Tape


class LossGrad(NamedTuple):
    """:meth:`SoftRasterizer.loss_and_grad` as numpy: iou [n_views], t and omega [B, 3]
    (dL/dt per metre, dL/domega per radian, L = -sum of the IoUs), alpha [n_pixels]."""

    iou: np.ndarray
    t: np.ndarray
    omega: np.ndarray
    alpha: np.ndarray


class SoftRasterizer:
    """Differentiable soft silhouettes of a :class:`MeshBatch`, the production path.

    Usage::

        rast = SoftRasterizer(MeshBatch.pack([(v, f)]), RasterSettings())
        out = rast.forward(R0, omega, t, ViewSet([K]))  # out.alpha: flat [n_pixels]
        grad = rast.backward(out, grad_alpha)           # grad.t, grad.omega: [B] vec3

    ``forward`` accepts numpy arrays, or Warp arrays of the right dtype for ``omega`` and ``t``
    (used as they are, zero-copy: the torch bridge passes DLPack views of torch tensors).
    A backward may run more than once for the same output (every gradient buffer is reset
    first); one whose output a later forward replaced raises. The baselines
    (``kernel="generated"``/``"plain"``, the bound pass) are
    :class:`nmr6d.render.variants.VariantRasterizer`.
    """

    def __init__(self, mesh: MeshBatch, settings: RasterSettings | None = None):
        kernels.init()
        self.settings = settings or RasterSettings()
        self._check_settings(self.settings)
        s = self.settings
        self.mesh = mesh
        self.scalar = DTYPES[s.dtype]
        self.np_dtype = NP_DTYPES[s.dtype]
        self.kp = kproject.kernels(self.scalar)
        self.ks = ksoft.kernels(self.scalar)
        self.ki = kiou.kernels(self.scalar)
        self.device = d = wp.get_device(s.device)
        self.nb = nb = int(s.threads)
        self.accumulate = s.accumulation() if d.is_cpu else "logsum"
        if s.accumulate == "product" and not d.is_cpu:
            raise ValueError(f"accumulate='product' needs a CPU device, got {d}")
        check_finite("meshes vertices", mesh.vertices, s.dtype)
        kernels.load(d)  # before any thread launches (see kernels.load)
        self.geo = mesh.device_arrays(d, self.np_dtype, self.kp.vec3)
        nv = len(mesh.vertices)
        # retain_grad: keep dL/duv readable after the projection's adjoint (one write per
        # element, and every backward zeroes it first)
        self.uv = wp.zeros((nb, nv), dtype=self.kp.vec2, device=d, requires_grad=True,
                           retain_grad=True)
        # per-share views, made once (indexing a Warp array builds a new array object)
        self.uv_k = [self.uv[k] for k in range(nb)]
        self.uv_grad_k = [self.uv.grad[k] for k in range(nb)]
        self.depth = wp.zeros(nv, dtype=self.scalar, device=d)
        # the instances' rotations so3_exp(omega) @ R0, formed per forward (kernels/project)
        self.R = wp.zeros(mesh.n_instances, dtype=self.kp.mat33, device=d, requires_grad=True)
        # vertices per thread of the projection's adjoint: a CPU thread sums a long run and adds
        # once; a GPU takes one vertex a thread (atomics are cheap there, parallelism is not)
        self._proj_chunk = 256 if d.is_cpu else 1
        # the summed-area face skip's switch (on only in the variants' replayed backward)
        self.use_skip = wp.zeros(1, dtype=wp.int32, device=d)
        self.px = Pixels(d, self.scalar, self.np_dtype, nb)
        self.records = Records(d, self.kp.vec3, len(mesh.faces), nb)
        self._generation = 0
        self._iou_generation = 0
        self._iou = None  # the soft IoU's buffers, made by the first iou_forward
        self._views = None  # the uploaded view layout (_upload_views)
        self._launch = Launches(d)
        self._up = Uploads(d, self.np_dtype)

    @staticmethod
    def _check_settings(s: RasterSettings) -> None:
        if not s.is_production:
            raise ValueError(
                f"SoftRasterizer runs the production kernel only (kernel='custom', "
                f"skip_radius=0), got kernel={s.kernel!r}, skip_radius={s.skip_radius!r}: "
                "the baselines are nmr6d.render.variants.VariantRasterizer"
            )

    @property
    def eps_sat(self) -> float:
        """The saturation level of a transmittance: eps, or 0 without the interior skip."""
        return self.settings.eps if self.settings.interior_skip else 0.0

    def set_sigma(self, sigma: float) -> None:
        """Use ``sigma`` (px^2) from the next :meth:`forward` on (e.g. an annealing schedule);
        the cut-off radius follows (``RasterSettings.r2``)."""
        self.settings = replace(self.settings, sigma=float(sigma))

    # -- profiling -------------------------------------------------------------------------
    def time_launches(self, on: bool = True) -> None:
        """From now on record the wall time of every kernel launch of the default path
        (``on``; clears what was recorded), or stop recording; read them with
        :meth:`launch_times`. A timed launch waits for its kernel (slower on a GPU)."""
        self._launch.timing = {} if on else None

    def skip_kernels(self, on: bool = True) -> None:
        """From now on prepare every kernel launch of the default path but do not run it
        (``on``), or run them again: for profiling the Python side only (the outputs are
        stale meanwhile)."""
        self._launch.skip = bool(on)

    def launch_times(self) -> dict[str, list[float]]:
        """Seconds per launch by launch site since :meth:`time_launches`: ``"scatter[k]"``
        is thread share k's scatter, a trailing ``'`` marks an adjoint (``"project'"``)."""
        return {k: list(v) for k, v in (self._launch.timing or {}).items()}

    # -- buffers ---------------------------------------------------------------------------
    def _ensure_pixels(self, views: ViewSet) -> None:
        n, ns = views.n_pixels, views.n_sat
        if n == self.px.n and ns == self.px.n_sat:
            return
        self.marks = None  # (remade below, around the new views of the buffers)
        if n >= 1 << 29:  # a pair record packs pixel * 4 + edge into an int32
            raise ValueError(f"views: at most 2^29 pixels per call, got {n}")
        grow, grow_sat = self.px.needs(n, ns)
        if grow or grow_sat:
            cap = n + n // 4 if grow else self.px.cap
            self._check_memory(self.px.nbytes(cap, ns + ns // 4)
                               + self.records.nbytes(self.records.cap, self.np_dtype),
                               f"{n} pixels")
        self.px.ensure(n, ns)
        self.marks = sat_marks(self.px.sat, self.px.satsum, self.use_skip)

    def _check_memory(self, nbytes: int, what: str) -> None:
        """RasterMemoryError (before anything is allocated) when ``nbytes`` of buffers would
        exceed ``RasterSettings.max_buffer_mb``."""
        limit = self.settings.max_buffer_mb * 2**20
        if nbytes > limit:
            raise RasterMemoryError(
                f"this call ({what}) needs {nbytes / 2**20:.0f} MiB of rasteriser buffers, "
                f"more than RasterSettings.max_buffer_mb = {self.settings.max_buffer_mb:g} MiB "
                "allows (raise it, or render fewer or smaller views or faces per call)"
            )

    def _upload_views(self, views: ViewSet, inst_view: np.ndarray) -> None:
        """The views' intrinsics and layout on the device. A refiner's windows move every step
        and change size by a pixel now and then: the small arrays are refilled in place, the
        per-face view index only when ``inst_view`` changes."""
        up, old = self._up, self._views
        self.K = up.buffer("K", views.K, self.kp.vec4)
        layout = np.concatenate([views.w, views.h, views.off, views.sat_off])
        if old is None or not np.array_equal(layout, old["layout"]):
            # a new bundle when the layout changed (a recorded launch keeps the old one's)
            self.layout = view_layout(*(
                up.buffer(name, a, wp.int32, np_dtype=np.int32)
                for name, a in (("view_w", views.w), ("view_h", views.h),
                                ("view_off", views.off), ("sat_off", views.sat_off))))
        if old is None or not np.array_equal(inst_view, old["inst_view"]):
            self.inst_view = wp.array(inst_view, dtype=wp.int32, device=self.device)
            self.face_view = wp.array(inst_view[self.mesh.face_inst], dtype=wp.int32,
                                      device=self.device)
        self._views = {"layout": layout, "inst_view": inst_view.copy()}

    def _pose_array(self, a, dtype, name: str, requires_grad: bool) -> wp.array:
        if isinstance(a, wp.array):
            if a.dtype != dtype or a.shape != (self.mesh.n_instances,):
                raise ValueError(
                    f"{name}: Warp array must be ({self.mesh.n_instances},) of "
                    f"{dtype}, got {a.shape} of {a.dtype}"
                )
            if requires_grad and a.grad is None:
                a.requires_grad = True
            return a
        return self._up.buffer(name, a, dtype, requires_grad)

    def _check_inputs(self, R0, omega, t, views, inst_view):
        B, dtype = self.mesh.n_instances, self.settings.dtype
        if not isinstance(views, ViewSet):
            raise ValueError("views must be a ViewSet")
        check_views(views, dtype)
        if omega is None:
            omega = np.zeros((B, 3))
        if not isinstance(omega, wp.array) and not isinstance(t, wp.array):
            R0, omega, t = check_poses(B, R0, omega, t, dtype)
        else:
            R0 = check_poses(B, R0, np.zeros((B, 3)), np.zeros((B, 3)), dtype)[0]
            for name, a in (("omega", omega), ("t", t)):
                if not isinstance(a, wp.array):
                    check_finite(name, np.asarray(a, np.float64), dtype)
                elif not np.all(np.isfinite(a.numpy())):
                    raise ValueError(f"{name} holds a non-finite value (NaN or inf)")
        return R0, omega, t, check_inst_view(B, inst_view, views)

    # -- forward / backward ----------------------------------------------------------------
    def forward(self, R0, omega, t, views: ViewSet, inst_view=None, requires_grad: bool = True,
                fresh_output: bool = False) -> SoftOutput:
        """Soft silhouettes of all views.

        R0 [B, 3, 3] rotation, omega [B, 3] radians, t [B, 3] metres (camera frame), views
        and inst_view [B] (default: every instance in view 0) as in :mod:`~.batch`. The
        output's ``alpha`` is a buffer the next forward overwrites, unless ``fresh_output``
        (a new array each call, as the torch bridge needs for the tensors it hands out).
        """
        R0, omega, t, iv = self._check_inputs(R0, omega, t, views, inst_view)
        # the call keeps copies of what it may read again (a rerun for the torch bridge): a
        # caller's array changed in place afterwards must not change this call's gradient
        # (Warp arrays of omega / t are read zero-copy; the bridge guards its tensors)
        given = tuple(a if isinstance(a, wp.array) else np.array(a, copy=True)
                      for a in (R0, omega, t)) + (iv.copy(),)
        self._ensure_pixels(views)
        alpha = (wp.zeros(views.n_pixels, dtype=self.scalar, device=self.device,
                          requires_grad=True) if fresh_output else self.px.alpha)
        self._upload_views(views, iv)
        kp, s = self.kp, self.settings
        R0 = self._up.buffer("R0", R0, kp.mat33)
        omega = self._pose_array(omega, kp.vec3, "omega", requires_grad)
        t = self._pose_array(t, kp.vec3, "t", requires_grad)
        self._generation += 1  # lets a backward tell whether its forward is current
        call = SoftCall(self._generation, s, bool(requires_grad), views, given, t, omega,
                        wp.Tape(), [wp.Tape() for _ in range(self.nb)], wp.Tape())
        n_share = (len(self.mesh.faces) + self.nb - 1) // self.nb  # faces per thread
        with wp.ScopedDevice(self.device):
            self._project(call.tape_proj, R0, omega, t)
            self._before_scatter(views, n_share)
            self._scatter(call, alpha, n_share)
            self._alpha(call.tape_alpha, alpha)
        return SoftOutput(alpha, self.px.cover, self.uv, call)

    def rerun(self, out: SoftOutput, fresh_output: bool = True) -> SoftOutput:
        """The forward of ``out`` again, with its own inputs and settings (e.g. its sigma):
        what a backward needs once a later forward replaced its state (the torch bridge)."""
        R0, omega, t, inst_view = out.call.inputs
        latest = self.settings
        self.settings = out.call.settings
        try:
            return self.forward(R0, omega, t, out.call.views, inst_view,
                                requires_grad=out.call.requires_grad, fresh_output=fresh_output)
        finally:
            self.settings = latest

    def is_current(self, out: SoftOutput) -> bool:
        """Whether the rasteriser's buffers and tapes still hold ``out``'s forward."""
        return out.call.generation == self._generation

    def _current(self, out, what: str) -> SoftCall:
        if not isinstance(out, SoftOutput):
            raise RuntimeError(f"{what}() needs the SoftOutput of a forward(), got "
                               f"{type(out).__name__}")
        if not self.is_current(out):
            raise RuntimeError(
                f"{what}(): this rasteriser ran forward #{self._generation} after that "
                f"output's forward #{out.call.generation}, so its tapes and buffers hold the "
                "later one: run that forward again first (the torch bridge does)"
            )
        return out.call

    def _project(self, tape: wp.Tape, R0: wp.array, omega: wp.array, t: wp.array) -> None:
        """R = so3_exp(omega) R0 and the projection, and their adjoints on ``tape``."""
        L, kp, B = self._launch, self.kp, self.mesh.n_instances
        rot_in, rot_out = [R0, omega], [self.R]
        nv = len(self.mesh.vertices)
        shared_uv = self._shared_uv
        dim_p = (1 if shared_uv else self.nb, nv)
        proj_in = [self.geo.verts, self.geo.vert_inst, self.inst_view, self.R, t, self.K]
        L("rotations", kp.rotations, B, rot_in, rot_out)
        L("project", kp.project, dim_p, proj_in, [self.uv, self.depth])

        def back() -> None:
            if shared_uv and self.nb > 1:
                L("uv'", kp.sum_shares, nv, [], [self.uv.grad])
            # in reverse order (as the tape runs them): the projection's adjoint (summed per
            # run of vertices), then Warp's generated adjoint of the rotations
            L("project'", kp.project_grad, (dim_p[0], -(-nv // self._proj_chunk)),
              proj_in + [self._proj_chunk], [self.uv.grad, self.R.grad, t.grad])
            L.adjoint("rotations'", kp.rotations, B, rot_in, rot_out)

        tape.record_func(back, arrays=[self.R, self.uv])

    @property
    def _shared_uv(self) -> bool:
        """Whether all thread shares read one projection (row 0 of uv): the production
        adjoint writes rows of its own, summed before the projection's adjoint."""
        return True

    def _before_scatter(self, views: ViewSet, n_share: int) -> None:
        """A step before the scatter (the variants' bound pass); none here."""

    def _start_trans(self, one: float) -> None:
        """The accumulator starts empty: 1 (a product) or 0 (a log-sum)."""
        self.px.trans.fill_(one)

    def face_inputs(self, share: int) -> list:
        """The arguments every scatter kernel starts with: the projection (row 0 when every
        share reads one), the faces and their views, the view layout and the saturation
        marks (``kernels.common.ViewLayout``, ``SatMarks``)."""
        uv = self.uv_k[0 if self._shared_uv else share]
        return [uv, self.depth, self.geo.faces, self.face_view, self.layout, self.marks]

    def scatter_inputs(self, band: int, store: bool) -> list:
        """``scatter_rec``'s inputs for one thread's band of the pixels (``self.bands``, set
        by the forward)."""
        s, sc = self.settings, self.scalar
        lo, hi = self.bands[band]
        return self.face_inputs(band) + [
            sc(1.0 / s.sigma), sc(s.r2), sc(self.eps_sat), sc(s.znear), sc(s.area_eps), lo, hi,
            int(store)]

    def scatter_outputs(self, band: int) -> list:
        """``scatter_rec``'s outputs for one thread's band of the pixels."""
        rec, rec_pix = self.records.k[band]
        return [self.px.trans, self.px.cover, rec, rec_pix, self.records.face_k[band],
                self.records.count_k[band]]

    def _scatter(self, call: SoftCall, alpha: wp.array, n_share: int) -> None:
        """The production scatter, one launch per thread's band of the pixels (every face,
        over its rows in the band: :func:`row_bands`), and its adjoint on each band's tape
        (``scatter_rec_grad`` over the pair records the forward stored; without
        ``requires_grad`` nothing is stored). When the records do not fit, the buffers grow
        to what was needed and the scatter runs again (the first call, or larger views)."""
        d, ks, nb, recs = self.device, self.ks, self.nb, self.records
        n_faces = len(self.mesh.faces)
        self.bands = row_bands(call.views, nb, self._row_work(call.views) if nb > 1 else None)
        store = call.requires_grad
        if recs.shrink:  # the last call needed under a quarter of the records held
            recs.grow(recs.shrink)
        while True:
            self._start_trans(0.0 if self.accumulate == "logsum" else 1.0)
            self.px.cover.zero_()
            recs.count.zero_()
            cmds = [self._launch.prepare(("scatter", k), ks.scatter_rec[self.accumulate],
                                         n_faces, self.scatter_inputs(k, store),
                                         self.scatter_outputs(k)) for k in range(nb)]

            def scatter(k: int, cmds=cmds) -> None:
                cmds[k]()
                wp.synchronize_device(d)

            run_bands(nb, scatter)
            if not store:
                return
            need = int(recs.count.numpy().max())
            if need <= recs.cap:
                break
            cap = need + need // 4
            # checked before allocating: a view of long thin faces may reserve billions
            self._check_memory(self.px.nbytes(self.px.cap, self.px.sat_cap)
                               + recs.nbytes(cap, self.np_dtype), f"{need} pair records a share")
            recs.grow(cap)
        recs.after(need)
        for k in range(nb):
            # prepared here, on the calling thread: the band thread that runs the tape only
            # launches it
            rec, rec_pix = recs.k[k]
            grad = self._launch.prepare(
                ("scatter'", k), ks.scatter_rec_grad, n_faces,
                [self.uv_k[0], self.geo.faces, recs.face_k[k], rec, rec_pix, alpha.grad,
                 self.px.dA], [self.uv_grad_k[k]])
            call.tapes_band[k].record_func(grad, arrays=[alpha, self.uv_k[0]])

    def _row_work(self, views: ViewSet) -> np.ndarray:
        """The scatter's work per row of the views (``kernels.soft.row_work``: the faces'
        box widths), rows in flat pixel order: what :func:`row_bands` balances."""
        s = self.settings
        rows = np.concatenate([[0], np.cumsum(views.h)]).astype(np.int32)
        base = self._up.buffer("row_base", rows[:-1], wp.int32)
        work = self._up.buffer("row_work", np.zeros(int(rows[-1]) + 1, np.int32), wp.int32)
        self._launch("row work", self.ks.row_work, len(self.mesh.faces),
                     self.face_inputs(0)[:6] + [self.scalar(math.sqrt(s.r2)),
                                                self.scalar(s.znear), self.scalar(s.area_eps),
                                                base], [work])
        return np.cumsum(work.numpy()[:-1], dtype=np.int64)

    def _alpha(self, tape: wp.Tape, alpha: wp.array) -> None:
        """A and dA/dlogsum from the transmittance in one pass. Its adjoint
        (alpha.grad * dA per pixel) is taken by the scatter's adjoint as it reads each record,
        so ``tape`` stays empty."""
        ks, px = self.ks, self.px
        self._launch("alpha", ks.alpha_log if self.accumulate == "logsum" else ks.alpha_rec,
                     px.n, [px.trans, self.scalar(self.eps_sat)], [alpha, px.dA])

    def _before_backward(self) -> None:
        """A step before the tapes run (the variants reset and mark their buffers)."""

    def backward(self, out: SoftOutput, grad_alpha=None) -> PoseGrad:
        """Back-propagate dL/dA through ``out``'s forward: ``grad_alpha`` [n_pixels], numpy
        or Warp (None: ``out.alpha.grad`` as already filled). Returns :class:`PoseGrad`
        (dL/dt per metre, dL/domega per radian). A RuntimeError when a later forward replaced
        ``out``'s state, or when that forward ran without ``requires_grad``."""
        call = self._current(out, "backward")
        alpha = out.alpha
        if grad_alpha is not None:
            warp_in = isinstance(grad_alpha, wp.array)
            g = grad_alpha if warp_in else np.asarray(grad_alpha, dtype=self.np_dtype)
            if g.shape != alpha.shape:
                raise ValueError(f"grad_A must have shape {alpha.shape}, got {g.shape}")
            if warp_in:
                wp.copy(alpha.grad, g)
            else:
                self._up.fill(alpha.grad, g)  # numpy straight into the buffer
        if not call.requires_grad:
            raise RuntimeError("backward() needs a forward() with requires_grad=True")
        for a in (self.uv, call.t, call.omega, self.R):
            a.grad.zero_()
        with wp.ScopedDevice(self.device):
            self._before_backward()
            call.tape_alpha.backward()

            def back(k: int) -> None:
                call.tapes_band[k].backward()
                wp.synchronize_device(self.device)

            run_bands(self.nb, back)
            call.tape_proj.backward()
        return PoseGrad(call.t.grad, call.omega.grad)

    def log_sum(self, out: SoftOutput) -> np.ndarray:
        """``out``'s per-pixel log-sum, sum over faces of log(1 - D_f) [n_pixels] float64
        (-inf where the product reached 0). Where the forward stopped adding to a saturated
        pixel this is its partial sum, already below ln(eps)."""
        self._current(out, "log_sum")
        with np.errstate(divide="ignore"):
            return np.log(self.px.trans.numpy().astype(np.float64))

    # -- soft IoU --------------------------------------------------------------------------
    def iou_forward(self, out: SoftOutput, mask, weight=None) -> IouOutput:
        """Soft IoU per view between ``out.alpha`` and ``mask`` ([n_pixels], values in
        [0, 1]: :func:`~nmr6d.render.batch.mask_values`); ``weight`` ([n_pixels], default
        ones) leaves pixels out with 0."""
        self._current(out, "iou_forward")
        n, nv, d = out.alpha.shape[0], len(out.call.views), self.device
        M = self._flat(mask, "mask", out.call.views, self.px.mask)
        W = self._flat(np.ones(n) if weight is None else weight, "weight", out.call.views,
                       self.px.weight)
        if self._iou is None or self._iou[0].shape != (nv,):
            self._iou = [wp.zeros(nv, dtype=self.scalar, device=d, requires_grad=True)
                         for _ in range(3)]
        iou, inter, union = self._iou
        inter.zero_()
        union.zero_()
        tape = wp.Tape()
        L, ki = self._launch, self.ki
        dim_s = (nv, int(out.call.views.h.max()))
        sums_in = [out.alpha, M, W, self.layout]
        sums_out = [inter, union]
        L("sums", ki.sums, dim_s, sums_in, sums_out)
        L("ratio", ki.ratio, nv, sums_out, [iou])

        def back() -> None:
            # Warp's generated adjoints, in reverse order (as the tape runs them)
            L.adjoint("ratio'", ki.ratio, nv, sums_out, [iou])
            L.adjoint("sums'", ki.sums, dim_s, sums_in, sums_out)

        tape.record_func(back, arrays=[out.alpha, inter, union, iou])
        self._iou_generation += 1
        return IouOutput(iou, inter, union, IouCall(self._iou_generation, out, tape))

    def iou_backward(self, io: IouOutput, grad_iou) -> PoseGrad:
        """dL/dIoU per view [n_views] -> back through the IoU and the silhouette; returns
        :class:`PoseGrad` as :meth:`backward`."""
        if not isinstance(io, IouOutput) or io.call.generation != self._iou_generation:
            raise RuntimeError("iou_backward() needs the output of the latest iou_forward()")
        self._current(io.call.out, "iou_backward")
        g = np.asarray(grad_iou, dtype=self.np_dtype).reshape(-1)
        if g.shape != io.iou.shape:
            raise ValueError(f"grad_iou: need one per view ({io.iou.shape[0]}), got {g.size}")
        io.call.out.alpha.grad.zero_()
        io.inter.grad.zero_()
        io.union.grad.zero_()
        self._up.fill(io.iou.grad, g)
        with wp.ScopedDevice(self.device):
            io.call.tape.backward()
        return self.backward(io.call.out, None)

    def loss_and_grad(self, R0, omega, t, views: ViewSet, mask, weight=None,
                      inst_view=None) -> LossGrad:
        """Loss = -sum over views of the soft IoU, as numpy (:class:`LossGrad`); poses as in
        :meth:`forward`."""
        out = self.forward(R0, omega, t, views, inst_view)
        io = self.iou_forward(out, mask, weight)
        iou = io.iou.numpy().copy()
        gt, go = self.iou_backward(io, -np.ones(len(views)))
        return LossGrad(iou, gt.numpy().astype(np.float64), go.numpy().astype(np.float64),
                        out.alpha.numpy().copy())

    def _flat(self, a, name: str, views: ViewSet, buf: wp.array) -> wp.array:
        """``a`` as a flat [n_pixels] array of the rasteriser's dtype: a Warp array as it is,
        numpy copied into ``buf``, validated first (:func:`mask_values`; a Warp array on the
        CPU is read in place). numpy may also be the one view's [h, w] image; any other shape
        is a ValueError (a [w, h] image has the right pixel count but would be scrambled)."""
        n = views.n_pixels
        if isinstance(a, wp.array):
            if a.shape != (n,) or a.dtype != self.scalar:
                raise ValueError(f"{name}: need a flat ({n},) {self.settings.dtype} array, got "
                                 f"{a.shape}")
            if a.device.is_cpu:  # (a view: no copy)
                mask_values(name, a.numpy(), weight=name == "weight")
            return a
        a = np.asarray(a)
        image = (int(views.h[0]), int(views.w[0]))
        if a.shape != (n,) and (len(views) > 1 or a.shape != image):
            one = f" or the view's (h, w) = {image}" if len(views) == 1 else ""
            raise ValueError(f"{name}: need shape ({n},) (the views' pixels, packed){one}, "
                             f"got {a.shape}")
        a = mask_values(name, a.reshape(-1), weight=name == "weight")
        self._up.fill(buf, a.astype(self.np_dtype, copy=False))
        return buf


def row_bands(views: ViewSet, n: int,
              row_work: np.ndarray | None = None) -> list[tuple[int, int]]:
    """The flat pixels [0, views.n_pixels) cut into ``n`` ranges that start and end at row
    starts (of any view), each thread's band of the production scatter: of as equal
    ``row_work`` (per row, rows in flat pixel order; by default each row's pixel count) as
    the rows allow, each cut at the row start nearest its even share. Where the work lies in
    fewer rows than ``n``, some bands are empty."""
    total = int(views.n_pixels)
    if n == 1:
        return [(0, total)]
    rows = zip(views.off, views.w, views.h, strict=True)
    starts = np.concatenate([o + np.arange(h, dtype=np.int64) * w for o, w, h in rows]
                            + [[total]])
    work = np.repeat(views.w, views.h) if row_work is None else row_work
    cum = np.concatenate([[0], np.cumsum(work, dtype=np.float64)])  # the work before row r
    want = cum[-1] * np.arange(1, n) / n
    hi = np.minimum(np.searchsorted(cum, want), len(cum) - 1)
    lo = np.maximum(hi - 1, 0)  # the rows on either side of each even cut: the nearer
    row = np.where(want - cum[lo] < cum[hi] - want, lo, hi)
    cuts = np.maximum.accumulate(np.concatenate([[0], starts[row], [total]]))
    return [(int(cuts[k]), int(cuts[k + 1])) for k in range(n)]
