"""The production soft silhouette's kernels (SoftRas-style, per-face scatter, Warp).

For pixel centre p and an active face f (``common.face_active``): d2 = the squared distance
from p to f's boundary, ``D_f = sigmoid(+-d2 / sigma)`` (+ inside), and
``A(p) = 1 - prod_f (1 - D_f)``. ``scatter_rec`` visits each face's row spans in groups of
``LANES`` pixels (``kernels.lanes.seg_lanes``: SIMD distances and factors), gathers a pixel's
factors (a product, or a sum of logs with atomic adds for a parallel launch: ``ACCUMULATE``)
and stores one record per pair; ``alpha_rec`` / ``alpha_log`` take A and dA/dlogsum;
``scatter_rec_grad``, the hand-written adjoint of both, is one pass over the records. Work is
bounded by the cut-off (outside pairs with D_f < eps are dropped) and the deep-interior skip (a
pixel whose partial product falls below eps is saturated: A = 1, no gradient). Threads split
the pixels, not the faces: one launch per thread's band of rows (a range of the flat pixel
index that starts and ends at row starts) runs every face over its rows in that band, so no two
threads touch a pixel, every pixel's factors are multiplied in face order whatever the number
of threads (the silhouette is bit-identical), and the skip sees all of a pixel's faces.

How the records, the skip and the accumulations work, and how the tests hold the adjoint to
Warp's generated one: docs/rasteriser.md. Pixel buffers are flat (:class:`common.ViewLayout`).
"""

import warp as wp

from .common import SatMarks, ViewLayout, family, funcs, nonneg
from .lanes import LANES, lanes

# How the production forward accumulates a pixel's factors (``scatter_rec``)
ACCUMULATE = ("product", "logsum")

def _face_pixels(scalar) -> dict:
    """Which pixels a face visits: its grown, clipped box (empty for an inactive face, or one
    whose box holds no unsaturated pixel) and its row spans; integer bounds, no adjoints."""
    fn = funcs(scalar)
    vec2 = fn.vec2
    vec3 = fn.vec3

    @wp.func
    def face_box(
        idx: wp.vec3i,
        p0: vec2,
        p1: vec2,
        p2: vec2,
        depth: wp.array(dtype=scalar),
        k: wp.int32,
        views: ViewLayout,
        marks: SatMarks,
        r: scalar,
        znear: scalar,
        area_eps: scalar,
    ) -> wp.vec4i:
        """The pixels a face visits in view k: (i0, i1, j0, j1), its box grown by r and
        clipped; empty (i0 > i1) for an inactive face, one off the view, or (with use_skip)
        one whose grown box holds no unsaturated pixel (``marks.use_skip``: summed-area
        table, O(1))."""
        none = wp.vec4i(1, 0, 1, 0)
        if not fn.face_active(
            depth[idx[0]], depth[idx[1]], depth[idx[2]], p0, p1, p2, znear, area_eps
        ):
            return none
        w = views.w[k]
        ir = fn.axis_range(p0[0], p1[0], p2[0], r, w)
        jr = fn.axis_range(p0[1], p1[1], p2[1], r, views.h[k])
        if ir[0] > ir[1] or jr[0] > jr[1]:
            return none
        if marks.use_skip[0] != 0:
            satsum = marks.satsum
            so = views.sat_off[k]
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
        views: ViewLayout,
        marks: SatMarks,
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

    @wp.func
    def face_at(
        f: wp.int32,
        uv: wp.array(dtype=vec2),
        depth: wp.array(dtype=scalar),
        faces: wp.array(dtype=wp.vec3i),
        face_view: wp.array(dtype=wp.int32),
        views: ViewLayout,
        marks: SatMarks,
        r: scalar,
        znear: scalar,
        area_eps: scalar,
    ):
        """Face f's vertex indices, its three projected vertices, its view and the pixels it
        visits there (:func:`face_box`): what every scatter starts with."""
        idx = faces[f]
        p0 = uv[idx[0]]
        p1 = uv[idx[1]]
        p2 = uv[idx[2]]
        k = face_view[f]
        return idx, p0, p1, p2, k, face_box(idx, p0, p1, p2, depth, k, views, marks, r, znear,
                                            area_eps)

    @wp.func
    def band_rows(box: wp.vec4i, off: wp.int32, w: wp.int32, pix_lo: wp.int32,
                  pix_hi: wp.int32) -> wp.vec4i:
        """``box`` (i0, i1, j0, j1) of a view whose row j starts at flat pixel off + j w, with
        its rows cut to those that start in [pix_lo, pix_hi) (a thread's band; the caller puts
        its ends at row starts); empty (i0 > i1) when none does."""
        none = wp.vec4i(1, 0, 1, 0)
        if box[0] > box[1] or pix_hi <= off:
            return none
        j0 = box[2]
        if pix_lo > off:
            j0 = wp.max(j0, (pix_lo - off + w - 1) / w)  # the first row start >= pix_lo
        j1 = wp.min(box[3], (pix_hi - off + w - 1) / w - 1)  # the last row start < pix_hi
        if j0 > j1:
            return none
        return wp.vec4i(box[0], box[1], j0, j1)

    @wp.func_grad(band_rows)
    def band_rows_grad(box: wp.vec4i, off: wp.int32, w: wp.int32, pix_lo: wp.int32,
                       pix_hi: wp.int32, adj_ret: wp.vec4i):
        pass

    return dict(face_box=face_box, wide_box=wide_box, face_slopes=face_slopes,
                row_span=row_span, face_at=face_at, band_rows=band_rows)


