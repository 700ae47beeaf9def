"""Plain numpy reference rasterisers (float64): the ground truth for the Warp kernels.

Everything here is dense and deliberately simple: every pixel is tested against every face (in
memory-bounded chunks), in float64, with the formulas below written out once. The Warp kernels in
``kernels/`` implement exactly the same formulas; tests compare them with this module.

Conventions (see :mod:`nmr6d.geometry`)
---------------------------------------
* Camera frame: OpenCV, x right, y down, z forward; metres and radians.
* Pose: model vertices ``v`` (pose frame, metres) map to the camera frame as ``P = R @ v + t``
  with ``R = so3_exp(omega) @ R0`` (left so(3) increment ``omega`` in radians on a base rotation
  ``R0``) and ``t`` in metres.
* Image coordinates (u, v) in pixels, origin at the top-left *corner* of the image; pixel
  (column i, row j) has its centre at (i + 0.5, j + 0.5). Images are arrays of shape (H, W)
  indexed ``[row j, column i]``.

Formulas
--------
1. Projection: ``u = fx * P_x / P_z + cx``, ``v = fy * P_y / P_z + cy``, depth ``z = P_z``.
2. A face is *active* iff all three vertex depths are ``> znear`` and its doubled screen area
   ``|cross(p1 - p0, p2 - p0)| > area_eps`` (px^2). Inactive faces contribute nothing: triangles
   that cross the near plane are dropped (not clipped); degenerate faces are dropped.
3. Soft silhouette (SoftRas), for a pixel centre p and an active face f with edges
   ``a_k -> b_k`` = (p0 -> p1, p1 -> p2, p2 -> p0):
   ``d2 = min_k |p - a_k - s_k (b_k - a_k)|^2`` with
   ``s_k = clip(dot(p - a_k, b_k - a_k) / |b_k - a_k|^2, 0, 1)``; p is inside iff the edge
   functions ``e_k = cross(b_k - a_k, p - a_k)`` are all ``>= 0`` or all ``<= 0`` (no back-face
   culling); ``x = +d2 / sigma`` inside, ``-d2 / sigma`` outside; ``D = sigmoid(x)``. An outside
   pair with ``d2 > r2 = sigma * ln((1 - eps) / eps)`` is dropped (there ``D < eps``); inside pairs
   always count. ``logsum(p) = sum_f log(1 - D_f) = -sum_f softplus(x_f)`` and
   ``A(p) = 1 - exp(logsum(p))``.
4. Soft IoU with a target mask M in [0, 1] and weights w >= 0: ``inter = sum w A M``,
   ``union = sum w (A + M - A M)``, ``IoU = inter / union`` (0 when ``union == 0``).
5. Hard z-buffer over several instances: pixel centre p is covered by active face f iff inside
   (rule above); with screen barycentrics ``l_k`` the perspective-correct depth is
   ``1 / z_p = sum_k l_k / z_k``; each pixel keeps the smallest depth, ties going to the smaller
   global face index (faces numbered instance by instance, in input order).

Notes on the soft formula
-------------------------
* Along an edge shared by two coplanar faces of one layer, both faces see ``d2 = 0`` (D = 1/2),
  so A dips to ``1 - 1/4 = 0.75`` exactly on the edge (``1 - 2^-k`` at a vertex shared by k
  faces); other layers covering the pixel fill the dip in.
* On an outer contour where L faces meet (e.g. the front and the back face of a closed mesh),
  A = ``1 - 2^-L`` on the contour itself, so the 0.5 level lies outside the geometric contour
  (about 0.66 px outside for L = 2 and sigma = 0.5).
* A has jumps of about ``eps * (1 - A)`` where a pair crosses the cut-off radius, and jumps when
  a face changes activity (near-plane crossing, area through ``area_eps``); the gradients below
  are those of the smooth pieces.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from nmr6d.geometry import Intrinsics, project, so3_exp

__all__ = [
    "DEFAULT_AREA_EPS",
    "DEFAULT_EPS",
    "DEFAULT_SIGMA",
    "DEFAULT_ZNEAR",
    "active_faces_ref",
    "cutoff_r2",
    "hard_raster_ref",
    "loss_and_grad_ref",
    "project_ref",
    "render_soft_ref",
    "render_soft_ref_vjp",
    "so3_exp_derivative",
    "soft_iou_ref",
    "soft_iou_ref_grad",
    "soft_silhouette_ref",
    "soft_silhouette_ref_vjp",
]

DEFAULT_SIGMA = 0.5  # px^2
DEFAULT_EPS = 1e-4
DEFAULT_ZNEAR = 0.1  # m
DEFAULT_AREA_EPS = 1e-8  # px^2 (doubled area)

# Upper bound on face x pixel pairs handled at once (each pair holds about 20 float64 numbers).
_PAIR_BUDGET = 1 << 17


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def _float_array(name: str, a: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """Convert to float64 and check the shape (None = any size) and, later, finiteness."""
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a float array of shape {shape}: {exc}") from exc
    if arr.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, arr.shape,
                                                                                strict=True)):
        raise ValueError(f"{name} must have shape {shape} (None = any), got {arr.shape}")
    return arr


def _finite_array(name: str, a: object, shape: tuple[int | None, ...]) -> np.ndarray:
    arr = _float_array(name, a, shape)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (found NaN or inf)")
    return arr


def _check_verts(verts: object, name: str = "verts") -> np.ndarray:
    v = _finite_array(name, verts, (None, 3))
    if v.shape[0] == 0:
        raise ValueError(f"{name} is empty: a mesh needs at least one vertex")
    return v


def _check_faces(faces: object, n_verts: int, name: str = "faces") -> np.ndarray:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{name} must have shape (M, 3), got {f.shape}")
    if f.shape[0] == 0:
        raise ValueError(f"{name} is empty: a mesh needs at least one face")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name} must hold integers (zero-based vertex indices), got {f.dtype}")
    if f.min() < 0 or f.max() >= n_verts:
        raise ValueError(f"{name} indices must lie in [0, {n_verts}), got range "
                         f"[{f.min()}, {f.max()}]")
    return f.astype(np.int64)


def _check_rotation(R: object, name: str) -> np.ndarray:
    r = _finite_array(name, R, (3, 3))
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-5) or np.linalg.det(r) <= 0:
        raise ValueError(f"{name} must be a rotation matrix (orthonormal, det +1)")
    return r


def _check_K(K: Intrinsics) -> None:
    for attr in ("fx", "fy", "cx", "cy"):
        val = getattr(K, attr, None)
        if val is None or not np.isfinite(val):
            raise ValueError(f"K.{attr} must be a finite number, got {val!r}")
    if K.fx <= 0 or K.fy <= 0:
        raise ValueError(f"K.fx and K.fy (focal lengths) must be positive, got "
                         f"fx={K.fx}, fy={K.fy}")
    _check_size(K.width, K.height, "K.width", "K.height")


def _check_size(width: object, height: object, wname: str = "width",
                hname: str = "height") -> tuple[int, int]:
    for name, val in ((wname, width), (hname, height)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val <= 0:
            raise ValueError(f"{name} must be a positive integer, got {val!r}")
    return int(width), int(height)


def _check_soft_params(sigma: float, eps: float, znear: float, area_eps: float) -> None:
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be positive and finite (px^2), got {sigma!r}")
    if not (np.isfinite(eps) and 0.0 < eps < 0.5):
        raise ValueError(f"eps must lie in (0, 0.5), got {eps!r}")
    _check_raster_params(znear, area_eps)


def _check_raster_params(znear: float, area_eps: float) -> None:
    if not (np.isfinite(znear) and znear > 0):
        raise ValueError(f"znear must be positive and finite (m), got {znear!r}")
    if not (np.isfinite(area_eps) and area_eps >= 0):
        raise ValueError(f"area_eps must be non-negative and finite (px^2), got {area_eps!r}")


def _check_image(name: str, a: object, shape: tuple[int, int] | None = None) -> np.ndarray:
    arr = _finite_array(name, a, (None, None) if shape is None else shape)
    return arr


# --------------------------------------------------------------------------------------------
# Projection and rotation derivative
# --------------------------------------------------------------------------------------------


def _hat(w: np.ndarray) -> np.ndarray:
    """(3,) -> skew matrix [w]x (3, 3) with [w]x @ u = cross(w, u)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def project_ref(verts: np.ndarray, R0: np.ndarray, omega: np.ndarray, t: np.ndarray,
                K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Transform and project model vertices.

    Args:
        verts: (N, 3) model vertices in metres, pose frame.
        R0: (3, 3) base rotation (pose frame -> camera frame).
        omega: (3,) so(3) left increment in radians; the rotation is ``so3_exp(omega) @ R0``.
        t: (3,) translation in metres, camera frame (OpenCV: x right, y down, z forward).
        K: intrinsics (pixels, corner-origin convention).

    Returns:
        uv: (N, 2) float64 pixel coordinates ``(fx P_x / P_z + cx, fy P_y / P_z + cy)``, corner
            origin; meaningless (possibly inf/NaN) for vertices with ``z <= 0``.
        z: (N,) float64 camera-frame depth ``P_z`` in metres.
    """
    v = _check_verts(verts)
    R0 = _check_rotation(R0, "R0")
    w = _finite_array("omega", omega, (3,))
    t = _finite_array("t", t, (3,))
    _check_K(K)
    return project(v @ (so3_exp(w) @ R0).T + t, K)


def so3_exp_derivative(omega: np.ndarray) -> np.ndarray:
    """Exact derivative of the Rodrigues map, ``dR[k] = d so3_exp(omega) / d omega_k``.

    Gallego & Yezzi (2015): ``dR/dw_k = ((w_k [w]x + [w x ((I - R) e_k)]x) / |w|^2) R`` for
    ``w != 0`` and ``[e_k]x`` at ``w = 0``. ``I - R`` is evaluated as ``-(a [w]x + b [w]x^2)``
    with ``a = sin|w| / |w|`` and ``b = 2 sin^2(|w| / 2) / |w|^2`` to avoid cancellation at small
    angles; below ``|w| = 1e-12`` the first-order form ``[e_k + w x e_k / 2]x R`` is used (its
    error is O(|w|^2)).

    Args:
        omega: (3,) rotation vector in radians.

    Returns:
        (3, 3, 3) float64 array; ``dR[k]`` is the (3, 3) derivative w.r.t. ``omega[k]``.
    """
    w = _finite_array("omega", omega, (3,))
    R = so3_exp(w)
    th = float(np.linalg.norm(w))
    eye = np.eye(3)
    out = np.empty((3, 3, 3))
    if th < 1e-12:
        for k in range(3):
            out[k] = _hat(eye[k] + 0.5 * np.cross(w, eye[k])) @ R
        return out
    W = _hat(w)
    a = np.sin(th) / th
    b = 2.0 * np.sin(0.5 * th) ** 2 / th**2
    i_minus_r = -(a * W + b * (W @ W))
    for k in range(3):
        out[k] = ((w[k] * W + _hat(np.cross(w, i_minus_r[:, k]))) / th**2) @ R
    return out


# --------------------------------------------------------------------------------------------
# Soft silhouette
# --------------------------------------------------------------------------------------------


def cutoff_r2(sigma: float = DEFAULT_SIGMA, eps: float = DEFAULT_EPS) -> float:
    """Squared cut-off radius ``r2 = sigma * ln((1 - eps) / eps)`` in px^2 (outside pairs beyond
    it are dropped; there ``sigmoid(-d2 / sigma) < eps``)."""
    return float(sigma * np.log((1.0 - eps) / eps))


def active_faces_ref(uv: np.ndarray, z: np.ndarray, faces: np.ndarray,
                     znear: float = DEFAULT_ZNEAR,
                     area_eps: float = DEFAULT_AREA_EPS) -> np.ndarray:
    """Which faces are active: all vertex depths ``> znear`` (m) and doubled screen area
    ``|cross(p1 - p0, p2 - p0)| > area_eps`` (px^2).

    Args:
        uv: (N, 2) projected vertices, px. z: (N,) depths, m. faces: (M, 3) int, zero-based.

    Returns:
        (M,) bool.
    """
    zf = z[faces]
    act = np.all(zf > znear, axis=1)
    idx = np.nonzero(act)[0]
    if idx.size:
        p = uv[faces[idx]]
        e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
        area2 = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        act[idx] = area2 > area_eps
    return act


def _pixel_centres(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Row-major pixel centres: flat index j * W + i -> (i + 0.5, j + 0.5); each (H * W,)."""
    jj, ii = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64),
                         indexing="ij")
    return ii.ravel() + 0.5, jj.ravel() + 0.5


