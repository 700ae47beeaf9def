"""What the kernel modules share: the per-dtype family factory (:func:`family`), the argument
bundles that recur (:class:`ViewLayout`, :class:`SatMarks`), the native-snippet switch, and
per-pixel triangle geometry for the soft and hard rasterisers (Warp functions, :data:`funcs`).

Image coordinates are pixels, corner-origin: pixel (i, j) has its centre at (i + 0.5, j + 0.5).
Triangles are tested without regard to orientation (no back-face culling).
"""

import os
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import warp as wp

SCALARS = (wp.float32, wp.float64)


def family(build: Callable[[type], dict]) -> Callable[..., SimpleNamespace]:
    """A kernel family: ``build(scalar)`` (a dict of Warp types, functions and kernels for one
    float dtype) run once per dtype in :data:`SCALARS`, at import, never per call. Returns
    ``get(scalar=wp.float32)``, the family's namespace for that dtype (float32 for speed,
    float64 for the gradient checks), with ``scalar`` set."""
    built = {s: SimpleNamespace(scalar=s, **build(s)) for s in SCALARS}

    def get(scalar=wp.float32) -> SimpleNamespace:
        return built[scalar]

    get.__doc__ = f"The ``{build.__name__.strip('_')}`` family for ``scalar`` (float32, float64)."
    return get


@wp.struct
class ViewLayout:
    """Where each view's pixels lie in the flat per-pixel buffers: view k is ``h[k]`` rows of
    ``w[k]`` pixels from ``off[k]`` (row-major); its summed-area table is ``(h + 1) * (w + 1)``
    ints from ``sat_off[k]``."""

    w: wp.array(dtype=wp.int32)
    h: wp.array(dtype=wp.int32)
    off: wp.array(dtype=wp.int32)
    sat_off: wp.array(dtype=wp.int32)


@wp.struct
class SatMarks:
    """The saturated pixels a scatter may skip: ``sat`` [n_pixels] (1: saturated, marked
    before the launch), ``satsum`` the summed-area tables of the unsaturated pixels
    (:class:`ViewLayout`), ``use_skip`` [1] (nonzero: skip whole faces whose grown box holds
    no unsaturated pixel; an array so a recorded launch can switch it later)."""

    sat: wp.array(dtype=wp.int32)
    satsum: wp.array(dtype=wp.int32)
    use_skip: wp.array(dtype=wp.int32)


def view_layout(w, h, off, sat_off) -> ViewLayout:
    """A :class:`ViewLayout` of four int32 Warp arrays (one entry per view)."""
    lay = ViewLayout()
    lay.w, lay.h, lay.off, lay.sat_off = w, h, off, sat_off
    return lay


def sat_marks(sat, satsum, use_skip) -> SatMarks:
    """A :class:`SatMarks` of three int32 Warp arrays."""
    marks = SatMarks()
    marks.sat, marks.satsum, marks.use_skip = sat, satsum, use_skip
    return marks

# The float32 family reads g(x) = log(1 + exp(-x)) (x >= 0) from a table: one cubic per
# interval of width 1 / G_RES on [0, G_MAX), beyond which g < exp(-24) ~ 4e-11 is taken as 0.
# Cubic Hermite through exact values and slopes: |error| < 1e-8 in g, < 2e-6 in g' (far
# below float32 rounding of the sums it enters), and g' is the exact derivative of the
# interpolant, so forward and adjoint agree. exp + log cost about 3x the table lookup.
G_RES = 16
G_MAX = 24.0
G_N = int(G_MAX * G_RES)


def g_table() -> np.ndarray:
    """(G_N, 4) float32: coefficients (c0, c1, c2, c3) of g on interval k in u in [0, 1]:
    g(x) = c0 + u (c1 + u (c2 + u c3)) with x = (k + u) / G_RES."""
    x = np.arange(G_N + 1, dtype=np.float64) / G_RES
    g = np.log1p(np.exp(-x))
    d = -1.0 / (1.0 + np.exp(x)) / G_RES  # dg/du = g'(x) / G_RES
    g0, g1, d0, d1 = g[:-1], g[1:], d[:-1], d[1:]
    c2 = 3.0 * (g1 - g0) - 2.0 * d0 - d1
    c3 = 2.0 * (g0 - g1) + d0 + d1
    return np.stack([g0, d0, c2, c3], 1).astype(np.float32)


