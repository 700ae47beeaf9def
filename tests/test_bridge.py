"""Torch bridge: zero-copy DLPack hand-over and torch.autograd.gradcheck through the kernels."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from nmr6d.bridge import soft_iou, soft_silhouette, split_views, to_torch, to_warp
from nmr6d.corpus import generate_model
from nmr6d.geometry import Intrinsics, euler_to_matrix
from nmr6d.raster import MeshBatch, RasterSettings, SoftRasterizer, ViewSet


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
    assert rast.t.ptr == t.data_ptr()  # the kernels read the tensor's own memory
    assert A.data_ptr() == rast.A.ptr  # and the result is a view of the Warp output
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
    iou_w, gt, _ = ref.loss_and_grad(R0, None, t.detach().numpy(), VIEWS,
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
