"""Soft silhouette (SoftRas-style) by per-face scatter (Warp).

For pixel centre p and an active face f (see ``common.face_active``):
``d2 = squared distance from p to f's boundary``, ``x = +d2 / sigma`` inside, ``-d2 / sigma``
outside (sigma in px^2), ``D_f = sigmoid(x)``, and
``A(p) = 1 - prod_f (1 - D_f) = 1 - exp(logsum(p))``, ``logsum(p) = sum_f -softplus(x_f)``.
The kernels with Warp's generated adjoint (the "generated" and "plain" variants) accumulate the
sum with ``+=`` only (no running product: the tape's adjoint of a dynamic loop sees no
loop-carried state) and take the exponential in a later kernel. With ``x = d2 / sigma`` the
term is ``-(x + g(x))`` inside and ``-g(x)`` outside, ``g(x) = log(1 + exp(-x))``: their
float32 reads g from a table of cubics (``common.g_table``; error < 1e-8, slope error < 3e-6),
float64 computes it exactly (gradient checks). The default forward (``scatter_rec``), which
has a hand-written adjoint and no tape replay, multiplies the transmittance
``prod_f (1 - D_f)`` directly: each factor is ``exp(-x) sigmoid(x)`` inside and ``sigmoid(x)``
outside, one exp and one division per pair, computed for 8 pixels at once (``seg_lanes``).

Work is bounded two ways, both exact to within the cut-off ``eps``:
* an outside pair whose ``D_f < eps`` (``d2 > r2 = sigma * ln((1 - eps) / eps)``) is dropped, so
  a face visits only the pixels of its box grown by ``r = sqrt(r2)``;
* the deep-interior skip: a pixel with ``logsum < ln(eps)`` has ``1 - A < eps`` and a gradient
  of the same order, so ``A = 1`` there and its adjoint is 0. The default forward
  (``scatter_rec``) skips a pixel once its partial product (this share's factors so far) is
  below ``eps``: every factor is <= 1, so the final product is below it too, and ``alpha_rec``
  sets ``A = 1`` wherever the transmittance is below ``eps``; the result does not depend on the
  face order or the thread count (a pixel either saturates, or all its factors were taken).
  The generated variants
  instead mark the saturated pixels after the forward (``mark_saturated``) and their replayed
  adjoints skip them, and whole faces whose grown box holds only saturated pixels, in O(1)
  through a summed-area table of the unsaturated pixels (``sat_rows``, ``sat_cols``).
  Optionally (front end: ``skip_radius``) a cheap forward-only bound pass (the generated
  scatter with the radius cut to a smaller ``rb``) sums, per pixel, a subset of the terms
  (inside pairs and outside pairs within ``rb``); every term is <= 0, so the partial sum bounds
  ``logsum`` from above and the forward skips the pixels it saturates (the default forward
  starts their transmittance at 0, ``trans_start``).

The default backward reads what the forward stored: per added pair a 16-byte record (the
derivative of its term with respect to d2, the pixel centre, the pixel and the nearest edge,
``pair_add_lanes``), each face's records contiguous (``face_rec``: first slot and count). Its
adjoint ``scatter_rec_grad`` is one pass over them: no pair is recomputed, pairs skipped by the
forward have no record, and records of pixels that saturated later meet a zero adjoint. The
tests hold it equal to Warp's generated adjoint of the "generated" scatter (float64 to 1e-9) and
to finite differences.

Devices: ``scatter_rec["product"]`` multiplies a pixel's transmittance with a plain
read-modify-write, exact only in a serial (CPU) launch; ``scatter_rec["logsum"]`` adds
log(1 - D_f) with an atomic add and skips only pixels marked before the launch, so it is
correct in a parallel (CUDA) launch and independent of the face order (``alpha_log`` takes the
exponential). Both store the same records for ``scatter_rec_grad``; the tests run both on the
CPU and hold them equal.

Threads: a launch takes one share of the faces (f = share, share + nshares, ...) and writes
its own log-sum or transmittance buffer (and record buffer), so concurrent launches (Warp
releases the GIL during a launch) never write the same memory; ``alpha_rec`` multiplies the
shares' transmittances (``combine`` sums the generated variants' log-sums). Interleaving keeps
the shares balanced.

Pixel buffers are flat: view k occupies ``[view_off[k], view_off[k] + view_h[k] * view_w[k])``,
row-major. Summed-area tables are flat too, ``(h + 1) * (w + 1)`` ints at ``sat_off[k]``.
"""

from types import SimpleNamespace

import numpy as np
import warp as wp

from .common import FUNCS, USE_NATIVE, g_table, native_source, nonneg

# Pixels per lane group in the custom scatter: the row spans of a car's small faces are a few
# pixels long; 8 measured faster than 4 or 16 (AVX-width float32 vectors).
LANES = 8

# How the default forward accumulates a pixel's factors (``make_scatter_rec``)
ACCUMULATE = ("product", "logsum")


