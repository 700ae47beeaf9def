"""One lane group of the production scatter (``kernels.soft``): a triangle against ``LANES``
pixel centres of one row at once, their edge distances and pair factors (``seg_lanes``, native
SIMD or pure Warp), and the face's edge frames it reads. Pixels are corner-origin (pixel (i, j)
has its centre at (i + 0.5, j + 0.5)); distances in pixels.
"""

import warp as wp

from .common import USE_NATIVE, family, funcs, native_source

# Pixels per lane group in the production scatter: the row spans of a car's small faces are a
# few pixels long; 8 measured faster than 4 or 16 (AVX-width float32 vectors).
LANES = 8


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

def _lanes(scalar) -> dict:
    """One lane group's work: the face's edge frames and ``seg_lanes`` (native SIMD, or the
    pure-Warp fallback with NMR6D_NO_NATIVE=1)."""
    fn = funcs(scalar)
    vec2 = fn.vec2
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

    return dict(mat35=mat35, mat5L=mat5L, edge_frames=edge_frames, seg_lanes=seg_lanes,
                seg_lanes_native=seg_lanes_native, seg_lanes_warp=seg_lanes_warp)


lanes = family(_lanes)
