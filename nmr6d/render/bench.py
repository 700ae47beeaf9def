"""The rasteriser benchmark's scene, shared by experiments/bench_raster.py, profile_raster.py
and check_device.py: the bench car's pose, its framing at a given coverage, the target mask,
the meshes of other face counts, the pair counts of the kernels' loops, and the timing rule.

Poses: R [3, 3] and t [3] metres, camera frame (OpenCV: x right, y down, z forward); pixels
corner-origin (pixel (i, j) has its centre at (i + 0.5, j + 0.5)).
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..geometry import Intrinsics, euler_to_matrix, project, transform
from .batch import MeshBatch, ViewSet
from .hard import hard_rasterize

POSE_R = euler_to_matrix([0.16, 0.35, np.pi])  # a typical Kaggle car: tilt, heading, c ~ pi
POSE_T = np.array([0.0, 1.6, 12.0])
SIGMA, EPS = 0.5, 1e-4


def subdivide(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle 1-to-4 at its edge midpoints (same surface, 4x the faces)."""
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(edges, 1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    mid = len(v) + inv.reshape(3, -1).T  # (F, 3): midpoints of edges 01, 12, 20
    v2 = np.concatenate([v, 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])])
    a, b, c = f.T
    m01, m12, m20 = mid.T
    f2 = np.concatenate([np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1),
                         np.stack([m20, m12, c], 1), np.stack([m01, m12, m20], 1)])
    return v2, f2.astype(np.int32)


