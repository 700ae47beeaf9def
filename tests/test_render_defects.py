"""Four holes in the render and refiner APIs, each closed and held: a call's own copy of R0 and
inst_view (an in-place change before its backward changes nothing), a mask of the wrong shape
refused, intrinsics that overflow the rasteriser's dtype refused, and the refiner's inputs
(an empty mesh, stop_iou outside (0, 1]) refused naming the field."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nmr6d.corpus import generate_model
from nmr6d.geometry import Intrinsics, euler_to_matrix
from nmr6d.refine import CarInput, RefineConfig
from nmr6d.render import MeshBatch, RasterSettings, SoftRasterizer, ViewSet, hard_rasterize
from nmr6d.render.torch import soft_silhouette

R0 = np.stack([euler_to_matrix([0.15, 0.4, np.pi]), euler_to_matrix([0.2, -0.8, -np.pi])])
R_OTHER = np.stack([euler_to_matrix([0.0, 1.2, 0.0]), euler_to_matrix([0.5, 0.3, 0.1])])
T = np.array([[0.1, 0.2, 9.0], [-0.1, 0.3, 11.0]])
OMEGA = np.array([[0.01, -0.02, 0.03], [0.0, 0.02, -0.01]])
VIEWS = ViewSet([Intrinsics(120.0, 120.0, 14.0, 10.0, 28, 20),
                 Intrinsics(100.0, 110.0, 12.0, 9.0, 24, 18)])
IV = np.array([0, 1])
F64 = RasterSettings(dtype="float64")


def _mesh() -> MeshBatch:
    ms = [generate_model(i * 30 + 5) for i in range(2)]
    return MeshBatch.pack([(m.pose_vertices(), m.faces) for m in ms])


def _g_alpha() -> np.ndarray:
    return np.random.default_rng(3).normal(size=VIEWS.n_pixels)


def _reference_grad(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """dL/dt, dL/domega (B, 3) of L = sum(g A) at (R0, OMEGA, T), from a rasteriser that saw
    nothing else; checked here against central finite differences in t (float64)."""
    rast = SoftRasterizer(_mesh(), F64)
    gt, go = rast.backward(rast.forward(R0, OMEGA, T, VIEWS, IV), g)
    gt, go = gt.numpy().astype(np.float64).copy(), go.numpy().astype(np.float64).copy()
    fresh = SoftRasterizer(_mesh(), F64)

    def loss(t: np.ndarray) -> float:
        out = fresh.forward(R0, OMEGA, t, VIEWS, IV, requires_grad=False)
        return float(g @ out.alpha.numpy())

    h = 1e-6
    fd = np.zeros_like(T)
    for b in range(2):
        for k in range(3):
            d = np.zeros_like(T)
            d[b, k] = h
            fd[b, k] = (loss(T + d) - loss(T - d)) / (2 * h)
    np.testing.assert_allclose(gt, fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())
    return gt, go


def test_rerun_ignores_in_place_changes_to_r0_and_inst_view():
    """A render, then its caller's R0 and inst_view changed in place and another render, then
    the first render's rerun and backward: its own forward's silhouette and gradient."""
    g = _g_alpha()
    want_t, want_o = _reference_grad(g)
    rast = SoftRasterizer(_mesh(), F64)
    R, iv, t = R0.copy(), IV.copy(), T.copy()
    first = rast.forward(R, OMEGA, t, VIEWS, iv, fresh_output=True)
    A = first.alpha.numpy().copy()
    R[:] = R_OTHER
    iv[:] = [1, 0]
    t[:] = T + 0.5
    rast.forward(R, OMEGA, t, VIEWS, iv)
    again = rast.rerun(first)
    np.testing.assert_array_equal(again.alpha.numpy(), A)
    gt, go = rast.backward(again, g)
    np.testing.assert_allclose(gt.numpy(), want_t, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(go.numpy(), want_o, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("as_tensor", [False, True])
def test_bridge_gradient_ignores_in_place_change_to_r0(as_tensor):
    """The torch bridge: R0 (numpy, or a tensor whose .numpy() shares its memory) changed in
    place after a render and another render before its backward: the first render's own
    gradient (the one finite differences give)."""
    g = _g_alpha()
    want_t, want_o = _reference_grad(g)
    rast = SoftRasterizer(_mesh(), F64)
    R = torch.tensor(R0) if as_tensor else R0.copy()
    t = torch.tensor(T, requires_grad=True)
    omega = torch.tensor(OMEGA, requires_grad=True)
    A = soft_silhouette(rast, t, R, VIEWS, omega=omega, inst_view=IV)
    R[:] = torch.tensor(R_OTHER) if as_tensor else R_OTHER
    soft_silhouette(rast, torch.tensor(T + 0.3), R, VIEWS, inst_view=IV)
    (A * torch.tensor(g)).sum().backward()
    np.testing.assert_allclose(t.grad.numpy(), want_t, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(omega.grad.numpy(), want_o, rtol=1e-10, atol=1e-12)


def test_iou_refuses_a_mask_of_the_wrong_shape():
    """A mask of the right pixel count but another 2-D shape is refused (it would be read
    scrambled); flat, or the one view's (h, w) image, is accepted and means the same."""
    K = VIEWS.intrinsics[0]
    one = ViewSet([K])
    mesh = MeshBatch.pack([(generate_model(5).pose_vertices(), generate_model(5).faces)])
    rast = SoftRasterizer(mesh, F64)
    out = rast.forward(R0[:1], None, T[:1], one)
    img = np.zeros((K.height, K.width), bool)
    img[4:16, 6:20] = True
    flat = float(rast.iou_forward(out, img.ravel()).iou.numpy()[0])
    assert float(rast.iou_forward(out, img).iou.numpy()[0]) == flat
    with pytest.raises(ValueError, match=r"mask: need shape \(560,\).*\(20, 28\).*got \(28, 20\)"):
        rast.iou_forward(out, img.reshape(K.width, K.height))
    with pytest.raises(ValueError, match=r"weight: need shape .*got \(28, 20\)"):
        rast.iou_forward(out, img.ravel(), np.ones((K.width, K.height)))
    # several views: only the packed flat layout
    rast2 = SoftRasterizer(_mesh(), F64)
    out2 = rast2.forward(R0, None, T, VIEWS, IV)
    n = VIEWS.n_pixels
    with pytest.raises(ValueError, match=rf"mask: need shape \({n},\).*got \(2, {n // 2}\)"):
        rast2.iou_forward(out2, np.zeros((2, n // 2)))


@pytest.mark.parametrize("field", ["fx", "fy", "cx", "cy"])
def test_intrinsics_beyond_float32_are_refused(field):
    """An intrinsic finite in float64 but inf in float32 (1e39): a float32 rasteriser (soft
    and hard) refuses it naming the view and the field; float64 renders it."""
    kw = dict(fx=120.0, fy=120.0, cx=14.0, cy=10.0, width=28, height=20)
    kw[field] = 1e39
    views = ViewSet([VIEWS.intrinsics[0], Intrinsics(**kw)])
    mesh = _mesh()
    with pytest.raises(ValueError, match=rf"views\[1\]\.{field} = 1e\+39 is beyond float32"):
        SoftRasterizer(mesh).forward(R0, None, T, views, IV)
    with pytest.raises(ValueError, match=rf"views\[1\]\.{field}"):
        hard_rasterize(mesh, R0, T, views, IV)
    out = SoftRasterizer(mesh, F64).forward(R0, None, T, views, IV)
    assert np.all(np.isfinite(out.alpha.numpy()))


def test_refiner_inputs_are_checked():
    """An empty or malformed mesh is a ValueError naming it (not numpy's zero-size error);
    stop_iou must lie in (0, 1]."""
    m = generate_model(5)
    v, f = m.pose_vertices(), m.faces
    mask = np.zeros((20, 28), bool)
    car = dict(R=R0[0], t=T[0], mask=mask)
    with pytest.raises(ValueError, match=r"vertices must be a non-empty.*\(0, 3\)"):
        CarInput(np.zeros((0, 3)), f, **car)
    with pytest.raises(ValueError, match=r"faces must be a non-empty.*\(0, 3\)"):
        CarInput(v, np.zeros((0, 3), np.int64), **car)
    with pytest.raises(ValueError, match="faces must be a non-empty.*float"):
        CarInput(v, f.astype(float), **car)
    with pytest.raises(ValueError, match=rf"faces index vertices 0..{len(v) - 1}"):
        CarInput(v, np.where(f == 0, len(v), f), **car)
    with pytest.raises(ValueError, match="vertices must be a non-empty, finite"):
        CarInput(np.where(v == v[0, 0], np.nan, v), f, **car)
    CarInput(v, f, **car)
    for bad in (0.0, -0.1, 1.01, float("nan")):
        with pytest.raises(ValueError, match=r"stop_iou must lie in \(0, 1\]"):
            RefineConfig(stop_iou=bad)
    assert RefineConfig(stop_iou=1.0).stop_iou == 1.0
