"""Projection, the Rodrigues map's exact derivative and the chain rule from pixels to a pose
(float64; :mod:`nmr6d.reference` documents the conventions)."""

from __future__ import annotations

import numpy as np

from nmr6d.geometry import Intrinsics, project, so3_exp
from nmr6d.reference.common import (
    _check_faces,
    _check_K,
    _check_rotation,
    _check_verts,
    _finite_array,
)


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


