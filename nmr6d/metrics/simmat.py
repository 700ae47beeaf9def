"""The A3DP-Abs shape similarity matrix as data: validation of an in-memory matrix and the
reading of a matrix file (ApolloScape's ``sim_mat.txt``, whitespace-separated text, or
``.npy``), whose errors name the file and line.

``sim_mat[pred_id, gt_id]`` is the shape similarity of two car models (ids 0..78). How a data
folder's matrix is chosen (its own ``sim_mat.txt`` or one computed from its meshes) is
:func:`nmr6d.similarity.data_similarity`; this module renders nothing.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from nmr6d.formats import N_CAR_MODELS


def check_sim_mat(sim_mat: Any) -> np.ndarray:
    """Validate a shape similarity matrix: (79, 79) finite floats; returns it as float64."""
    m = np.asarray(sim_mat, dtype=np.float64)
    if m.shape != (N_CAR_MODELS, N_CAR_MODELS):
        raise ValueError(f"sim_mat must be {N_CAR_MODELS}x{N_CAR_MODELS}, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("sim_mat must hold only finite numbers")
    return m
