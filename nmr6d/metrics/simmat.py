"""The A3DP-Abs shape similarity matrix as data: validation of an in-memory matrix and the
reading of a matrix file (ApolloScape's ``sim_mat.txt``: 79 lines of 79 whitespace-separated
numbers; or ``.npy``), whose errors name the file, line and column.

``sim_mat[pred_id, gt_id]`` is the shape similarity of two car models (ids 0..78). A file is
checked for what a similarity matrix is -- square, 79 x 79 (or the size of the data's corpus),
symmetric, diagonal 1, values in [0, 1] -- because a wrong one silently changes every A3DP-Abs
shape criterion. How a data folder's matrix is chosen (its own ``sim_mat.txt`` or one computed
from its meshes) is :func:`nmr6d.similarity.data_similarity`; this module renders nothing.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from nmr6d.formats import N_CAR_MODELS, read_text

#: Tolerance of the symmetry and unit-diagonal checks (ApolloScape's file has 6 decimals).
SIM_TOL = 1e-6


def check_sim_mat(sim_mat: Any) -> np.ndarray:
    """Validate a shape similarity matrix: (79, 79) finite floats; returns it as float64."""
    m = np.asarray(sim_mat, dtype=np.float64)
    if m.shape != (N_CAR_MODELS, N_CAR_MODELS):
        raise ValueError(f"sim_mat must be {N_CAR_MODELS}x{N_CAR_MODELS}, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("sim_mat must hold only finite numbers")
    return m


def _parse_text(src: str) -> np.ndarray:
    rows: list[list[float]] = []
    for lineno, line in enumerate(read_text(src).splitlines(), 1):
        toks = line.split()
        if not toks:
            continue
        if rows and len(toks) != len(rows[0]):
            raise ValueError(f"{src} line {lineno}: {len(toks)} numbers, line 1 has "
                             f"{len(rows[0])} (a square {N_CAR_MODELS}x{N_CAR_MODELS} matrix "
                             "expected)")
        vals = []
        for col, tok in enumerate(toks, 1):
            try:
                vals.append(float(tok))
            except ValueError:
                raise ValueError(f"{src} line {lineno}, column {col}: {tok!r} is not a "
                                 "number") from None
        rows.append(vals)
    if not rows:
        raise ValueError(f"{src}: empty file, a {N_CAR_MODELS}x{N_CAR_MODELS} similarity matrix "
                         "expected")
    return np.array(rows, dtype=np.float64)


def read_sim_mat(path: str | os.PathLike, size: int | None = None) -> np.ndarray:
    """Read and validate a similarity matrix file -> (79, 79) float64, ``[pred_id, gt_id]``.

    ``path``: ``.npy`` or text (one matrix row a line, whitespace separated). The matrix must
    be 79 x 79, or ``size`` x ``size`` (the data's corpus of ids 0..size-1; padded to 79 with
    similarity 0 between different ids and 1 on the diagonal); symmetric and with diagonal 1
    within :data:`SIM_TOL`; every value finite and in [0, 1].

    Raises:
        FileNotFoundError: naming the file when it does not exist.
        ValueError: naming the file and the line (matrix row) and column of the first bad value.
    """
    src = os.fspath(path)
    if not os.path.isfile(src):
        raise FileNotFoundError(2, "similarity matrix not found", src)
    where = "line"
    if src.lower().endswith(".npy"):
        where = "row"
        try:
            m = np.asarray(np.load(src, allow_pickle=False), dtype=np.float64)
        except (ValueError, OSError, TypeError) as e:
            raise ValueError(f"{src}: cannot read a .npy similarity matrix ({e})") from None
        if m.ndim != 2:
            raise ValueError(f"{src}: a {m.ndim}-D array, a {N_CAR_MODELS}x{N_CAR_MODELS} "
                             "matrix expected")
    else:
        m = _parse_text(src)
    ok_sizes = {N_CAR_MODELS} | ({int(size)} if size else set())
    n = m.shape[0]
    if m.shape[0] != m.shape[1] or n not in ok_sizes:
        want = " or ".join(f"{k}x{k}" for k in sorted(ok_sizes, reverse=True))
        raise ValueError(f"{src}: a {m.shape[0]}x{m.shape[1]} matrix, {want} expected "
                         f"({N_CAR_MODELS}x{N_CAR_MODELS}: ApolloScape's sim_mat.txt)")

    def at(i: int, j: int) -> str:
        return f"{src} {where} {i + 1}, column {j + 1}"

    def v(i: int, j: int) -> str:
        return repr(float(m[i, j]))

    bad = np.argwhere(~np.isfinite(m))
    if bad.size:
        i, j = bad[0]
        raise ValueError(f"{at(i, j)}: {v(i, j)} is not finite")
    bad = np.argwhere((m < 0) | (m > 1))
    if bad.size:
        i, j = bad[0]
        raise ValueError(f"{at(i, j)}: {v(i, j)} is outside [0, 1] (a silhouette IoU)")
    bad = np.flatnonzero(np.abs(np.diag(m) - 1.0) > SIM_TOL)
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{at(i, i)}: the diagonal must be 1 (a model is its own shape), "
                         f"got {v(i, i)}")
    bad = np.argwhere(np.abs(m - m.T) > SIM_TOL)
    if bad.size:
        i, j = bad[0]
        raise ValueError(f"{at(i, j)}: {v(i, j)} but {where} {j + 1}, column {i + 1}: "
                         f"{v(j, i)} (the matrix must be symmetric)")
    if n == N_CAR_MODELS:
        return m
    full = np.zeros((N_CAR_MODELS, N_CAR_MODELS))
    np.fill_diagonal(full, 1.0)
    full[:n, :n] = m
    return full


__all__ = ["SIM_TOL", "check_sim_mat", "read_sim_mat"]
