"""The rasteriser on any device and any input: the parallel ("logsum") accumulation held to
the CPU's serial one, the saturated-pixel rule, the memory bound and int64 record slots, and
the validation that runs before any launch (one test per case)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp

from nmr6d import reference as ref
from nmr6d.corpus import generate_model
from nmr6d.geometry import Intrinsics, euler_to_matrix
from nmr6d.render import (
    MeshBatch,
    RasterMemoryError,
    RasterSettings,
    SoftRasterizer,
    ViewSet,
    hard_rasterize,
    mask_values,
)
from nmr6d.render.variants import rasterizer

CAR_R = euler_to_matrix(np.array([0.15, 0.5, np.pi]))
CAR_T = np.array([0.1, 0.3, 9.0])
CAR_K = Intrinsics(230.0, 230.0, 24.0, 16.0, 48, 32)
OMEGA = [[0.01, 0.02, 0.03]]


def _car(model_id: int = 60):
    m = generate_model(model_id)
    return m.pose_vertices(), m.faces


def _run(v, f, views, g, **kw):
    """(A, dA/dlogsum-side saturation mask, dL/d(t, omega)) for dL/dA = g."""
    rast = rasterizer(MeshBatch.pack([(v, f)]), RasterSettings(**kw))
    out = rast.forward([CAR_R], OMEGA, [CAR_T], views)
    A = out.alpha.numpy().astype(np.float64).copy()
    gt, go = rast.backward(out, g)
    grad = np.concatenate([gt.numpy()[0], go.numpy()[0]]).astype(np.float64)
    return A, rast.px.dA.numpy()[: views.n_pixels].copy(), grad, (rast, out)


def _rel(a, b) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


# --- the parallel formulation ----------------------------------------------------------------


@pytest.mark.parametrize("threads,skip_radius", [(1, 0.0), (2, 0.0), (1, 0.7)])
def test_logsum_accumulation_equals_product(threads, skip_radius):
    """The CUDA formulation (atomic log-sum), run on the CPU, gives the CPU's serial product
    path's silhouette and gradient (float64 to 1e-12 / 1e-10), with and without a bound pass,
    on one thread or two; in float32 to float32 rounding."""
    v, f = _car()
    views = ViewSet([CAR_K])
    g = np.random.default_rng(0).normal(size=views.n_pixels)
    for dtype, tol_a, tol_g in (("float64", 1e-12, 1e-10), ("float32", 2e-6, 2e-5)):
        kw = dict(dtype=dtype, threads=threads, skip_radius=skip_radius)
        A0, dA0, g0, r0 = _run(v, f, views, g, accumulate="product", **kw)
        A1, dA1, g1, r1 = _run(v, f, views, g, accumulate="logsum", **kw)
        assert r0[0].accumulate == "product" and r1[0].accumulate == "logsum"
        assert (A0 == 1.0).sum() > 20  # saturated pixels are part of the comparison
        assert np.abs(A1 - A0).max() <= tol_a
        np.testing.assert_array_equal(A1 == 1.0, A0 == 1.0)
        np.testing.assert_array_equal(r1[1].cover.numpy(), r0[1].cover.numpy())
        assert np.linalg.norm(g0) > 1.0 and _rel(g1, g0) <= tol_g


def test_logsum_gradient_matches_finite_differences():
    """float64, the cut-off made negligible: the logsum path's gradient of the soft IoU
    against central differences of the numpy reference."""
    v, f = _car(20)
    views = ViewSet([CAR_K])
    mask = (ref.render_soft_ref(v, f, CAR_R, np.zeros(3), CAR_T + [0.05, 0.02, 0.3], CAR_K)
            > 0.5).astype(float)
    rast = SoftRasterizer(MeshBatch.pack([(v, f)]),
                          RasterSettings(dtype="float64", eps=1e-12, accumulate="logsum"))
    omega = np.array([0.02, -0.03, 0.01])
    _, gt, go, _ = rast.loss_and_grad([CAR_R], [omega], [CAR_T], views, mask.ravel())

    def loss(t, om):
        A = ref.render_soft_ref(v, f, CAR_R, om, t, CAR_K, eps=1e-12)
        return -ref.soft_iou_ref(A, mask)

    def fd(fun, x, h=1e-6):
        out = np.zeros(3)
        for i in range(3):
            e = np.zeros(3)
            e[i] = h
            out[i] = (fun(x + e) - fun(x - e)) / (2 * h)
        return out

    fd_t, fd_o = fd(lambda x: loss(x, omega), CAR_T), fd(lambda x: loss(CAR_T, x), omega)
    assert np.linalg.norm(fd_t) > 1e-3
    assert _rel(gt[0], fd_t) < 1e-4 and _rel(go[0], fd_o) < 1e-4


def test_logsum_result_does_not_depend_on_face_order():
    """In a parallel launch faces meet a pixel in any order: with the faces permuted the
    logsum path gives the same silhouette, saturated set and gradient (float64)."""
    v, f = _car()
    views = ViewSet([CAR_K])
    g = np.random.default_rng(2).normal(size=views.n_pixels)
    perm = np.random.default_rng(3).permutation(len(f))
    A0, _, g0, _ = _run(v, f, views, g, dtype="float64", accumulate="logsum")
    A1, _, g1, _ = _run(v, f[perm], views, g, dtype="float64", accumulate="logsum")
    assert (A0 == 1.0).sum() > 20
    np.testing.assert_array_equal(A1 == 1.0, A0 == 1.0)
    assert np.abs(A1 - A0).max() < 1e-13 and _rel(g1, g0) < 1e-12


def test_accumulate_setting():
    assert RasterSettings().accumulation() == "product"
    assert RasterSettings(device="cuda").accumulation() == "logsum"
    with pytest.raises(ValueError, match="accumulate"):
        RasterSettings(accumulate="sum")
    with pytest.raises(ValueError, match="accumulate='product'"):
        RasterSettings(accumulate="product", device="cuda")


# --- the saturated-pixel rule, exactly -------------------------------------------------------


@pytest.mark.parametrize("accumulate", ["product", "logsum"])
def test_saturated_pixels_are_one_with_no_gradient(accumulate):
    """Saturation changes A by < eps and the gradient by the cut-off's order, below what a
    finite-difference check sees, so it is tested exactly: against the full log-sum of a
    rasteriser without the skip, a pixel with logsum < ln eps has A = 1 and dA = 0, and a dL/dA
    that is nonzero only there gives a zero gradient; every other pixel has A = 1 - exp(logsum)
    and dA = -exp(logsum)."""
    v, f = _car()
    views = ViewSet([CAR_K])
    n = views.n_pixels
    eps = 1e-4
    full = SoftRasterizer(MeshBatch.pack([(v, f)]),
                          RasterSettings(dtype="float64", interior_skip=False))
    ls = full.log_sum(full.forward([CAR_R], OMEGA, [CAR_T], views))
    sat = ls < math.log(eps)
    near = np.abs(ls - math.log(eps)) < 1e-9  # rounding may fall either way there
    assert sat.sum() > 20 and (~sat & (ls < 0)).sum() > 20
    A, dA, _, (rast, out) = _run(v, f, views, np.zeros(n), dtype="float64",
                                 accumulate=accumulate)
    assert (A[sat & ~near] == 1.0).all() and (dA[sat & ~near] == 0.0).all()
    keep = ~sat & ~near
    np.testing.assert_allclose(A[keep], 1.0 - np.exp(ls[keep]), rtol=0, atol=1e-13)
    np.testing.assert_allclose(dA[keep], -np.exp(ls[keep]), rtol=1e-12, atol=1e-300)
    gt, go = rast.backward(out, np.where(sat, 1.0, 0.0))
    assert not gt.numpy().any() and not go.numpy().any()
    # ... and the pixels just short of saturation do carry a gradient
    gt, _ = rast.backward(out, np.where(~sat & (ls < math.log(eps) + 1.0), 1.0, 0.0))
    assert np.abs(gt.numpy()).max() > 0.0


# --- memory -----------------------------------------------------------------------------------


def test_record_slots_count_in_int64():
    """Record slots are reserved by an int64 atomic add: started near 2^31, the count passes
    it without wrapping, no face stores a record (they do not fit) and nothing is written out
    of bounds (the caller then grows the buffer or raises, see the next test)."""
    v, f = _car()
    views = ViewSet([CAR_K])
    rast = SoftRasterizer(MeshBatch.pack([(v, f)]))
    rast.forward([CAR_R], None, [CAR_T], views)
    ks, recs = rast.ks, rast.records
    count = wp.array(np.array([2**31 - 5], np.int64), dtype=wp.int64)
    recs.pix.fill_(-1)
    recs.face.fill_(wp.vec2i(7, 7))
    wp.launch(ks.scatter_rec["product"], dim=len(f),
              inputs=rast.scatter_inputs(0, store=True),
              outputs=rast.scatter_outputs(0)[:-1] + [count])
    total = int(count.numpy()[0])
    assert total > 2**31  # (an int32 count would be negative here)
    assert (recs.pix.numpy() == -1).all()
    fr = recs.face.numpy()[0]  # band 0's row
    assert (fr[:, 1] == 0).all()


def test_memory_bound_raises_before_allocating():
    v, f = _car()
    big = ViewSet([Intrinsics(2000.0, 2000.0, 256.0, 256.0, 512, 512)])
    rast = SoftRasterizer(MeshBatch.pack([(v, f)]), RasterSettings(max_buffer_mb=8))
    cap = rast.records.cap
    # the records this car needs at 512^2 (tens of MB) exceed 8 MiB: an error naming the setting
    with pytest.raises(RasterMemoryError, match="max_buffer_mb = 8"):
        rast.forward([CAR_R], None, [CAR_T], big)
    assert rast.records.cap == cap  # nothing was allocated
    # the pixel buffers alone: 2^28 pixels need GBs, refused before any allocation
    huge = ViewSet([Intrinsics(1e4, 1e4, 8192.0, 8192.0, 16384, 16384)])
    with pytest.raises(MemoryError, match="max_buffer_mb"):
        SoftRasterizer(MeshBatch.pack([(v, f)])).forward([CAR_R], None, [CAR_T], huge)
    with pytest.raises(ValueError, match="max_buffer_mb"):
        RasterSettings(max_buffer_mb=0)


def test_buffers_shrink_back():
    """After a large call, a call needing under a quarter of the buffers held gets smaller
    ones (pixel buffers and pair records), with the same result as a fresh rasteriser."""
    v, f = _car()
    small = ViewSet([CAR_K])
    large = ViewSet([Intrinsics(230.0, 230.0, 600.0, 500.0, 1200, 1000)])  # 1.2 M pixels
    rast = SoftRasterizer(MeshBatch.pack([(v, f)]))
    rast.forward([CAR_R], None, [CAR_T], large)
    big_pix = rast.px.cap
    rast.records.grow(3 << 20)  # as if a call had needed millions of records
    A = rast.forward([CAR_R], None, [CAR_T], small).alpha.numpy().copy()
    assert rast.px.cap < big_pix // 4
    rast.forward([CAR_R], None, [CAR_T], small)
    assert rast.records.cap == rast.records.base_cap
    fresh = SoftRasterizer(MeshBatch.pack([(v, f)])).forward([CAR_R], None, [CAR_T], small)
    np.testing.assert_array_equal(A, fresh.alpha.numpy())


# --- validation before any launch ------------------------------------------------------------


def test_vertices_that_overflow_float32():
    v, f = _car()
    v = v.copy()
    v[3, 1] = 1e39
    mesh = MeshBatch.pack([(v, f)])
    with pytest.raises(ValueError, match="vertices .*float32"):
        SoftRasterizer(mesh)
    with pytest.raises(ValueError, match="vertices .*float32"):
        hard_rasterize(mesh, [CAR_R], [CAR_T], ViewSet([CAR_K]))
    SoftRasterizer(mesh, RasterSettings(dtype="float64"))  # fits float64


def test_pose_that_overflows_float32():
    rast = SoftRasterizer(MeshBatch.pack([_car()]))
    with pytest.raises(ValueError, match="^t .*float32"):
        rast.forward([CAR_R], None, [[0.0, 1e39, 9.0]], ViewSet([CAR_K]))


def test_sigma_out_of_the_dtype_range():
    with pytest.raises(ValueError, match="sigma"):
        RasterSettings(sigma=1e-40)  # float32: 1 / sigma = inf
    with pytest.raises(ValueError, match="sigma"):
        RasterSettings(sigma=1e-320, dtype="float64")
    with pytest.raises(ValueError, match="sigma"):
        RasterSettings(sigma=1e38)  # float32: the cut-off radius^2 = inf
    RasterSettings(sigma=1e-30, dtype="float64")
    rast = SoftRasterizer(MeshBatch.pack([_car()]))
    with pytest.raises(ValueError, match="sigma"):
        rast.set_sigma(1e-45)


def test_image_sizes_that_overflow_int32():
    with pytest.raises(ValueError, match="int32"):
        ViewSet([Intrinsics(1e3, 1e3, 10.0, 10.0, 50000, 50000)])
    with pytest.raises(ValueError, match="int32"):
        ViewSet([Intrinsics(1e3, 1e3, 10.0, 10.0, 40000, 30000)] * 2)


def test_iou_before_forward_is_a_clear_error():
    rast = SoftRasterizer(MeshBatch.pack([_car()]))
    with pytest.raises(RuntimeError, match="forward"):
        rast.iou_forward(None, np.zeros(CAR_K.width * CAR_K.height))
    with pytest.raises(RuntimeError, match="iou_forward"):
        rast.iou_backward(None, [-1.0])


@pytest.mark.parametrize("R,what", [(2.0 * np.eye(3), "R R"), (np.diag([1.0, 1.0, -1.0]), "det"),
                                    (CAR_R + 0.01, "R R")])
def test_rotation_that_is_not_orthonormal(R, what):
    rast = SoftRasterizer(MeshBatch.pack([_car()]))
    with pytest.raises(ValueError, match=f"R0\\[0\\] is not a rotation.*{what}"):
        rast.forward([R], None, [CAR_T], ViewSet([CAR_K]))
    with pytest.raises(ValueError, match="R\\[0\\] is not a rotation"):
        hard_rasterize(MeshBatch.pack([_car()]), [R], [CAR_T], ViewSet([CAR_K]))


def test_float_instance_view_index():
    rast = SoftRasterizer(MeshBatch.pack([_car()]))
    views = ViewSet([CAR_K, CAR_K])
    with pytest.raises(ValueError, match="inst_view .*integer"):
        rast.forward([CAR_R], None, [CAR_T], views, inst_view=[1.0])
    with pytest.raises(ValueError, match="inst_view .*integer"):
        rast.forward([CAR_R], None, [CAR_T], views, inst_view=[0.7])
    rast.forward([CAR_R], None, [CAR_T], views, inst_view=np.array([1], np.int64))


def test_mask_values():
    """bool, 0/1 and 0/255 integer masks give the same IoU (0/255 divided by 255 explicitly);
    other values are a ValueError naming the argument; weights must be >= 0."""
    rast = SoftRasterizer(MeshBatch.pack([_car()]))
    views = ViewSet([CAR_K])
    out = rast.forward([CAR_R], None, [CAR_T], views)
    m = np.asarray(out.alpha.numpy()) > 0.5
    ious = [float(rast.iou_forward(out, x).iou.numpy()[0]) for x in
            (m.astype(np.float32), m, m.astype(np.uint8), m.astype(np.int64) * 255,
             wp.array(m.astype(np.float32)))]
    assert ious[0] > 0.5 and ious == [ious[0]] * 5
    for bad in (m * 2, m * 2.0, m * 254, m - 0.5):
        with pytest.raises(ValueError, match="^mask"):
            rast.iou_forward(out, bad)
    with pytest.raises(ValueError, match="^mask"):
        rast.iou_forward(out, wp.array((m * 255).astype(np.float32)))
    with pytest.raises(ValueError, match="^weight"):
        rast.iou_forward(out, m, -np.ones(m.size))
    with pytest.raises(ValueError, match="^mask"):
        mask_values("mask", np.array(["a"]))
    np.testing.assert_array_equal(mask_values("mask", np.array([0, 255], np.uint8)), [0.0, 1.0])
