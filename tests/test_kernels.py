"""Warp kernels against the numpy reference and finite differences.

Forward checks are in float32 against the float64 reference (to 1e-5); gradient checks run
the float64 kernels against central finite differences of the float64 reference with the
cut-off made negligible (eps = 1e-12: the cut-off itself makes the loss jump by about eps).
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

import kernels
from kernels import common
from nmr6d import reference as ref
from nmr6d.corpus import generate_model
from nmr6d.geometry import Intrinsics, euler_to_matrix, so3_exp
from nmr6d.render import (
    HardCover,
    MeshBatch,
    RasterSettings,
    ViewSet,
    hard_cover,
    hard_rasterize,
    silhouette_image,
)
from nmr6d.render.launch import run_bands
from nmr6d.render.soft import row_bands
from nmr6d.render.variants import rasterizer


def random_mesh(seed: int, n_verts: int = 40, n_faces: int = 30, spread: float = 0.6):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n_verts, 3)) * spread
    f = rng.integers(0, n_verts, size=(n_faces * 2, 3))
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])][:n_faces]
    return v, f.astype(np.int32)


def car_mesh(model_id: int = 20):
    m = generate_model(model_id)
    return m.pose_vertices(), m.faces


CAR_R = euler_to_matrix(np.array([0.15, 0.5, np.pi]))
CAR_T = np.array([0.1, 0.3, 9.0])
SMALL_K = Intrinsics(60.0, 60.0, 24.0, 20.0, 48, 40)
CAR_K = Intrinsics(230.0, 230.0, 24.0, 16.0, 48, 32)


def warp_silhouette(v, f, R, t, K, omega=None, **kw) -> np.ndarray:
    return silhouette_image(v, f, R, t, K, RasterSettings(**kw), omega=omega)


def ref_silhouette(v, f, R, t, K, omega=None, eps=1e-4, sigma=0.5) -> np.ndarray:
    om = np.zeros(3) if omega is None else np.asarray(omega)
    return ref.render_soft_ref(v, f, R, om, t, K, sigma=sigma, eps=eps)


# --- forward ---------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("skip_radius", [0.0, 0.75])
def test_forward_matches_reference_random(seed, skip_radius):
    v, f = random_mesh(seed)
    t = np.array([0.05, -0.1, 5.0])
    # eps 1e-6: the deep-interior skip (with the forward bound pass) is exact to within eps
    A = warp_silhouette(v, f, np.eye(3), t, SMALL_K, eps=1e-6, skip_radius=skip_radius)
    R = ref_silhouette(v, f, np.eye(3), t, SMALL_K, eps=1e-6)
    assert R.max() > 0.9 and R.min() < 0.1  # a real silhouette, not an empty image
    np.testing.assert_allclose(A, R, atol=1e-5, rtol=0)


def test_forward_matches_reference_car():
    v, f = car_mesh()
    A = warp_silhouette(v, f, CAR_R, CAR_T, CAR_K, eps=1e-6)
    R = ref_silhouette(v, f, CAR_R, CAR_T, CAR_K, eps=1e-6)
    assert (R > 0.5).mean() > 0.2
    np.testing.assert_allclose(A, R, atol=1e-5, rtol=0)


def test_forward_default_cutoff_within_eps():
    """With the default cut-off the kernel equals the reference with the same cut-off."""
    v, f = random_mesh(3)
    t = np.array([0.0, 0.0, 4.0])
    A = warp_silhouette(v, f, np.eye(3), t, SMALL_K, interior_skip=True)
    R = ref_silhouette(v, f, np.eye(3), t, SMALL_K, eps=1e-4)
    np.testing.assert_allclose(A, R, atol=1e-4 + 1e-5, rtol=0)


def test_run_bands_runs_every_share_and_reraises():
    """run_bands runs each share once, share 0 on the calling thread and the others on
    other threads, and re-raises a share's exception only after every share has ended."""
    import threading
    import time

    for n in (1, 2, 3):
        seen: dict[int, int] = {}
        run_bands(n, lambda k, seen=seen: seen.setdefault(k, threading.get_ident()))
        assert sorted(seen) == list(range(n))
        assert seen[0] == threading.get_ident()
        assert all(seen[k] != seen[0] for k in range(1, n))
    ended = []

    def fails(k: int) -> None:
        if k == 1:
            raise KeyError("share 1")
        time.sleep(0.05)
        ended.append(k)

    with pytest.raises(KeyError, match="share 1"):
        run_bands(3, fails)
    assert sorted(ended) == [0, 2]


_FIRST_LAUNCHES = """
import sys, threading
import warp as wp
import kernels
kernels.init()
kernels.load("cpu")
from kernels import soft
ks = soft.kernels(wp.float32)
n = 1 << 16
trans = wp.ones(n, dtype=wp.float32)  # transmittance 1: nothing covered, A = 0
outs = [[wp.zeros(n, dtype=wp.float32) for _ in range(2)] for _ in range(2)]
barrier = threading.Barrier(2)

def first_launch(k):
    barrier.wait()
    wp.launch(ks.alpha_rec, dim=n, inputs=[trans, 1e-4], outputs=outs[k],
              record_cmd=True).launch()

threads = [threading.Thread(target=first_launch, args=(k,)) for k in range(2)]
for th in threads:
    th.start()
for th in threads:
    th.join()
print("ok", float(outs[0][0].numpy().sum() + outs[1][0].numpy().sum()))
"""