NATIVE_DIR = Path(__file__).resolve().parent / "native"

# NMR6D_NO_NATIVE=1 (read once, at import) replaces every native snippet by a pure-Warp
# function: the fallback for a Warp whose internal type layout or native-function support
# changed. Slower (the default scatter loses its SIMD), same results to float rounding; CI runs
# the kernel tests once with it (.ci/run).
USE_NATIVE = os.environ.get("NMR6D_NO_NATIVE", "").strip() in ("", "0")


def native_source(name: str) -> str:
    """The text of the native snippet ``kernels/native/<name>`` (C++ pasted into a
    ``wp.func_native`` body)."""
    return (NATIVE_DIR / name).read_text()


if USE_NATIVE:

    @wp.func_native(native_source("nonneg.h"))
    def nonneg(i: wp.int32) -> wp.int32:
        """i, promised to be >= 0 (for indices that are so by construction; breaking the
        promise is undefined). Warp wraps a negative array index (i += length) on every
        access; with the promise the compiler drops that (measured: a quarter of the soft
        scatter's adjoint)."""
        ...

else:

    @wp.func
    def nonneg(i: wp.int32) -> wp.int32:
        """i (the pure-Warp fallback of the native ``nonneg``: no promise to the compiler)."""
        return i


def _distances(scalar) -> dict:
    """Distances and inside/active tests of a triangle in the image plane."""
    vec2 = wp.types.vector(2, scalar)
    vec3 = wp.types.vector(3, scalar)
    vec4 = wp.types.vector(4, scalar)

    @wp.func
    def cross2(a: vec2, b: vec2) -> scalar:
        return a[0] * b[1] - a[1] * b[0]

    @wp.func
    def seg_d2(p: vec2, a: vec2, b: vec2) -> scalar:
        """Squared distance from p to the segment a-b (a != b)."""
        e = b - a
        s = wp.clamp(wp.dot(p - a, e) / wp.dot(e, e), scalar(0.0), scalar(1.0))
        q = p - a - s * e
        return wp.dot(q, q)

    @wp.func
    def tri_d2(p: vec2, p0: vec2, p1: vec2, p2: vec2) -> scalar:
        """Squared distance from p to the triangle's boundary (its three edges)."""
        return wp.min(wp.min(seg_d2(p, p0, p1), seg_d2(p, p1, p2)), seg_d2(p, p2, p0))

    @wp.func
    def seg_d2_inv(p: vec2, a: vec2, b: vec2, inv_ee: scalar) -> scalar:
        """seg_d2 with 1 / |b - a|^2 precomputed per face."""
        e = b - a
        s = wp.clamp(wp.dot(p - a, e) * inv_ee, scalar(0.0), scalar(1.0))
        q = p - a - s * e
        return wp.dot(q, q)

    @wp.func
    def inv_edge_lengths(p0: vec2, p1: vec2, p2: vec2) -> vec3:
        """1 / |edge|^2 for edges 0-1, 1-2, 2-0 (an active face has no zero-length edge)."""
        one = scalar(1.0)
        return vec3(
            one / wp.dot(p1 - p0, p1 - p0),
            one / wp.dot(p2 - p1, p2 - p1),
            one / wp.dot(p0 - p2, p0 - p2),
        )

    @wp.func
    def tri_inside(p: vec2, p0: vec2, p1: vec2, p2: vec2) -> bool:
        """True when p is inside or on the triangle, whatever its winding."""
        c0 = cross2(p1 - p0, p - p0)
        c1 = cross2(p2 - p1, p - p1)
        c2 = cross2(p0 - p2, p - p2)
        zero = scalar(0.0)
        pos = c0 >= zero and c1 >= zero and c2 >= zero
        neg = c0 <= zero and c1 <= zero and c2 <= zero
        return pos or neg

    @wp.func
    def face_active(
        z0: scalar,
        z1: scalar,
        z2: scalar,
        p0: vec2,
        p1: vec2,
        p2: vec2,
        znear: scalar,
        area_eps: scalar,
    ) -> bool:
        """A face counts when all its depths exceed znear (faces crossing the near plane are
        dropped) and its doubled screen area exceeds area_eps (degenerate faces are dropped)."""
        front = z0 > znear and z1 > znear and z2 > znear
        return front and wp.abs(cross2(p1 - p0, p2 - p0)) > area_eps

    @wp.func
    def softplus(x: scalar) -> scalar:
        """log(1 + exp(x)) without overflow; exp's argument is clamped at -80 so it never
        makes denormals (which slow a CPU backward 1.5-2x); the change is below e^-80."""
        return wp.max(x, scalar(0.0)) + wp.log(
            scalar(1.0) + wp.exp(wp.max(-wp.abs(x), scalar(-80.0)))
        )

    return dict(
        vec2=vec2, vec3=vec3, vec4=vec4, cross2=cross2, seg_d2=seg_d2, tri_d2=tri_d2,
        seg_d2_inv=seg_d2_inv, inv_edge_lengths=inv_edge_lengths, tri_inside=tri_inside,
        face_active=face_active, softplus=softplus
    )


