"""Torch bridge: differentiable soft silhouettes for torch code, zero-copy through DLPack.

:func:`soft_silhouette` wraps :class:`~nmr6d.render.soft.SoftRasterizer` in a
``torch.autograd.Function``. The forward hands ``t`` and ``omega`` to the Warp kernels as
DLPack views (the kernels read the tensors' own memory) and returns the silhouette as a DLPack
view of a Warp array made for this call; the backward hands ``grad_output`` over the same way
and returns the Warp gradient buffers as tensors. Warp arrays carry no torch autograd of their
own: this Function connects the two.

Shapes: t [B, 3] metres and omega [B, 3] radians, camera frame (OpenCV), float32 or float64 on
the CPU (the rasteriser's dtype and device); R0 [B, 3, 3] (held fixed). The output is flat
[n_pixels]; :func:`split_views` gives [h, w] images.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

import kernels

from .batch import ViewSet
from .soft import SoftRasterizer

_TORCH_DTYPE = {"float32": torch.float32, "float64": torch.float64}


def to_warp(x: torch.Tensor, dtype) -> wp.array:
    """Zero-copy Warp view of a contiguous torch tensor through DLPack (int64 must be cast to
    int32 by the caller: Warp's kernels take int32 indices)."""
    kernels.init()
    return wp.from_dlpack(torch.utils.dlpack.to_dlpack(x), dtype=dtype)


def to_torch(a: wp.array) -> torch.Tensor:
    """Zero-copy torch view of a Warp array through DLPack."""
    return torch.utils.dlpack.from_dlpack(a)


class _SoftSilhouette(torch.autograd.Function):
    """One differentiable render. Per-call state lives in ``ctx``: ``t`` and ``omega`` saved
    with ``ctx.save_for_backward`` (changing either in place after the forward makes the
    backward raise through torch's version counter, where the kernels would have re-read the
    changed values), and the forward's :class:`~nmr6d.render.soft.SoftOutput` (``ctx.out``).
    When another forward replaced that output's state (a second render before this
    backward), the backward first reruns this call's forward with its own inputs and settings
    (``SoftRasterizer.rerun``), so each backward gets its own forward's gradient in any order
    (tests/test_bridge.py); R0 and inst_view are read from the call's own copies there, so
    changing the caller's R0 (numpy, or a tensor sharing its memory) in place between the
    forward and the backward changes nothing (tests/test_render_defects.py)."""

    @staticmethod
    def forward(ctx, t, omega, rast: SoftRasterizer, R0, views: ViewSet, inst_view):
        s = rast.settings
        want = _TORCH_DTYPE[s.dtype]
        if t.dtype != want or omega.dtype != want:
            raise ValueError(
                f"t and omega must be {want} for a {s.dtype} rasteriser, "
                f"got {t.dtype} and {omega.dtype}"
            )
        vec3 = rast.kp.vec3
        t_c, o_c = t.detach().contiguous(), omega.detach().contiguous()
        wt, wo = to_warp(t_c, vec3), to_warp(o_c, vec3)
        wt.requires_grad = True
        wo.requires_grad = True
        need_grad = bool(ctx.needs_input_grad[0] or ctx.needs_input_grad[1])
        out = rast.forward(R0, wo, wt, views, inst_view, requires_grad=need_grad,
                           fresh_output=True)
        ctx.save_for_backward(t, omega)
        ctx.rast = rast
        ctx.out = out
        ctx.keep = (t_c, o_c)  # the Warp views point into these (copies when not contiguous)
        return to_torch(out.alpha)

    @staticmethod
    def backward(ctx, grad_A):
        ctx.saved_tensors  # noqa: B018 - raises if t or omega changed in place since
        rast: SoftRasterizer = ctx.rast
        if not rast.is_current(ctx.out):
            # another forward reused the rasteriser's tapes since (same inputs, checked
            # unchanged above, and the same settings, e.g. its sigma)
            ctx.out = rast.rerun(ctx.out)
        out = ctx.out
        rast.backward(out, to_warp(grad_A.contiguous(), rast.scalar))
        # Clone: the buffers are refilled by the next backward (B x 3 numbers, not images).
        gt = to_torch(out.call.t.grad).reshape(-1, 3).clone()
        go = to_torch(out.call.omega.grad).reshape(-1, 3).clone()
        return gt, go, None, None, None, None


def soft_silhouette(
    rast: SoftRasterizer,
    t: torch.Tensor,
    R0,
    views: ViewSet,
    omega: torch.Tensor | None = None,
    inst_view=None,
) -> torch.Tensor:
    """Differentiable soft silhouettes, flat [n_pixels] tensor in [0, 1].

    t [B, 3] metres and omega [B, 3] radians (default zeros) are differentiable; R0 [B, 3, 3]
    numpy or tensor, fixed. Pose convention: ``v_cam = so3_exp(omega) @ R0 @ v + t``.
    """
    if omega is None:
        omega = torch.zeros_like(t)
    R0 = R0.detach().cpu().numpy() if isinstance(R0, torch.Tensor) else np.asarray(R0)
    return _SoftSilhouette.apply(t, omega, rast, R0, views, inst_view)


def soft_iou(
    A: torch.Tensor, mask: torch.Tensor, views: ViewSet, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """Soft IoU per view [n_views] in torch, the formula of :mod:`kernels.iou`:
    sum(w A M) / sum(w (A + M - A M)), 0 where the union is 0. A, mask, weight [n_pixels]."""
    pv = torch.from_numpy(views.pix_view().astype(np.int64))
    w = torch.ones_like(A) if weight is None else weight
    inter = torch.zeros(len(views), dtype=A.dtype).index_add_(0, pv, w * A * mask)
    union = torch.zeros(len(views), dtype=A.dtype).index_add_(0, pv, w * (A + mask - A * mask))
    return torch.where(
        union > 0, inter / union.clamp_min(torch.finfo(A.dtype).tiny), torch.zeros_like(union)
    )


def split_views(flat: torch.Tensor, views: ViewSet) -> list[torch.Tensor]:
    """Flat [n_pixels] tensor -> list of [h, w] views (views of the same memory)."""
    return [
        flat[o : o + h * w].view(int(h), int(w))
        for o, h, w in zip(views.off, views.h, views.w, strict=True)
    ]