def test_two_threads_first_launches_after_load():
    """After kernels.load, two threads may make a module's first (recorded) launches at the
    same moment. Without it this exact script segfaulted in Warp's lazy module load on every
    run here (the soft rasteriser's band threads did this until it loaded modules first).
    A fresh process, so the module is not loaded yet."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root))
    run = subprocess.run([sys.executable, "-c", _FIRST_LAUNCHES], capture_output=True,
                         text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.split() == ["ok", "0.0"]


def test_threads_give_identical_results():
    v, f = car_mesh(50)
    rs = []
    for th in (1, 2, 3):
        rast = rasterizer(MeshBatch.pack([(v, f)]), RasterSettings(threads=th))
        views = ViewSet([CAR_K])
        out = rast.forward([CAR_R], None, [CAR_T], views)
        A = out.alpha.numpy().copy()
        gt, go = rast.backward(out, np.linspace(-1, 1, views.n_pixels))
        rs.append((A, gt.numpy().copy(), go.numpy().copy()))
    for A, gt, go in rs[1:]:
        # each pixel is one band's, its factors multiplied in face order: the same bits;
        # a face's gradient is summed per band, then the bands: equal to float32 rounding
        np.testing.assert_array_equal(A, rs[0][0])
        np.testing.assert_allclose(gt, rs[0][1], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(go, rs[0][2], rtol=1e-5, atol=1e-6)


def test_row_bands_cut_the_pixels_at_row_starts():
    """The threads' bands: consecutive, covering every pixel once, each end a row start (of
    some view) or the end, of near-equal sizes; more bands than rows leaves some empty."""
    views = ViewSet([Intrinsics(100.0, 100.0, 32.0, 32.0, 64, 64),
                     Intrinsics(100.0, 100.0, 16.0, 10.0, 30, 20)])
    starts = set()
    for o, w, h in zip(views.off, views.w, views.h, strict=True):
        starts |= {int(o + j * w) for j in range(h)}
    n = views.n_pixels
    for nb in (1, 2, 3, 7):
        bands = row_bands(views, nb)
        assert len(bands) == nb and bands[0][0] == 0 and bands[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(bands, bands[1:], strict=False))
        assert all(lo in starts | {n} for lo, _ in bands)
        sizes = [hi - lo for lo, hi in bands]
        assert max(sizes) - min(sizes) <= 2 * 64  # within a row of the even cut, each side
    one_row = ViewSet([Intrinsics(10.0, 10.0, 4.0, 0.5, 8, 1)])
    assert row_bands(one_row, 3) == [(0, 0), (0, 8), (8, 8)]
    # by work: all of it in the second view's last 5 rows puts the cut among them
    work = np.zeros(64 + 20)
    work[-5:] = 1.0
    lo, hi = row_bands(views, 2, work)[1]
    assert hi == n and lo in {int(views.off[1] + j * 30) for j in (17, 18)}


def test_thread_bands_balance_the_records():
    """Two threads' bands are cut by the faces' work per row (``row_work``), not by pixel
    count: the bench car's two bands store near-equal numbers of pair records (cut by pixels,
    its lower band stores about twice its upper one's)."""
    v, f = car_mesh(50)
    views = ViewSet([CAR_K])
    rast = rasterizer(MeshBatch.pack([(v, f)]), RasterSettings(threads=2))
    rast.forward([CAR_R], None, [CAR_T], views)
    counts = rast.records.count.numpy()[::8].astype(float)
    assert counts.min() > 0.85 * counts.max(), counts


def test_interior_skip_saturates_big_faces():
    """Two layers of large triangles: the deep interior is saturated and skipped, exactly to
    within the cut-off, value and gradient."""
    quad = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    v = np.concatenate([quad, quad + [0, 0, 0.3]])
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], np.int32)
    K = Intrinsics(40.0, 40.0, 32.0, 32.0, 64, 64)
    t = np.array([0.0, 0.0, 3.0])
    out = {}
    for skip in (False, True, "bound"):
        settings = RasterSettings(interior_skip=bool(skip), eps=1e-4,
                                  skip_radius=0.75 if skip == "bound" else 0.0)
        rast = rasterizer(MeshBatch.pack([(v, f)]), settings)
        views = ViewSet([K])
        res = rast.forward([np.eye(3)], None, [t], views)
        A = res.alpha.numpy().copy()
        logsum = rast.log_sum(res)
        gt, _ = rast.backward(res, np.ones(views.n_pixels))
        skipped = (rast.px.sat.numpy() > 0) | (logsum < np.log(1e-4))
        out[skip] = (A, gt.numpy().copy(), skipped.sum() / (A > 0.5).sum(), logsum)
    for skip in (True, "bound"):
        assert out[skip][2] > 0.5  # most of the silhouette was skipped
        np.testing.assert_allclose(out[skip][0], out[False][0], atol=1e-4)
        np.testing.assert_allclose(out[skip][1], out[False][1], rtol=1e-3, atol=1e-3)
    # the forward stopped adding to saturated pixels (partial sums above the full ones)
    assert np.any(out[True][3] > out[False][3] + 1.0)


def test_batched_views_equal_separate_launches():
    meshes = [car_mesh(20), car_mesh(50), random_mesh(4)]
    Rs = [CAR_R, euler_to_matrix([0.1, -0.7, np.pi]), np.eye(3)]
    ts = [CAR_T, np.array([-0.2, 0.2, 10.0]), np.array([0.0, 0.0, 5.0])]
    Ks = [CAR_K, Intrinsics(200.0, 210.0, 30.0, 18.0, 64, 40), SMALL_K]
    rast = rasterizer(MeshBatch.pack(meshes), RasterSettings())
    views = ViewSet(Ks)
    A = views.split(rast.forward(Rs, None, ts, views, inst_view=[0, 1, 2]).alpha.numpy())
    for b in range(3):
        single = warp_silhouette(*meshes[b], Rs[b], ts[b], Ks[b])
        np.testing.assert_allclose(A[b], single, atol=1e-6)


# --- gradients -------------------------------------------------------------------------------


