"""Torch bridge: zero-copy DLPack hand-over and torch.autograd.gradcheck through the kernels."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from nmr6d.corpus import generate_model
from nmr6d.geometry import Intrinsics, euler_to_matrix
from nmr6d.render import MeshBatch, RasterSettings, SoftRasterizer, ViewSet
from nmr6d.render.torch import soft_iou, soft_silhouette, split_views, to_torch, to_warp


def _cars(n: int = 2):
    ms = [generate_model(i * 30 + 5) for i in range(n)]
    return [(m.pose_vertices(), m.faces) for m in ms]


R0 = np.stack([euler_to_matrix([0.15, 0.4, np.pi]), euler_to_matrix([0.2, -0.8, -np.pi])])
VIEWS = ViewSet([Intrinsics(120.0, 120.0, 14.0, 10.0, 28, 20),
                 Intrinsics(100.0, 110.0, 12.0, 9.0, 24, 18)])


def test_dlpack_shares_memory():
    x = torch.arange(12, dtype=torch.float32).reshape(4, 3)
    w = to_warp(x, wp.vec3)
    assert w.ptr == x.data_ptr() and w.shape == (4,)
    x[1, 2] = 42.0  # a write through torch is seen by Warp
    assert w.numpy()[1, 2] == 42.0
    back = to_torch(w)
    assert back.data_ptr() == x.data_ptr()


def test_forward_hands_tensors_over_without_copies():
    rast = SoftRasterizer(MeshBatch.pack(_cars()), RasterSettings())
    t = torch.tensor([[0.1, 0.2, 9.0], [-0.1, 0.3, 11.0]], requires_grad=True)
    A = soft_silhouette(rast, t, R0, VIEWS, inst_view=[0, 1])
    out = A.grad_fn.out  # (the autograd node is the Function's ctx)
    assert out.call.t.ptr == t.data_ptr()  # the kernels read the tensor's own memory
    assert A.data_ptr() == out.alpha.ptr  # and the result is a view of the Warp output
    imgs = split_views(A, VIEWS)
    assert imgs[0].shape == (20, 28) and imgs[1].shape == (18, 24)
    assert 0.1 < float(imgs[0].detach().mean()) < 0.9
    A2 = soft_silhouette(rast, t.detach() + 0.1, R0, VIEWS, inst_view=[0, 1])
    assert A2.data_ptr() != A.data_ptr()  # a fresh output per call: A is not overwritten


def test_backward_matches_warp_gradient():
    rast = SoftRasterizer(MeshBatch.pack(_cars()), RasterSettings(dtype="float64"))
    t = torch.tensor([[0.1, 0.2, 9.0], [-0.1, 0.3, 11.0]], dtype=torch.float64,
                     requires_grad=True)
    mask = (torch.rand(VIEWS.n_pixels, generator=torch.Generator().manual_seed(0)) > 0.5)
    iou = soft_iou(soft_silhouette(rast, t, R0, VIEWS, inst_view=[0, 1]), mask.double(), VIEWS)
    (-iou.sum()).backward()
    ref = SoftRasterizer(MeshBatch.pack(_cars()), RasterSettings(dtype="float64"))
    iou_w, gt, _, _ = ref.loss_and_grad(R0, None, t.detach().numpy(), VIEWS,
                                        mask.double().numpy(), inst_view=[0, 1])
    np.testing.assert_allclose(iou.detach().numpy(), iou_w, rtol=1e-12)
    np.testing.assert_allclose(t.grad.numpy(), gt, rtol=1e-9, atol=1e-12)


def test_gradcheck_float64_t_and_rotation():
    rast = SoftRasterizer(MeshBatch.pack(_cars()), RasterSettings(dtype="float64", eps=1e-12))
    t = torch.tensor([[0.1, 0.2, 9.0], [-0.1, 0.3, 11.0]], dtype=torch.float64,
                     requires_grad=True)
    om = torch.tensor([[0.01, -0.02, 0.03], [0.0, 0.05, -0.01]], dtype=torch.float64,
                      requires_grad=True)
    mask = (torch.rand(VIEWS.n_pixels, generator=torch.Generator().manual_seed(1)) > 0.5).double()

    def f(t, om):
        return soft_iou(soft_silhouette(rast, t, R0, VIEWS, om, inst_view=[0, 1]), mask, VIEWS)

    assert torch.autograd.gradcheck(f, (t, om), eps=1e-6, atol=1e-7, rtol=1e-4)


def test_dtype_mismatch_is_an_error():
    rast = SoftRasterizer(MeshBatch.pack(_cars(1)), RasterSettings(dtype="float32"))
    t = torch.zeros(1, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="float32"):
        soft_silhouette(rast, t, R0[:1], ViewSet([VIEWS.intrinsics[0]]))


def _mask(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(VIEWS.n_pixels, generator=g) > 0.5).double()


def _ref_grad(t: np.ndarray, mask: torch.Tensor, sigma: float = 0.5) -> np.ndarray:
    ref = SoftRasterizer(MeshBatch.pack(_cars()), RasterSettings(dtype="float64", sigma=sigma))
    return ref.loss_and_grad(R0, None, t, VIEWS, mask.numpy(), inst_view=[0, 1])[1]


def test_in_place_change_after_forward_raises():
    """The backward reads t's memory (a DLPack view): changing t in place after the forward
    would give a gradient at the new t with no error; saved for backward, it raises."""
    rast = SoftRasterizer(MeshBatch.pack(_cars()), RasterSettings(dtype="float64"))
    t = torch.tensor([[0.1, 0.2, 9.0], [-0.1, 0.3, 11.0]], dtype=torch.float64,
                     requires_grad=True)
    loss = -soft_iou(soft_silhouette(rast, t, R0, VIEWS, inst_view=[0, 1]), _mask(0),
                     VIEWS).sum()
    with torch.no_grad():
        t += 0.05
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        loss.backward()


def test_each_backward_gets_its_own_forward():
    """Two renders through one rasteriser before either backward (the second with another
    sigma): the backwards, in reverse order, each give their own forward's gradient (the
    bridge replays a forward whose tapes a later one reused, with that call's settings)."""
    rast = SoftRasterizer(MeshBatch.pack(_cars()), RasterSettings(dtype="float64"))
    t1 = torch.tensor([[0.1, 0.2, 9.0], [-0.1, 0.3, 11.0]], dtype=torch.float64,
                      requires_grad=True)
    t2 = torch.tensor([[0.2, 0.1, 9.5], [-0.2, 0.3, 10.0]], dtype=torch.float64,
                      requires_grad=True)
    l1 = -soft_iou(soft_silhouette(rast, t1, R0, VIEWS, inst_view=[0, 1]), _mask(1), VIEWS).sum()
    rast.set_sigma(0.8)
    l2 = -soft_iou(soft_silhouette(rast, t2, R0, VIEWS, inst_view=[0, 1]), _mask(2), VIEWS).sum()
    l1.backward()  # replays forward 1 (sigma 0.5)
    l2.backward()  # replays forward 2 (sigma 0.8)
    assert rast.settings.sigma == 0.8
    g1 = _ref_grad(t1.detach().numpy(), _mask(1), 0.5)
    g2 = _ref_grad(t2.detach().numpy(), _mask(2), 0.8)
    assert np.abs(g1).max() > 1e-3 and np.abs(g1 - g2).max() > 1e-3
    np.testing.assert_allclose(t1.grad.numpy(), g1, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(t2.grad.numpy(), g2, rtol=1e-9, atol=1e-12)


def test_stale_backward_on_the_rasteriser_raises():
    """Without the bridge, a backward handed an earlier forward's call is an error, not the
    later forward's gradient."""
    rast = SoftRasterizer(MeshBatch.pack(_cars(1)), RasterSettings())
    views = ViewSet([VIEWS.intrinsics[0]])
    first = rast.forward(R0[:1], None, [[0.1, 0.2, 9.0]], views)
    second = rast.forward(R0[:1], None, [[0.1, 0.2, 9.5]], views)
    g = np.ones(views.n_pixels)
    with pytest.raises(RuntimeError, match="run that forward again"):
        rast.backward(first, g)
    rast.backward(second, g)
