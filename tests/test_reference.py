"""Tests of the numpy reference rasterisers (nmr6d.reference): finite differences, hand-checked
cases and input validation. Small images (24 x 20) and meshes keep the whole file fast."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from nmr6d import reference as ref
from nmr6d.geometry import Intrinsics, euler_to_matrix, project, so3_exp, transform
from nmr6d.reference import common as ref_common
from nmr6d.reference.pose import _hat

W, H = 24, 20
K = Intrinsics(30.0, 32.0, 12.3, 9.7, W, H)


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------


def _scalar_soft(uv, z, faces, width, height, sigma, eps, znear=0.1, area_eps=1e-8):
    """Per-pixel, per-face pure-Python transcription of the formula (independent of the module)."""
    r2 = sigma * math.log((1 - eps) / eps)
    A = np.zeros((height, width))
    for j in range(height):
        for i in range(width):
            p = (i + 0.5, j + 0.5)
            logsum = 0.0
            for f in faces:
                if not all(z[k] > znear for k in f):
                    continue
                q = [uv[k] for k in f]
                ar = (q[1][0] - q[0][0]) * (q[2][1] - q[0][1]) - (q[1][1] - q[0][1]) * (
                    q[2][0] - q[0][0])
                if abs(ar) <= area_eps:
                    continue
                d2, es = math.inf, []
                for k in range(3):
                    a, b = q[k], q[(k + 1) % 3]
                    ex, ey = b[0] - a[0], b[1] - a[1]
                    wx, wy = p[0] - a[0], p[1] - a[1]
                    s = min(1.0, max(0.0, (wx * ex + wy * ey) / (ex * ex + ey * ey)))
                    d2 = min(d2, (wx - s * ex) ** 2 + (wy - s * ey) ** 2)
                    es.append(ex * wy - ey * wx)
                inside = all(e >= 0 for e in es) or all(e <= 0 for e in es)
                if not inside and d2 > r2:
                    continue
                x = d2 / sigma if inside else -d2 / sigma
                logsum -= max(x, 0.0) + math.log1p(math.exp(-abs(x)))
            A[j, i] = 1.0 - math.exp(logsum)
    return A


def _random_2d_mesh(seed: int):
    """A few overlapping triangles of both orientations, some partly off-screen."""
    rng = np.random.default_rng(seed)
    n = 9
    uv = np.stack([rng.uniform(-4, W + 4, n), rng.uniform(-4, H + 4, n)], 1)
    faces = np.array([[0, 1, 2], [2, 1, 3], [3, 4, 5], [6, 7, 8], [0, 4, 8]])
    z = rng.uniform(2.0, 6.0, n)
    return uv, z, faces


def _box_mesh(sx=0.6, sy=0.4, sz=1.0):
    """Closed box (8 vertices, 12 triangles), half sizes in metres, centred at the origin."""
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = []
    for a, b, c, d in quads:
        f += [[a, b, c], [a, c, d]]
    return v, np.array(f)


def _rel_err(a, b):
    return float(np.linalg.norm(np.ravel(a) - np.ravel(b)) / max(np.linalg.norm(np.ravel(b)),
                                                                  1e-300))


def _fd_pose(fn, t: np.ndarray, om: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Central differences of fn(t, omega) (a scalar) in t (per metre) and omega (per radian),
    step h."""
    fd_t, fd_w = np.zeros(3), np.zeros(3)
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd_t[k] = (fn(t + e, om) - fn(t - e, om)) / (2 * h)
        fd_w[k] = (fn(t, om + e) - fn(t, om - e)) / (2 * h)
    return fd_t, fd_w


def _eps_exact_r2(eps: float, r2: float) -> float:
    """A sigma with sigma * ln((1 - eps) / eps) == r2 exactly in float64 (as the module does)."""
    L = math.log((1.0 - eps) / eps)
    s = r2 / L
    for _ in range(20):
        prod = s * L
        if prod == r2:
            return s
        s = np.nextafter(s, np.inf if prod < r2 else -np.inf)
    raise AssertionError("no exact sigma found")


# ------------------------------------------------------------------------------------------
# projection and rotation derivative
# ------------------------------------------------------------------------------------------