# The per-lane-group work of the custom scatter as a native snippet (``seg_lanes``,
# kernels/native/seg_lanes.h): the edge distances and each pair's factor 1 - D. Warp's CPU code
# leaves the vectorisation of its vector types to LLVM's SLP vectoriser, which vectorised one
# formulation of the distances and scalarised a cheaper one (measured); clang's vector
# extensions make the SIMD explicit. CUDA (one thread per face, no lanes to fill) gets the same
# arithmetic as a plain loop, as does a build with NMR6D_SCALAR_SEG defined (the tests check
# the two against each other). exp(-x) for x in [0, 80]: float32 takes Cephes' expf on all
# lanes (within 2 ulp, tests/test_kernels.py), float64 (the gradient checks) exp per lane.
# With NMR6D_NO_NATIVE=1 (``common.USE_NATIVE``) ``seg_lanes`` is a pure-Warp function instead.
_SEG_LANES = native_source("seg_lanes.h").replace("LANE_COUNT", str(LANES))
_EXP_NEG_F32 = native_source("exp_neg_f32.h").replace("LANE_COUNT", str(LANES))
_EXP_NEG_F64 = native_source("exp_neg_f64.h").replace("LANE_COUNT", str(LANES))


def seg_lanes_snippet(scalar) -> str:
    """``seg_lanes``' native code for ``scalar`` (wp.float32 or wp.float64)."""
    return _SEG_LANES.replace("EXP_NEG_LANES",
                              _EXP_NEG_F32 if scalar == wp.float32 else _EXP_NEG_F64)


