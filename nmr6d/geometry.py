"""Camera, pose and frame conventions of nmr6d (docs/conventions.md).

Frames and units
----------------
* Camera frame: OpenCV, x right, y down, z forward; metres and radians.
* Image coordinates (u, v) in pixels with the origin at the top-left *corner* of the top-left
  pixel: pixel (column i, row j) has its centre at (i + 0.5, j + 0.5). With this convention a
  downscale by s maps u -> s * u exactly, so fx, fy, cx, cy all scale by s (docs/conventions.md).
* Pose (a, b, c, x, y, z): R = Rz(c) @ Ry(b) @ Rx(a) (scipy ``from_euler("xyz", [a, b, c])``,
  extrinsic x then y then z); a about the camera x axis (small tilt), b about y (heading),
  c about z (close to +-pi for upright cars). t = (x, y, z) in metres, camera frame.
* Kaggle meshes are stored with the roof at -y and the front at +z; the labels assume that frame
  turned by pi about z, so ``v_cam = R @ (diag(-1, -1, 1) @ v_stored) + t``
  (:func:`stored_to_pose_frame`).
* Quaternions are unit, scalar first (w, x, y, z), with w >= 0 (canonical sign).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

# Kaggle PKU/Baidu (ApolloScape "Camera 5") full-resolution intrinsics and frame.
KAGGLE_FX = 2304.5479
KAGGLE_FY = 2305.8757
KAGGLE_CX = 1686.2379
KAGGLE_CY = 1354.9849
KAGGLE_WIDTH = 3384
KAGGLE_HEIGHT = 2710
KAGGLE_TOP_CROP = 1480  # the top rows hold no cars; the paper crops them

STORED_FLIP = np.diag([-1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one image (or ROI window) in pixels, corner-origin convention.

    ``u = fx * X / Z + cx``, ``v = fy * Y / Z + cy`` for a camera-frame point (X, Y, Z) in metres.
    ``width`` x ``height`` is the image size in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"Intrinsics.{name} must be finite, got {v!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(
                f"Intrinsics focal lengths must be positive, got fx={self.fx}, fy={self.fy}"
            )
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"Intrinsics size must be positive, got {self.width}x{self.height}")

    @staticmethod
    def kaggle(scale: float = 1.0, crop_top: bool = False) -> Intrinsics:
        """Kaggle intrinsics, optionally with the top 1480 rows cropped, downscaled by ``scale``."""
        k = Intrinsics(KAGGLE_FX, KAGGLE_FY, KAGGLE_CX, KAGGLE_CY, KAGGLE_WIDTH, KAGGLE_HEIGHT)
        if crop_top:
            k = k.crop(0, KAGGLE_TOP_CROP, KAGGLE_WIDTH, KAGGLE_HEIGHT - KAGGLE_TOP_CROP)
        return k.scaled(scale) if scale != 1.0 else k

    def scaled(self, s: float) -> Intrinsics:
        """Intrinsics of the image resized by factor ``s`` (size rounded to whole pixels)."""
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"scale must be positive and finite, got {s!r}")
        return Intrinsics(
            self.fx * s,
            self.fy * s,
            self.cx * s,
            self.cy * s,
            max(1, int(round(self.width * s))),
            max(1, int(round(self.height * s))),
        )

    def crop(self, u0: float, v0: float, width: int, height: int) -> Intrinsics:
        """Intrinsics of the sub-window whose top-left corner is (u0, v0) px, same resolution."""
        return Intrinsics(self.fx, self.fy, self.cx - u0, self.cy - v0, int(width), int(height))

    def roi(self, box: tuple[float, float, float, float], out_w: int, out_h: int) -> Intrinsics:
        """Intrinsics of an ROI window: box (u0, v0, u1, v1) px resampled to out_w x out_h pixels.

        The window may extend beyond the image, but must overlap it and have positive size.
        """
        u0, v0, u1, v1 = (float(x) for x in box)
        if not all(np.isfinite([u0, v0, u1, v1])) or u1 <= u0 or v1 <= v0:
            raise ValueError(f"ROI box must be finite with u1 > u0 and v1 > v0, got {box!r}")
        if u1 <= 0 or v1 <= 0 or u0 >= self.width or v0 >= self.height:
            raise ValueError(f"ROI box {box!r} lies outside the {self.width}x{self.height} image")
        if out_w <= 0 or out_h <= 0:
            raise ValueError(f"ROI output size must be positive, got {out_w}x{out_h}")
        sx, sy = out_w / (u1 - u0), out_h / (v1 - v0)
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            (self.cx - u0) * sx,
            (self.cy - v0) * sy,
            int(out_w),
            int(out_h),
        )

    def with_size(self, width: int, height: int) -> Intrinsics:
        return replace(self, width=int(width), height=int(height))

    def matrix(self) -> np.ndarray:
        """3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_array(self) -> np.ndarray:
        """(fx, fy, cx, cy) as float64."""
        return np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)


def _rx(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2
    )