def test_project_ref_matches_geometry():
    v, _ = _box_mesh()
    R0 = euler_to_matrix(np.array([0.2, 0.7, -3.0]))
    om = np.array([0.05, -0.1, 0.02])
    t = np.array([0.3, -0.2, 6.0])
    uv, z = ref.project_ref(v, R0, om, t, K)
    uv2, z2 = project(transform(v, so3_exp(om) @ R0, t), K)
    np.testing.assert_allclose(uv, uv2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(z, z2, rtol=0, atol=1e-12)
    P = (so3_exp(om) @ R0) @ v[0] + t
    assert uv[0, 0] == pytest.approx(K.fx * P[0] / P[2] + K.cx, abs=1e-12)
    assert uv[0, 1] == pytest.approx(K.fy * P[1] / P[2] + K.cy, abs=1e-12)


@pytest.mark.parametrize("omega", [[0.0, 0.0, 0.0], [1e-9, -2e-9, 5e-10], [1e-5, 2e-5, -1e-5],
                                   [0.3, -0.5, 0.2], [2.0, 1.5, -1.0]])
def test_so3_exp_derivative_fd(omega):
    w = np.array(omega)
    dR = ref.so3_exp_derivative(w)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (so3_exp(w + e) - so3_exp(w - e)) / (2 * h)
        np.testing.assert_allclose(dR[k], fd, rtol=0, atol=1e-8)
    if not np.any(w):
        for k in range(3):
            np.testing.assert_array_equal(dR[k], _hat(np.eye(3)[k]))


# ------------------------------------------------------------------------------------------
# soft silhouette forward
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("sigma,eps", [(0.5, 1e-4), (2.0, 1e-3)])
def test_soft_matches_scalar_transcription(seed, sigma, eps, monkeypatch):
    uv, z, faces = _random_2d_mesh(seed)
    A_ref = _scalar_soft(uv, z, faces, W, H, sigma, eps)
    A = ref.soft_silhouette_ref(uv, z, faces, W, H, sigma=sigma, eps=eps)
    np.testing.assert_allclose(A, A_ref, rtol=0, atol=1e-13)
    monkeypatch.setattr(ref_common, "_PAIR_BUDGET", 37)  # force many pixel and face chunks
    A2, L2 = ref.soft_silhouette_ref(uv, z, faces, W, H, sigma=sigma, eps=eps, return_logsum=True)
    np.testing.assert_allclose(A2, A, rtol=0, atol=1e-15)
    np.testing.assert_allclose(A2, -np.expm1(L2), rtol=0, atol=0)
    assert A.shape == (H, W) and A.dtype == np.float64


def test_big_square_inside_edge_and_far_pixel():
    # Square [2.5, 17.5]^2 as two triangles; the shared diagonal u = v runs through pixel centres.
    uv = np.array([[2.5, 2.5], [17.5, 2.5], [17.5, 17.5], [2.5, 17.5]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    z = np.full(4, 5.0)
    A = ref.soft_silhouette_ref(uv, z, faces, W, H)
    # pixel (col 14, row 6) = (14.5, 6.5): inside face 0, nearest edge u = 17.5 at d2 = 9;
    # face 1 is 5.66 px away (d2 = 32 > r2 = 4.6): dropped. A = sigmoid(9 / 0.5).
    assert A[6, 14] == pytest.approx(1.0 / (1.0 + math.exp(-18.0)), abs=1e-15)
    assert A[6, 14] > 1 - 1e-7
    # on the internal diagonal both faces have d2 = 0: D = 1/2 each, A = 1 - 1/4 (the dip).
    assert A[10, 10] == pytest.approx(0.75, abs=1e-15)
    # on the outer edge (away from corners): one face at d2 = 0, A = 1/2.
    assert A[12, 2] == pytest.approx(0.5, abs=1e-15)  # pixel centre (2.5, 12.5) on u = 2.5
    # near the outer edge the other face is within r: (2.5, 5.5) is 2.12 px from the diagonal
    assert A[5, 2] == pytest.approx(1 - 0.5 * (1 - 1 / (1 + math.exp(9.0))), abs=1e-15)
    # far pixel: exactly zero (cut-off).
    assert A[0, 23] == 0.0 and A[19, 23] == 0.0
    assert np.all((A >= 0) & (A <= 1))


def test_pixel_exactly_at_cutoff_radius():
    eps = 1e-4
    sigma = _eps_exact_r2(eps, 4.0)  # r2 == 4.0 exactly, r = 2 px
    assert ref.cutoff_r2(sigma, eps) == 4.0
    # Triangle off-screen to the upper left; its vertex (-1.5, 0.5) is exactly 2 px from the
    # centre (0.5, 0.5) of pixel (0, 0); every other pixel centre is further than 2 px.
    uv = np.array([[-1.5, 0.5], [-1.5, -10.0], [-30.0, -5.0]])
    faces = np.array([[0, 1, 2]])
    z = np.full(3, 4.0)
    A = ref.soft_silhouette_ref(uv, z, faces, W, H, sigma=sigma, eps=eps)
    # d2 == r2 is kept: D = sigmoid(-r2 / sigma) = eps.
    assert A[0, 0] == pytest.approx(eps, rel=1e-9)
    A_masked = A.copy()
    A_masked[0, 0] = 0.0
    assert np.all(A_masked == 0.0)
    # just beyond r: dropped, the image is all zero.
    uv2 = uv.copy()
    uv2[0, 0] = np.nextafter(-1.5, -np.inf) - 1e-12
    assert np.all(ref.soft_silhouette_ref(uv2, z, faces, W, H, sigma=sigma, eps=eps) == 0.0)


def test_mesh_behind_camera_all_zero_no_nan():
    v, f = _box_mesh()
    t = np.array([0.0, 0.0, -5.0])
    mask = np.zeros((H, W))
    mask[5:15, 6:18] = 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        A = ref.render_soft_ref(v, f, np.eye(3), np.zeros(3), t, K)
        assert np.all(A == 0.0)
        gt, gw = ref.render_soft_ref_vjp(v, f, np.eye(3), np.zeros(3), t, K, np.ones((H, W)))
        assert np.all(gt == 0.0) and np.all(gw == 0.0)
        loss, gt, gw = ref.loss_and_grad_ref(v, f, np.eye(3), np.array([0.1, 0.2, 0.3]), t, K,
                                             mask)
        assert loss == 0.0 and np.all(gt == 0.0) and np.all(gw == 0.0)
        # a vertex exactly on the camera plane (uv = inf/NaN) is just as harmless
        v2 = v.copy()
        v2[0] = [0.0, 0.0, 5.0]  # z = 0 after t
        uv, z = ref.project_ref(v2, np.eye(3), np.zeros(3), t, K)
        assert z[0] == 0.0
        assert np.all(ref.soft_silhouette_ref(uv, z, f, W, H) == 0.0)
        gt, gw = ref.render_soft_ref_vjp(v2, f, np.eye(3), np.zeros(3), t, K, np.ones((H, W)))
        assert np.all(np.isfinite(gt)) and np.all(gt == 0.0) and np.all(gw == 0.0)


def test_near_plane_crossing_face_dropped():
    uv = np.array([[2.0, 2.0], [20.0, 3.0], [10.0, 18.0]])
    z_ok = np.array([1.0, 1.0, 1.0])
    z_near = np.array([1.0, 1.0, 0.05])  # one vertex in front of the camera but inside znear
    assert ref.soft_silhouette_ref(uv, z_ok, np.array([[0, 1, 2]]), W, H).max() > 0.99
    assert np.all(ref.soft_silhouette_ref(uv, z_near, np.array([[0, 1, 2]]), W, H) == 0.0)
    assert np.all(ref.soft_silhouette_ref(uv, z_near, np.array([[0, 1, 2]]), W, H,
                                          znear=0.01) == ref.soft_silhouette_ref(
        uv, z_ok, np.array([[0, 1, 2]]), W, H))


def test_degenerate_face_contributes_nothing():
    uv, z, faces = _random_2d_mesh(3)
    # collinear vertices (zero area) and a face with a repeated vertex
    uv = np.vstack([uv, [[1.0, 1.0], [10.0, 7.0], [19.0, 13.0]]])
    z = np.concatenate([z, [3.0, 3.0, 3.0]])
    deg = np.array([[9, 10, 11], [2, 2, 5]])
    faces2 = np.vstack([faces, deg])
    act = ref.active_faces_ref(uv, z, faces2)
    assert act[:len(faces)].all() and not act[len(faces):].any()
    A1 = ref.soft_silhouette_ref(uv, z, faces, W, H)
    A2 = ref.soft_silhouette_ref(uv, z, faces2, W, H)
    np.testing.assert_array_equal(A1, A2)
    g = np.random.default_rng(0).normal(size=(H, W))
    np.testing.assert_array_equal(ref.soft_silhouette_ref_vjp(uv, z, faces, W, H, g),
                                  ref.soft_silhouette_ref_vjp(uv, z, faces2, W, H, g))
    # only the degenerate faces: all zero
    assert np.all(ref.soft_silhouette_ref(uv, z, deg, W, H) == 0.0)


def test_face_partly_off_screen():
    uv = np.array([[-10.0, 5.0], [12.0, -8.0], [15.0, 30.0]])
    z = np.full(3, 3.0)
    faces = np.array([[0, 1, 2]])
    A = ref.soft_silhouette_ref(uv, z, faces, W, H)
    np.testing.assert_allclose(A, _scalar_soft(uv, z, faces, W, H, 0.5, 1e-4), atol=1e-14,
                               rtol=0)
    assert A[0, 1] > 0.99 and A[10, 5] > 0.99  # covered top row / interior
    assert A[19, 0] == 0.0 and A[0, 23] == 0.0 and A[19, 23] == 0.0  # outside, beyond r
    assert not np.any(np.signbit(A))  # no negative zeros
    # wholly off-screen (further than r from the image): nothing
    assert np.all(ref.soft_silhouette_ref(uv + [-40.0, 0.0], z, faces, W, H) == 0.0)


# ------------------------------------------------------------------------------------------
# gradients
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("sigma", [0.5, 2.0])
def test_soft_vjp_vs_finite_differences(seed, sigma):
    uv, z, faces = _random_2d_mesh(seed)
    eps = 1e-12
    g = np.random.default_rng(100 + seed).normal(size=(H, W))
    grad = ref.soft_silhouette_ref_vjp(uv, z, faces, W, H, g, sigma, eps)
    h = 1e-6
    fd = np.zeros_like(uv)
    for n in range(uv.shape[0]):
        for c in range(2):
            up, dn = uv.copy(), uv.copy()
            up[n, c] += h
            dn[n, c] -= h
            fp = np.sum(g * ref.soft_silhouette_ref(up, z, faces, W, H, sigma, eps))
            fm = np.sum(g * ref.soft_silhouette_ref(dn, z, faces, W, H, sigma, eps))
            fd[n, c] = (fp - fm) / (2 * h)
    assert np.linalg.norm(fd) > 1.0  # a meaningful gradient
    assert _rel_err(grad, fd) < 1e-6


def test_soft_vjp_chunking_invariant(monkeypatch):
    uv, z, faces = _random_2d_mesh(4)
    g = np.random.default_rng(7).normal(size=(H, W))
    g1 = ref.soft_silhouette_ref_vjp(uv, z, faces, W, H, g)
    monkeypatch.setattr(ref_common, "_PAIR_BUDGET", 53)
    g2 = ref.soft_silhouette_ref_vjp(uv, z, faces, W, H, g)
    np.testing.assert_allclose(g1, g2, rtol=1e-12, atol=1e-13)


def _posed_box():
    v, f = _box_mesh(0.5, 0.35, 0.9)
    R0 = euler_to_matrix(np.array([0.25, 0.6, -2.9]))
    t = np.array([0.15, -0.1, 6.0])
    return v, f, R0, t


@pytest.mark.parametrize("omega", [[0.0, 0.0, 0.0], [0.12, -0.31, 0.2]])
def test_render_soft_vjp_vs_finite_differences(omega):
    v, f, R0, t = _posed_box()
    om = np.array(omega)
    eps = 1e-12
    g = np.random.default_rng(5).normal(size=(H, W))
    gt, gw = ref.render_soft_ref_vjp(v, f, R0, om, t, K, g, eps=eps)

    def fn(tt, ww):
        return np.sum(g * ref.render_soft_ref(v, f, R0, ww, tt, K, eps=eps))

    h = 1e-6
    fd_t, fd_w = _fd_pose(fn, t, om, h)
    assert np.linalg.norm(fd_t) > 1.0 and np.linalg.norm(fd_w) > 1.0
    assert _rel_err(gt, fd_t) < 1e-6
    assert _rel_err(gw, fd_w) < 1e-6


def test_render_soft_vjp_mesh_straddling_near_plane():
    # box from z = -0.1 to 1.9 m: faces with a vertex at z <= znear are dropped, no NaN, and the
    # gradient of what is left still matches finite differences
    v, f = _box_mesh(0.05, 0.04, 1.0)
    R0, om, t = np.eye(3), np.array([0.01, -0.02, 0.015]), np.array([0.01, 0.02, 0.9])
    eps = 1e-12
    uv, z = ref.project_ref(v, R0, om, t, K)
    act = ref.active_faces_ref(uv, z, f)
    assert 0 < act.sum() < len(f)
    g = np.random.default_rng(9).normal(size=(H, W))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gt, gw = ref.render_soft_ref_vjp(v, f, R0, om, t, K, g, eps=eps)

    def fn(tt, ww):
        return np.sum(g * ref.render_soft_ref(v, f, R0, ww, tt, K, eps=eps))

    h = 1e-7
    fd_t, fd_w = _fd_pose(fn, t, om, h)
    assert np.linalg.norm(fd_t) > 1.0
    assert _rel_err(gt, fd_t) < 1e-6 and _rel_err(gw, fd_w) < 1e-6


def test_soft_iou_and_grad():
    rng = np.random.default_rng(11)
    A = rng.uniform(0.05, 0.95, (H, W))
    M = (rng.uniform(size=(H, W)) > 0.5).astype(float)
    M[0, :5] = 0.3  # soft target values too
    w = rng.uniform(0.2, 2.0, (H, W))
    # hand values
    assert ref.soft_iou_ref(M, M) < 1.0  # soft target values: IoU(M, M) = 1 only if binary
    Mb = (M > 0.5).astype(float)
    assert ref.soft_iou_ref(Mb, Mb) == 1.0
    assert ref.soft_iou_ref(Mb, 1.0 - Mb) == 0.0
    assert ref.soft_iou_ref(np.zeros((H, W)), np.zeros((H, W))) == 0.0
    assert np.all(ref.soft_iou_ref_grad(np.zeros((H, W)), np.zeros((H, W))) == 0.0)
    assert ref.soft_iou_ref(A, M, w) == pytest.approx(
        np.sum(w * A * M) / np.sum(w * (A + M - A * M)), rel=1e-14)
    for ww in (None, w):
        grad = ref.soft_iou_ref_grad(A, M, ww)
        fd = np.zeros_like(A)
        h = 1e-6
        for j in range(H):
            for i in range(W):
                up, dn = A.copy(), A.copy()
                up[j, i] += h
                dn[j, i] -= h
                fd[j, i] = (ref.soft_iou_ref(up, M, ww) - ref.soft_iou_ref(dn, M, ww)) / (2 * h)
        assert _rel_err(grad, fd) < 1e-7


def test_loss_and_grad_vs_finite_differences():
    v, f, R0, t = _posed_box()
    om = np.array([0.05, 0.1, -0.07])
    eps = 1e-12
    mask = ref.render_soft_ref(v, f, R0, np.zeros(3), t + [0.2, 0.1, 0.3], K) > 0.5
    mask = mask.astype(float)
    weight = np.ones((H, W))
    weight[:, :4] = 0.0
    loss, gt, gw = ref.loss_and_grad_ref(v, f, R0, om, t, K, mask, weight, eps=eps)
    A = ref.render_soft_ref(v, f, R0, om, t, K, eps=eps)
    assert loss == pytest.approx(-ref.soft_iou_ref(A, mask, weight), abs=1e-15)
    assert -1.0 < loss < 0.0

    def fn(tt, ww):
        return ref.loss_and_grad_ref(v, f, R0, ww, tt, K, mask, weight, eps=eps)[0]

    h = 1e-6
    fd_t, fd_w = _fd_pose(fn, t, om, h)
    assert _rel_err(gt, fd_t) < 1e-6
    assert _rel_err(gw, fd_w) < 1e-6


# ------------------------------------------------------------------------------------------
# hard raster
# ------------------------------------------------------------------------------------------


def _square(half: float, n_tri_offset: int = 0):
    v = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]]) + n_tri_offset
    return v, f