def _softplus_table(scalar) -> dict:
    """g(x) = log(1 + exp(-x)) and its slope for the kernels with a generated adjoint: from
    the table in float32 (:func:`g_table`), exactly in float64."""
    vec4 = wp.types.vector(4, scalar)

    # g for the kernels with a generated adjoint (the default forward computes its factors
    # with exp in seg_lanes); g_neg_d is the slope that adjoint differentiates to (tests)
    if scalar == wp.float32:

        @wp.func
        def g_neg(x: scalar, tab: wp.array(dtype=vec4)) -> scalar:
            """g(x) = log(1 + exp(-x)) for x >= 0, from the table (see g_table)."""
            t = x * scalar(G_RES)
            out = scalar(0.0)
            if t < scalar(G_N):
                k = wp.int32(t)
                u = t - scalar(k)
                c = tab[k]
                out = c[0] + u * (c[1] + u * (c[2] + u * c[3]))
            return out

        @wp.func
        def g_neg_d(x: scalar, tab: wp.array(dtype=vec4)) -> scalar:
            """g'(x) = -sigmoid(-x), the derivative of the table's interpolant."""
            t = x * scalar(G_RES)
            out = scalar(0.0)
            if t < scalar(G_N):
                k = wp.int32(t)
                u = t - scalar(k)
                c = tab[k]
                out = (c[1] + u * (scalar(2.0) * c[2] + scalar(3.0) * u * c[3])) * scalar(G_RES)
            return out

    else:

        @wp.func
        def g_neg(x: scalar, tab: wp.array(dtype=vec4)) -> scalar:
            """g(x) = log(1 + exp(-x)) for x >= 0, exactly (float64: the table is unused);
            exp's argument is clamped at -80 so it never makes denormals (which slow a CPU
            backward 1.5-2x); the change is below e^-80."""
            return wp.log(scalar(1.0) + wp.exp(wp.max(-x, scalar(-80.0))))

        @wp.func
        def g_neg_d(x: scalar, tab: wp.array(dtype=vec4)) -> scalar:
            """g'(x) = -sigmoid(-x), exactly."""
            return -scalar(1.0) / (scalar(1.0) + wp.exp(wp.min(x, scalar(80.0))))

    return dict(
        g_neg=g_neg, g_neg_d=g_neg_d
    )