def _ry(b: np.ndarray) -> np.ndarray:
    c, s = np.cos(b), np.sin(b)
    o, z = np.ones_like(b), np.zeros_like(b)
    return np.stack(
        [np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2
    )


def _rz(c_: np.ndarray) -> np.ndarray:
    c, s = np.cos(c_), np.sin(c_)
    o, z = np.ones_like(c_), np.zeros_like(c_)
    return np.stack(
        [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


def euler_to_matrix(abc: np.ndarray) -> np.ndarray:
    """Euler angles (..., 3) = (a, b, c) in radians -> rotation matrices (..., 3, 3).

    R = Rz(c) @ Ry(b) @ Rx(a) (extrinsic x, y, z), as both evaluators and the renderer use.
    """
    abc = np.asarray(abc, dtype=np.float64)
    if abc.shape[-1] != 3:
        raise ValueError(f"euler angles must have last dimension 3, got shape {abc.shape}")
    return _rz(abc[..., 2]) @ _ry(abc[..., 1]) @ _rx(abc[..., 0])


def matrix_to_euler(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> Euler (a, b, c) radians, inverse of :func:`euler_to_matrix`.

    b is returned in [-pi/2, pi/2]; a and c in (-pi, pi]. At gimbal lock (|b| = pi/2) a is set to 0.
    """
    R = np.asarray(R, dtype=np.float64)
    sb = np.clip(-R[..., 2, 0], -1.0, 1.0)
    b = np.arcsin(sb)
    cb = np.sqrt(R[..., 2, 1] ** 2 + R[..., 2, 2] ** 2)
    lock = cb < 1e-9
    a = np.where(lock, 0.0, np.arctan2(R[..., 2, 1], R[..., 2, 2]))
    c = np.where(
        lock, np.arctan2(-R[..., 0, 1], R[..., 1, 1]), np.arctan2(R[..., 1, 0], R[..., 0, 0])
    )
    return np.stack([a, b, c], -1)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), (w, x, y, z), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4))
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Shepperd's method: pick the largest diagonal term for numerical stability.
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], 1)
    k = np.argmax(cand, 1)
    for i in range(4):
        sel = k == i
        if not np.any(sel):
            continue
        r = m[sel]
        if i == 0:
            s = np.sqrt(1.0 + tr[sel]) * 2
            q[sel] = np.stack(
                [
                    0.25 * s,
                    (r[:, 2, 1] - r[:, 1, 2]) / s,
                    (r[:, 0, 2] - r[:, 2, 0]) / s,
                    (r[:, 1, 0] - r[:, 0, 1]) / s,
                ],
                1,
            )
        elif i == 1:
            s = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
            q[sel] = np.stack(
                [
                    (r[:, 2, 1] - r[:, 1, 2]) / s,
                    0.25 * s,
                    (r[:, 0, 1] + r[:, 1, 0]) / s,
                    (r[:, 0, 2] + r[:, 2, 0]) / s,
                ],
                1,
            )
        elif i == 2:
            s = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
            q[sel] = np.stack(
                [
                    (r[:, 0, 2] - r[:, 2, 0]) / s,
                    (r[:, 0, 1] + r[:, 1, 0]) / s,
                    0.25 * s,
                    (r[:, 1, 2] + r[:, 2, 1]) / s,
                ],
                1,
            )
        else:
            s = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
            q[sel] = np.stack(
                [
                    (r[:, 1, 0] - r[:, 0, 1]) / s,
                    (r[:, 0, 2] + r[:, 2, 0]) / s,
                    (r[:, 1, 2] + r[:, 2, 1]) / s,
                    0.25 * s,
                ],
                1,
            )
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    return q.reshape(R.shape[:-2] + (4,))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4), (w, x, y, z) (normalised here) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12) or not np.all(np.isfinite(q)):
        raise ValueError("quaternion must be finite and non-zero")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def euler_to_quat(abc: np.ndarray) -> np.ndarray:
    """Euler (a, b, c) radians (..., 3) -> unit quaternion (w, x, y, z) with w >= 0."""
    return matrix_to_quat(euler_to_matrix(abc))


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> Euler (a, b, c) radians."""
    return matrix_to_euler(quat_to_matrix(q))


def so3_exp(omega: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (..., 3) in radians -> rotation matrix (..., 3, 3)."""
    w = np.asarray(omega, dtype=np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    A = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    B = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + A * K + B * (K @ K)


def rotation_angle_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations, degrees, in [0, 180]."""
    Rr = np.swapaxes(np.asarray(R1), -1, -2) @ np.asarray(R2)
    cos = np.clip((np.trace(Rr, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def stored_to_pose_frame(vertices: np.ndarray) -> np.ndarray:
    """Kaggle stored-frame vertices (N, 3) -> the frame the pose labels assume: flip x and y."""
    return np.asarray(vertices, dtype=np.float64) * np.array([-1.0, -1.0, 1.0])


def transform(vertices: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Model-frame vertices (N, 3) m -> camera frame: R @ v + t (R (3, 3), t (3,) metres)."""
    return np.asarray(vertices, dtype=np.float64) @ np.asarray(R, dtype=np.float64).T + np.asarray(
        t
    )


def project(points_cam: np.ndarray, K: Intrinsics,
            znear: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The pinhole projection: camera-frame points (N, 3) m -> (uv (N, 2) px, depth z (N,) m).

    ``u = fx * X / Z + cx``, ``v = fy * Y / Z + cy`` (corner-origin pixels), evaluated in float64
    in exactly that order, so every caller gets the same bits. ``z`` is a copy of ``Z``.

    ``znear`` is the depth floor in metres. ``None``: every point is projected, and points at
    ``Z <= 0`` give inf, NaN or mirrored coordinates (without warnings). A number: points with
    ``Z <= znear`` get ``uv = NaN``, so that for finite points ``np.isfinite(uv[:, 0])`` marks
    exactly those in front of the floor (``Z > znear``).
    """
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[:, 2].copy()
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        u = K.fx * p[:, 0] / z + K.cx
        v = K.fy * p[:, 1] / z + K.cy
    uv = np.stack([u, v], 1)
    if znear is not None:
        uv[~(z > float(znear))] = np.nan
    return uv, z


def pose_to_Rt(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose (a, b, c, x, y, z) (radians, metres) -> (R (3, 3), t (3,))."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (6,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose must be 6 finite numbers (a b c x y z), got {pose!r}")
    return euler_to_matrix(pose[:3]), pose[3:].copy()
