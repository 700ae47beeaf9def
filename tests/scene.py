"""The test scene the refiner's tests share: quarter-scale Kaggle intrinsics, one corpus car
(model 20) at a known pose, and its hard masks. Poses: ``v_cam = R @ v + t``, t metres,
OpenCV camera frame."""

from __future__ import annotations

import numpy as np

from nmr6d.corpus import builtin_corpus
from nmr6d.geometry import Intrinsics, euler_to_matrix
from nmr6d.render import MeshBatch, ViewSet, hard_rasterize

K = Intrinsics.kaggle(0.25)
R_TRUE = euler_to_matrix([0.15, 0.4, np.pi])
T_TRUE = np.array([1.0, 1.6, 15.0])


def car_mesh(model_id: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """A corpus car's (vertices (N, 3) m in the pose frame, faces (M, 3))."""
    m = builtin_corpus()[model_id]
    return m.pose_vertices(), m.faces


def render_masks(meshes, Rs, ts, K_=K) -> list[np.ndarray]:
    """Hard masks of all cars rendered together into the image (they occlude each other)."""
    hr = hard_rasterize(MeshBatch.pack(meshes), Rs, ts, ViewSet([K_]))
    return [hr.instance[0] == i for i in range(len(meshes))]
