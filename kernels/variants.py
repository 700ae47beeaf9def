"""The baseline scatter kernels, with Warp's generated adjoints (benchmarks and tests).

``scatter["generated"]`` visits the row spans one pixel at a time with the production
distance shortcuts (``pair_term``): the reference the production adjoint is held equal to;
``scatter["plain"]`` visits every pixel of each face's grown box with the plain per-pair
formula (``pair_term_plain``). Both add ``log(1 - D_f)`` with ``+=`` only (no running product:
the tape's adjoint of a dynamic loop sees no loop-carried state); with x = d2 / sigma the term
is -(x + g(x)) inside and -g(x) outside, g(x) = log(1 + exp(-x)) (``common.g_neg``: a table of
cubics in float32, exact in float64). ``combine`` sums the shares' log-sums, ``alpha`` takes
A = 1 - exp(logsum). Pixel buffers as in :mod:`kernels.soft`.
"""

import numpy as np
import warp as wp

from .common import SatMarks, ViewLayout, family, funcs, g_table
from .soft import face_pixels


def _pair_terms(scalar) -> dict:
    """One face-pixel pair's term: the production shortcuts, or the plain formula."""
    fn = funcs(scalar)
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

    return dict(pair_term=pair_term, pair_term_plain=pair_term_plain)


pair_terms = family(_pair_terms)


def _scatter(scalar) -> dict:
    """The generated-adjoint scatter, one kernel per variant."""
    fn = funcs(scalar)
    vec2 = fn.vec2
    vec4 = fn.vec4
    fp = face_pixels(scalar)
    pt = pair_terms(scalar)
    pair_term, pair_term_plain = pt.pair_term, pt.pair_term_plain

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
            views: ViewLayout,
            marks: SatMarks,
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
            r = wp.sqrt(r2)
            idx, p0, p1, p2, k, box = fp.face_at(f, uv, depth, faces, face_view, views, marks, r,
                                                 znear, area_eps)
            if box[0] > box[1]:
                return
            w = views.w[k]
            off = views.off[k]
            ie = fn.inv_edge_lengths(p0, p1, p2)
            o = wp.sign(fn.cross2(p1 - p0, p2 - p0))  # winding, +-1 (active faces have area)
            sl = fp.face_slopes(p0, p1, p2, box, r)
            for j in range(box[2], box[3] + 1):
                row = off + j * w
                py = scalar(j) + scalar(0.5)
                span = wp.vec2i(box[0], box[1] + 1)
                if wp.static(variant != "plain"):
                    span = fp.row_span(p0, p1, p2, sl, py, r, box, w)
                for i in range(span[0], span[1]):
                    pix = row + i
                    if marks.sat[pix] == 0:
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

    return {"scatter": {v: make_scatter(v) for v in ("generated", "plain")}}


def _log_alpha(scalar) -> dict:
    """The shares' log-sums summed, and A = 1 - exp(logsum); the table g reads."""
    vec4 = funcs(scalar).vec4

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

    def make_gtab(device=None) -> wp.array:
        """The g table the scatter reads (``common.g_table``; float64 computes g exactly and
        gets a one-row placeholder)."""
        tab = g_table() if scalar == wp.float32 else np.zeros((1, 4))
        return wp.array(tab, dtype=vec4, device=device)

    return dict(combine=combine, alpha=alpha, make_gtab=make_gtab)


def _variants(scalar) -> dict:
    return {**_scatter(scalar), **_log_alpha(scalar)}


kernels = family(_variants)