def _fd(fun, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        g[i] = (fun(xp) - fun(xm)) / (2 * h)
    return g


def _rel(a, b) -> float:
    return float(np.linalg.norm(np.ravel(a) - np.ravel(b)) / max(np.linalg.norm(b), 1e-30))


@pytest.mark.parametrize("kernel", ["custom", "generated", "plain"])
@pytest.mark.parametrize("case", ["random", "car"])
def test_gradient_matches_finite_differences(kernel, case):
    if case == "random":
        v, f = random_mesh(5)
        R, t, K = np.eye(3), np.array([0.05, -0.1, 5.0]), SMALL_K
    else:
        v, f = car_mesh()
        R, t, K = CAR_R, CAR_T, CAR_K
    omega = np.array([0.02, -0.03, 0.01])
    mask = (ref_silhouette(v, f, R, t + [0.05, 0.02, 0.3], K) > 0.5).astype(float)
    settings = RasterSettings(dtype="float64", eps=1e-12, kernel=kernel)
    rast = rasterizer(MeshBatch.pack([(v, f)]), settings)
    views = ViewSet([K])
    iou, gt, go, _ = rast.loss_and_grad([R], [omega], [t], views, mask.ravel())

    def loss(tt, oo):
        A = ref.render_soft_ref(v, f, R, oo, tt, K, eps=1e-12)
        return -ref.soft_iou_ref(A, mask)

    fd_t = _fd(lambda x: loss(x, omega), t)
    fd_o = _fd(lambda x: loss(t, x), omega)
    assert np.linalg.norm(fd_t) > 1e-3
    assert _rel(gt[0], fd_t) < 1e-4
    assert _rel(go[0], fd_o) < 1e-4
    assert iou[0] == pytest.approx(-loss(t, omega), abs=1e-12)


def test_kernel_variants_agree():
    """The custom adjoint equals Warp's generated adjoint (and the plain baseline)."""
    v, f = car_mesh(60)
    views = ViewSet([CAR_K])
    g = np.random.default_rng(0).normal(size=views.n_pixels)
    grads = {}
    for kernel in ("custom", "generated", "plain"):
        rast = rasterizer(
            MeshBatch.pack([(v, f)]), RasterSettings(dtype="float64", kernel=kernel)
        )
        out = rast.forward([CAR_R], [[0.01, 0.02, 0.03]], [CAR_T], views)
        rast.backward(out, g)
        grads[kernel] = (out.alpha.numpy().copy(), out.uv.grad.numpy()[0].copy())
    assert np.abs(grads["generated"][1]).max() > 1.0
    for kernel in ("custom", "plain"):
        np.testing.assert_allclose(grads[kernel][0], grads["generated"][0], atol=1e-12)
        np.testing.assert_allclose(grads[kernel][1], grads["generated"][1], rtol=1e-9, atol=1e-9)


def test_pair_records_grow_when_they_do_not_fit():
    """The default forward stores one record per added pair for its backward; when the
    buffers are too small it grows them and runs again: same A and gradient as a rasteriser
    whose buffers fitted, and after a forward without gradient, backward is an error."""
    v, f = car_mesh(60)
    views = ViewSet([CAR_K])
    g = np.random.default_rng(3).normal(size=views.n_pixels)
    out = []
    for cap in (None, 8):
        rast = rasterizer(MeshBatch.pack([(v, f)]), RasterSettings(threads=2))
        if cap is not None:
            rast.records.grow(cap)
        res = rast.forward([CAR_R], [[0.01, 0.02, 0.03]], [CAR_T], views)
        A = res.alpha.numpy().copy()
        gt, go = rast.backward(res, g)
        out.append((A, np.concatenate([gt.numpy()[0], go.numpy()[0]]), rast.records.cap))
    assert out[1][2] > 8  # grown
    np.testing.assert_array_equal(out[1][0], out[0][0])
    np.testing.assert_allclose(out[1][1], out[0][1], rtol=1e-6, atol=1e-9)
    res = rast.forward([CAR_R], None, [CAR_T], views, requires_grad=False)
    with pytest.raises(RuntimeError, match="requires_grad"):
        rast.backward(res, g)
    huge = ViewSet([Intrinsics(1e4, 1e4, 16384.0, 8192.0, 32768, 16384)])  # 2^29 pixels
    with pytest.raises(ValueError, match="2\\^29 pixels"):
        rast.forward([CAR_R], None, [CAR_T], huge)


def test_backward_takes_numpy_or_warp_grad_of_the_right_shape():
    """dL/dA may come as numpy (copied into the gradient buffer) or as a Warp array: the
    same gradient either way; a wrong shape is an error naming grad_A, for both."""
    v, f = car_mesh(60)
    views = ViewSet([CAR_K])
    rast = rasterizer(MeshBatch.pack([(v, f)]), RasterSettings())
    g = np.random.default_rng(5).normal(size=views.n_pixels)
    out = []
    for grad in (g, wp.array(g.astype(np.float32))):
        res = rast.forward([CAR_R], None, [CAR_T], views)
        gt, go = rast.backward(res, grad)
        out.append(np.concatenate([gt.numpy()[0], go.numpy()[0]]))
    np.testing.assert_array_equal(out[0], out[1])
    assert np.abs(out[0]).max() > 0
    for bad in (g[:-1], wp.array(g[:-1].astype(np.float32))):
        with pytest.raises(ValueError, match="grad_A must have shape"):
            rast.backward(res, bad)


def test_launch_times_cover_every_launch_of_a_call():
    """time_launches records one wall time per launch site and call (forward and backward,
    each thread band apart, and the bands' row work) until it is switched off; it changes no
    result."""
    v, f = car_mesh(60)
    views = ViewSet([CAR_K])
    rast = rasterizer(MeshBatch.pack([(v, f)]), RasterSettings(threads=2))
    g = np.random.default_rng(6).normal(size=views.n_pixels)
    assert rast.launch_times() == {}
    out = rast.forward([CAR_R], None, [CAR_T], views)
    want = np.concatenate([a.numpy()[0] for a in rast.backward(out, g)])
    rast.time_launches()
    for _ in range(2):
        out = rast.forward([CAR_R], None, [CAR_T], views)
        got = np.concatenate([a.numpy()[0] for a in rast.backward(out, g)])
    np.testing.assert_array_equal(got, want)
    times = rast.launch_times()
    sites = {"rotations", "project", "row work", "scatter[0]", "scatter[1]", "alpha",
             "scatter'[0]", "scatter'[1]", "uv'", "project'", "rotations'"}
    assert set(times) == sites
    assert all(len(t) == 2 and min(t) > 0 for t in times.values())
    rast.time_launches(False)
    rast.forward([CAR_R], None, [CAR_T], views)
    assert rast.launch_times() == {}


def test_skip_kernels_runs_no_launch_and_switches_back():
    """skip_kernels (profiling the Python side) runs no kernel: the forward's output buffer
    keeps what the last real forward wrote, the gradients stay zero, nothing is timed; switched
    off, the results are those of before."""
    v, f = car_mesh(60)
    views = ViewSet([CAR_K])
    rast = rasterizer(MeshBatch.pack([(v, f)]), RasterSettings(threads=2))
    g = np.random.default_rng(6).normal(size=views.n_pixels)
    out = rast.forward([CAR_R], None, [CAR_T], views)
    A0 = out.alpha.numpy().copy()
    want = np.concatenate([a.numpy()[0] for a in rast.backward(out, g)])
    assert np.abs(want).max() > 0
    rast.skip_kernels()
    rast.time_launches()
    out = rast.forward([CAR_R], None, [CAR_T + 0.5], views)
    np.testing.assert_array_equal(out.alpha.numpy(), A0)
    grads = np.concatenate([a.numpy()[0] for a in rast.backward(out, g)])
    assert not grads.any() and rast.launch_times() == {}
    rast.time_launches(False)
    rast.skip_kernels(False)
    A = rast.forward([CAR_R], None, [CAR_T + 0.5], views).alpha.numpy()
    assert np.abs(A - A0).max() > 0.5
    out = rast.forward([CAR_R], None, [CAR_T], views)
    np.testing.assert_array_equal(out.alpha.numpy(), A0)
    got = np.concatenate([a.numpy()[0] for a in rast.backward(out, g)])
    np.testing.assert_array_equal(got, want)


def test_reused_rasterizer_equals_fresh_ones():
    """A rasteriser reused across calls (recorded launches replayed, buffers refilled in place
    and viewed at each call's size) gives what a fresh one gives, as sigma, the view's size,
    the pose and the mask change between calls."""
    v, f = car_mesh(60)
    mesh = MeshBatch.pack([(v, f)])
    small = Intrinsics(230.0, 230.0, 20.0, 14.0, 40, 28)
    rast = rasterizer(mesh, RasterSettings())
    calls = [(0.5, CAR_K, CAR_T), (0.1, CAR_K, CAR_T + [0.02, 0.0, 0.1]),
             (0.1, small, CAR_T), (0.3, CAR_K, CAR_T - [0.01, 0.01, 0.2])]
    for sigma, K, t in calls:
        views = ViewSet([K])
        mask = (ref_silhouette(v, f, CAR_R, t + [0.03, 0.01, 0.2], K) > 0.5).astype(float)
        rast.set_sigma(sigma)
        got = rast.loss_and_grad([CAR_R], [[0.01, 0.0, 0.02]], [t], views, mask.ravel())
        A = got.alpha
        fresh = rasterizer(mesh, RasterSettings(sigma=sigma))
        want = fresh.loss_and_grad([CAR_R], [[0.01, 0.0, 0.02]], [t], views, mask.ravel())
        np.testing.assert_array_equal(A, want.alpha)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)
        assert np.abs(want.t).max() > 0


