"""Dense SoftRas soft silhouette, its vector-Jacobian product, the soft IoU and the loss
(formulas 2-4 of :mod:`nmr6d.reference`)."""

from __future__ import annotations

import numpy as np

from nmr6d.geometry import Intrinsics
from nmr6d.reference.common import (
    DEFAULT_AREA_EPS,
    DEFAULT_EPS,
    DEFAULT_SIGMA,
    DEFAULT_ZNEAR,
    _check_faces,
    _check_image,
    _check_size,
    _check_soft_params,
    _chunks,
    _finite_array,
    _float_array,
    _pixel_centres,
    active_faces_ref,
)
from nmr6d.reference.pose import _Posed

# --------------------------------------------------------------------------------------------
# Soft silhouette
# --------------------------------------------------------------------------------------------


def cutoff_r2(sigma: float = DEFAULT_SIGMA, eps: float = DEFAULT_EPS) -> float:
    """Squared cut-off radius ``r2 = sigma * ln((1 - eps) / eps)`` in px^2 (outside pairs beyond
    it are dropped; there ``sigmoid(-d2 / sigma) < eps``)."""
    return float(sigma * np.log((1.0 - eps) / eps))


def _pairs(fuv: np.ndarray, px: np.ndarray, py: np.ndarray) -> dict[str, np.ndarray]:
    """Per (face, pixel) geometry for faces fuv (F, 3, 2) px and pixel centres px, py (P,).

    Edge k runs from vertex k to vertex (k + 1) % 3. Returns arrays of shape (F, P):
    ``d2`` (squared distance to the nearest edge), ``k`` (argmin edge, first on ties),
    ``s`` (segment parameter on that edge), ``rx, ry`` (p minus the nearest edge point),
    ``inside`` (bool).
    """
    ax, ay = fuv[:, :, 0, None], fuv[:, :, 1, None]  # (F, 3, 1)
    bx, by = np.roll(ax, -1, axis=1), np.roll(ay, -1, axis=1)
    ex, ey = bx - ax, by - ay
    wx, wy = px[None, None, :] - ax, py[None, None, :] - ay  # (F, 3, P)
    ee = ex * ex + ey * ey
    dot = wx * ex + wy * ey
    s = np.zeros_like(dot)
    np.divide(dot, ee, out=s, where=np.broadcast_to(ee > 0, dot.shape))
    np.clip(s, 0.0, 1.0, out=s)
    rx, ry = wx - s * ex, wy - s * ey
    d2k = rx * rx + ry * ry
    k = np.argmin(d2k, axis=1)  # (F, P)
    kk = k[:, None, :]
    cr = ex * wy - ey * wx
    inside = np.all(cr >= 0, axis=1) | np.all(cr <= 0, axis=1)
    return {
        "d2": np.take_along_axis(d2k, kk, 1)[:, 0],
        "k": k,
        "s": np.take_along_axis(s, kk, 1)[:, 0],
        "rx": np.take_along_axis(rx, kk, 1)[:, 0],
        "ry": np.take_along_axis(ry, kk, 1)[:, 0],
        "inside": inside,
    }


def _softplus(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0) + np.log1p(np.exp(-np.abs(x)))


def _sigmoid(x: np.ndarray) -> np.ndarray:
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


def _x_keep(pr: dict[str, np.ndarray], sigma: float, r2: float) -> tuple[np.ndarray, np.ndarray]:
    x = np.where(pr["inside"], pr["d2"], -pr["d2"]) / sigma
    keep = pr["inside"] | (pr["d2"] <= r2)
    return x, keep


