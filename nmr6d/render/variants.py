"""The baselines of the production silhouette, kept for the benchmarks and the tests.

:class:`VariantRasterizer` is a :class:`~nmr6d.render.soft.SoftRasterizer` that overrides its
scatter, per-pixel and backward steps for ``RasterSettings.kernel``:

* "generated": row spans one pixel at a time with Warp's generated adjoint (the tape replays
  every loop iteration): the reference the production adjoint is held equal to;
* "plain": every pixel of each face's grown box, the plain per-pair formula, generated
  adjoint: the baseline the benchmark measures against;
* "custom": the production kernel (with the bound pass below, or as the production path).

and, for ``skip_radius > 0``, runs a forward-only bound pass before the scatter: the generated
scatter with the radius cut to skip_radius sums a subset of each pixel's log-sum terms (all
<= 0), an upper bound, so pixels whose bound is below ln(eps) are saturated and skipped.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import warp as wp

from kernels import sat as ksat
from kernels import variants as kvariants
from kernels.common import sat_marks

from ..geometry import Intrinsics
from .batch import MeshBatch, ViewSet
from .launch import record, run_bands
from .settings import RasterSettings
from .soft import SoftCall, SoftOutput, SoftRasterizer


class VariantRasterizer(SoftRasterizer):
    """A :class:`SoftRasterizer` for any :class:`RasterSettings` (baseline kernels, the bound
    pass); same API. Its own buffers: logsum_parts [shares, cap] and logsum [n_pixels] (the
    generated kernels' per-share and total log-sums), bound_parts and bound (the bound
    pass's)."""

    def __init__(self, mesh: MeshBatch, settings: RasterSettings | None = None):
        super().__init__(mesh, settings)
        self.kv = kvariants.kernels(self.scalar)
        self.kt = ksat.kernels(self.scalar)
        self.no_skip = wp.zeros(1, dtype=wp.int32, device=self.device)
        self.gtab = self.kv.make_gtab(self.device)
        self._sat_dirty = False  # sat / use_skip hold marks to clear
        self._cap = 0
        self.no_skip_marks = None

    @staticmethod
    def _check_settings(s: RasterSettings) -> None:
        pass  # every kernel and the bound pass

    @property
    def _generated(self) -> bool:
        return self.settings.kernel != "custom"

    @property
    def _shared_uv(self) -> bool:
        """The generated adjoints add into the gradient of what they read, so each share
        projects and reads its own row of uv."""
        return not self._generated

    @property
    def log_eps(self) -> float:
        """ln(eps) with the deep-interior skip (a pixel whose log-sum falls below it is
        saturated), else a value no log-sum reaches."""
        return math.log(self.settings.eps) if self.settings.interior_skip else -1.0e30

    def _ensure_pixels(self, views: ViewSet) -> None:
        super()._ensure_pixels(views)
        d, sc, nb, n = self.device, self.scalar, self.nb, views.n_pixels
        if self._cap != self.px.cap:
            cap = self._cap = self.px.cap
            self._logsum_parts = wp.zeros((nb, cap), dtype=sc, device=d, requires_grad=True)
            self._bound_parts = wp.zeros((nb, cap), dtype=sc, device=d)
            self._totals = [wp.zeros(cap, dtype=sc, device=d, requires_grad=True)
                            for _ in range(2)] if nb > 1 else None
        if self.no_skip_marks is None or self.no_skip_marks.sat is not self.px.sat:
            # the marks with the face skip off (the bound pass, the pair count)
            self.no_skip_marks = sat_marks(self.px.sat, self.px.satsum, self.no_skip)
        self.logsum_parts, self.bound_parts = self._logsum_parts, self._bound_parts
        if nb == 1:
            self.logsum, self.bound = self._logsum_parts[0][:n], self._bound_parts[0]
        else:
            self.logsum, self.bound = self._totals[0][:n], self._totals[1]

    def generated_inputs(self, share: int, r2: float, face_skip: bool = True,
                         inv_sigma: float | None = None) -> list:
        """The generated scatter's inputs for one share (r2: cut-off radius^2 px^2;
        face_skip: whether it may skip faces by the summed-area table; inv_sigma: 1 / sigma
        by default)."""
        s, sc = self.settings, self.scalar
        front = self.face_inputs(share)
        if not face_skip:
            front[-1] = self.no_skip_marks
        return front + [sc(1.0 / s.sigma if inv_sigma is None else inv_sigma), sc(r2),
                        sc(self.log_eps), sc(s.znear), sc(s.area_eps), share, self.nb,
                        self.gtab]

    def _mark_saturated(self, bound: wp.array) -> None:
        """sat |= (bound < ln eps), then the summed-area table of the unsaturated pixels."""
        kt, views, px = self.kt, self._last_views, self.px
        self._sat_dirty = True
        wp.launch(kt.mark_saturated, dim=views.n_pixels,
                  inputs=[bound, self.scalar(math.log(self.settings.eps))], outputs=[px.sat],
                  record_tape=False)
        px.satsum.zero_()
        wp.launch(kt.sat_rows, dim=(len(views), int(views.h.max())),
                  inputs=[px.sat, self.layout], outputs=[px.satsum], record_tape=False)
        wp.launch(kt.sat_cols, dim=(len(views), int(views.w.max())), inputs=[self.layout],
                  outputs=[px.satsum], record_tape=False)

    def _before_scatter(self, views: ViewSet, n_share: int) -> None:
        """Clear the last call's marks, then the bound pass (``skip_radius > 0``)."""
        s, d, kv = self.settings, self.device, self.kv
        self._last_views = views
        # use_skip is an array so the backward can switch the summed-area face skip on after
        # the launch was recorded (the tape replays the recorded arguments)
        if self._sat_dirty:
            self.use_skip.zero_()
            self.px.sat.zero_()
            self._sat_dirty = False
        if not (s.interior_skip and s.skip_radius > 0):
            return
        self.bound_parts.zero_()

        def bound(k: int) -> None:
            wp.launch(kv.scatter["generated"], dim=n_share,
                      inputs=self.generated_inputs(k, s.skip_radius**2, face_skip=False),
                      outputs=[self.bound_parts[k], self.px.cover], record_tape=False)
            wp.synchronize_device(d)

        run_bands(self.nb, bound)
        if self.nb > 1:
            self.bound.zero_()
            wp.launch(kv.combine, dim=(self.nb, views.n_pixels), inputs=[self.bound_parts],
                      outputs=[self.bound], record_tape=False)
        self._mark_saturated(self.bound)
        self.use_skip.fill_(1)

    def _start_trans(self, one: float) -> None:
        """After a bound pass the pixels it marked start saturated (``trans_start``)."""
        if not self._sat_dirty:
            return super()._start_trans(one)
        logs = self.accumulate == "logsum"
        wp.launch(self.kt.trans_start, dim=self.px.n,
                  inputs=[self.px.sat, self.scalar(one), self.scalar(-1e30 if logs else 0)],
                  outputs=[self.px.trans], device=self.device, record_tape=False)

    def _scatter(self, call: SoftCall, alpha: wp.array, n_share: int) -> None:
        if not self._generated:
            return super()._scatter(call, alpha, n_share)
        d = self.device
        self.logsum_parts.zero_()
        self.logsum.zero_()
        self.px.cover.zero_()
        kernel = self.kv.scatter[self.settings.kernel]
        r2 = self.settings.r2

        def scatter(k: int) -> None:
            record(call.tapes_band[k], kernel, n_share,
                   self.generated_inputs(k, r2),
                   [self.logsum_parts[k], self.px.cover], d)
            wp.synchronize_device(d)

        run_bands(self.nb, scatter)

    def _alpha(self, tape: wp.Tape, alpha: wp.array) -> None:
        if not self._generated:
            return super()._alpha(tape, alpha)
        kv, d, n = self.kv, self.device, self.px.n
        if self.nb > 1:
            record(tape, kv.combine, (self.nb, n), [self.logsum_parts], [self.logsum], d)
        record(tape, kv.alpha, n, [self.logsum, self.px.sat, self.scalar(self.log_eps)],
               [alpha], d)

    def _before_backward(self) -> None:
        if not self._generated:
            return
        self.logsum_parts.grad.zero_()
        if self.nb > 1:
            self.logsum.grad.zero_()
        if self.settings.interior_skip:
            # Now the exact log-sum is known: pixels with 1 - A < eps carry a gradient of the
            # cut-off's order, so the replayed kernels (which read sat / satsum) skip them
            # too. A was already computed exactly there.
            self._mark_saturated(self.logsum)
            self.use_skip.fill_(1)

    def log_sum(self, out: SoftOutput) -> np.ndarray:
        if not self._generated:
            return super().log_sum(out)
        self._current(out, "log_sum")
        return self.logsum.numpy().astype(np.float64)


def rasterizer(mesh: MeshBatch, settings: RasterSettings | None = None) -> SoftRasterizer:
    """The production :class:`SoftRasterizer` for production settings, else a
    :class:`VariantRasterizer`."""
    s = settings or RasterSettings()
    return SoftRasterizer(mesh, s) if s.is_production else VariantRasterizer(mesh, s)


def silhouette_image(vertices, faces, R, t, K: Intrinsics,
                     settings: RasterSettings | None = None, omega=None) -> np.ndarray:
    """The soft silhouette [K.height, K.width] float64 of one mesh at pose (R, t), numpy in
    and out: vertices [N, 3] metres in the pose frame, faces [M, 3], R [3, 3], t [3] metres
    camera frame, omega [3] radians (left increment, default 0). Baseline settings
    (``kernel``, ``skip_radius``) run :class:`VariantRasterizer` (:func:`rasterizer`)."""
    rast = rasterizer(MeshBatch.pack([(vertices, faces)]), settings)
    views = ViewSet([K])
    out = rast.forward([R], None if omega is None else [omega], [t], views, requires_grad=False)
    return views.split(out.alpha.numpy())[0].astype(np.float64)


def kept_pairs(mesh: MeshBatch, R0, t, views: ViewSet,
               settings: RasterSettings) -> tuple[int, int]:
    """(kept, needed) of one instance at pose (R0 [3, 3], t [3] metres, camera frame): the
    face-pixel pairs that contribute (D_f >= eps), and those of them at pixels that end
    unsaturated (log-sum >= ln eps, so A < 1 - eps and the gradient is not zero). Every exact
    method must evaluate the needed pairs; a saturated pixel needs only enough terms to show
    that it saturates. Counted by the generated kernel itself: with 1/sigma ~ 0 every kept
    pair adds exactly -log 2 (the cut-off radius unchanged)."""
    rast = VariantRasterizer(mesh, replace(settings, kernel="plain", interior_skip=False,
                                           skip_radius=0.0, threads=1))
    out = rast.forward([R0], None, [t], views, requires_grad=False)
    unsat = rast.log_sum(out) >= math.log(settings.eps)
    rast.logsum.zero_()
    wp.launch(rast.kv.scatter["generated"], dim=len(mesh.faces),
              inputs=rast.generated_inputs(0, settings.r2, face_skip=False, inv_sigma=1e-30),
              outputs=[rast.logsum, rast.px.cover], record_tape=False)
    per_pixel = -rast.logsum.numpy().astype(np.float64) / math.log(2)
    return int(round(per_pixel.sum())), int(round(per_pixel[unsat].sum()))