def _chunks(n_pix: int, n_faces: int) -> tuple[int, int]:
    pc = max(1, min(n_pix, _PAIR_BUDGET))
    fc = max(1, min(n_faces, _PAIR_BUDGET // pc))
    return pc, fc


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


class _Posed:
    """Validated mesh + pose, projected (internal)."""

    def __init__(self, verts: np.ndarray, faces: np.ndarray, R0: np.ndarray, omega: np.ndarray,
                 t: np.ndarray, K: Intrinsics) -> None:
        self.v = _check_verts(verts)
        self.f = _check_faces(faces, self.v.shape[0])
        self.R0 = _check_rotation(R0, "R0")
        self.omega = _finite_array("omega", omega, (3,))
        self.t = _finite_array("t", t, (3,))
        _check_K(K)
        self.K = K
        self.P = self.v @ (so3_exp(self.omega) @ self.R0).T + self.t
        self.uv, self.z = project(self.P, K)

    def pose_grad(self, grad_uv: np.ndarray, znear: float) -> tuple[np.ndarray, np.ndarray]:
        """Chain grad_uv (N, 2) through projection and pose -> (grad_t (3,), grad_omega (3,))."""
        K, P = self.K, self.P
        front = self.z > znear  # every vertex of an active face; others have zero grad_uv
        gP = np.zeros_like(P)
        X, Y, Z = P[front, 0], P[front, 1], P[front, 2]
        gu, gv = grad_uv[front, 0], grad_uv[front, 1]
        gP[front, 0] = gu * K.fx / Z
        gP[front, 1] = gv * K.fy / Z
        gP[front, 2] = -(gu * K.fx * X + gv * K.fy * Y) / Z**2
        grad_t = gP.sum(axis=0)
        V0 = self.v @ self.R0.T  # R0 v, (N, 3)
        dR = so3_exp_derivative(self.omega)
        grad_omega = np.array([np.sum(gP * (V0 @ dR[k].T)) for k in range(3)])
        return grad_t, grad_omega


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


# --------------------------------------------------------------------------------------------
# Hard z-buffer
# --------------------------------------------------------------------------------------------


Instance = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def hard_raster_ref(
    instances: Sequence[Instance], K: Intrinsics, znear: float = DEFAULT_ZNEAR,
    area_eps: float = DEFAULT_AREA_EPS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hard z-buffer of several mesh instances in one image (formula 5 of the module docstring).

    Args:
        instances: sequence of ``(verts (N, 3) m pose frame, faces (M, 3) int zero-based,
            R (3, 3) full rotation, t (3,) m camera frame)``; ``P = R @ v + t``.
        K: intrinsics; the image is K.height x K.width.
        znear: near plane in metres; area_eps: doubled-area threshold in px^2 (active faces).

    Returns:
        depth: (H, W) float64 perspective-correct camera depth in metres, inf where empty.
        face_id: (H, W) int32 global face index (faces numbered instance by instance, in input
            order, counting inactive faces), -1 where empty.
        inst_id: (H, W) int32 instance index, -1 where empty.
    """
    _check_K(K)
    _check_raster_params(znear, area_eps)
    W, H = K.width, K.height
    px, py = _pixel_centres(W, H)
    n_pix = px.size
    depth = np.full(n_pix, np.inf)
    face_id = np.full(n_pix, -1, dtype=np.int64)
    inst_id = np.full(n_pix, -1, dtype=np.int64)
    offset = 0
    for n, inst in enumerate(instances):
        if len(inst) != 4:
            raise ValueError(f"instances[{n}] must be (verts, faces, R, t)")
        verts, faces, R, t = inst
        v = _check_verts(verts, f"instances[{n}] verts")
        f = _check_faces(faces, v.shape[0], f"instances[{n}] faces")
        R = _check_rotation(R, f"instances[{n}] R")
        t = _finite_array(f"instances[{n}] t", t, (3,))
        uv, z = project(v @ R.T + t, K)
        act = np.nonzero(active_faces_ref(uv, z, f, znear, area_eps))[0]
        pc, fc = _chunks(n_pix, max(1, act.size))
        for p0 in range(0, n_pix, pc):
            sl = slice(p0, min(n_pix, p0 + pc))
            for f0 in range(0, act.size, fc):
                fidx = act[f0:f0 + fc]
                d = _face_depths(uv[f[fidx]], z[f[fidx]], px[sl], py[sl])  # (F, P)
                best = np.argmin(d, axis=0)  # first (smallest face index) on ties
                dbest = d[best, np.arange(d.shape[1])]
                upd = dbest < depth[sl]  # strict: earlier (smaller) indices win ties
                depth[sl] = np.where(upd, dbest, depth[sl])
                face_id[sl] = np.where(upd, offset + fidx[best], face_id[sl])
                inst_id[sl] = np.where(upd, n, inst_id[sl])
        offset += f.shape[0]
    return (depth.reshape(H, W), face_id.reshape(H, W).astype(np.int32),
            inst_id.reshape(H, W).astype(np.int32))


def _face_depths(fuv: np.ndarray, fz: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Depth (F, P) of faces fuv (F, 3, 2) px with vertex depths fz (F, 3) m at pixel centres
    (P,), inf where not covered. Barycentrics l_k = e_(k+1) / area2 with e_k the edge function of
    edge k -> k + 1 (the edge opposite vertex k + 2); 1 / z_p = sum_k l_k / z_k."""
    ax, ay = fuv[:, :, 0, None], fuv[:, :, 1, None]
    bx, by = np.roll(ax, -1, axis=1), np.roll(ay, -1, axis=1)
    e = (bx - ax) * (py[None, None, :] - ay) - (by - ay) * (px[None, None, :] - ax)  # (F, 3, P)
    inside = np.all(e >= 0, axis=1) | np.all(e <= 0, axis=1)
    p0, p1, p2 = fuv[:, 0], fuv[:, 1], fuv[:, 2]
    area2 = ((p1[:, 0] - p0[:, 0]) * (p2[:, 1] - p0[:, 1])
             - (p1[:, 1] - p0[:, 1]) * (p2[:, 0] - p0[:, 0]))[:, None]  # signed, non-zero
    lam = np.roll(e, -1, axis=1) / area2[:, None]  # lam[:, k] = e_(k+1) / area2
    inv_z = np.sum(lam / fz[:, :, None], axis=1)
    with np.errstate(divide="ignore"):
        d = 1.0 / inv_z
    return np.where(inside, d, np.inf)
