"""The reference rasterisers' shared pieces: default parameters, input checks, active faces,
pixel centres and chunking (:mod:`nmr6d.reference` documents the conventions and formulas)."""

from __future__ import annotations

import numpy as np

from nmr6d.geometry import Intrinsics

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