face_pixels = family(_face_pixels)


def _pairs(scalar) -> dict:
    """One lane group of a face's row against the pixels' accumulators: a product with the
    partial-product skip, or atomic log adds; both store the same pair records."""
    fn = funcs(scalar)
    vec2 = fn.vec2
    vec3 = fn.vec3
    ln = lanes(scalar)
    mat35, seg_lanes = ln.mat35, ln.seg_lanes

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
    def settled(trans: wp.array(dtype=scalar), cover: wp.array(dtype=wp.int32), p: wp.int32,
                eps_sat: scalar) -> bool:
        """Whether pixel p is saturated (partial product below eps_sat) and covered: no
        further face can change it in the "product" scatter."""
        q = nonneg(p)
        return trans[q] < eps_sat and cover[q] != 0

    @wp.func
    def trim_span(
        span: wp.vec2i,
        row0: wp.int32,
        trans: wp.array(dtype=scalar),
        cover: wp.array(dtype=wp.int32),
        eps_sat: scalar,
    ) -> wp.vec2i:
        """``span`` [lo, hi) of a row whose pixel i is row0 + i, without its leading and
        trailing pixels that are saturated (partial product below eps_sat) and covered: the
        "product" scatter would change none of them (no factor, no record, the coverage
        already set), so the lane groups start at the first pixel that can change. The same
        pairs are added in the same order; their distances can differ in the last bit from
        an untrimmed span's (``seg_lanes`` counts a pixel from its group's first), but not
        with the thread count: the trim depends only on the pixel's earlier faces, all of them
        in its own band."""
        lo = span[0]
        hi = span[1]
        while lo < hi and settled(trans, cover, row0 + lo, eps_sat):
            lo += 1
        while hi > lo and settled(trans, cover, row0 + hi - 1, eps_sat):
            hi -= 1
        return wp.vec2i(lo, hi)

    return dict(pair_add_lanes=pair_add_lanes, pair_add_lanes_log=pair_add_lanes_log,
                trim_span=trim_span)