def test_hard_raster_nearer_square_wins_and_depth():
    v, f = _square(1.0)
    I3 = np.eye(3)
    far = (v, f, I3, np.array([0.0, 0.0, 8.0]))  # instance 0, faces 0-1
    near = (v * 0.5, f, I3, np.array([0.0, 0.0, 5.0]))  # instance 1, faces 2-3
    depth, fid, iid = ref.hard_raster_ref([far, near], K)
    assert depth.shape == (H, W) and fid.dtype == np.int32 and iid.dtype == np.int32
    # near square: |u - cx| < 0.5 * 30 / 5 = 3 px; far square: < 30 / 8 = 3.75 px (fx), so the
    # centre pixel sees the near one, a pixel 3.3 px right of cx only the far one.
    j, i = 9, 12  # centre (12.5, 9.5) near (cx, cy) = (12.3, 9.7)
    assert iid[j, i] == 1 and fid[j, i] in (2, 3) and depth[j, i] == pytest.approx(5.0, abs=1e-12)
    jj, ii = 9, 15  # centre u = 15.5: 3.2 px from cx
    assert iid[jj, ii] == 0 and fid[jj, ii] in (0, 1)
    assert depth[jj, ii] == pytest.approx(8.0, abs=1e-12)
    # empty pixels
    assert np.isinf(depth[0, 0]) and fid[0, 0] == -1 and iid[0, 0] == -1
    # order of the instances does not matter for the visible depth
    depth2, _, iid2 = ref.hard_raster_ref([near, far], K)
    np.testing.assert_array_equal(depth2, depth)
    np.testing.assert_array_equal(iid2[iid >= 0], 1 - iid[iid >= 0])