def _make(scalar):
    fn = FUNCS[scalar]
    vec2 = fn.vec2
    vec3 = fn.vec3
    vec4 = fn.vec4

    @wp.func
    def pair_term(
        p: vec2,
        p0: vec2,
        p1: vec2,
        p2: vec2,
        ie: vec3,
        o: scalar,
        inv_sigma: scalar,
        r2: scalar,
        gtab: wp.array(dtype=vec4),
    ) -> vec2:
        """(log(1 - D_f) at p, or exactly 0 for a dropped (outside, beyond r2) pair; 1 when p
        is inside or on the triangle, else 0).

        ie: the face's inverse squared edge lengths; o: its winding (+1 or -1), so that the
        edge functions o * c_k are all >= 0 exactly inside. The squared distance to the
        boundary is computed with the least work that gives it exactly: inside a triangle it
        is the smallest squared distance to an edge *line* (c_k^2 / |e_k|^2); outside, the
        nearest point lies on an edge whose line separates p from the triangle (o * c_k < 0),
        so only those edges' segments are measured. With x = d2 / sigma >= 0 the term is
        -softplus(x) = -(x + g(x)) inside and -softplus(-x) = -g(x) outside,
        g(x) = log(1 + exp(-x)) (``common.g_neg``; gtab: its table, read by float32 only).
        """
        c0 = o * fn.cross2(p1 - p0, p - p0)
        c1 = o * fn.cross2(p2 - p1, p - p1)
        c2 = o * fn.cross2(p0 - p2, p - p2)
        zero = scalar(0.0)
        term = zero
        inside = zero
        if c0 >= zero and c1 >= zero and c2 >= zero:
            x = wp.min(wp.min(c0 * c0 * ie[0], c1 * c1 * ie[1]), c2 * c2 * ie[2]) * inv_sigma
            term = -(x + fn.g_neg(x, gtab))
            inside = scalar(1.0)
        else:
            d2 = scalar(1.0e30)
            if c0 < zero:
                d2 = wp.min(d2, fn.seg_d2_inv(p, p0, p1, ie[0]))
            if c1 < zero:
                d2 = wp.min(d2, fn.seg_d2_inv(p, p1, p2, ie[1]))
            if c2 < zero:
                d2 = wp.min(d2, fn.seg_d2_inv(p, p2, p0, ie[2]))
            if d2 <= r2:
                term = -fn.g_neg(d2 * inv_sigma, gtab)
        return vec2(term, inside)

    mat32 = wp.types.matrix(shape=(3, 2), dtype=scalar)
    mat35 = wp.types.matrix(shape=(3, 5), dtype=scalar)
    mat5L = wp.types.matrix(shape=(5, LANES), dtype=scalar)

    @wp.func
    def edge_frames(p0: vec2, p1: vec2, p2: vec2, o: scalar) -> mat35:
        """Row k: edge k (from vertex k to k + 1 mod 3) as (unit direction u, unit normal n
        pointing into the triangle (o: its winding, +-1), length)."""
        one = scalar(1.0)
        e0 = p1 - p0
        e1 = p2 - p1
        e2 = p0 - p2
        l0 = wp.length(e0)
        l1 = wp.length(e1)
        l2 = wp.length(e2)
        u0 = e0 * (one / l0)
        u1 = e1 * (one / l1)
        u2 = e2 * (one / l2)
        return mat35(
            u0[0], u0[1], -u0[1] * o, u0[0] * o, l0,
            u1[0], u1[1], -u1[1] * o, u1[0] * o, l1,
            u2[0], u2[1], -u2[1] * o, u2[0] * o, l2,
        )  # fmt: skip

    @wp.func_native(seg_lanes_snippet(scalar))
    def seg_lanes_native(
        x0: scalar, py: scalar, p0: vec2, p1: vec2, p2: vec2, fr: mat35, inv_sigma: scalar
    ) -> mat5L:
        """The triangle (p0, p1, p2; fr: its ``edge_frames``) against the pixel centres
        (x0 + l, py), l < LANES, of one lane group, per lane: row 0, the smallest signed
        distance to an edge line (>= 0 exactly inside or on the triangle); row 1, the squared
        distance d2 to the boundary (the smallest squared segment distance, which inside is
        the squared distance to the nearest edge line); row 2, the first edge that attains it
        (0, 1, 2); row 3, the pair's factor 1 - D_f; row 4, v = -sigma d log(1 - D_f) / d d2.
        With w = p - a, s = w . u, h = w . n, edge k's squared segment distance is
        h^2 + (s - clamp(s, 0, length))^2. With x = d2 / sigma, y = exp(-x) and
        sg = sigmoid(x) = 1 / (1 + y): inside, 1 - D_f = 1 - sigmoid(x) = y sg and v = sg;
        outside, 1 - D_f = sigmoid(x) = sg and v = sg - 1. x is capped at 80 (no denormals;
        for any eps >= 1e-30, which ``RasterSettings`` requires, a capped pair saturates its
        pixel if inside and is beyond the cut-off if outside)."""
        ...

    @wp.func
    def seg_lanes_warp(
        x0: scalar, py: scalar, p0: vec2, p1: vec2, p2: vec2, fr: mat35, inv_sigma: scalar
    ) -> mat5L:
        """``seg_lanes_native`` in pure Warp, the same arithmetic as its plain loop: the
        fallback that NMR6D_NO_NATIVE=1 selects (no native code, no reliance on Warp's internal
        type layout)."""
        r = mat5L()
        zero = scalar(0.0)
        one = scalar(1.0)
        lf = zero  # the lane as a float (a float counter: see pair_add_lanes on l)
        for l in range(LANES):
            hm = zero
            dm = zero
            km = zero
            kf = zero
            for kk in range(3):
                a = p0
                if kk == 1:
                    a = p1
                if kk == 2:
                    a = p2
                wx = x0 - a[0]
                wy = py - a[1]
                s = lf * fr[kk, 0] + (wx * fr[kk, 0] + wy * fr[kk, 1])
                h = lf * fr[kk, 2] + (wx * fr[kk, 2] + wy * fr[kk, 3])
                sc = wp.clamp(s, zero, fr[kk, 4])
                d = h * h + (s - sc) * (s - sc)
                if kk == 0 or d < dm:  # strict: the first nearest edge
                    dm = d
                    km = kf
                if kk == 0 or h < hm:
                    hm = h
                kf += one
            y = wp.exp(-wp.min(dm * inv_sigma, scalar(80.0)))
            sg = one / (one + y)
            r[0, l] = hm
            r[1, l] = dm
            r[2, l] = km
            if hm >= zero:
                r[3, l] = y * sg
                r[4, l] = sg
            else:
                r[3, l] = sg
                r[4, l] = sg - one
            lf += one
        return r

    seg_lanes = seg_lanes_native if USE_NATIVE else seg_lanes_warp

    @wp.func
    def pair_add_lanes(
        trans: wp.array(dtype=scalar),
        pix0: wp.int32,
        n: wp.int32,
        x0: scalar,
        py: scalar,
        p0: vec2,
        p1: vec2,
        p2: vec2,
        fr: mat35,
        inv_sigma: scalar,
        r2: scalar,
        eps_sat: scalar,
        cover: wp.array(dtype=wp.int32),
        rec: wp.array(dtype=vec3),
        rec_pix: wp.array(dtype=wp.int32),
        cur: wp.int32,
        store: wp.int32,
    ) -> wp.int32:
        """trans[pix] *= 1 - D_f for the kept pairs of the face with the n (<= LANES) pixels
        pix0, pix0 + 1, ... of one row (centres x0 + l, py; fr: the face's ``edge_frames``),
        and their coverage; with ``store``, each added pair's derivative record goes to
        rec[cur], rec_pix[cur] (cur + 1 onwards; returns the next free slot).

        ``seg_lanes`` computes the distances and the factors for all lanes at once (SIMD): d2
        is the smallest of the three segment distances (inside and out: the same d2 as
        :func:`pair_term`); the per-lane rest is scalar. A pixel is skipped when this
        share's partial product is already below eps_sat (eps, or 0 without the interior skip:
        every factor is <= 1, so the final product is too, and 1 - A < eps; the pixels a bound
        pass marked saturated start at 0, ``trans_start``); its coverage is still recorded.
        (A product here, where the generated variants sum logs: this kernel has no generated
        adjoint to confuse, and a product needs no log per pair.)

        The record (see ``scatter_rec_grad``): the pair's term log(1 - D_f) has
        d term / d d2 = -v / sigma (v from ``seg_lanes``: 1 + g'(x) inside and g'(x)
        outside, x = d2 / sigma, g as in pair_term). d2 is the
        minimum over the edges a-b and over s of |p - a - s (b - a)|^2; at the minimiser
        (the first nearest edge k, foot s*, q = p - a - s* (b - a)) the envelope theorem
        gives dd2/da = -2 q (1 - s*), dd2/db = -2 q s*. So the pair's gradient is
        (1 - s*) w to a and s* w to b with w = (2 v / sigma) q. The record holds
        (2 v / sigma, p_x, p_y) and pix * 4 + k (so at most 2^29 pixels a call); the
        backward recomputes s* and q from the pixel centre and edge k (cheaper there, where
        only unsaturated pixels are asked, than here for every pair). These are total
        derivatives (the edge lengths and the winding are functions of the vertices and get
        no adjoint of their own).
        """
        hd = seg_lanes(x0, py, p0, p1, p2, fr, inv_sigma)
        out = cur
        for l in range(LANES):
            if l < n:
                pix = nonneg(pix0 + l)
                ins = hd[0, l] >= scalar(0.0)
                tp = trans[pix]
                if tp >= eps_sat:
                    if ins or hd[1, l] <= r2:
                        if ins:
                            cover[pix] = 1
                        trans[pix] = tp * hd[3, l]
                        if store != 0:
                            # (pix - pix0, not l: Warp 1.19 retypes the unrolled loop's
                            # constant l when it is converted to a float)
                            q = nonneg(out)
                            rec[q] = vec3(scalar(2.0) * hd[4, l] * inv_sigma,
                                          x0 + scalar(pix - pix0), py)
                            rec_pix[q] = pix * 4 + int(hd[2, l])
                            out += 1
                elif ins:
                    cover[pix] = 1
        return out

    @wp.func
    def pair_add_lanes_log(
        logs: wp.array(dtype=scalar),
        pix0: wp.int32,
        n: wp.int32,
        x0: scalar,
        py: scalar,
        p0: vec2,
        p1: vec2,
        p2: vec2,
        fr: mat35,
        inv_sigma: scalar,
        r2: scalar,
        sat: wp.array(dtype=wp.int32),
        cover: wp.array(dtype=wp.int32),
        rec: wp.array(dtype=vec3),
        rec_pix: wp.array(dtype=wp.int32),
        cur: wp.int32,
        store: wp.int32,
    ) -> wp.int32:
        """``pair_add_lanes`` for a parallel launch (the "logsum" accumulation, the default on
        CUDA): logs[pix] += log(1 - D_f) by an atomic add, so faces that overlap on a pixel
        never lose an update, whatever the thread order. It skips only the pixels a bound
        pass marked (``sat``, fixed before the launch), never on a running value another
        thread is changing, so what it adds, and records, does not depend on the face order:
        the saturated pixels' records meet dA = 0 (``alpha_log``). Same records as
        ``pair_add_lanes``."""
        hd = seg_lanes(x0, py, p0, p1, p2, fr, inv_sigma)
        out = cur
        for l in range(LANES):
            if l < n:
                pix = nonneg(pix0 + l)
                ins = hd[0, l] >= scalar(0.0)
                if sat[pix] == 0:
                    if ins or hd[1, l] <= r2:
                        if ins:
                            cover[pix] = 1
                        wp.atomic_add(logs, pix, wp.log(hd[3, l]))
                        if store != 0:
                            q = nonneg(out)
                            rec[q] = vec3(scalar(2.0) * hd[4, l] * inv_sigma,
                                          x0 + scalar(pix - pix0), py)
                            rec_pix[q] = pix * 4 + int(hd[2, l])
                            out += 1
                elif ins:
                    cover[pix] = 1
        return out

    @wp.func
    def pair_term_plain(
        p: vec2, p0: vec2, p1: vec2, p2: vec2, inv_sigma: scalar, r2: scalar
    ) -> vec2:
        """The formula written the plain way (3 segment distances and an inside test for every
        pair, exact softplus): the internal baseline, not used by default. Same output as
        :func:`pair_term`."""
        d2 = fn.tri_d2(p, p0, p1, p2)
        term = scalar(0.0)
        inside = scalar(0.0)
        if fn.tri_inside(p, p0, p1, p2):
            term = -fn.softplus(d2 * inv_sigma)
            inside = scalar(1.0)
        elif d2 <= r2:
            term = -fn.softplus(-d2 * inv_sigma)
        return vec2(term, inside)

    @wp.func
    def face_box(
        idx: wp.vec3i,
        p0: vec2,
        p1: vec2,
        p2: vec2,
        depth: wp.array(dtype=scalar),
        k: wp.int32,
        view_w: wp.array(dtype=wp.int32),
        view_h: wp.array(dtype=wp.int32),
        satsum: wp.array(dtype=wp.int32),
        sat_off: wp.array(dtype=wp.int32),
        use_skip: wp.array(dtype=wp.int32),
        r: scalar,
        znear: scalar,
        area_eps: scalar,
    ) -> wp.vec4i:
        """The pixels a face visits in view k: (i0, i1, j0, j1), its box grown by r and
        clipped; empty (i0 > i1) for an inactive face, one off the view, or (with use_skip)
        one whose grown box holds no unsaturated pixel (summed-area table, O(1))."""
        none = wp.vec4i(1, 0, 1, 0)
        if not fn.face_active(
            depth[idx[0]], depth[idx[1]], depth[idx[2]], p0, p1, p2, znear, area_eps
        ):
            return none
        w = view_w[k]
        ir = fn.axis_range(p0[0], p1[0], p2[0], r, w)
        jr = fn.axis_range(p0[1], p1[1], p2[1], r, view_h[k])
        if ir[0] > ir[1] or jr[0] > jr[1]:
            return none
        if use_skip[0] != 0:
            so = sat_off[k]
            w1 = w + 1
            n_open = (
                satsum[so + (jr[1] + 1) * w1 + ir[1] + 1]
                - satsum[so + jr[0] * w1 + ir[1] + 1]
                - satsum[so + (jr[1] + 1) * w1 + ir[0]]
                + satsum[so + jr[0] * w1 + ir[0]]
            )
            if n_open == 0:
                return none
        return wp.vec4i(ir[0], ir[1], jr[0], jr[1])

    # integer pixel bounds: no adjoint
    @wp.func_grad(face_box)
    def face_box_grad(
        idx: wp.vec3i,
        p0: vec2,
        p1: vec2,
        p2: vec2,
        depth: wp.array(dtype=scalar),
        k: wp.int32,
        view_w: wp.array(dtype=wp.int32),
        view_h: wp.array(dtype=wp.int32),
        satsum: wp.array(dtype=wp.int32),
        sat_off: wp.array(dtype=wp.int32),
        use_skip: wp.array(dtype=wp.int32),
        r: scalar,
        znear: scalar,
        area_eps: scalar,
        adj_ret: wp.vec4i,
    ):
        pass

    @wp.func
    def wide_box(box: wp.vec4i, r: scalar) -> bool:
        """Whether a face's box is wide enough for per-row spans (see row_span)."""
        return scalar(box[1] - box[0]) >= scalar(4.0) * r + scalar(2.0)

    @wp.func
    def face_slopes(p0: vec2, p1: vec2, p2: vec2, box: wp.vec4i, r: scalar) -> vec3:
        """``edge_slopes`` for a wide box, else zeros (row_span does not read them)."""
        sl = vec3()
        if wide_box(box, r):
            sl = fn.edge_slopes(p0, p1, p2)
        return sl

    @wp.func_grad(face_slopes)
    def face_slopes_grad(p0: vec2, p1: vec2, p2: vec2, box: wp.vec4i, r: scalar, adj_ret: vec3):
        pass

    @wp.func
    def row_span(
        p0: vec2, p1: vec2, p2: vec2, sl: vec3, py: scalar, r: scalar, box: wp.vec4i, w: wp.int32
    ) -> wp.vec2i:
        """[lo, hi) of the pixels in row centre py within r of the triangle's part in the strip
        |y - py| <= r (sl: ``edge_slopes``), within the face's box. A box narrower than
        4 r + 2 px keeps its whole width: on such small faces the strip clip costs more than
        the few pairs it saves (measured, experiments/bench_raster.py)."""
        if not wide_box(box, r):
            return wp.vec2i(box[0], box[1] + 1)
        xs = fn.strip_xrange(p0, p1, p2, sl, py - r, py + r)
        span = fn.pixel_range(xs[0] - r, xs[1] + r, w)
        return wp.vec2i(wp.max(span[0], box[0]), wp.min(span[1], box[1]) + 1)

    @wp.func_grad(row_span)
    def row_span_grad(
        p0: vec2,
        p1: vec2,
        p2: vec2,
        sl: vec3,
        py: scalar,
        r: scalar,
        box: wp.vec4i,
        w: wp.int32,
        adj_ret: wp.vec2i,
    ):
        pass

    def make_scatter(variant: str):
        """The per-face scatter kernel with Warp's generated adjoint (it replays each loop
        iteration). ``variant`` is fixed at code generation (wp.static):

        * "generated": row spans, one pixel at a time (exact distance shortcuts): the check
          that the default "custom" path (``scatter_rec``) is held equal to;
        * "plain": the whole grown box, the plain per-pair formula (the baseline).
        """

        @wp.kernel
        def scatter(
            uv: wp.array(dtype=vec2),
            depth: wp.array(dtype=scalar),
            faces: wp.array(dtype=wp.vec3i),
            face_view: wp.array(dtype=wp.int32),
            view_w: wp.array(dtype=wp.int32),
            view_h: wp.array(dtype=wp.int32),
            view_off: wp.array(dtype=wp.int32),
            sat: wp.array(dtype=wp.int32),
            satsum: wp.array(dtype=wp.int32),
            sat_off: wp.array(dtype=wp.int32),
            use_skip: wp.array(dtype=wp.int32),
            inv_sigma: scalar,
            r2: scalar,
            log_eps: scalar,
            znear: scalar,
            area_eps: scalar,
            share: wp.int32,
            nshares: wp.int32,
            gtab: wp.array(dtype=vec4),
            logsum: wp.array(dtype=scalar),
            cover: wp.array(dtype=wp.int32),
        ):
            # this launch's share of the faces: f = share, share + nshares, ...
            f = wp.tid() * nshares + share
            if f >= faces.shape[0]:
                return
            idx = faces[f]
            p0 = uv[idx[0]]
            p1 = uv[idx[1]]
            p2 = uv[idx[2]]
            k = face_view[f]
            r = wp.sqrt(r2)
            box = face_box(idx, p0, p1, p2, depth, k, view_w, view_h, satsum, sat_off,
                           use_skip, r, znear, area_eps)
            if box[0] > box[1]:
                return
            w = view_w[k]
            off = view_off[k]
            ie = fn.inv_edge_lengths(p0, p1, p2)
            o = wp.sign(fn.cross2(p1 - p0, p2 - p0))  # winding, +-1 (active faces have area)
            sl = face_slopes(p0, p1, p2, box, r)
            for j in range(box[2], box[3] + 1):
                row = off + j * w
                py = scalar(j) + scalar(0.5)
                span = wp.vec2i(box[0], box[1] + 1)
                if wp.static(variant != "plain"):
                    span = row_span(p0, p1, p2, sl, py, r, box, w)
                for i in range(span[0], span[1]):
                    pix = row + i
                    if sat[pix] == 0:
                        p = vec2(scalar(i) + scalar(0.5), py)
                        pr = vec2()
                        if wp.static(variant == "generated"):
                            pr = pair_term(p, p0, p1, p2, ie, o, inv_sigma, r2, gtab)
                        else:
                            pr = pair_term_plain(p, p0, p1, p2, inv_sigma, r2)
                        if pr[0] < scalar(0.0):
                            logsum[pix] += pr[0]
                        if pr[1] > scalar(0.0):
                            cover[pix] = 1

        return scatter

    def make_scatter_rec(accumulate: str):
        """The default ("custom") forward, for one way of accumulating a pixel's factors
        (fixed at code generation, wp.static):

        * "product": trans[pix] *= 1 - D_f, a plain read-modify-write with the partial-product
          skip (``pair_add_lanes``): exact only when no two threads touch a pixel at once, as
          in a CPU launch, which is serial (the CPU default: one multiply per pair, no log);
        * "logsum": logs[pix] += log(1 - D_f) by an atomic add (``pair_add_lanes_log``),
          correct in a parallel launch (the CUDA default; selectable on the CPU, where the tests
          hold it equal to "product")."""

        @wp.kernel(enable_backward=False)
        def scatter_rec(
            uv: wp.array(dtype=vec2),
            depth: wp.array(dtype=scalar),
            faces: wp.array(dtype=wp.vec3i),
            face_view: wp.array(dtype=wp.int32),
            view_w: wp.array(dtype=wp.int32),
            view_h: wp.array(dtype=wp.int32),
            view_off: wp.array(dtype=wp.int32),
            sat: wp.array(dtype=wp.int32),
            satsum: wp.array(dtype=wp.int32),
            sat_off: wp.array(dtype=wp.int32),
            use_skip: wp.array(dtype=wp.int32),
            inv_sigma: scalar,
            r2: scalar,
            eps_sat: scalar,
            znear: scalar,
            area_eps: scalar,
            share: wp.int32,
            nshares: wp.int32,
            store: wp.int32,
            trans: wp.array(dtype=scalar),
            cover: wp.array(dtype=wp.int32),
            rec: wp.array(dtype=vec3),
            rec_pix: wp.array(dtype=wp.int32),
            face_rec: wp.array(dtype=wp.vec2i),
            rec_count: wp.array(dtype=wp.int64),
        ):
            """Row spans in groups of ``LANES`` pixels (SIMD): trans (this share's row) gets
            the product of the kept pairs' 1 - D_f (the transmittance exp(logsum), "product":
            filled with 1 before) or their log-sum ("logsum": filled with 0); eps_sat is eps, or
            0 without the interior skip. With ``store`` each face reserves as many record
            slots as its grown box has pixels (an int64 count in rec_count[0], so no box area
            can wrap it; when they do not fit in ``rec`` nothing is stored and the caller grows
            ``rec``, within its memory bound, and runs again), writes the records of the pairs
            it added there and its (first slot, count) to face_rec[f]. ``scatter_rec_grad`` is
            the adjoint: one pass over the records, no recomputation; the tests hold it equal
            to Warp's generated adjoint and to finite differences."""
            f = wp.tid() * nshares + share
            if f >= faces.shape[0]:
                return
            idx = faces[f]
            p0 = uv[idx[0]]
            p1 = uv[idx[1]]
            p2 = uv[idx[2]]
            k = face_view[f]
            r = wp.sqrt(r2)
            box = face_box(idx, p0, p1, p2, depth, k, view_w, view_h, satsum, sat_off,
                           use_skip, r, znear, area_eps)
            if box[0] > box[1]:
                face_rec[f] = wp.vec2i(0, 0)
                return
            st = store
            base = int(0)
            if st != 0:
                need = wp.int64(box[1] - box[0] + 1) * wp.int64(box[3] - box[2] + 1)
                base64 = wp.atomic_add(rec_count, 0, need)
                if base64 + need > wp.int64(rec.shape[0]):
                    st = 0
                else:
                    base = wp.int32(base64)  # < rec.shape[0] < 2^31
            cur = base
            w = view_w[k]
            off = view_off[k]
            o = wp.sign(fn.cross2(p1 - p0, p2 - p0))  # winding, +-1 (active faces have area)
            fr = edge_frames(p0, p1, p2, o)
            sl = face_slopes(p0, p1, p2, box, r)
            j = box[2]
            py = scalar(j) + scalar(0.5)
            span = row_span(p0, p1, p2, sl, py, r, box, w)
            i = span[0]
            while j <= box[3]:
                if i < span[1]:
                    x0 = scalar(i) + scalar(0.5)
                    if wp.static(accumulate == "product"):
                        cur = pair_add_lanes(trans, off + j * w + i, span[1] - i, x0, py, p0,
                                             p1, p2, fr, inv_sigma, r2, eps_sat, cover, rec,
                                             rec_pix, cur, st)
                    else:
                        cur = pair_add_lanes_log(trans, off + j * w + i, span[1] - i, x0, py,
                                                 p0, p1, p2, fr, inv_sigma, r2, sat, cover,
                                                 rec, rec_pix, cur, st)
                    i += LANES
                if i >= span[1]:
                    j += 1
                    py = scalar(j) + scalar(0.5)
                    span = row_span(p0, p1, p2, sl, py, r, box, w)
                    i = span[0]
            face_rec[f] = wp.vec2i(base, cur - base)

        return scatter_rec

    scatter_rec = {a: make_scatter_rec(a) for a in ACCUMULATE}

    @wp.kernel(enable_backward=False)
    def scatter_rec_grad(
        uv: wp.array(dtype=vec2),
        faces: wp.array(dtype=wp.vec3i),
        face_rec: wp.array(dtype=wp.vec2i),
        rec: wp.array(dtype=vec3),
        rec_pix: wp.array(dtype=wp.int32),
        share: wp.int32,
        nshares: wp.int32,
        A_adj: wp.array(dtype=scalar),
        dA: wp.array(dtype=scalar),
        uv_adj: wp.array(dtype=vec2),
    ):
        """Adjoint of ``scatter_rec`` and of ``alpha_rec`` in one pass: uv_adj += dL/duv, given
        A_adj = dL/dA and ``alpha_rec``'s dA = dA/dlogsum (every share's log-sum adjoint is
        their product, dL/dlogsum, taken per record here instead of in a pass over the
        pixels). From the face's records (``pair_add_lanes``): the record of pixel p (centre
        p_c) and nearest edge a-b gives the foot s* and q = p_c - a - s* (b - a),
        w = (2 v / sigma) q, and adds g (1 - s*) w to a and g s* w to b,
        g = A_adj[p] dA[p]. Pixels with dA = 0 are skipped (the saturated ones: ``alpha_rec``
        holds A = 1 there)."""
        f = wp.tid() * nshares + share
        if f >= faces.shape[0]:
            return
        fr = face_rec[f]
        if fr[1] <= 0:
            return
        idx = faces[f]
        p0 = uv[idx[0]]
        p1 = uv[idx[1]]
        p2 = uv[idx[2]]
        ie = fn.inv_edge_lengths(p0, p1, p2)
        # vertices and their gradients as rows indexed by the record's edge (edge k runs
        # from vertex k to k + 1 mod 3): dynamic row indexing, no branch on k, whose value is
        # a coin flip per record (branching on it cost a quarter of this kernel, measured)
        verts = mat32(p0[0], p0[1], p1[0], p1[1], p2[0], p2[1])
        acc = mat32()
        for qq in range(fr[0], fr[0] + fr[1]):
            q = nonneg(qq)
            pk = rec_pix[q]
            pp = nonneg(pk >> 2)
            g = dA[pp]
            if g != scalar(0.0):
                g *= A_adj[pp]
                rv = rec[q]
                ka = pk & 3
                kb = wp.where(ka == 2, 0, ka + 1)
                a = verts[ka]
                ed = verts[kb] - a
                pa = vec2(rv[1], rv[2]) - a
                sf = wp.clamp(wp.dot(pa, ed) * ie[ka], scalar(0.0), scalar(1.0))
                wv = (pa - sf * ed) * (g * rv[0])
                acc[ka] = acc[ka] + (scalar(1.0) - sf) * wv
                acc[kb] = acc[kb] + sf * wv
        a0 = acc[0]
        a1 = acc[1]
        a2 = acc[2]
        wp.atomic_add(uv_adj, idx[0], a0)
        wp.atomic_add(uv_adj, idx[1], a1)
        wp.atomic_add(uv_adj, idx[2], a2)

    scatter = {v: make_scatter(v) for v in ("generated", "plain")}

    @wp.kernel(enable_backward=False)
    def mark_saturated(
        bound: wp.array(dtype=scalar), log_eps: scalar, sat: wp.array(dtype=wp.int32)
    ):
        """sat |= (bound < ln eps): bound is an upper bound on logsum (or logsum itself)."""
        p = wp.tid()
        if bound[p] < log_eps:
            sat[p] = 1

    @wp.kernel(enable_backward=False)
    def sat_rows(
        sat: wp.array(dtype=wp.int32),
        view_w: wp.array(dtype=wp.int32),
        view_h: wp.array(dtype=wp.int32),
        view_off: wp.array(dtype=wp.int32),
        sat_off: wp.array(dtype=wp.int32),
        satsum: wp.array(dtype=wp.int32),
    ):
        """Row prefix sums of unsaturated pixels (launch: views x max height)."""
        k, j = wp.tid()
        w = view_w[k]
        if j >= view_h[k]:
            return
        base = sat_off[k] + (j + 1) * (w + 1)
        run = int(0)
        for i in range(w):
            run += 1 - sat[view_off[k] + j * w + i]
            satsum[base + i + 1] = run

    @wp.kernel(enable_backward=False)
    def sat_cols(
        view_w: wp.array(dtype=wp.int32),
        view_h: wp.array(dtype=wp.int32),
        sat_off: wp.array(dtype=wp.int32),
        satsum: wp.array(dtype=wp.int32),
    ):
        """Column prefix sums over the row sums (launch: views x max width)."""
        k, i = wp.tid()
        w = view_w[k]
        if i >= w:
            return
        for j in range(1, view_h[k]):
            a = sat_off[k] + (j + 1) * (w + 1) + i + 1
            satsum[a] = satsum[a] + satsum[a - (w + 1)]

    @wp.kernel
    def combine(parts: wp.array2d(dtype=scalar), total: wp.array(dtype=scalar)):
        """total[p] = sum over shares s of parts[s, p] (launch: shares x pixels; serial on the
        CPU, atomic on a GPU)."""
        s, p = wp.tid()
        total[p] += parts[s, p]

    @wp.kernel
    def alpha(
        logsum: wp.array(dtype=scalar),
        sat: wp.array(dtype=wp.int32),
        log_eps: scalar,
        A: wp.array(dtype=scalar),
    ):
        """A = 1 - exp(logsum); saturated pixels (marked, or logsum < log_eps) are 1 (exact
        to within the cut-off)."""
        p = wp.tid()
        a = scalar(1.0)
        if sat[p] == 0 and logsum[p] >= log_eps:
            a = scalar(1.0) - wp.exp(wp.max(logsum[p], scalar(-80.0)))  # no denormals
        A[p] = a

    @wp.kernel(enable_backward=False)
    def trans_start(sat: wp.array(dtype=wp.int32), one: scalar, marked: scalar,
                    parts: wp.array2d(dtype=scalar)):
        """The default forward's starting values after a bound pass (launch: shares x
        pixels): ``one`` (the empty product 1, or the empty log-sum 0), but ``marked`` (0, or
        -1e30) in share 0's row where the pass marked the pixel saturated, so ``alpha_rec`` /
        ``alpha_log`` give it A = 1 (and "product"'s ``scatter_rec`` skips it; without a bound
        pass the rows are filled with ``one``)."""
        s, p = wp.tid()
        v = one
        if s == 0 and sat[p] != 0:
            v = marked
        parts[s, p] = v

    @wp.kernel(enable_backward=False)
    def alpha_log(
        parts: wp.array2d(dtype=scalar),
        eps_sat: scalar,
        trans: wp.array(dtype=scalar),
        A: wp.array(dtype=scalar),
        dA: wp.array(dtype=scalar),
    ):
        """``alpha_rec`` for the "logsum" accumulation: trans = exp(the shares' log-sums
        summed; 0 below -80, no denormals), then as ``alpha_rec``: A = 1 - trans and
        dA = -trans, or A = 1 and dA = 0 where trans < eps_sat (saturated)."""
        p = wp.tid()
        ls = parts[0, p]
        for s in range(1, parts.shape[0]):
            ls += parts[s, p]
        tr = scalar(0.0)
        if ls > scalar(-80.0):
            tr = wp.exp(ls)
        trans[p] = tr
        a = scalar(1.0)
        da = scalar(0.0)
        if tr >= eps_sat:
            a = scalar(1.0) - tr
            da = -tr
        A[p] = a
        dA[p] = da

    @wp.kernel(enable_backward=False)
    def alpha_rec(
        parts: wp.array2d(dtype=scalar),
        eps_sat: scalar,
        trans: wp.array(dtype=scalar),
        A: wp.array(dtype=scalar),
        dA: wp.array(dtype=scalar),
    ):
        """The default path's per-pixel pass: trans = the product of the shares'
        transmittances (rows of ``parts``, from ``scatter_rec``), A = 1 - trans, and
        dA/dlogsum = -trans, which ``scatter_rec_grad`` reads (it takes this pass's adjoint
        per record: the tests hold the result equal to the generated adjoints of ``combine``
        and ``alpha``). Saturated pixels (trans < eps_sat, which includes those a bound pass
        marked: ``trans_start``) get A = 1 and dA = 0, as ``alpha`` gives them."""
        p = wp.tid()
        tr = parts[0, p]
        for s in range(1, parts.shape[0]):
            tr *= parts[s, p]
        trans[p] = tr
        a = scalar(1.0)
        da = scalar(0.0)
        if tr >= eps_sat:
            a = scalar(1.0) - tr
            da = -tr
        A[p] = a
        dA[p] = da

    def make_gtab(device=None) -> wp.array:
        """The g table the scatter reads (``common.g_table``; float64 computes g exactly and
        gets a one-row placeholder)."""
        tab = g_table() if scalar == wp.float32 else np.zeros((1, 4))
        return wp.array(tab, dtype=vec4, device=device)

    return SimpleNamespace(
        scalar=scalar,
        vec2=vec2,
        make_gtab=make_gtab,
        pair_term=pair_term,
        scatter=scatter,
        edge_frames=edge_frames,
        seg_lanes=seg_lanes,
        mat35=mat35,
        mat5L=mat5L,
        scatter_rec=scatter_rec,
        scatter_rec_grad=scatter_rec_grad,
        mark_saturated=mark_saturated,
        sat_rows=sat_rows,
        sat_cols=sat_cols,
        alpha=alpha,
        alpha_rec=alpha_rec,
        alpha_log=alpha_log,
        pair_add_lanes=pair_add_lanes,
        pair_add_lanes_log=pair_add_lanes_log,
        seg_lanes_native=seg_lanes_native,
        seg_lanes_warp=seg_lanes_warp,
        trans_start=trans_start,
        combine=combine,
    )


_KERNELS = {wp.float32: _make(wp.float32), wp.float64: _make(wp.float64)}


def kernels(scalar=wp.float32) -> SimpleNamespace:
    """The soft-silhouette kernel family for ``scalar`` (wp.float32 or wp.float64)."""
    return _KERNELS[scalar]