def _ranges(scalar) -> dict:
    """Which pixels a face visits: clipped ranges, row spans and interleaved rows (integer
    bounds, with empty adjoints)."""
    vec2 = wp.types.vector(2, scalar)
    vec3 = wp.types.vector(3, scalar)

    @wp.func
    def pixel_range(lo: scalar, hi: scalar, n: wp.int32) -> wp.vec2i:
        """Pixels whose centres c = i + 0.5 satisfy lo <= c <= hi, clipped to [0, n - 1]
        (empty when x > y). Bounds are clamped first so huge coordinates cannot overflow."""
        big = scalar(n + 1)
        i0 = wp.int32(wp.ceil(wp.clamp(lo - scalar(0.5), scalar(-1.0), big)))
        i1 = wp.int32(wp.floor(wp.clamp(hi - scalar(0.5), scalar(-1.0), big)))
        return wp.vec2i(wp.max(i0, 0), wp.min(i1, n - 1))

    @wp.func
    def edge_slopes(p0: vec2, p1: vec2, p2: vec2) -> vec3:
        """dx/dy of edges 0-1, 1-2, 2-0 (0 for a horizontal edge), once per face."""
        zero = scalar(0.0)
        d0 = p1[1] - p0[1]
        d1 = p2[1] - p1[1]
        d2 = p0[1] - p2[1]
        s0 = zero
        s1 = zero
        s2 = zero
        if d0 != zero:
            s0 = (p1[0] - p0[0]) / d0
        if d1 != zero:
            s1 = (p2[0] - p1[0]) / d1
        if d2 != zero:
            s2 = (p0[0] - p2[0]) / d2
        return vec3(s0, s1, s2)

    @wp.func
    def edge_xrange(a: vec2, b: vec2, slope: scalar, ylo: scalar, yhi: scalar, xr: vec2) -> vec2:
        """Grow the x-range xr = (min, max) by the part of segment a-b with ylo <= y <= yhi."""
        y0 = wp.max(wp.min(a[1], b[1]), ylo)
        y1 = wp.min(wp.max(a[1], b[1]), yhi)
        out = xr
        if y0 <= y1:
            xa = a[0]
            xb = b[0]
            if a[1] != b[1]:
                xa = a[0] + (y0 - a[1]) * slope
                xb = a[0] + (y1 - a[1]) * slope
            out = vec2(wp.min(out[0], wp.min(xa, xb)), wp.max(out[1], wp.max(xa, xb)))
        return out

    @wp.func
    def strip_xrange(p0: vec2, p1: vec2, p2: vec2, sl: vec3, ylo: scalar, yhi: scalar) -> vec2:
        """x-range (min, max) of the triangle's part within ylo <= y <= yhi (min > max when the
        strip misses it); sl: :func:`edge_slopes`. The part is a convex polygon whose corners
        all lie on the triangle's edges, so clipping the three edges to the strip suffices."""
        xr = vec2(scalar(1.0e30), scalar(-1.0e30))
        xr = edge_xrange(p0, p1, sl[0], ylo, yhi, xr)
        xr = edge_xrange(p1, p2, sl[1], ylo, yhi, xr)
        return edge_xrange(p2, p0, sl[2], ylo, yhi, xr)

    # Bounds only pick which pixels a face visits (integers downstream): give them empty
    # adjoints so the backward does not differentiate them for every row.
    @wp.func_grad(pixel_range)
    def pixel_range_grad(lo: scalar, hi: scalar, n: wp.int32, adj_ret: wp.vec2i):
        pass

    @wp.func_grad(strip_xrange)
    def strip_xrange_grad(
        p0: vec2, p1: vec2, p2: vec2, sl: vec3, ylo: scalar, yhi: scalar, adj_ret: vec2
    ):
        pass

    @wp.func_grad(edge_slopes)
    def edge_slopes_grad(p0: vec2, p1: vec2, p2: vec2, adj_ret: vec3):
        pass

    @wp.func
    def axis_range(a: scalar, b: scalar, c: scalar, grow: scalar, n: wp.int32) -> wp.vec2i:
        """Pixels whose centres lie within ``grow`` of [min(a, b, c), max(a, b, c)] on one axis
        (a triangle's box, grown), clipped to [0, n - 1]."""
        return pixel_range(wp.min(wp.min(a, b), c) - grow, wp.max(wp.max(a, b), c) + grow, n)

    @wp.func_grad(axis_range)
    def axis_range_grad(
        a: scalar, b: scalar, c: scalar, grow: scalar, n: wp.int32, adj_ret: wp.vec2i
    ):
        pass

    @wp.func
    def first_row(j0: wp.int32, band: wp.int32, nbands: wp.int32) -> wp.int32:
        """The first row >= j0 of band ``band``: rows j with j % nbands == band belong to it."""
        return j0 + ((band - j0) % nbands + nbands) % nbands

    return dict(
        pixel_range=pixel_range, strip_xrange=strip_xrange, edge_slopes=edge_slopes,
        first_row=first_row, axis_range=axis_range
    )


def _geometry(scalar) -> dict:
    """The per-pixel triangle geometry: :func:`_distances`, :func:`_softplus_table`,
    :func:`_ranges`."""
    return {**_distances(scalar), **_softplus_table(scalar), **_ranges(scalar)}


funcs = family(_geometry)