def test_hard_raster_tilted_plane_depth():
    v, f = _square(1.5)
    R = euler_to_matrix(np.array([0.4, -0.5, 0.1]))
    t = np.array([0.2, -0.1, 6.0])
    depth, fid, _ = ref.hard_raster_ref([(v, f, R, t)], K)
    n = R[:, 2]  # plane normal (model z) in the camera frame; plane: n . P = n . t
    jj, ii = np.nonzero(fid >= 0)
    assert jj.size > 30
    ray = np.stack([(ii + 0.5 - K.cx) / K.fx, (jj + 0.5 - K.cy) / K.fy, np.ones(jj.size)], 1)
    z_plane = (n @ t) / (ray @ n)
    np.testing.assert_allclose(depth[jj, ii], z_plane, rtol=1e-12, atol=0)
    # coverage equals the inside test of the projected quad's triangles
    uv, z = project(transform(v, R, t), K)
    A = ref.soft_silhouette_ref(uv, z, f, W, H)
    assert np.all(A[fid >= 0] >= 0.5 - 1e-12)  # inside pairs have D >= 1/2


def test_hard_raster_ties_to_lower_face_index():
    v, f = _square(1.0)
    I3 = np.eye(3)
    t = np.array([0.0, 0.0, 6.0])
    K2 = Intrinsics(30.0, 30.0, 12.0, 10.0, W, H)  # corners project exactly to (7|17, 5|15)
    # the same square twice in one mesh (faces 0-1 and 2-3) and once more as a second instance
    f_dup = np.vstack([f, f])
    depth, fid, iid = ref.hard_raster_ref([(v, f_dup, I3, t), (v, f[::-1], I3, t)], K2)
    covered = fid >= 0
    assert covered.sum() == 100  # pixel centres (7.5 .. 16.5) x (5.5 .. 14.5)
    assert np.all(np.isin(fid[covered], [0, 1])) and np.all(iid[covered] == 0)
    np.testing.assert_allclose(depth[covered], 6.0, rtol=1e-15)
    # pixel centres on the shared diagonal (i - j = 2) are covered by both faces (inclusive
    # edges): the lower index wins
    d0, _, _ = ref.hard_raster_ref([(v, f[:1], I3, t)], K2)
    d1, _, _ = ref.hard_raster_ref([(v, f[1:], I3, t)], K2)
    both = np.isfinite(d0) & np.isfinite(d1)
    jj, ii = np.nonzero(both)
    assert jj.size == 10 and np.all(ii - jj == 2)
    assert np.all(fid[both] == 0)
    # swapping the two faces swaps the winner on the diagonal
    _, fid2, _ = ref.hard_raster_ref([(v, f[::-1], I3, t)], K2)
    assert np.all(fid2[both] == 0) and np.all(fid2[np.isfinite(d0) & ~both] == 1)