def test_partial_sum_skip_is_exact_to_the_cutoff():
    """Many layers of small faces (as in a car's wheels): the custom forward stops multiplying
    into a pixel once its partial transmittance is below eps (its log, the partial log-sum,
    below ln(eps)). A, the coverage and the gradient equal the generated kernel's (which adds
    every pair), for one and two threads."""
    n = 6
    g = np.stack(np.meshgrid(np.linspace(-1, 1, n + 1), np.linspace(-1, 1, n + 1)), -1)
    g = g.reshape(-1, 2)
    quads = [(i * (n + 1) + j, i * (n + 1) + j + 1, (i + 1) * (n + 1) + j + 1)
             for i in range(n) for j in range(n)]
    quads += [(a, c, c - 1) for a, _, c in quads]
    layers = 12
    v = np.concatenate([np.c_[g, np.full(len(g), 0.05 * k)] for k in range(layers)])
    f = np.concatenate([np.array(quads) + k * len(g) for k in range(layers)]).astype(np.int32)
    K = Intrinsics(40.0, 40.0, 32.0, 32.0, 64, 64)
    R, t = euler_to_matrix([0.2, 0.3, 0.1]), np.array([0.0, 0.0, 3.0])
    views = ViewSet([K])
    gA = np.random.default_rng(2).normal(size=views.n_pixels)
    out = {}
    for kernel, threads in (("generated", 1), ("custom", 1), ("custom", 2)):
        rast = rasterizer(MeshBatch.pack([(v, f)]), RasterSettings(kernel=kernel,
                                                                       threads=threads))
        res = rast.forward([R], None, [t], views)
        A = res.alpha.numpy().copy()
        logsum = rast.log_sum(res)
        gt, go = rast.backward(res, gA)
        out[kernel, threads] = (A, logsum, res.cover.numpy().copy(),
                                np.concatenate([gt.numpy()[0], go.numpy()[0]]))
    A0, ls0, cov0, g0 = out["generated", 1]
    log_eps = np.log(1e-4)
    assert (ls0 < log_eps).sum() > 0.5 * (A0 > 0.5).sum()  # most of the plate is saturated
    assert np.all(A0[ls0 < log_eps] == 1.0)
    for key in (("custom", 1), ("custom", 2)):
        A, ls, cov, gr = out[key]
        assert np.any(ls > ls0 + 1.0)  # pairs were skipped (the partial sums stopped early)
        np.testing.assert_array_equal(ls < log_eps, ls0 < log_eps)
        np.testing.assert_allclose(A, A0, atol=2e-6)
        np.testing.assert_array_equal(cov, cov0)
        assert _rel(gr, g0) < 1e-5


_F32 = common.funcs(wp.float32)


@wp.kernel
def _eval_g(x: wp.array(dtype=float), tab: wp.array(dtype=_F32.vec4),
            g: wp.array(dtype=float), d: wp.array(dtype=float)):
    i = wp.tid()
    g[i] = _F32.g_neg(x[i], tab)
    d[i] = _F32.g_neg_d(x[i], tab)


def test_g_table_matches_exact():
    """float32 reads g(x) = log(1 + exp(-x)) from a table of cubics: value and slope match the
    exact ones far below float32 rounding of the sums they enter, and are continuous."""
    kernels.init()  # the cache folder before Warp's first launch
    x = np.concatenate([np.linspace(0.0, 30.0, 20011), np.arange(common.G_N + 1) / common.G_RES])
    tab = wp.array(common.g_table(), dtype=_F32.vec4)
    xs = wp.array(x.astype(np.float32), dtype=float)
    g, d = wp.zeros(len(x), dtype=float), wp.zeros(len(x), dtype=float)
    wp.launch(_eval_g, dim=len(x), inputs=[xs, tab], outputs=[g, d])
    x32 = xs.numpy().astype(np.float64)
    assert np.abs(g.numpy() - np.log1p(np.exp(-x32))).max() < 1e-7
    assert np.abs(d.numpy() + 1.0 / (1.0 + np.exp(x32))).max() < 3e-6


_S32 = kernels.lanes.lanes(wp.float32)


@wp.func_native("#define NMR6D_SCALAR_SEG\n" + kernels.lanes.seg_lanes_snippet(wp.float32))
def _seg_lanes_scalar(x0: float, py: float, p0: wp.vec2, p1: wp.vec2, p2: wp.vec2,
                      fr: _S32.mat35, inv_sigma: float) -> _S32.mat5L: ...


@wp.kernel
def _eval_seg_lanes(tri: wp.array(dtype=wp.vec2), pix: wp.array(dtype=wp.vec2),
                    inv_sigma: float,
                    simd: wp.array(dtype=_S32.mat5L), plain: wp.array(dtype=_S32.mat5L),
                    pure: wp.array(dtype=_S32.mat5L)):
    i = wp.tid()
    p0 = tri[3 * i]
    p1 = tri[3 * i + 1]
    p2 = tri[3 * i + 2]
    fr = _S32.edge_frames(p0, p1, p2, wp.sign(_F32.cross2(p1 - p0, p2 - p0)))
    simd[i] = _S32.seg_lanes_native(pix[i][0], pix[i][1], p0, p1, p2, fr, inv_sigma)
    plain[i] = _seg_lanes_scalar(pix[i][0], pix[i][1], p0, p1, p2, fr, inv_sigma)
    pure[i] = _S32.seg_lanes_warp(pix[i][0], pix[i][1], p0, p1, p2, fr, inv_sigma)


