"""Rendering the synthetic scenes' silhouettes: every car in one view through the hard z-buffer
(:func:`render_scene`, :func:`render_instances`) or each car alone (:func:`render_alone`), and
value noise for textures. Poses (R, t): ``v_cam = R @ v + t``, metres, OpenCV camera frame;
images in px, corner origin.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from nmr6d.geometry import Intrinsics, euler_to_matrix, project
from nmr6d.render import HardRaster, MeshBatch, ViewSet, hard_rasterize


def render_instances(meshes: Sequence[tuple[np.ndarray, np.ndarray]], poses: np.ndarray,
                     K: Intrinsics, threads: int = 1) -> HardRaster:
    """Hard z-buffer render of several cars into ONE view (they occlude each other).

    meshes: [(pose-frame vertices (N, 3) metres, faces (M, 3)), ...] (use
    :meth:`CarModel.pose_vertices`); poses (n, 6) ``a b c x y z`` (radians, metres, camera
    frame). Returns :class:`HardRaster` with one view: depth (H, W) metres, face, instance
    (index into ``meshes``, -1 empty).
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    mesh = MeshBatch.pack(list(meshes))
    return hard_rasterize(mesh, euler_to_matrix(poses[:, :3]), poses[:, 3:], ViewSet([K]),
                          threads=threads)


#: Depth floor (metres) of :func:`render_alone`'s window: vertices nearer than this do not
#: count towards the projected box (a car with some of them renders into the whole frame).
ALONE_ZNEAR = 1e-3