def _check_soft_inputs(uv: np.ndarray, z: np.ndarray, faces: np.ndarray, width: int,
                       height: int, sigma: float, eps: float, znear: float,
                       area_eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    _check_soft_params(sigma, eps, znear, area_eps)
    w, h = _check_size(width, height)
    z = _finite_array("z", z, (None,))
    if z.shape[0] == 0:
        raise ValueError("z is empty: a mesh needs at least one vertex")
    uv = _float_array("uv", uv, (z.shape[0], 2))
    front = z > znear
    if not np.all(np.isfinite(uv[front])):
        raise ValueError("uv must be finite for every vertex with z > znear")
    f = _check_faces(faces, z.shape[0])
    return uv, z, f, w, h


def _soft_logsum(uv: np.ndarray, fa: np.ndarray, width: int, height: int, sigma: float,
                 eps: float) -> np.ndarray:
    """logsum (H * W,) over the active faces fa (F, 3)."""
    px, py = _pixel_centres(width, height)
    n_pix = px.size
    logsum = np.zeros(n_pix)
    if fa.shape[0] == 0:
        return logsum
    r2 = cutoff_r2(sigma, eps)
    pc, fc = _chunks(n_pix, fa.shape[0])
    for p0 in range(0, n_pix, pc):
        sl = slice(p0, min(n_pix, p0 + pc))
        for f0 in range(0, fa.shape[0], fc):
            pr = _pairs(uv[fa[f0:f0 + fc]], px[sl], py[sl])
            x, keep = _x_keep(pr, sigma, r2)
            logsum[sl] -= np.where(keep, _softplus(x), 0.0).sum(axis=0)
    return logsum


def _soft_vjp(uv: np.ndarray, fa: np.ndarray, width: int, height: int, sigma: float, eps: float,
              logsum: np.ndarray, grad_A: np.ndarray) -> np.ndarray:
    """grad_uv (N, 2) of sum(grad_A * A) given the forward logsum (H * W,)."""
    grad_uv = np.zeros_like(uv)
    if fa.shape[0] == 0:
        return grad_uv
    px, py = _pixel_centres(width, height)
    n_pix = px.size
    r2 = cutoff_r2(sigma, eps)
    # dA/dx_f = exp(logsum) * sigmoid(x_f)  (A = 1 - exp(logsum), dlogsum/dx_f = -sigmoid(x_f))
    g_pix = grad_A.ravel() * np.exp(logsum)
    pc, fc = _chunks(n_pix, fa.shape[0])
    for p0 in range(0, n_pix, pc):
        sl = slice(p0, min(n_pix, p0 + pc))
        if not np.any(g_pix[sl]):
            continue
        for f0 in range(0, fa.shape[0], fc):
            fch = fa[f0:f0 + fc]
            pr = _pairs(uv[fch], px[sl], py[sl])
            x, keep = _x_keep(pr, sigma, r2)
            # d2 = |p - (1 - s) a - s b|^2 with s the (clamped) minimiser: d d2/da = -2 (1 - s) r,
            # d d2/db = -2 s r (envelope theorem / constant clamp); dx/dd2 = +-1/sigma.
            g_d2 = np.where(keep, g_pix[None, sl] * _sigmoid(x), 0.0)
            g_d2 *= np.where(pr["inside"], 1.0, -1.0) / sigma
            ga = -2.0 * (1.0 - pr["s"]) * g_d2
            gb = -2.0 * pr["s"] * g_d2
            gf = np.zeros((fch.shape[0], 3, 2))
            for k in range(3):
                m = pr["k"] == k
                for c, r in enumerate((pr["rx"], pr["ry"])):
                    gf[:, k, c] += np.sum(np.where(m, ga * r, 0.0), axis=1)
                    gf[:, (k + 1) % 3, c] += np.sum(np.where(m, gb * r, 0.0), axis=1)
            np.add.at(grad_uv, fch, gf)
    return grad_uv


def soft_silhouette_ref(uv: np.ndarray, z: np.ndarray, faces: np.ndarray, width: int, height: int,
                        sigma: float = DEFAULT_SIGMA, eps: float = DEFAULT_EPS,
                        znear: float = DEFAULT_ZNEAR, area_eps: float = DEFAULT_AREA_EPS,
                        return_logsum: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Dense SoftRas soft silhouette of one mesh (formulas 2 and 3 of the module docstring).

    Args:
        uv: (N, 2) projected vertices in pixels, corner origin (finite where ``z > znear``).
        z: (N,) vertex depths in metres (camera frame).
        faces: (M, 3) int zero-based vertex indices.
        width, height: image size W x H in pixels.
        sigma: softness in px^2 (> 0). eps: cut-off in (0, 0.5). znear: near plane in metres.
        area_eps: doubled-area threshold in px^2 for an active face.
        return_logsum: also return ``logsum = sum_f log(1 - D_f)``.

    Returns:
        A: (H, W) float64 in [0, 1], ``A = 1 - exp(logsum)``; with ``return_logsum`` the tuple
        ``(A, logsum)``, logsum (H, W) float64 <= 0.
    """
    uv, z, f, w, h = _check_soft_inputs(uv, z, faces, width, height, sigma, eps, znear, area_eps)
    fa = f[active_faces_ref(uv, z, f, znear, area_eps)]
    logsum = _soft_logsum(uv, fa, w, h, sigma, eps)
    A = (0.0 - np.expm1(logsum)).reshape(h, w)
    if return_logsum:
        return A, logsum.reshape(h, w)
    return A


def soft_silhouette_ref_vjp(uv: np.ndarray, z: np.ndarray, faces: np.ndarray, width: int,
                            height: int, grad_A: np.ndarray, sigma: float = DEFAULT_SIGMA,
                            eps: float = DEFAULT_EPS, znear: float = DEFAULT_ZNEAR,
                            area_eps: float = DEFAULT_AREA_EPS) -> np.ndarray:
    """Exact vector-Jacobian product of :func:`soft_silhouette_ref` w.r.t. ``uv``.

    Differentiates through the min/argmin over edges, the segment clamp and the inside sign
    (face activity and the cut-off are piecewise constant). ``z`` only decides activity and gets
    no gradient.

    Args:
        uv, z, faces, width, height, sigma, eps, znear, area_eps: as for
            :func:`soft_silhouette_ref`.
        grad_A: (H, W) cotangent of A.

    Returns:
        grad_uv: (N, 2) float64, ``d sum(grad_A * A) / d uv`` in 1/px units of A; zero for
        vertices of no active face.
    """
    uv, z, f, w, h = _check_soft_inputs(uv, z, faces, width, height, sigma, eps, znear, area_eps)
    gA = _check_image("grad_A", grad_A, (h, w))
    fa = f[active_faces_ref(uv, z, f, znear, area_eps)]
    logsum = _soft_logsum(uv, fa, w, h, sigma, eps)
    return _soft_vjp(uv, fa, w, h, sigma, eps, logsum, gA)


# --------------------------------------------------------------------------------------------
# Pose-level soft rendering
# --------------------------------------------------------------------------------------------


def render_soft_ref(verts: np.ndarray, faces: np.ndarray, R0: np.ndarray, omega: np.ndarray,
                    t: np.ndarray, K: Intrinsics, sigma: float = DEFAULT_SIGMA,
                    eps: float = DEFAULT_EPS, znear: float = DEFAULT_ZNEAR,
                    area_eps: float = DEFAULT_AREA_EPS) -> np.ndarray:
    """Soft silhouette of a posed mesh.

    Args:
        verts: (N, 3) model vertices, metres, pose frame. faces: (M, 3) int zero-based.
        R0: (3, 3) base rotation; omega: (3,) left so(3) increment, radians
            (``R = so3_exp(omega) @ R0``); t: (3,) metres, camera frame; K: intrinsics.
        sigma, eps, znear, area_eps: as for :func:`soft_silhouette_ref`.

    Returns:
        A: (K.height, K.width) float64 in [0, 1].
    """
    ps = _Posed(verts, faces, R0, omega, t, K)
    return soft_silhouette_ref(ps.uv, ps.z, ps.f, K.width, K.height, sigma, eps, znear, area_eps)


def render_soft_ref_vjp(verts: np.ndarray, faces: np.ndarray, R0: np.ndarray, omega: np.ndarray,
                        t: np.ndarray, K: Intrinsics, grad_A: np.ndarray,
                        sigma: float = DEFAULT_SIGMA, eps: float = DEFAULT_EPS,
                        znear: float = DEFAULT_ZNEAR,
                        area_eps: float = DEFAULT_AREA_EPS) -> tuple[np.ndarray, np.ndarray]:
    """Vector-Jacobian product of :func:`render_soft_ref` w.r.t. t and omega.

    Args:
        verts, faces, R0, omega, t, K, sigma, eps, znear, area_eps: as for
            :func:`render_soft_ref`.
        grad_A: (K.height, K.width) cotangent of A.

    Returns:
        grad_t: (3,) ``d sum(grad_A * A) / dt`` per metre (camera frame);
        grad_omega: (3,) ``d sum(grad_A * A) / d omega`` per radian (exact Rodrigues derivative).
    """
    ps = _Posed(verts, faces, R0, omega, t, K)
    grad_uv = soft_silhouette_ref_vjp(ps.uv, ps.z, ps.f, K.width, K.height, grad_A, sigma, eps,
                                      znear, area_eps)
    return ps.pose_grad(grad_uv, znear)


# --------------------------------------------------------------------------------------------
# Soft IoU and the loss
# --------------------------------------------------------------------------------------------


def _iou_inputs(A: np.ndarray, M: np.ndarray,
                w: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    A = _check_image("A", A)
    M = _check_image("M", M, A.shape)
    if np.any(M < 0) or np.any(M > 1):
        raise ValueError("M (target mask) must lie in [0, 1]")
    if w is None:
        w = np.ones_like(A)
    else:
        w = _check_image("w", w, A.shape)
        if np.any(w < 0):
            raise ValueError("w (pixel weights) must be non-negative")
    return A, M, w


def soft_iou_ref(A: np.ndarray, M: np.ndarray, w: np.ndarray | None = None) -> float:
    """Soft IoU ``sum w A M / sum w (A + M - A M)`` (0 when the union is 0).

    Args:
        A: (H, W) soft silhouette in [0, 1]. M: (H, W) target mask in [0, 1].
        w: optional (H, W) non-negative pixel weights (default ones).

    Returns:
        IoU as a Python float.
    """
    A, M, w = _iou_inputs(A, M, w)
    inter = float(np.sum(w * A * M))
    union = float(np.sum(w * (A + M - A * M)))
    return inter / union if union > 0 else 0.0


def soft_iou_ref_grad(A: np.ndarray, M: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Gradient of :func:`soft_iou_ref` w.r.t. A.

    ``dIoU/dA = w (M - IoU (1 - M)) / union`` (zero when the union is 0).

    Args:
        A, M, w: as for :func:`soft_iou_ref`, each (H, W).

    Returns:
        (H, W) float64.
    """
    A, M, w = _iou_inputs(A, M, w)
    inter = float(np.sum(w * A * M))
    union = float(np.sum(w * (A + M - A * M)))
    if not union > 0:
        return np.zeros_like(A)
    iou = inter / union
    return w * (M - iou * (1.0 - M)) / union


def loss_and_grad_ref(verts: np.ndarray, faces: np.ndarray, R0: np.ndarray, omega: np.ndarray,
                      t: np.ndarray, K: Intrinsics, mask: np.ndarray,
                      weight: np.ndarray | None = None, sigma: float = DEFAULT_SIGMA,
                      eps: float = DEFAULT_EPS, znear: float = DEFAULT_ZNEAR,
                      area_eps: float = DEFAULT_AREA_EPS) -> tuple[float, np.ndarray, np.ndarray]:
    """Loss ``-IoU(render_soft_ref(...), mask, weight)`` and its gradients.

    Args:
        verts, faces, R0, omega, t, K, sigma, eps, znear, area_eps: as for
            :func:`render_soft_ref`.
        mask: (K.height, K.width) target mask in [0, 1]. weight: optional (K.height, K.width)
            non-negative pixel weights.

    Returns:
        (loss, grad_t (3,) per metre, grad_omega (3,) per radian).
    """
    ps = _Posed(verts, faces, R0, omega, t, K)
    _check_soft_params(sigma, eps, znear, area_eps)
    w_, h_ = K.width, K.height
    mask = _check_image("mask", mask, (h_, w_))
    fa = ps.f[active_faces_ref(ps.uv, ps.z, ps.f, znear, area_eps)]
    logsum = _soft_logsum(ps.uv, fa, w_, h_, sigma, eps)
    A = (0.0 - np.expm1(logsum)).reshape(h_, w_)
    loss = -soft_iou_ref(A, mask, weight)
    grad_A = -soft_iou_ref_grad(A, mask, weight)
    grad_uv = _soft_vjp(ps.uv, fa, w_, h_, sigma, eps, logsum, grad_A)
    grad_t, grad_omega = ps.pose_grad(grad_uv, znear)
    return loss, grad_t, grad_omega