def _cross2(u, v):
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _seg_d2(p, a, b):
    e = b - a
    s = np.clip(((p - a) @ e) / (e @ e), 0.0, 1.0)
    q = p - a - s[:, None] * e
    return (q * q).sum(1)


def test_seg_lanes_simd_and_plain_match_numpy():
    """The lane-group work of the default scatter (a native snippet: clang vectors on the CPU,
    a plain loop on CUDA, checked here on the CPU) against numpy: the signed distance to the
    nearest edge line (>= 0 exactly inside), the squared distance to the boundary, the first
    nearest edge, the factor 1 - D and v = -sigma d log(1 - D) / d d2, for both windings,
    sub-pixel and long faces, pixels inside and out (the SIMD path's exp is a polynomial); and
    the pure-Warp fallback that NMR6D_NO_NATIVE=1 selects."""
    kernels.init()
    rng = np.random.default_rng(7)
    n = 400
    scale = rng.choice([0.3, 2.0, 12.0], size=n)[:, None, None]
    tri = rng.normal(size=(n, 3, 2)) * scale + rng.uniform(0, 20, size=(n, 1, 2))
    pix = rng.uniform(-4, 24, size=(n, 2)).astype(np.float32) + 0.5
    tri = tri.astype(np.float32)
    sigma = 0.5
    simd = wp.zeros(n, dtype=_S32.mat5L)
    plain = wp.zeros(n, dtype=_S32.mat5L)
    pure = wp.zeros(n, dtype=_S32.mat5L)
    wp.launch(_eval_seg_lanes, dim=n, inputs=[wp.array(tri.reshape(-1, 2), dtype=wp.vec2),
                                               wp.array(pix, dtype=wp.vec2), 1.0 / sigma],
              outputs=[simd, plain, pure])
    simd, plain, pure = simd.numpy(), plain.numpy(), pure.numpy()
    assert simd.shape == (n, 5, kernels.lanes.LANES)
    t64 = tri.astype(np.float64)
    n_in = 0
    for i in range(n):
        p = np.stack([pix[i, 0] + np.arange(kernels.lanes.LANES), np.full(kernels.lanes.LANES,
                                                                          pix[i, 1])], 1)
        a, b, c = t64[i]
        o = np.sign(_cross2(b - a, c - a))
        h = np.stack([o * _cross2(e1 - e0, p - e0) / np.linalg.norm(e1 - e0)
                      for e0, e1 in ((a, b), (b, c), (c, a))])
        d2 = np.stack([_seg_d2(p, e0, e1) for e0, e1 in ((a, b), (b, c), (c, a))])
        inside = (h >= 0).all(0)
        n_in += inside.sum()
        for got in (simd[i], plain[i], pure[i]):
            np.testing.assert_allclose(got[0], h.min(0), atol=2e-4 * (1 + np.abs(h).max()))
            np.testing.assert_allclose(got[1], d2.min(0), rtol=2e-4, atol=2e-4)
            srt = np.sort(d2, 0)
            clear = srt[1] - srt[0] > 1e-3 * (1 + srt[0])  # no near-tie for the nearest edge
            assert (got[2][clear] == d2.argmin(0)[clear]).all()
            # inside, d2 is the squared distance to the nearest edge line
            np.testing.assert_allclose(got[1][inside], (h.min(0) ** 2)[inside], rtol=2e-4,
                                       atol=2e-4)
            # the factor and v from the kernel's own d2 (float64 here)
            x = np.minimum(got[1].astype(np.float64) / sigma, 80.0)
            sg = 1.0 / (1.0 + np.exp(-x))
            ins = got[0] >= 0
            np.testing.assert_allclose(got[3], np.where(ins, np.exp(-x) * sg, sg), rtol=1e-6,
                                       atol=1e-30)
            np.testing.assert_allclose(got[4], np.where(ins, sg, sg - 1.0), rtol=1e-6,
                                       atol=1e-7)
        np.testing.assert_allclose(simd[i][:3], plain[i][:3], rtol=1e-5, atol=1e-5)
        # the pure-Warp fallback (NMR6D_NO_NATIVE=1) is the plain loop's arithmetic
        np.testing.assert_allclose(pure[i], plain[i], rtol=1e-5, atol=1e-6)
    assert n_in > 50  # the inside branch was exercised


def test_float32_custom_adjoint_matches_generated_and_float64():
    """In float32 (the table's family) the custom adjoint equals the generated one to float32
    rounding, and both equal the float64 gradient to 1e-4 (norm-relative)."""
    v, f = car_mesh(60)
    views = ViewSet([CAR_K])
    g = np.random.default_rng(1).normal(size=views.n_pixels)
    out = {}
    for dtype, kernel in (("float32", "custom"), ("float32", "generated"), ("float64", "custom")):
        rast = rasterizer(MeshBatch.pack([(v, f)]), RasterSettings(dtype=dtype, kernel=kernel))
        res = rast.forward([CAR_R], [[0.01, 0.02, 0.03]], [CAR_T], views)
        t, om = rast.backward(res, g)
        out[dtype, kernel] = np.concatenate([t.numpy()[0], om.numpy()[0]]).astype(np.float64)
    ref64 = out["float64", "custom"]
    assert np.linalg.norm(ref64) > 1.0
    assert _rel(out["float32", "custom"], out["float32", "generated"]) < 1e-5
    assert _rel(out["float32", "custom"], ref64) < 1e-4


def test_uv_gradient_matches_reference_vjp():
    v, f = random_mesh(7)
    t = np.array([0.0, 0.1, 4.5])
    rast = rasterizer(MeshBatch.pack([(v, f)]), RasterSettings(dtype="float64", eps=1e-12))
    views = ViewSet([SMALL_K])
    out = rast.forward([np.eye(3)], None, [t], views)
    g = np.random.default_rng(1).normal(size=views.n_pixels)
    rast.backward(out, g)
    uv, z = ref.project_ref(v, np.eye(3), np.zeros(3), t, SMALL_K)
    want = ref.soft_silhouette_ref_vjp(
        uv,
        z,
        f,
        SMALL_K.width,
        SMALL_K.height,
        g.reshape(SMALL_K.height, SMALL_K.width),
        0.5,
        1e-12,
        0.1,
        1e-8,
    )
    np.testing.assert_allclose(out.uv.grad.numpy()[0], want, rtol=1e-8, atol=1e-8)