def _scatter_rec(scalar) -> dict:
    """The production forward, one kernel per accumulation."""
    fn = funcs(scalar)
    vec2 = fn.vec2
    vec3 = fn.vec3
    fp = face_pixels(scalar)
    edge_frames = lanes(scalar).edge_frames
    pa = _pairs(scalar)
    pair_add_lanes, pair_add_lanes_log = pa["pair_add_lanes"], pa["pair_add_lanes_log"]
    trim_span = pa["trim_span"]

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
            views: ViewLayout,
            marks: SatMarks,
            inv_sigma: scalar,
            r2: scalar,
            eps_sat: scalar,
            znear: scalar,
            area_eps: scalar,
            pix_lo: wp.int32,
            pix_hi: wp.int32,
            store: wp.int32,
            trans: wp.array(dtype=scalar),
            cover: wp.array(dtype=wp.int32),
            rec: wp.array(dtype=vec3),
            rec_pix: wp.array(dtype=wp.int32),
            face_rec: wp.array(dtype=wp.vec2i),
            rec_count: wp.array(dtype=wp.int64),
        ):
            """Row spans in groups of ``LANES`` pixels (SIMD): trans (one for all bands) gets
            the product of the kept pairs' 1 - D_f (the transmittance exp(logsum), "product":
            filled with 1 before) or their log-sum ("logsum": filled with 0); eps_sat is eps, or
            0 without the interior skip. With ``store`` each face reserves as many record
            slots as its grown box has pixels (an int64 count in rec_count[0], so no box area
            can wrap it; when they do not fit in ``rec`` nothing is stored and the caller grows
            ``rec``, within its memory bound, and runs again), writes the records of the pairs
            it added there and its (first slot, count) to face_rec[f]. ``scatter_rec_grad`` is
            the adjoint: one pass over the records, no recomputation; the tests hold it equal
            to Warp's generated adjoint and to finite differences. Only the rows of the band
            [pix_lo, pix_hi) of the flat pixel index are visited (``band_rows``); face_rec is
            this band's row."""
            f = wp.tid()
            r = wp.sqrt(r2)
            idx, p0, p1, p2, k, box = fp.face_at(f, uv, depth, faces, face_view, views, marks, r,
                                                 znear, area_eps)
            box = fp.band_rows(box, views.off[k], views.w[k], pix_lo, pix_hi)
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
            w = views.w[k]
            off = views.off[k]
            o = wp.sign(fn.cross2(p1 - p0, p2 - p0))  # winding, +-1 (active faces have area)
            fr = edge_frames(p0, p1, p2, o)
            sl = fp.face_slopes(p0, p1, p2, box, r)
            j = box[2]
            py = scalar(j) + scalar(0.5)
            span = fp.row_span(p0, p1, p2, sl, py, r, box, w)
            if wp.static(accumulate == "product"):
                span = trim_span(span, off + j * w, trans, cover, eps_sat)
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
                                                 p0, p1, p2, fr, inv_sigma, r2, marks.sat, cover,
                                                 rec, rec_pix, cur, st)
                    i += LANES
                if i >= span[1]:
                    j += 1
                    py = scalar(j) + scalar(0.5)
                    span = fp.row_span(p0, p1, p2, sl, py, r, box, w)
                    if wp.static(accumulate == "product"):
                        span = trim_span(span, off + j * w, trans, cover, eps_sat)
                    i = span[0]
            face_rec[f] = wp.vec2i(base, cur - base)

        return scatter_rec

    return {"scatter_rec": {a: make_scatter_rec(a) for a in ACCUMULATE}}


def _scatter_rec_grad(scalar) -> dict:
    """The hand-written adjoint of ``scatter_rec`` and of the per-pixel pass."""
    fn = funcs(scalar)
    vec2 = fn.vec2
    vec3 = fn.vec3
    mat32 = wp.types.matrix(shape=(3, 2), dtype=scalar)

    @wp.kernel(enable_backward=False)
    def scatter_rec_grad(
        uv: wp.array(dtype=vec2),
        faces: wp.array(dtype=wp.vec3i),
        face_rec: wp.array(dtype=wp.vec2i),
        rec: wp.array(dtype=vec3),
        rec_pix: wp.array(dtype=wp.int32),
        A_adj: wp.array(dtype=scalar),
        dA: wp.array(dtype=scalar),
        uv_adj: wp.array(dtype=vec2),
    ):
        """Adjoint of ``scatter_rec`` and of ``alpha_rec`` in one pass: uv_adj += dL/duv, given
        A_adj = dL/dA and ``alpha_rec``'s dA = dA/dlogsum (the log-sum's adjoint is their
        product, dL/dlogsum, taken per record here instead of in a pass over the
        pixels). From the face's records (``pair_add_lanes``): the record of pixel p (centre
        p_c) and nearest edge a-b gives the foot s* and q = p_c - a - s* (b - a),
        w = (2 v / sigma) q, and adds g (1 - s*) w to a and g s* w to b,
        g = A_adj[p] dA[p]. Pixels with dA = 0 are skipped (the saturated ones: ``alpha_rec``
        holds A = 1 there). One launch per thread's band: face_rec and rec are the band's,
        uv_adj its own row (summed after)."""
        f = wp.tid()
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
        # (a while loop: Warp's range() loop cost a seventh of this kernel, measured)
        qq = fr[0]
        q_end = fr[0] + fr[1]
        while qq < q_end:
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
            qq += 1
        a0 = acc[0]
        a1 = acc[1]
        a2 = acc[2]
        wp.atomic_add(uv_adj, idx[0], a0)
        wp.atomic_add(uv_adj, idx[1], a1)
        wp.atomic_add(uv_adj, idx[2], a2)

    return dict(scatter_rec_grad=scatter_rec_grad)


