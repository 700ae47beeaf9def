"""What the synthetic scenes share: the folder format's name and version, angles in the labels'
convention (:func:`canonical_euler`) and per-model data (pose-frame vertices, face materials,
footprint). Poses: R = Rz(c) Ry(b) Rx(a), radians; vertices in metres, pose frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nmr6d.corpus import CarModel
from nmr6d.geometry import matrix_to_euler

FORMAT = "nmr6d-synth"
VERSION = 1


def _wrap(x: np.ndarray | float) -> np.ndarray:
    """Angles (radians) wrapped to (-pi, pi]."""
    x = np.asarray(x, dtype=np.float64)
    y = np.mod(x + np.pi, 2 * np.pi) - np.pi
    return np.where(y == -np.pi, np.pi, y)


def canonical_euler(R: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) -> Euler (a, b, c) radians (R = Rz(c) Ry(b) Rx(a)) with |a| <= pi/2.

    Every rotation has two triples, (a, b, c) and (a + pi, pi - b, c + pi); Kaggle's labels keep
    a small (the camera tilt) and b (the heading) over the whole circle, so this picks the one
    with |a| <= pi/2. All three wrapped to (-pi, pi].
    """
    a, b, c = matrix_to_euler(R)
    if abs(a) > np.pi / 2:
        a, b, c = a + np.pi, np.pi - b, c + np.pi
    return _wrap(np.array([a, b, c]))


@dataclass
class ModelData:
    model: CarModel
    verts: np.ndarray  # (N, 3) pose frame, metres (roof at +y, front at +z)
    faces: np.ndarray  # (M, 3) int32
    material: np.ndarray  # (M,) 0 body, 1 glass, 2 rubber / underbody
    length: float  # along pose z, metres
    width: float  # along pose x, metres
    y_min: float  # pose-frame y of the wheels' bottoms (negative), metres


def model_data(m: CarModel) -> ModelData:
    v = m.pose_vertices()
    f = np.asarray(m.faces, dtype=np.int32)
    y_min, y_max = float(v[:, 1].min()), float(v[:, 1].max())
    H = y_max - y_min
    hv = v[f][..., 1] - y_min  # (M, 3) vertex heights above the ground, metres
    h = hv.mean(1)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    nn = np.linalg.norm(n, axis=1)
    ny = np.abs(n[:, 1]) / np.where(nn > 0, nn, 1.0)
    mat = np.zeros(len(f), np.int8)
    mat[(hv.min(1) > 0.6 * H) & (hv.max(1) < 0.965 * H) & (ny < 0.93)] = 1
    mat[h < 0.2] = 2
    ext = np.ptp(v, axis=0)
    return ModelData(m, v, f, mat, float(ext[2]), float(ext[0]), y_min)
