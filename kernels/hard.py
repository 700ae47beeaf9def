"""Hard z-buffer rasteriser (Warp): depth, face id and instance id per pixel.

Many instances render into the same view at once, so cars occlude each other. A pixel centre is
covered by an active face when it lies inside or on it (no back-face culling); its depth is the
perspective-correct ``1 / z = sum_k l_k / z_k`` with ``l_k`` the screen barycentrics. The smallest
depth wins; ties go to the smaller face index. Two passes (depth by ``atomic_min``, then the face
id of the winning depth) keep this deterministic. As in ``soft``, a launch takes one band of rows
so concurrent launches write disjoint pixels. Not differentiable (it is for masks and IoU).

``cover`` is the coverage alone (one pass, no depth): a pixel is 1 when an active face of an
instance rendered into its view covers it, by the same rule, over the same pixels, as
``zpass``. Where each view shows one instance (the refiner's native IoU: every car alone in its
window) that is exactly where ``finish`` gives that instance.
"""

import warp as wp

from .common import ViewLayout, family, funcs

NO_FACE = 2147483647  # fid before resolution: larger than any face index


def _zbuffer(scalar) -> dict:
    fn = funcs(scalar)
    vec2 = fn.vec2
    vec3 = fn.vec3

    @wp.func
    def face_depth_coeffs(
        p0: vec2, p1: vec2, p2: vec2, z0: scalar, z1: scalar, z2: scalar
    ) -> vec3:
        """1 / z at a pixel centre p is affine in q = p - p0: a + b * q_x + c * q_y (the
        screen barycentrics l1 = (q x e2) / A, l2 = (e1 x q) / A weight 1/z1 - 1/z0 and
        1/z2 - 1/z0; e_k = p_k - p0, A = e1 x e2). (a, b, c) once per face: one division per
        pixel instead of five; relative to p0 so that no large products cancel."""
        e1 = p1 - p0
        e2 = p2 - p0
        ia = scalar(1.0) / fn.cross2(e1, e2)
        iz0 = scalar(1.0) / z0
        d1 = (scalar(1.0) / z1 - iz0) * ia
        d2 = (scalar(1.0) / z2 - iz0) * ia
        return vec3(iz0, e2[1] * d1 - e1[1] * d2, e1[0] * d2 - e2[0] * d1)

    @wp.kernel(enable_backward=False)
    def zpass(
        uv: wp.array(dtype=vec2),
        depth: wp.array(dtype=scalar),
        faces: wp.array(dtype=wp.vec3i),
        face_view: wp.array(dtype=wp.int32),
        views: ViewLayout,
        znear: scalar,
        area_eps: scalar,
        band: wp.int32,
        nbands: wp.int32,
        resolve: wp.int32,
        zbuf: wp.array(dtype=scalar),
        fid: wp.array(dtype=wp.int32),
    ):
        """resolve == 0: zbuf = min depth. resolve == 1: fid = min face index at that depth."""
        f = wp.tid()
        idx = faces[f]
        p0 = uv[idx[0]]
        p1 = uv[idx[1]]
        p2 = uv[idx[2]]
        z0 = depth[idx[0]]
        z1 = depth[idx[1]]
        z2 = depth[idx[2]]
        if not fn.face_active(z0, z1, z2, p0, p1, p2, znear, area_eps):
            return
        k = face_view[f]
        w = views.w[k]
        off = views.off[k]
        jr = fn.axis_range(p0[1], p1[1], p2[1], scalar(0.0), views.h[k])
        ir = fn.axis_range(p0[0], p1[0], p2[0], scalar(0.0), w)
        if jr[0] > jr[1] or ir[0] > ir[1]:
            return
        # a narrow box (most faces of a car are a few pixels) is scanned whole; wider ones
        # clip each row to the triangle's span
        narrow = ir[1] - ir[0] < 4
        sl = vec3()
        if not narrow:
            sl = fn.edge_slopes(p0, p1, p2)
        dz = face_depth_coeffs(p0, p1, p2, z0, z1, z2)
        # (while loops: Warp's stepped range() cost up to a seventh of this kernel on the
        # CPU, measured; and with one band no integer modulo per face)
        j = jr[0]
        if nbands > 1:
            j = fn.first_row(jr[0], band, nbands)
        while j <= jr[1]:
            py = scalar(j) + scalar(0.5)
            span = ir
            if not narrow:
                xs = fn.strip_xrange(p0, p1, p2, sl, py, py)  # the triangle's span on this row
                span = fn.pixel_range(xs[0], xs[1], w)
            i = span[0]
            while i <= span[1]:
                p = vec2(scalar(i) + scalar(0.5), py)
                if fn.tri_inside(p, p0, p1, p2):
                    pix = off + j * w + i
                    q = p - p0
                    zp = scalar(1.0) / (dz[0] + dz[1] * q[0] + dz[2] * q[1])
                    if resolve == 0:
                        wp.atomic_min(zbuf, pix, zp)
                    elif zp == zbuf[pix]:
                        wp.atomic_min(fid, pix, f)
                i += 1
            j += nbands

    @wp.kernel(enable_backward=False)
    def cover(
        uv: wp.array(dtype=vec2),
        depth: wp.array(dtype=scalar),
        faces: wp.array(dtype=wp.vec3i),
        face_view: wp.array(dtype=wp.int32),
        views: ViewLayout,
        znear: scalar,
        area_eps: scalar,
        band: wp.int32,
        nbands: wp.int32,
        covered: wp.array(dtype=wp.int32),
    ):
        """covered = 1 where an active face covers the pixel centre (``zpass``'s faces, rows and
        spans; every writer writes the same 1, so the order does not matter)."""
        f = wp.tid()
        idx = faces[f]
        p0 = uv[idx[0]]
        p1 = uv[idx[1]]
        p2 = uv[idx[2]]
        k = face_view[f]
        w = views.w[k]
        # the box first: most of a car's faces at its native resolution hold no pixel centre
        # (six in ten in the refiner's windows), and this test is the cheapest; the same
        # faces pass all three tests in any order
        ir = fn.axis_range(p0[0], p1[0], p2[0], scalar(0.0), w)
        if ir[0] > ir[1]:
            return
        jr = fn.axis_range(p0[1], p1[1], p2[1], scalar(0.0), views.h[k])
        if jr[0] > jr[1]:
            return
        if not fn.face_active(depth[idx[0]], depth[idx[1]], depth[idx[2]], p0, p1, p2, znear,
                              area_eps):
            return
        off = views.off[k]
        narrow = ir[1] - ir[0] < 4
        sl = vec3()
        if not narrow:
            sl = fn.edge_slopes(p0, p1, p2)
        j = jr[0]
        if nbands > 1:  # (as in zpass)
            j = fn.first_row(jr[0], band, nbands)
        while j <= jr[1]:
            py = scalar(j) + scalar(0.5)
            span = ir
            if not narrow:
                xs = fn.strip_xrange(p0, p1, p2, sl, py, py)
                span = fn.pixel_range(xs[0], xs[1], w)
            i = span[0]
            while i <= span[1]:
                pix = off + j * w + i
                # (a covered pixel stays covered: its inside test can be skipped)
                if covered[pix] == 0:
                    if fn.tri_inside(vec2(scalar(i) + scalar(0.5), py), p0, p1, p2):
                        covered[pix] = 1
                i += 1
            j += nbands

    @wp.kernel(enable_backward=False)
    def finish(
        fid: wp.array(dtype=wp.int32),
        face_inst: wp.array(dtype=wp.int32),
        zbuf: wp.array(dtype=scalar),
        inst: wp.array(dtype=wp.int32),
    ):
        """Empty pixels: fid = inst = -1, depth = +inf; else inst = face_inst[fid]."""
        p = wp.tid()
        f = fid[p]
        if f == NO_FACE:
            fid[p] = -1
            inst[p] = -1
            zbuf[p] = scalar(wp.inf)
        else:
            inst[p] = face_inst[f]

    return dict(zpass=zpass, cover=cover, finish=finish)


kernels = family(_zbuffer)
