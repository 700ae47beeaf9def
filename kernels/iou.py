"""Soft IoU between soft silhouettes and target masks, per view (Warp).

``inter_k = sum_p w_p A_p M_p``, ``union_k = sum_p w_p (A_p + M_p - A_p M_p)`` over the pixels of
view k, ``IoU_k = inter_k / union_k`` (0 when union_k = 0). ``M`` is the target mask in [0, 1];
``w`` a per-pixel weight (1 counts, 0 ignores: e.g. pixels that nearer cars cover).
Differentiable in A.
"""

from types import SimpleNamespace

import warp as wp


def _make(scalar):
    @wp.kernel
    def sums(
        A: wp.array(dtype=scalar),
        M: wp.array(dtype=scalar),
        W: wp.array(dtype=scalar),
        pix_view: wp.array(dtype=wp.int32),
        inter: wp.array(dtype=scalar),
        union_: wp.array(dtype=scalar),
    ):
        p = wp.tid()
        k = pix_view[p]
        a = A[p]
        m = M[p]
        inter[k] += W[p] * a * m
        union_[k] += W[p] * (a + m - a * m)

    @wp.kernel
    def ratio(
        inter: wp.array(dtype=scalar), union_: wp.array(dtype=scalar), iou: wp.array(dtype=scalar)
    ):
        k = wp.tid()
        u = union_[k]
        v = scalar(0.0)
        if u > scalar(0.0):
            v = inter[k] / u
        iou[k] = v

    return SimpleNamespace(scalar=scalar, sums=sums, ratio=ratio)


_KERNELS = {wp.float32: _make(wp.float32), wp.float64: _make(wp.float64)}


def kernels(scalar=wp.float32) -> SimpleNamespace:
    """The soft-IoU kernel family for ``scalar`` (wp.float32 or wp.float64)."""
    return _KERNELS[scalar]