def _rotations(poses: np.ndarray | tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Poses (n, 6) ``a b c x y z``, or a pair (R (n, 3, 3), t (n, 3) metres) -> (R, t)."""
    if isinstance(poses, tuple):
        R, t = poses
        return (np.asarray(R, dtype=np.float64).reshape(-1, 3, 3),
                np.asarray(t, dtype=np.float64).reshape(-1, 3))
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    return euler_to_matrix(poses[:, :3]), poses[:, 3:]


def _alone_box(vertices: np.ndarray, R: np.ndarray, t: np.ndarray,
               K: Intrinsics) -> tuple[int, int, int, int] | None:
    """Window (u0, v0, u1, v1) px inside the frame of one car's projected vertices; the whole
    frame when some lie behind :data:`ALONE_ZNEAR`; None when it projects outside the frame."""
    uv, _ = project(np.asarray(vertices, dtype=np.float64) @ R.T + t, K, znear=ALONE_ZNEAR)
    ok = np.isfinite(uv[:, 0])
    if not ok.any():
        return None
    u, w = uv[ok, 0], uv[ok, 1]
    u0, u1 = max(0, int(math.floor(u.min()))), min(K.width, int(math.ceil(u.max())) + 1)
    v0, v1 = max(0, int(math.floor(w.min()))), min(K.height, int(math.ceil(w.max())) + 1)
    if u1 <= u0 or v1 <= v0:
        return None
    if not ok.all():  # partly behind the camera: use the whole frame
        return 0, 0, K.width, K.height
    return u0, v0, u1, v1


def render_alone(meshes: Sequence[tuple[np.ndarray, np.ndarray]],
                 poses: np.ndarray | tuple[np.ndarray, np.ndarray], K: Intrinsics,
                 threads: int = 1, *,
                 crop: bool = True) -> list[tuple[np.ndarray, int, int, np.ndarray]]:
    """Each car rendered alone (hard z-buffer, its own view). One launch.

    Same arguments as :func:`render_instances`; ``poses`` may also be a pair (R (n, 3, 3),
    t (n, 3) metres). Returns per car (mask (h, w) bool, u0, v0, depth (h, w) metres): the
    silhouette in the image-frame window whose top-left pixel is (u0, v0). ``crop=True``: the
    window is the car's projected box inside the frame, an empty (0, 0) mask when the car
    projects outside it; ``crop=False``: every car in the whole frame (u0 = v0 = 0).
    """
    R, t = _rotations(poses)
    if crop:
        boxes = [_alone_box(v, R[k], t[k], K) for k, (v, _f) in enumerate(meshes)]
    else:
        boxes = [(0, 0, K.width, K.height)] * len(meshes)
    keep = [k for k, b in enumerate(boxes) if b is not None]
    views = [K if not crop else K.crop(b[0], b[1], b[2] - b[0], b[3] - b[1])
             for b in (boxes[k] for k in keep)]
    out: list[tuple[np.ndarray, int, int, np.ndarray]] = [
        (np.zeros((0, 0), bool), 0, 0, np.zeros((0, 0))) for _ in meshes]
    if not keep:
        return out
    mesh = MeshBatch.pack([meshes[k] for k in keep])
    hr = hard_rasterize(mesh, R[keep], t[keep], ViewSet(views), np.arange(len(keep)),
                        threads=threads)
    for j, k in enumerate(keep):
        u0, v0 = boxes[k][0], boxes[k][1]
        out[k] = (hr.instance[j] >= 0, u0, v0, hr.depth[j])
    return out


@dataclass
class SceneRender:
    """Cars of one image rendered together (hard z-buffer, they occlude each other) and alone.

    instance (H, W) int32: index of the nearest car at each pixel, -1 none; face (H, W) int32:
    its face; alone: per car what :func:`render_alone` returns; visible_pixels (n,) int64:
    pixels where the car is the nearest; bboxes: per car (u0, v0, u1, v1) of those pixels (px,
    corner-origin, u1 / v1 exclusive) or None when it has none.
    """

    instance: np.ndarray
    face: np.ndarray
    alone: list[tuple[np.ndarray, int, int, np.ndarray]]
    visible_pixels: np.ndarray
    bboxes: list[tuple[int, int, int, int] | None]

    def instance_png(self, labelled: Sequence[int]) -> np.ndarray:
        """uint16 (H, W) instance image: labelled[j] -> j + 1, everything else 0."""
        out = np.zeros(self.instance.shape, np.uint16)
        for j, k in enumerate(labelled):
            out[self.instance == k] = j + 1
        return out

    def visibility(self, k: int, scale: float) -> dict[str, Any]:
        """Car k's meta fields: visible_pixels, alone_pixels (inside the frame),
        visible_fraction, area (visible / scale^2: full-resolution px, ``scale`` = this frame's
        size over the 3384 x 2710 Kaggle frame) and bbox (see the module docs)."""
        vis, alone = int(self.visible_pixels[k]), int(self.alone[k][0].sum())
        box = self.bboxes[k]
        return {"visible_pixels": vis, "alone_pixels": alone,
                "visible_fraction": (vis / alone) if alone else 0.0,
                "area": vis / scale ** 2, "bbox": list(box) if box else None}


def render_scene(meshes: Sequence[tuple[np.ndarray, np.ndarray]], poses: np.ndarray,
                 K: Intrinsics, threads: int = 1) -> SceneRender:
    """All cars into one view (:func:`render_instances`) and each alone (:func:`render_alone`),
    with per-car visible pixel counts and boxes. The one renderer of instance masks: ``synth``
    and ``prepare`` both use it. Arguments as :func:`render_instances` (pose-frame vertices;
    poses (n, 6) a b c radians, x y z metres, camera frame)."""
    hr = render_instances(meshes, poses, K, threads)
    inst, fid = hr.instance[0], hr.face[0]
    alone = render_alone(meshes, poses, K, threads)
    n = len(meshes)
    counts = np.bincount(inst[inst >= 0], minlength=n).astype(np.int64)
    bboxes: list[tuple[int, int, int, int] | None] = []
    for k in range(n):
        if not counts[k]:
            bboxes.append(None)
            continue
        ys, xs = np.nonzero(inst == k)
        bboxes.append((int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1))
    return SceneRender(inst, fid, alone, counts, bboxes)


def noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """Smooth value noise (h, w) float32, unit-ish amplitude, features of ~cell px."""
    gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