def test_soft_iou_kernel_matches_reference():
    v, f = car_mesh()
    rng = np.random.default_rng(2)
    mask = rng.random((CAR_K.height, CAR_K.width))
    weight = (rng.random(mask.shape) > 0.2).astype(float)
    rast = rasterizer(MeshBatch.pack([(v, f)]), RasterSettings(dtype="float64"))
    views = ViewSet([CAR_K])
    out = rast.forward([CAR_R], None, [CAR_T], views)
    A = out.alpha.numpy().reshape(mask.shape).copy()
    io = rast.iou_forward(out, mask.ravel(), weight.ravel())
    iou = io.iou.numpy()[0]
    assert iou == pytest.approx(ref.soft_iou_ref(A, mask, weight), abs=1e-12)
    rast.iou_backward(io, [1.0])
    # the IoU adjoint reached A (then the silhouette): compare dIoU/dA with the reference
    out = rast.forward([CAR_R], None, [CAR_T], views)
    io = rast.iou_forward(out, mask.ravel(), weight.ravel())
    out.alpha.grad.zero_()
    io.inter.grad.zero_()
    io.union.grad.zero_()
    io.iou.grad.fill_(1.0)
    io.call.tape.backward()
    np.testing.assert_allclose(
        out.alpha.grad.numpy().reshape(mask.shape), ref.soft_iou_ref_grad(A, mask, weight),
        atol=1e-12
    )


# --- edge cases ------------------------------------------------------------------------------


def _grad_checked(v, f, R, t, K, **kw):
    rast = rasterizer(MeshBatch.pack([(v, f)]), RasterSettings(dtype="float64", **kw))
    views = ViewSet([K])
    out = rast.forward([R], None, [t], views)
    A = out.alpha.numpy().reshape(K.height, K.width).copy()
    gt, go = rast.backward(out, np.ones(views.n_pixels))
    return A, gt.numpy()[0].copy(), go.numpy()[0].copy()


def test_mesh_behind_camera_is_empty_with_zero_gradient():
    v, f = car_mesh()
    A, gt, go = _grad_checked(v, f, CAR_R, np.array([0.0, 0.0, -8.0]), CAR_K)
    assert np.all(A == 0) and np.all(gt == 0) and np.all(go == 0)
    assert np.all(np.isfinite(A))


def test_face_crossing_near_plane_is_dropped():
    v = np.array([[0.0, 0.0, 0.05], [0.3, 0.0, 1.0], [0.0, 0.3, 1.0]])
    f = np.array([[0, 1, 2]], np.int32)
    A, gt, go = _grad_checked(v, f, np.eye(3), np.zeros(3), SMALL_K)
    assert np.all(A == 0) and np.all(np.isfinite(gt)) and np.all(gt == 0)


def test_degenerate_faces_are_harmless():
    v, f = random_mesh(8)
    extra_v = np.array([[0.0, 0.0, 0.0], [0.2, 0.2, 0.0]])
    v2 = np.concatenate([v, extra_v])
    n = len(v)
    degenerate = np.array([[n, n, n + 1], [n, n + 1, n + 1], [n, n, n]], np.int32)
    t = np.array([0.0, 0.0, 5.0])
    A1 = warp_silhouette(v, f, np.eye(3), t, SMALL_K)
    A2 = warp_silhouette(v2, np.concatenate([f, degenerate]), np.eye(3), t, SMALL_K)
    np.testing.assert_array_equal(A1, A2)


def test_partly_offscreen_and_subpixel_faces():
    # a big triangle hanging off the top-left corner and a tiny one (0.02 px^2)
    v = np.array(
        [
            [-2.0, -2.0, 4.0],
            [0.5, -2.0, 4.0],
            [-2.0, 0.2, 4.0],
            [0.3, 0.3, 4.0],
            [0.301, 0.3, 4.0],
            [0.3, 0.303, 4.0],
        ]
    )
    f = np.array([[0, 1, 2], [3, 4, 5]], np.int32)
    A = warp_silhouette(v, f, np.eye(3), np.zeros(3), SMALL_K, eps=1e-6)
    R = ref_silhouette(v, f, np.eye(3), np.zeros(3), SMALL_K, eps=1e-6)
    np.testing.assert_allclose(A, R, atol=1e-5)
    assert A[0, 0] > 0.99  # covered corner
    tiny = A[int(0.3 * 60 / 4 + 20), int(0.3 * 60 / 4 + 24)]
    assert 0 < tiny < 0.6  # a sub-pixel face still shows, softly


def test_pixel_at_cutoff_radius():
    """A pixel exactly at distance r outside an edge is kept (D = eps); beyond it, dropped."""
    eps = 1e-4
    r2 = 0.5 * np.log((1 - eps) / eps)
    r = np.sqrt(r2)
    # a vertical edge at u = 10.5 + r (in pixels), so pixel centre u = 10.5 is at distance r
    K = Intrinsics(1.0, 1.0, 0.0, 0.0, 32, 8)
    u0 = 10.5 + r
    v = np.array([[u0, -100.0, 1.0], [u0 + 20, -100.0, 1.0], [u0, 100.0, 1.0]])
    f = np.array([[0, 1, 2]], np.int32)
    A = warp_silhouette(v, f, np.eye(3), np.zeros(3), K, dtype="float64", eps=eps)
    assert A[4, 10] == pytest.approx(eps, rel=1e-6)
    assert A[4, 9] == 0.0


# --- hard rasteriser -------------------------------------------------------------------------


def test_hard_raster_matches_reference():
    meshes = [car_mesh(20), car_mesh(70)]
    Rs = [CAR_R, euler_to_matrix([0.1, 1.2, np.pi])]
    ts = [np.array([-0.8, 0.3, 9.0]), np.array([0.9, 0.5, 12.0])]
    K = Intrinsics(110.0, 110.0, 32.0, 16.0, 64, 36)
    mesh = MeshBatch.pack(meshes)
    out = hard_rasterize(mesh, Rs, ts, ViewSet([K]), dtype="float64", threads=2)
    depth, fid, inst = ref.hard_raster_ref(
        [(v, f, R, t) for (v, f), R, t in zip(meshes, Rs, ts, strict=True)], K
    )
    assert (inst == 0).sum() > 100 and (inst == 1).sum() > 100  # both visible, overlapping
    np.testing.assert_array_equal(out.instance[0], inst)
    agree = (out.face[0] == fid).mean()
    assert agree > 0.995  # exact ties between coplanar faces may differ in rounding
    finite = np.isfinite(depth)
    np.testing.assert_array_equal(np.isfinite(out.depth[0]), finite)
    np.testing.assert_allclose(out.depth[0][finite], depth[finite], rtol=1e-9)


