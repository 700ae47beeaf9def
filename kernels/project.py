"""Transform and project model vertices (Warp).

For vertex v of instance b seen in view k = inst_view[b]:
``P = so3_exp(omega[b]) @ R0[b] @ v + t[b]`` (metres, camera frame: x right, y down, z forward),
``u = fx * P_x / P_z + cx``, ``v = fy * P_y / P_z + cy`` (pixels, corner-origin: pixel (i, j)
has its centre at (i + 0.5, j + 0.5)), ``depth = P_z`` with ``(fx, fy, cx, cy) = K[k]``.
``omega`` is a rotation vector (radians) applied on the left, so ``omega = 0`` gives ``R0``: the
3-vector rotation parameter for so(3) updates. Differentiable in ``t`` and ``omega``.

``rotations`` first forms R = so3_exp(omega) @ R0 once per instance (the sine and cosine per
vertex cost more than the projection); ``project`` then takes R. The launch is 2-D,
(copies, V): it writes ``copies`` identical rows of ``uv`` so that each rasterising thread owns
one row and its gradient (no two threads add into one ``.grad``).
"""

import warp as wp

from .common import family

# The depth floor of the perspective divide (metres): ``project`` divides by max(P_z, Z_FLOOR)
# and ``project_grad`` differentiates exactly that, so both read it from here.
Z_FLOOR = 1.0e-4


def _projection(scalar) -> dict:
    vec2 = wp.types.vector(2, scalar)
    vec3 = wp.types.vector(3, scalar)
    vec4 = wp.types.vector(4, scalar)
    mat33 = wp.types.matrix((3, 3), scalar)

    @wp.func
    def so3_exp(w: vec3) -> mat33:
        th2 = wp.dot(w, w)
        a = scalar(1.0) - th2 / scalar(6.0)
        b = scalar(0.5) - th2 / scalar(24.0)
        if th2 > scalar(1.0e-8):  # Taylor below: sqrt(0) has no derivative
            th = wp.sqrt(th2)
            a = wp.sin(th) / th
            b = (scalar(1.0) - wp.cos(th)) / th2
        k = mat33(scalar(0.0), -w[2], w[1], w[2], scalar(0.0), -w[0], -w[1], w[0], scalar(0.0))
        return wp.identity(3, dtype=scalar) + a * k + b * (k * k)

    @wp.kernel
    def rotations(R0: wp.array(dtype=mat33), omega: wp.array(dtype=vec3),
                  R: wp.array(dtype=mat33)):
        """R[b] = so3_exp(omega[b]) @ R0[b], once per instance (launch: B)."""
        b = wp.tid()
        R[b] = so3_exp(omega[b]) * R0[b]

    @wp.kernel
    def project(
        verts: wp.array(dtype=vec3),
        vert_inst: wp.array(dtype=wp.int32),
        inst_view: wp.array(dtype=wp.int32),
        R: wp.array(dtype=mat33),
        t: wp.array(dtype=vec3),
        K: wp.array(dtype=vec4),
        uv: wp.array2d(dtype=vec2),
        depth: wp.array(dtype=scalar),
    ):
        """Vertices to pixels with the instances' rotations R (from ``rotations``)."""
        c, v = wp.tid()
        b = vert_inst[v]
        k = K[inst_view[b]]
        p = R[b] * verts[v] + t[b]
        # A vertex at or behind the camera gets a finite (meaningless) uv; its faces are
        # inactive (depth <= znear), and the floor keeps 0 * inf out of the backward.
        zc = wp.max(p[2], scalar(Z_FLOOR))
        uv[c, v] = vec2(k[0] * p[0] / zc + k[2], k[1] * p[1] / zc + k[3])
        if c == 0:
            depth[v] = p[2]

    @wp.kernel(enable_backward=False)
    def project_grad(
        verts: wp.array(dtype=vec3),
        vert_inst: wp.array(dtype=wp.int32),
        inst_view: wp.array(dtype=wp.int32),
        R: wp.array(dtype=mat33),
        t: wp.array(dtype=vec3),
        K: wp.array(dtype=vec4),
        chunk: wp.int32,
        uv_adj: wp.array2d(dtype=vec2),
        R_adj: wp.array(dtype=mat33),
        t_adj: wp.array(dtype=vec3),
    ):
        """Adjoint of ``project`` for the pose (launch: copies x ceil(V / chunk)):
        R_adj[b] += dL/dR and t_adj[b] += dL/dt from uv_adj = dL/duv. With P = R v + t and
        z = max(P_z, Z_FLOOR): du/dP = (fx / z, 0, -fx P_x / z^2), dv/dP = (0, fy / z,
        -fy P_y / z^2) (no z terms where the floor holds), dL/dt = sum of dL/dP over the
        instance's vertices and dL/dR = sum of dL/dP v^T. A thread sums a run of ``chunk``
        vertices and adds once per instance it meets, where the generated adjoint adds per
        vertex (the vertices and the intrinsics get no gradient; depth, which only decides
        which faces are active, has none). The tests hold it equal to the generated adjoint."""
        c, n = wp.tid()
        v0 = n * chunk
        v1 = wp.min(v0 + chunk, verts.shape[0])
        b = vert_inst[v0]
        gR = mat33()
        gt = vec3()
        for v in range(v0, v1):
            bv = vert_inst[v]
            if bv != b:
                wp.atomic_add(R_adj, b, gR)
                wp.atomic_add(t_adj, b, gt)
                gR = mat33()
                gt = vec3()
                b = bv
            k = K[inst_view[b]]
            x = verts[v]
            p = R[b] * x + t[b]
            g = uv_adj[c, v]
            zc = wp.max(p[2], scalar(Z_FLOOR))
            gu = g[0] * k[0] / zc
            gv = g[1] * k[1] / zc
            gz = scalar(0.0)
            if p[2] > scalar(Z_FLOOR):
                gz = -(gu * p[0] + gv * p[1]) / zc
            gp = vec3(gu, gv, gz)
            gt += gp
            gR += wp.outer(gp, x)
        wp.atomic_add(R_adj, b, gR)
        wp.atomic_add(t_adj, b, gt)

    @wp.kernel(enable_backward=False)
    def sum_shares(uv_adj: wp.array2d(dtype=vec2)):
        """uv_adj[0, v] = sum over rows c of uv_adj[c, v] (launch: V). When every thread's
        share of the faces reads row 0 of uv (the projection ran once), the shares' adjoints,
        kept in their own rows so that concurrent threads never add into the same memory,
        sum to row 0's adjoint (the adjoint of reading one array in several places)."""
        v = wp.tid()
        a = uv_adj[0, v]
        for c in range(1, uv_adj.shape[0]):
            a += uv_adj[c, v]
        uv_adj[0, v] = a

    return dict(
        vec2=vec2,
        vec3=vec3,
        vec4=vec4,
        mat33=mat33,
        so3_exp=so3_exp,
        rotations=rotations,
        project=project,
        project_grad=project_grad,
        sum_shares=sum_shares,
    )


kernels = family(_projection)