def test_hard_raster_behind_camera_and_empty_list():
    v, f = _square(1.0)
    depth, fid, iid = ref.hard_raster_ref([(v, f, np.eye(3), np.array([0.0, 0.0, -3.0]))], K)
    assert np.all(np.isinf(depth)) and np.all(fid == -1) and np.all(iid == -1)
    depth, fid, iid = ref.hard_raster_ref([], K)
    assert np.all(np.isinf(depth)) and np.all(fid == -1)


# ------------------------------------------------------------------------------------------
# validation
# ------------------------------------------------------------------------------------------


class _BadK:
    fx, fy, cx, cy, width, height = -1.0, 30.0, 12.0, 10.0, W, H


def _good():
    v, f = _box_mesh()
    return dict(verts=v, faces=f, R0=np.eye(3), omega=np.zeros(3), t=np.array([0, 0, 5.0]), K=K)


@pytest.mark.parametrize("key,value,match", [
    ("verts", np.array([[0.0, np.nan, 1.0]] * 8), "verts"),
    ("verts", np.zeros((0, 3)), "verts"),
    ("faces", np.zeros((0, 3), dtype=int), "faces"),
    ("faces", np.array([[0, 1, 8]]), "faces"),
    ("faces", np.array([[0, -1, 2]]), "faces"),
    ("faces", np.array([[0.0, 1.0, 2.0]]), "faces"),
    ("R0", np.full((3, 3), np.inf), "R0"),
    ("R0", 2 * np.eye(3), "R0"),
    ("omega", np.array([0.0, np.nan, 0.0]), "omega"),
    ("t", np.array([0.0, 0.0, np.inf]), "t"),
    ("K", _BadK(), "K.fx"),
])
def test_bad_inputs_name_the_argument(key, value, match):
    kw = _good()
    kw[key] = value
    with pytest.raises(ValueError, match=match):
        ref.render_soft_ref(**kw)
    with pytest.raises(ValueError, match=match):
        ref.render_soft_ref_vjp(**kw, grad_A=np.ones((H, W)))


