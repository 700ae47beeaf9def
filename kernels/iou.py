"""Soft IoU between soft silhouettes and target masks, per view (Warp).

``inter_k = sum_p w_p A_p M_p``, ``union_k = sum_p w_p (A_p + M_p - A_p M_p)`` over the pixels of
view k, ``IoU_k = inter_k / union_k`` (0 when union_k = 0). ``M`` is the target mask in [0, 1];
``w`` a per-pixel weight (1 counts, 0 ignores: e.g. pixels that nearer cars cover).
Differentiable in A.
"""

import warp as wp

from .common import ViewLayout, family


def _soft_iou(scalar) -> dict:
    @wp.kernel
    def sums(
        A: wp.array(dtype=scalar),
        M: wp.array(dtype=scalar),
        W: wp.array(dtype=scalar),
        views: ViewLayout,
        inter: wp.array(dtype=scalar),
        union_: wp.array(dtype=scalar),
    ):
        """Add row j of view k into inter[k], union_[k] (launch: views x max height; pixels
        flat, ``views``). One add per row into the sums."""
        k, j = wp.tid()
        if j >= views.h[k]:
            return
        w = views.w[k]
        base = views.off[k] + j * w
        si = scalar(0.0)
        su = scalar(0.0)
        for i in range(w):
            a = A[base + i]
            m = M[base + i]
            wt = W[base + i]
            si += wt * a * m
            su += wt * (a + m - a * m)
        wp.atomic_add(inter, k, si)
        wp.atomic_add(union_, k, su)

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

    return dict(sums=sums, ratio=ratio)


kernels = family(_soft_iou)