@pytest.mark.parametrize("kernel", ["custom", "generated", "plain"])
@pytest.mark.parametrize("threads", [1, 2])
def test_soft_forward_coverage_equals_hard_mask(kernel, threads):
    """The soft forward's by-product ``cover`` is the hard coverage: per view the union of its
    instances' hard masks (here two cars in one view, a third alone in a second view)."""
    meshes = [car_mesh(20), car_mesh(70), car_mesh(5)]
    Rs = [CAR_R, euler_to_matrix([0.1, 1.2, np.pi]), CAR_R]
    ts = [np.array([-0.8, 0.3, 9.0]), np.array([0.9, 0.5, 12.0]), np.array([0.2, 0.4, 10.0])]
    K = Intrinsics(110.0, 110.0, 32.0, 16.0, 64, 36)
    views = ViewSet([K, K.roi((0.0, 0.0, 64.0, 36.0), 40, 24)])
    iv = [0, 0, 1]
    mesh = MeshBatch.pack(meshes)
    rast = rasterizer(mesh, RasterSettings(kernel=kernel, threads=threads))
    cover = views.split(rast.forward(Rs, None, ts, views, iv).cover.numpy())
    hard = hard_rasterize(mesh, Rs, ts, views, iv).instance
    assert (hard[0] >= 0).sum() > 200 and (hard[1] >= 0).sum() > 50
    for k in range(2):
        np.testing.assert_array_equal(cover[k], (hard[k] >= 0).astype(np.int32))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("threads", [1, 2])
def test_hard_cover_equals_hard_mask(dtype, threads):
    """hard_cover (coverage alone, no depth) is the z-buffer's coverage: per view the union of
    its instances' hard masks; a car half behind znear keeps only its front faces; with one car
    a view (the refiner's native IoU), the car's own hard mask."""
    meshes = [car_mesh(20), car_mesh(70), car_mesh(5), car_mesh(20)]
    Rs = [CAR_R, euler_to_matrix([0.1, 1.2, np.pi]), CAR_R, CAR_R]
    ts = [np.array([-0.8, 0.3, 9.0]), np.array([0.9, 0.5, 12.0]), np.array([0.2, 0.4, 10.0]),
          np.array([0.0, 0.3, 1.2])]
    K = Intrinsics(110.0, 110.0, 32.0, 16.0, 64, 36)
    wide = Intrinsics(15.0, 15.0, 32.0, 16.0, 64, 36)
    views = ViewSet([K, K.roi((0.0, 0.0, 64.0, 36.0), 40, 24), wide])
    iv = [0, 0, 1, 2]
    mesh = MeshBatch.pack(meshes)
    kw = dict(dtype=dtype, threads=threads, znear=1.0)
    cover = views.split(hard_cover(mesh, Rs, ts, views, iv, **kw))
    hard = hard_rasterize(mesh, Rs, ts, views, iv, **kw).instance
    assert (hard[0] >= 0).sum() > 200 and (hard[1] >= 0).sum() > 50
    assert 0 < (hard[2] >= 0).sum() < hard[2].size  # partly clipped by znear
    for k in range(3):
        np.testing.assert_array_equal(cover[k], (hard[k] >= 0).astype(np.int32))


def test_hard_cover_reused_for_new_poses_and_views():
    """A HardCover called again with other poses, other views (sizes) and another inst_view
    gives what a fresh z-buffer render gives each time (its buffers and replayed launches
    follow the inputs)."""
    meshes = [car_mesh(20), car_mesh(70)]
    mesh = MeshBatch.pack(meshes)
    K = Intrinsics(110.0, 110.0, 32.0, 16.0, 64, 36)
    calls = [
        ([CAR_R, CAR_R], [[-0.8, 0.3, 9.0], [0.9, 0.5, 12.0]], [K, K], [0, 1]),
        ([CAR_R, CAR_R], [[-0.5, 0.3, 8.0], [0.6, 0.4, 11.0]], [K, K], [0, 1]),
        ([CAR_R, CAR_R], [[-0.5, 0.3, 8.0], [0.6, 0.4, 11.0]],
         [K.roi((0.0, 0.0, 64.0, 36.0), 40, 24), K], [0, 1]),
        ([CAR_R, CAR_R], [[-0.5, 0.3, 8.0], [0.6, 0.4, 11.0]], [K, K], [1, 0]),
    ]
    for threads in (1, 2):
        cover = HardCover(mesh, threads=threads)
        for Rs, ts, Ks, iv in calls:
            views = ViewSet(Ks)
            got = cover(Rs, np.array(ts), views, iv)
            inst = views.pack(hard_rasterize(mesh, Rs, np.array(ts), views, iv).instance)
            assert got.sum() > 100
            np.testing.assert_array_equal(got, (inst >= 0).astype(np.int32))


def test_hard_raster_nearer_car_occludes():
    v, f = car_mesh(20)
    mesh = MeshBatch.pack([(v, f), (v, f)])
    K = Intrinsics(200.0, 200.0, 32.0, 20.0, 64, 40)
    ts = [np.array([0.3, 0.2, 12.0]), np.array([0.0, 0.2, 8.0])]
    out = hard_rasterize(mesh, [CAR_R, CAR_R], ts, ViewSet([K]))
    far_alone = hard_rasterize(MeshBatch.pack([(v, f)]), [CAR_R], [ts[0]], ViewSet([K]))
    overlap = (far_alone.instance[0] == 0) & (out.instance[0] >= 0)
    assert overlap.sum() > 50
    assert np.all(out.instance[0][overlap] == 1)  # the nearer car wins everywhere it overlaps


# --- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda v, f: ([(v * np.nan, f)], {}), "vertices"),
        (lambda v, f: ([(v[:0], f)], {}), "vertices"),
        (lambda v, f: ([(v, f[:0])], {}), "faces"),
        (lambda v, f: ([(v, f + len(v))], {}), "faces"),
    ],
)
def test_bad_meshes(make, match):
    v, f = random_mesh(0)
    meshes, _ = make(v, f)
    with pytest.raises(ValueError, match=match):
        MeshBatch.pack(meshes)