@pytest.mark.parametrize("kw,match", [
    (dict(sigma=0.0), "sigma"), (dict(sigma=-1.0), "sigma"), (dict(sigma=np.nan), "sigma"),
    (dict(eps=0.0), "eps"), (dict(eps=0.5), "eps"), (dict(eps=1.2), "eps"),
    (dict(znear=0.0), "znear"), (dict(area_eps=-1.0), "area_eps"),
])
def test_bad_parameters(kw, match):
    uv, z, faces = _random_2d_mesh(0)
    with pytest.raises(ValueError, match=match):
        ref.soft_silhouette_ref(uv, z, faces, W, H, **kw)
    with pytest.raises(ValueError, match=match):
        ref.render_soft_ref(**_good(), **kw)


def test_bad_soft_and_iou_and_raster_inputs():
    uv, z, faces = _random_2d_mesh(0)
    bad_uv = uv.copy()
    bad_uv[0, 0] = np.nan
    with pytest.raises(ValueError, match="uv"):
        ref.soft_silhouette_ref(bad_uv, z, faces, W, H)
    with pytest.raises(ValueError, match="z"):
        ref.soft_silhouette_ref(uv, np.where(np.arange(len(z)) == 0, np.nan, z), faces, W, H)
    with pytest.raises(ValueError, match="width"):
        ref.soft_silhouette_ref(uv, z, faces, 0, H)
    with pytest.raises(ValueError, match="grad_A"):
        ref.soft_silhouette_ref_vjp(uv, z, faces, W, H, np.ones((H + 1, W)))
    A = np.full((H, W), 0.5)
    with pytest.raises(ValueError, match="M"):
        ref.soft_iou_ref(A, np.full((H, W), 2.0))
    with pytest.raises(ValueError, match="w"):
        ref.soft_iou_ref(A, A, -np.ones((H, W)))
    with pytest.raises(ValueError, match="mask"):
        ref.loss_and_grad_ref(**_good(), mask=np.ones((H, W + 1)))
    v, f = _square(1.0)
    with pytest.raises(ValueError, match=r"instances\[1\] verts"):
        ref.hard_raster_ref([(v, f, np.eye(3), np.array([0, 0, 5.0])),
                             (v * np.nan, f, np.eye(3), np.array([0, 0, 5.0]))], K)
    with pytest.raises(ValueError, match=r"instances\[0\] R"):
        ref.hard_raster_ref([(v, f, np.zeros((3, 3)), np.array([0, 0, 5.0]))], K)
    with pytest.raises(ValueError, match=r"instances\[0\] t"):
        ref.hard_raster_ref([(v, f, np.eye(3), np.array([0, np.nan, 5.0]))], K)
    with pytest.raises(ValueError, match="K.fx"):
        ref.hard_raster_ref([(v, f, np.eye(3), np.array([0, 0, 5.0]))], _BadK())