def decimate(v: np.ndarray, f: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-clustering decimation to about ``target`` faces (bisection on the cell size)."""

    def cluster(cell: float):
        q = np.floor(v / cell).astype(np.int64)
        _, lab, cnt = np.unique(q, axis=0, return_inverse=True, return_counts=True)
        lab = lab.ravel()
        vn = np.zeros((len(cnt), 3))
        np.add.at(vn, lab, v)
        vn /= cnt[:, None]
        fn = lab[f]
        fn = fn[(fn[:, 0] != fn[:, 1]) & (fn[:, 1] != fn[:, 2]) & (fn[:, 0] != fn[:, 2])]
        fn = np.unique(np.sort(fn, 1), axis=0)
        return vn, fn.astype(np.int32)

    lo, hi = 1e-4, 1.0
    for _ in range(30):
        mid = math.sqrt(lo * hi)
        n = len(cluster(mid)[1])
        if n > target:
            lo = mid
        else:
            hi = mid
    return cluster(hi)


def framed_view(v, f, res: int, coverage: float = 0.4) -> Intrinsics:
    """A res x res window centred on the car (vertices [V, 3] m, faces [F, 3]) at the bench
    pose, sized so its hard mask covers ``coverage`` of the window."""
    K = Intrinsics.kaggle()
    uv, _ = project(transform(v, POSE_R, POSE_T), K)
    centre = (uv.min(0) + uv.max(0)) / 2
    side = float((uv.max(0) - uv.min(0)).max())
    mesh = MeshBatch.pack([(v, f)])
    for _ in range(4):
        box = (centre[0] - side / 2, centre[1] - side / 2, centre[0] + side / 2,
               centre[1] + side / 2)
        roi = K.roi(box, res, res)
        cov = (hard_rasterize(mesh, [POSE_R], [POSE_T], ViewSet([roi])).instance[0] >= 0).mean()
        side *= math.sqrt(cov / coverage)
    return roi


def _active_faces(uv: np.ndarray, z: np.ndarray, f: np.ndarray, znear: float,
                  area_eps: float) -> np.ndarray:
    """The kernels' active-face rule (``kernels.common.face_active``): every depth > znear
    (m) and doubled screen area > area_eps (px^2)."""
    p = uv[f]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    with np.errstate(invalid="ignore"):  # (vertices at z = 0 project to inf)
        area2 = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    return np.all(z[f] > znear, axis=1) & (area2 > area_eps)


def pair_counts(uv: np.ndarray, z: np.ndarray, f: np.ndarray, K: Intrinsics) -> dict:
    """Face-pixel pairs in the grown boxes, in the per-row spans, and kept (numpy mirror of the
    kernels' loops, float64)."""
    r2 = SIGMA * math.log((1 - EPS) / EPS)
    r = math.sqrt(r2)
    fa = _active_faces(uv, z, f, 0.1, 1e-8)
    tri = uv[f[fa]]
    lo, hi = tri.min(1) - r, tri.max(1) + r
    i0 = np.clip(np.ceil(lo[:, 0] - 0.5), 0, K.width - 1)
    i1 = np.clip(np.floor(hi[:, 0] - 0.5), -1, K.width - 1)
    j0 = np.clip(np.ceil(lo[:, 1] - 0.5), 0, K.height - 1)
    j1 = np.clip(np.floor(hi[:, 1] - 0.5), -1, K.height - 1)
    box = np.clip(i1 - i0 + 1, 0, None) * np.clip(j1 - j0 + 1, 0, None)
    span_total = 0
    for t_, a0, a1, b0, b1 in zip(tri, i0, i1, j0, j1, strict=True):
        if a1 < a0 or b1 < b0:
            continue
        if a1 - a0 < 4.0 * r + 2.0:  # a narrow box keeps its width (kernels/soft.row_span)
            span_total += int((a1 - a0 + 1) * (b1 - b0 + 1))
            continue
        py = np.arange(b0, b1 + 1) + 0.5
        xs_lo = np.full(len(py), np.inf)
        xs_hi = np.full(len(py), -np.inf)
        for k in range(3):
            a, b = t_[k], t_[(k + 1) % 3]
            dy = b[1] - a[1]
            if dy != 0:
                ta, tb = (py - r - a[1]) / dy, (py + r - a[1]) / dy
                s0 = np.maximum(0.0, np.minimum(ta, tb))
                s1 = np.minimum(1.0, np.maximum(ta, tb))
                ok = s0 <= s1
                xa, xb = a[0] + s0 * (b[0] - a[0]), a[0] + s1 * (b[0] - a[0])
                xs_lo = np.where(ok, np.minimum(xs_lo, np.minimum(xa, xb)), xs_lo)
                xs_hi = np.where(ok, np.maximum(xs_hi, np.maximum(xa, xb)), xs_hi)
            else:
                ok = (a[1] >= py - r) & (a[1] <= py + r)
                xs_lo = np.where(ok, np.minimum(xs_lo, min(a[0], b[0])), xs_lo)
                xs_hi = np.where(ok, np.maximum(xs_hi, max(a[0], b[0])), xs_hi)
        s_lo = np.maximum(np.ceil(xs_lo - r - 0.5), a0)
        s_hi = np.minimum(np.floor(xs_hi + r - 0.5), a1)
        span_total += int(np.clip(s_hi - s_lo + 1, 0, None).sum())
    return {"box": int(box.sum()), "span": span_total}


def pose_pair_counts(v: np.ndarray, f: np.ndarray, K: Intrinsics) -> dict:
    """:func:`pair_counts` of the mesh at the bench pose in view K."""
    uv, z = project(transform(v, POSE_R, POSE_T), K)
    return pair_counts(uv, z, f, K)


def target_mask(mesh: MeshBatch, views: ViewSet) -> np.ndarray:
    """The bench's target: the hard silhouette (views' layout, float64 0/1) of the mesh
    shifted from the bench pose by (0.05, 0.03, 0.4) m, so the soft IoU loss has a gradient."""
    shifted = POSE_T + [0.05, 0.03, 0.4]
    return (hard_rasterize(mesh, [POSE_R], [shifted], views).instance[0] >= 0).astype(np.float64)


def median_ms(fn, reps: int) -> float:
    """The median wall time (ms) of ``reps`` calls of ``fn`` after one warm-up call."""
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))
