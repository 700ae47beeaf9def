"""Hard z-buffer of several mesh instances (formula 5 of :mod:`nmr6d.reference`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from nmr6d.geometry import Intrinsics, project
from nmr6d.reference.common import (
    DEFAULT_AREA_EPS,
    DEFAULT_ZNEAR,
    _check_faces,
    _check_K,
    _check_raster_params,
    _check_rotation,
    _check_verts,
    _chunks,
    _finite_array,
    _pixel_centres,
    active_faces_ref,
)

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