def test_bad_settings_and_poses():
    with pytest.raises(ValueError, match="sigma"):
        RasterSettings(sigma=0.0)
    with pytest.raises(ValueError, match="sigma"):
        RasterSettings(sigma=-1.0)
    with pytest.raises(ValueError, match="eps"):
        RasterSettings(eps=0.0)
    with pytest.raises(ValueError, match="eps"):
        RasterSettings(eps=1e-40)
    with pytest.raises(ValueError, match="fx"):
        Intrinsics(-1.0, 10.0, 0.0, 0.0, 8, 8)
    with pytest.raises(ValueError, match="fy"):
        Intrinsics(1.0, 0.0, 0.0, 0.0, 8, 8)
    v, f = random_mesh(0)
    rast = rasterizer(MeshBatch.pack([(v, f)]))
    views = ViewSet([SMALL_K])
    with pytest.raises(ValueError, match="^t "):
        rast.forward([np.eye(3)], None, [[0.0, np.inf, 5.0]], views)
    with pytest.raises(ValueError, match="omega"):
        rast.forward([np.eye(3)], [[np.nan, 0, 0]], [[0.0, 0.0, 5.0]], views)
    with pytest.raises(ValueError, match="R0"):
        rast.forward([np.eye(3) * np.nan], None, [[0.0, 0.0, 5.0]], views)
    with pytest.raises(ValueError, match="inst_view"):
        rast.forward([np.eye(3)], None, [[0.0, 0.0, 5.0]], views, inst_view=[3])


def test_roi_outside_image_is_an_error():
    K = Intrinsics.kaggle(0.25)
    with pytest.raises(ValueError, match="ROI"):
        K.roi((5000.0, 10.0, 5100.0, 60.0), 32, 32)
    with pytest.raises(ValueError, match="ROI"):
        K.roi((10.0, 10.0, 5.0, 60.0), 32, 32)


def test_so3_kernel_matches_numpy():
    v, f = random_mesh(9)
    omega = np.array([0.3, -0.2, 0.5])
    R0 = euler_to_matrix([0.1, 0.2, 0.3])
    A1 = warp_silhouette(v, f, R0, [0, 0, 5.0], SMALL_K, omega=omega, dtype="float64")
    A2 = warp_silhouette(v, f, so3_exp(omega) @ R0, [0, 0, 5.0], SMALL_K, dtype="float64")
    np.testing.assert_allclose(A1, A2, atol=1e-12)


@pytest.mark.parametrize("chunk", [1, 7, 256])
def test_projection_adjoint_matches_generated(chunk):
    """``project_grad`` (the projection's adjoint, summed per run of ``chunk`` vertices) equals
    Warp's generated adjoint of ``project`` in float64: three instances of uneven sizes, two
    uv copies, two views, and vertices at or behind the depth floor (no z gradient there)."""
    kernels.init()
    kp = kernels.project.kernels(wp.float64)
    rng = np.random.default_rng(3)
    counts = [5, 11, 17]
    nv = sum(counts)
    verts = rng.normal(size=(nv, 3))
    vert_inst = np.repeat(np.arange(3), counts).astype(np.int32)
    R = np.stack([euler_to_matrix(rng.uniform(-1, 1, 3)) for _ in range(3)])
    t = np.array([[0.1, -0.2, 6.0], [0.3, 0.1, 4.0], [0.0, 0.0, 0.0]])  # the last straddles z=0
    K = np.array([[200.0, 210.0, 32.0, 24.0], [120.0, 120.0, 16.0, 16.0]])
    uv_adj = rng.normal(size=(2, nv, 2))

    def arrays():
        return dict(
            verts=wp.array(verts, dtype=kp.vec3), vert_inst=wp.array(vert_inst),
            inst_view=wp.array(np.array([0, 1, 0], np.int32)),
            R=wp.array(R, dtype=kp.mat33, requires_grad=True),
            t=wp.array(t, dtype=kp.vec3, requires_grad=True),
            K=wp.array(K, dtype=kp.vec4),
            uv=wp.zeros((2, nv), dtype=kp.vec2, requires_grad=True),
            depth=wp.zeros(nv, dtype=wp.float64),
        )

    a = arrays()
    ins = [a["verts"], a["vert_inst"], a["inst_view"], a["R"], a["t"], a["K"]]
    tape = wp.Tape()
    with tape:
        wp.launch(kp.project, dim=(2, nv), inputs=ins, outputs=[a["uv"], a["depth"]])
    assert (a["depth"].numpy()[vert_inst == 2] < 1e-4).any()  # the floor is exercised
    tape.backward(grads={a["uv"]: wp.array(uv_adj, dtype=kp.vec2)})
    b = arrays()
    wp.launch(kp.project_grad, dim=(2, -(-nv // chunk)),
              inputs=[b["verts"], b["vert_inst"], b["inst_view"], b["R"], b["t"], b["K"], chunk],
              outputs=[wp.array(uv_adj, dtype=kp.vec2), b["R"].grad, b["t"].grad])
    for name in ("R", "t"):
        want, got = a[name].grad.numpy(), b[name].grad.numpy()
        assert np.abs(want).max() > 1.0
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())


_CACHE_LATE = """
import os, sys, warnings
import warp as wp
wp.config.log_level = wp.LOG_WARNING
wp.init()  # someone else initialises Warp first, with its default cache
import kernels
with warnings.catch_warnings():
    warnings.simplefilter("error")
    kernels.init()
from tiny_cache_kernel import k
wp.launch(k, dim=3, inputs=[wp.zeros(3)])
wp.synchronize()
print("CACHE", wp.config.kernel_cache_dir)
"""

_TINY = """
import warp as wp

@wp.kernel
def k(a: wp.array(dtype=float)):
    a[wp.tid()] = 1.0
"""


def test_cache_folder_applies_when_warp_was_initialised_first(tmp_path):
    """kernels.init() after someone else's wp.init() still puts the kernel cache in
    $NMR6D_WARP_CACHE (no warning: it is applied), so later modules compile there."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    (tmp_path / "tiny_cache_kernel.py").write_text(_TINY)
    cache = tmp_path / "cache"
    root = str(Path(kernels.__file__).resolve().parents[1])
    env = dict(os.environ, NMR6D_WARP_CACHE=str(cache),
               PYTHONPATH=os.pathsep.join([str(tmp_path), root]))
    env.pop("WARP_CACHE_PATH", None)
    run = subprocess.run([sys.executable, "-c", _CACHE_LATE], capture_output=True, text=True,
                         env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    line = [x for x in run.stdout.splitlines() if x.startswith("CACHE ")][0]
    assert Path(line[6:]).resolve().is_relative_to(cache.resolve())
    assert any(p.name.startswith("wp_tiny_cache_kernel") for p in cache.rglob("wp_*"))