def _alpha(scalar) -> dict:
    """The production per-pixel pass: A = 1 - the transmittance and dA/dlogsum."""

    @wp.kernel(enable_backward=False)
    def alpha_log(
        acc: wp.array(dtype=scalar),
        eps_sat: scalar,
        A: wp.array(dtype=scalar),
        dA: wp.array(dtype=scalar),
    ):
        """``alpha_rec`` for the "logsum" accumulation: acc holds the log-sum and gets the
        transmittance exp(log-sum) in its place (0 below -80, no denormals), then as
        ``alpha_rec``: A = 1 - trans and dA = -trans, or A = 1 and dA = 0 where
        trans < eps_sat (saturated)."""
        p = wp.tid()
        ls = acc[p]
        tr = scalar(0.0)
        if ls > scalar(-80.0):
            tr = wp.exp(ls)
        acc[p] = tr
        a = scalar(1.0)
        da = scalar(0.0)
        if tr >= eps_sat:
            a = scalar(1.0) - tr
            da = -tr
        A[p] = a
        dA[p] = da

    @wp.kernel(enable_backward=False)
    def alpha_rec(
        acc: wp.array(dtype=scalar),
        eps_sat: scalar,
        A: wp.array(dtype=scalar),
        dA: wp.array(dtype=scalar),
    ):
        """The default path's per-pixel pass: from the transmittance acc (``scatter_rec``'s
        product), A = 1 - trans and dA/dlogsum = -trans, which ``scatter_rec_grad`` reads (it
        takes this pass's adjoint per record: the tests hold the result equal to the generated
        adjoints of ``combine`` and ``alpha``). Saturated pixels (trans < eps_sat, which
        includes those a bound pass marked: ``trans_start``) get A = 1 and dA = 0, as
        ``alpha`` gives them."""
        p = wp.tid()
        tr = acc[p]
        a = scalar(1.0)
        da = scalar(0.0)
        if tr >= eps_sat:
            a = scalar(1.0) - tr
            da = -tr
        A[p] = a
        dA[p] = da

    return dict(alpha_log=alpha_log, alpha_rec=alpha_rec)


def _bands(scalar) -> dict:
    """The work per row that the thread bands are balanced by."""
    vec2 = funcs(scalar).vec2
    fp = face_pixels(scalar)

    @wp.kernel(enable_backward=False)
    def row_work(
        uv: wp.array(dtype=vec2),
        depth: wp.array(dtype=scalar),
        faces: wp.array(dtype=wp.vec3i),
        face_view: wp.array(dtype=wp.int32),
        views: ViewLayout,
        marks: SatMarks,
        r: scalar,
        znear: scalar,
        area_eps: scalar,
        row_base: wp.array(dtype=wp.int32),
        work: wp.array(dtype=wp.int32),
    ):
        """Each face's box width added to the rows its box spans, as differences: work[row]
        += width at its first row, -= width past its last (a running sum gives the work per
        row; row = row_base[view] + j, rows in flat pixel order). One add per face, so the
        count costs a fraction of the scatter it balances; atomic, so it runs in parallel."""
        f = wp.tid()
        idx, p0, p1, p2, k, box = fp.face_at(f, uv, depth, faces, face_view, views, marks, r,
                                             znear, area_eps)
        if box[0] > box[1]:
            return
        wd = box[1] - box[0] + 1
        wp.atomic_add(work, row_base[k] + box[2], wd)
        wp.atomic_add(work, row_base[k] + box[3] + 1, -wd)

    return dict(row_work=row_work)


def _production(scalar) -> dict:
    return {**_scatter_rec(scalar), **_scatter_rec_grad(scalar), **_alpha(scalar),
            **_bands(scalar)}


kernels = family(_production)
