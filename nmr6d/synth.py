"""Synthetic Kaggle-format scenes: ``nmr6d synth --out DIR --images N --seed S --scale 0.25``.

Output folder (laid out like the Kaggle PKU/Baidu set; see docs/formats.md)
---------------------------------------------------------------------------
::

    train.csv                     ImageId,PredictionString; 7 numbers per car model_id a b c x y z
    train_images/<id>.jpg         RGB, JPEG quality 90
    train_masks/<id>.jpg          ignore masks (white = ignored), only for images that have one
    car_models_json/<name>.json   the corpus (corpus.write_corpus), all models
    camera/camera_intrinsic.txt   fx fy cx cy (+ width, height) of the written frame, see below
    train_instances/<id>.png      EXTRA: uint16, 0 = background, k = k-th car of the csv row
    train_meta/<id>.json          EXTRA: per-car visible pixels / fraction, see below
    synth_config.json             EXTRA: the settings the folder was generated with
    test_images/<id>.jpg          with ``--test-images N``: a test part, no labels
    test_masks/<id>.jpg           its ignore masks

Frames: the 3384 x 2710 Kaggle frame scaled by ``scale`` (default 0.25: 846 x 678), intrinsics
``Intrinsics.kaggle(scale)`` (corner-origin pixels). ``camera_intrinsic.txt`` holds Kaggle's
four lines ``fx = ...;``, ``fy``, ``Cx``, ``Cy`` (already scaled, pixels of the written images)
and two more, ``width = W;`` and ``height = H;`` (read by :func:`nmr6d.data.read_camera_file`).

Poses (labels): ``a b c`` radians, R = Rz(c) @ Ry(b) @ Rx(a), applied to the model's pose-frame
vertices (:meth:`CarModel.pose_vertices`); ``x y z`` metres, OpenCV camera frame (x right, y down,
z forward). Of the two Euler triples of a rotation the one with |a| <= pi/2 is written, every
angle wrapped to (-pi, pi]. Floats are written in round-trip form: re-rendering the csv poses
reproduces the instance masks exactly.

Scenes
------
Per image, a road plane tilted with the camera: y = h0 + s z (h0 ~ 1.5 m, s ~ 0.17, i.e. the
plane is rotated by atan(s) about the camera x axis; pixels below the horizon row
v = cy + fy s see the road). On it: 2-5 lanes (the camera in one of them, sometimes oncoming
lanes on the left), optional rows of parked cars beside the road (parallel, or angled /
perpendicular), sometimes a cross street with crossing cars, and a few cars at any heading.
1-15 visible cars (a triangular distribution peaking at 12) are placed by rejection sampling
(z in 5-120 m, denser near the camera; no two footprints, rectangles 0.3 m larger than the cars,
overlap, so no two cars intersect in 3-D); cars wholly hidden behind nearer ones are removed and
the scene topped up (up to 4 rounds).
Each car sits on the road with its wheels on the plane: R = Rx(-atan s) @ Rz(pi) @ Ry(psi) @ dR
with psi the heading on the road and dR a small random (suspension / camber) rotation of about
1 degree. Hence for cars driving along the road a ~ atan(s) ~ 0.17 rad, b ~ psi, c ~ +-pi; for
oncoming cars a ~ -0.17 and for crossing cars a ~ 0 (the tilt becomes a roll).

All cars render into one view through the hard z-buffer (they occlude each other). Cars with no
visible pixel (out of frame or hidden) are dropped. About half the images get ignore regions
(convex polygons over a cluster of far cars, z > 40 m, or a far patch at the horizon), as
Kaggle's masks do: every car with half or more of its visible pixels inside, and every car
occluded by such a car, is left out of train.csv (its pixels are covered by the mask and are 0 in
the instance PNG); the mask never covers a labelled car's visible pixels. So a labelled car's
instance mask equals its mask re-rendered with the labelled cars alone.

RGB: sky gradient with cloud noise, a skyline of building blocks with windows, asphalt with
multi-scale noise, lane markings, sidewalks; soft shadows under cars; cars shaded per face with
ambient + two-sided Lambert from the face normal, one colour per car, dark glass (faces wholly
above 0.6 of the height, not roof) and dark rubber / underbody (face centroid in the lowest
0.2 m); haze with distance; slight blur and noise.

train_meta/<id>.json: ``image_id``, ``index``, ``seed``, ``scale``, ``width``, ``height``,
``intrinsics`` {fx, fy, cx, cy}, ``road`` {h0 (m), slope}, ``has_mask``, ``cars`` (csv order):
``model_id``, ``pose`` [a, b, c, x, y, z], ``visible_pixels`` (pixels of the car in the image),
``alone_pixels`` (pixels when rendered alone, inside the image frame, so truncation by the border
does not count as occlusion), ``visible_fraction`` = visible / alone, ``area`` = visible /
scale^2 (an estimate of the full-resolution visible area, px), ``bbox`` [u0, v0, u1, v1] of the
visible pixels (px, corner-origin, u1 / v1 exclusive), ``group`` (where it was placed: "lane",
"parked", "cross" or "any"); ``ignored_cars`` (same fields; not in the csv).

Determinism and resuming: image ``index`` uses ``numpy.random.default_rng([seed, index, salt])``
only, so images do not depend on each other or on the number of images. Every file is written
atomically (temp file + ``os.replace``); the meta file is written last and marks the image done.
A rerun into the same folder skips finished images, redoes unfinished ones, then rebuilds
train.csv (atomically) from the meta records of images 0..N-1. A folder generated with other
settings (seed, scale, models, corpus) is refused.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from nmr6d import formats
from nmr6d.corpus import KAGGLE_TRAIN_IDS, CarModel, builtin_corpus, load_corpus, write_corpus
from nmr6d.data import CAMERA_FILE, write_camera_file
from nmr6d.formats import CarPose
from nmr6d.fsutil import atomic_write_bytes
from nmr6d.geometry import Intrinsics, euler_to_matrix, matrix_to_euler, project, so3_exp
from nmr6d.render import HardRaster, MeshBatch, ViewSet, hard_rasterize
from nmr6d.similarity import corpus_hash

_SALT = 0x53594E54  # "SYNT"
_FORMAT = "nmr6d-synth"
_VERSION = 1
JPEG_QUALITY = 90
FOOTPRINT_MARGIN = 0.3  # metres added around each car's footprint rectangle
Z_RANGE = (5.0, 120.0)  # metres, car centre depth
MAX_CARS = 15
FAR_Z = 40.0  # metres: cars beyond may be put in an ignore region
TEST_OFFSET = 1_000_000  # image index of the first test-part image

# Car paint colours (RGB) and how common they are.
_PAINTS = np.array([[235, 235, 232], [20, 20, 22], [170, 172, 176], [100, 102, 106],
                    [160, 25, 25], [30, 60, 140], [20, 30, 70], [150, 130, 100],
                    [210, 170, 30], [40, 90, 50]], dtype=np.float64)
_PAINT_P = np.array([0.30, 0.15, 0.15, 0.12, 0.08, 0.08, 0.04, 0.04, 0.02, 0.02])
_GLASS = np.array([38.0, 44.0, 52.0])
_RUBBER = np.array([24.0, 24.0, 26.0])


# --------------------------------------------------------------------------------------------
# Angles
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Per-model data
# --------------------------------------------------------------------------------------------


@dataclass
class _ModelData:
    model: CarModel
    verts: np.ndarray  # (N, 3) pose frame, metres (roof at +y, front at +z)
    faces: np.ndarray  # (M, 3) int32
    material: np.ndarray  # (M,) 0 body, 1 glass, 2 rubber / underbody
    length: float  # along pose z, metres
    width: float  # along pose x, metres
    y_min: float  # pose-frame y of the wheels' bottoms (negative), metres


def _model_data(m: CarModel) -> _ModelData:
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
    return _ModelData(m, v, f, mat, float(ext[2]), float(ext[0]), y_min)


# --------------------------------------------------------------------------------------------
# Rendering helpers
# --------------------------------------------------------------------------------------------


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


def _noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """Smooth value noise (h, w) float32, unit-ish amplitude, features of ~cell px."""
    gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)


# --------------------------------------------------------------------------------------------
# Scene sampling
# --------------------------------------------------------------------------------------------


@dataclass
class _Road:
    h0: float  # camera height above the road plane along y, metres
    slope: float  # dy/dz of the plane in the camera frame
    lane_w: float
    lanes: list[tuple[float, float]]  # (lateral centre u m, direction psi rad)
    left_edge: float
    right_edge: float

    @property
    def theta(self) -> float:
        return math.atan(self.slope)

    def to_cam(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Road coordinates (lateral u, forward w along the plane) metres -> camera (.., 3)."""
        u, w = np.asarray(u, float), np.asarray(w, float)
        th = self.theta
        return np.stack([u, self.h0 + w * math.sin(th), w * math.cos(th)], -1)

    def w_of_z(self, z: float) -> float:
        return z / math.cos(self.theta)


@dataclass
class _Car:
    md: _ModelData
    model_id: int
    u: float
    w: float
    psi: float
    pose: np.ndarray  # (6,) a b c x y z
    group: str


def _footprint(u: float, w: float, psi: float, length: float, width: float) -> np.ndarray:
    """Corners (4, 2) in road coords (u, w) of a footprint rectangle with heading psi."""
    f = np.array([-math.sin(psi), math.cos(psi)])  # forward in (u, w)
    lat = np.array([math.cos(psi), math.sin(psi)])
    c = np.array([u, w])
    hl, hw = length / 2, width / 2
    return np.stack([c + f * hl + lat * hw, c + f * hl - lat * hw, c - f * hl - lat * hw,
                     c - f * hl + lat * hw])


def _overlap(p: np.ndarray, q: np.ndarray) -> bool:
    """Separating-axis test of two convex quads (4, 2)."""
    for poly in (p, q):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            ax = np.array([-e[1], e[0]])
            a, b = p @ ax, q @ ax
            if a.max() < b.min() or b.max() < a.min():
                return False
    return True


def _sample_road(rng: np.random.Generator) -> _Road:
    slope = float(np.clip(0.17 + rng.normal(0, 0.012), 0.13, 0.21))
    h0 = float(np.clip(1.5 + rng.normal(0, 0.06), 1.3, 1.7))
    n = int(rng.integers(2, 6))
    lane_w = float(rng.uniform(3.2, 3.8))
    ego = int(rng.integers(0, n))
    n_opp = int(rng.integers(1, ego + 1)) if (ego > 0 and rng.random() < 0.5) else 0
    lanes = [((k - ego) * lane_w, math.pi if k < n_opp else 0.0) for k in range(n)]
    return _Road(h0, slope, lane_w, lanes, (-ego - 0.5) * lane_w, (n - 1 - ego + 0.5) * lane_w)


def _sample_z(rng: np.random.Generator) -> float:
    lo, hi = Z_RANGE
    return lo + (hi - lo) * float(rng.random()) ** 1.4


def _sample_groups(rng: np.random.Generator, road: _Road) -> list[tuple[str, float, dict]]:
    """Where cars go: moving lanes, parked rows, a cross street, anywhere (name, weight, args)."""
    groups: list[tuple[str, float, dict[str, Any]]] = [("lane", 0.55, {})]
    for side in (-1.0, 1.0):
        if rng.random() < (0.5 if side < 0 else 0.6):
            perp = rng.random() < 0.35
            edge = road.left_edge if side < 0 else road.right_edge
            groups.append(("parked", 0.3, dict(
                side=side, perp=perp, edge=edge, w0=float(rng.uniform(0, 6)),
                psi=(float(side * math.pi / 2 + rng.uniform(-0.4, 0.4)) if perp else
                     (0.0 if rng.random() < 0.7 else math.pi)),
                spacing=float(rng.uniform(2.6, 3.2) if perp else rng.uniform(5.4, 6.6)))))
    if rng.random() < 0.25:
        groups.append(("cross", 0.12, dict(w=float(rng.uniform(25, 70)))))
    groups.append(("any", 0.05, {}))
    return groups


def _place_cars(rng: np.random.Generator, road: _Road, groups: Sequence[tuple[str, float, dict]],
                mds: Sequence[_ModelData], ids: Sequence[int], K: Intrinsics, cars: list[_Car],
                n_add: int) -> None:
    """Add up to ``n_add`` cars to ``cars`` on ``road`` (rejection sampling; no footprint
    overlaps any other, old or new)."""
    gp = np.array([g[1] for g in groups])
    gp /= gp.sum()
    feet = [_footprint(c.u, c.w, c.psi, c.md.length + 2 * FOOTPRINT_MARGIN,
                       c.md.width + 2 * FOOTPRINT_MARGIN) for c in cars]
    n_target = len(cars) + n_add
    th = road.theta
    m_tilt = np.array([[1, 0, 0], [0, math.cos(-th), -math.sin(-th)],
                       [0, math.sin(-th), math.cos(-th)]])
    flip = np.diag([-1.0, -1.0, 1.0])  # Rz(pi)
    for _ in range(n_add * 25):
        if len(cars) >= n_target:
            break
        gname, _, g = groups[int(rng.choice(len(groups), p=gp))]
        k = int(rng.integers(0, len(ids)))
        md = mds[k]
        if gname == "lane":
            uc, psi0 = road.lanes[int(rng.integers(0, len(road.lanes)))]
            u = uc + rng.normal(0, 0.25)
            psi = psi0 + rng.normal(0, 0.04) + (rng.normal(0, 0.15) if rng.random() < 0.15 else 0)
            w = road.w_of_z(_sample_z(rng))
        elif gname == "parked":
            side = g["side"]
            half = (md.length if g["perp"] else md.width) / 2
            u = g["edge"] + side * (0.4 + half + rng.uniform(0, 0.3))
            slot = int(rng.integers(0, 40))
            w = g["w0"] + 5.0 + slot * g["spacing"] + rng.normal(0, 0.15)
            psi = g["psi"] + rng.normal(0, 0.05)
        elif gname == "cross":
            u = float(rng.uniform(-25, 25))
            w = g["w"] + (rng.choice([-1.0, 1.0]) * rng.uniform(1.5, 2.0))
            psi = (math.pi / 2 if rng.random() < 0.5 else -math.pi / 2) + rng.normal(0, 0.08)
        else:
            u = float(rng.uniform(road.left_edge - 6, road.right_edge + 6))
            w = road.w_of_z(_sample_z(rng))
            psi = float(rng.uniform(-math.pi, math.pi))
        z = w * math.cos(th)
        if not (Z_RANGE[0] <= z <= Z_RANGE[1]):
            continue
        uc = project(np.array([[u, 0.0, z]]), K)[0][0, 0]  # must project near the frame
        if not (-0.05 * K.width <= uc <= 1.05 * K.width):
            continue
        foot = _footprint(u, w, psi, md.length + 2 * FOOTPRINT_MARGIN,
                          md.width + 2 * FOOTPRINT_MARGIN)
        if any(_overlap(foot, q) for q in feet):
            continue
        dR = so3_exp(rng.normal(0, 0.012, 3))
        Ry = np.array([[math.cos(psi), 0, math.sin(psi)], [0, 1, 0],
                       [-math.sin(psi), 0, math.cos(psi)]])
        R = m_tilt @ flip @ Ry @ dR
        abc = canonical_euler(R)
        R = euler_to_matrix(abc)  # render exactly what the label says
        t = road.to_cam(u, w) - R @ np.array([0.0, md.y_min, 0.0])
        cars.append(_Car(md, int(ids[k]), float(u), float(w), float(psi),
                         np.concatenate([abc, t]), gname))
        feet.append(foot)


# --------------------------------------------------------------------------------------------
# Background and shading
# --------------------------------------------------------------------------------------------


def _background(rng: np.random.Generator, K: Intrinsics,
                road: _Road) -> tuple[np.ndarray, np.ndarray]:
    """Sky, skyline, road and sidewalks: (float32 (H, W, 3) RGB 0..255, haze colour (3,))."""
    H, W = K.height, K.width
    dy = ((np.arange(H) + 0.5 - K.cy) / K.fy).astype(np.float64)
    dx = ((np.arange(W) + 0.5 - K.cx) / K.fx).astype(np.float64)
    v_h = K.cy + K.fy * road.slope  # horizon row (px)
    img = np.empty((H, W, 3), np.float32)
    # sky: gradient + clouds
    top = np.array([120, 155, 200]) + rng.uniform(-15, 15, 3)
    hor = np.array([205, 212, 220]) + rng.uniform(-10, 10, 3)
    g = np.clip(np.arange(H) / max(v_h, 1.0), 0, 1)[:, None, None]
    img[:] = (top * (1 - g) + hor * g).astype(np.float32)
    clouds = np.clip(_noise(rng, H, W, W / 6) + 0.5 * _noise(rng, H, W, W / 20), 0, None)
    img += (18 * clouds)[..., None]
    # skyline of building blocks with windows
    sky_h = max(v_h, 1.0)
    x = 0
    cols = np.arange(W)
    rows = np.arange(H)[:, None]
    while x < W:
        bw = int(rng.uniform(0.04, 0.16) * W) + 1
        if rng.random() < 0.85:
            bh = rng.uniform(0.05, 0.55) * sky_h
            y0 = int(max(0, v_h - bh))
            y1 = int(min(H, math.ceil(v_h) + 2))
            col = np.array([rng.uniform(90, 190)] * 3) * rng.uniform(0.85, 1.1, 3)
            blk = img[y0:y1, x:x + bw]
            blk[:] = col.astype(np.float32)
            pw, ph = int(rng.integers(5, 12)), int(rng.integers(6, 14))
            cc = cols[x:x + bw] - x
            win = ((cc % pw) < 0.55 * pw)[None, :] & (((rows[y0:y1] - y0) % ph) < 0.5 * ph)
            blk[win] *= float(rng.uniform(0.55, 0.8))
        x += bw
    # ground: road, markings, sidewalks, verge
    below = np.nonzero(dy > road.slope + 1e-4)[0]
    if len(below):
        th = road.theta
        tt = road.h0 / (dy[below] - road.slope)  # ray length so that the point is on the plane
        Z = tt[:, None] * np.ones((1, W))
        U = tt[:, None] * dx[None, :]
        Wf = tt[:, None] * (dy[below, None] * math.sin(th) + math.cos(th))
        hb = len(below)
        fine = _noise(rng, hb, W, 1.5) * 7 + _noise(rng, hb, W, 6) * 5 + _noise(rng, hb, W, 40) * 6
        asphalt = float(rng.uniform(85, 120))
        ground = np.full((hb, W, 3), asphalt, np.float32) + fine[..., None]
        ground *= np.array([1.0, 1.0, 1.02], np.float32)
        on_road = (U >= road.left_edge) & (U <= road.right_edge)
        side = (~on_road) & (U >= road.left_edge - 4.0) & (U <= road.right_edge + 4.0)
        pav = float(rng.uniform(140, 175))
        ground[side] = (pav + 1.3 * fine[side])[:, None] * np.array([1.0, 0.98, 0.94])
        verge = ~(on_road | side)
        vcol = np.array([90, 105, 80]) if rng.random() < 0.5 else np.array([120, 115, 110])
        ground[verge] = (vcol + 2.0 * fine[verge][:, None]).astype(np.float32)
        # lane markings: dashed between lanes, solid at the edges, yellow between directions
        lw = 0.075 + 0.02 * np.maximum(Z - 40, 0) / 40  # widen far lines a little (aliasing)
        dashed = np.mod(Wf, 9.0) < 3.0
        for k in range(1, len(road.lanes)):
            ub = 0.5 * (road.lanes[k - 1][0] + road.lanes[k][0])
            line = np.abs(U - ub) < lw
            if road.lanes[k - 1][1] != road.lanes[k][1]:
                ground[line] = np.array([215, 185, 60], np.float32)
            else:
                ground[line & dashed] = np.array([220, 220, 215], np.float32)
        for ub in (road.left_edge + 0.3, road.right_edge - 0.3):
            ground[np.abs(U - ub) < lw] = np.array([220, 220, 215], np.float32)
        haze = (1 - np.exp(-Z / 250.0))[..., None].astype(np.float32)
        ground = ground * (1 - haze) + hor.astype(np.float32) * haze
        img[below] = ground
    return img, hor.astype(np.float64)


def _shadows(img: np.ndarray, cars: Sequence[_Car], road: _Road, K: Intrinsics) -> None:
    """Darken the road under each car (soft footprint shadow), in place."""
    sh = np.zeros(img.shape[:2], np.float32)
    for car in cars:
        foot = _footprint(car.u, car.w + 0.15, car.psi, car.md.length * 1.05, car.md.width * 1.1)
        p = road.to_cam(foot[:, 0], foot[:, 1])
        uv, _ = project(p, K)
        cv2.fillConvexPoly(sh, np.round(uv * 4).astype(np.int32), 1.0, lineType=cv2.LINE_AA,
                           shift=2)
    k = max(3, int(round(K.width / 300)) | 1)
    sh = cv2.GaussianBlur(sh, (k, k), 0)
    img *= (1.0 - 0.5 * np.clip(sh, 0, 1))[..., None]


def _face_colours(rng: np.random.Generator, cars: Sequence[_Car], hor: np.ndarray) -> np.ndarray:
    """Shaded colour (F_total, 3) of every face of the packed cars, RGB 0..255."""
    L = np.array([rng.uniform(-0.6, 0.6), -1.0, rng.uniform(-0.6, 0.1)])
    L /= np.linalg.norm(L)
    amb, dif = float(rng.uniform(0.38, 0.5)), float(rng.uniform(0.5, 0.65))
    out = []
    for car in cars:
        md = car.md
        R = euler_to_matrix(car.pose[:3])
        v = md.verts @ R.T + car.pose[3:]
        f = md.faces
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        nn = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(nn > 0, n / np.where(nn > 0, nn, 1), 0)
        shade = amb + dif * np.abs(n @ L)
        paint = _PAINTS[int(rng.choice(len(_PAINTS), p=_PAINT_P))] * rng.uniform(0.9, 1.08)
        base = np.stack([np.clip(paint, 0, 255), _GLASS * rng.uniform(0.8, 1.3), _RUBBER])
        col = base[md.material] * shade[:, None]
        glass = md.material == 1  # a little sky reflection on the glass
        col[glass] += 40 * np.abs(n[glass, 1:2])
        hz = 1 - math.exp(-car.pose[5] / 350.0)
        out.append(col * (1 - hz) + hor * hz)
    return np.concatenate(out).astype(np.float32)


# --------------------------------------------------------------------------------------------
# One image
# --------------------------------------------------------------------------------------------


@dataclass
class SynthImage:
    """One generated image: rgb (H, W, 3) uint8, instance (H, W) uint16, ignore (H, W) bool or
    None, meta (the train_meta JSON document), cars (labelled, csv order)."""

    rgb: np.ndarray
    instance: np.ndarray
    ignore: np.ndarray | None
    meta: dict[str, Any]
    cars: list[CarPose]


def image_id_for(seed: int, index: int) -> str:
    """Kaggle-like image id ``ID_<9 hex>`` derived from (seed, index)."""
    return "ID_" + hashlib.sha1(f"nmr6d-synth:{int(seed)}:{int(index)}".encode()).hexdigest()[:9]


def _image_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(seed) >> 32, int(index), _SALT])


def _ignore_regions(rng: np.random.Generator, K: Intrinsics, road: _Road, cars: Sequence[_Car],
                    boxes: Sequence[tuple[int, int, int, int] | None]) -> np.ndarray | None:
    """Ignore polygons (H, W) bool before carving, or None for no mask."""
    if rng.random() >= 0.5:
        return None
    H, W = K.height, K.width
    region = np.zeros((H, W), np.uint8)
    far = [k for k, c in enumerate(cars) if c.pose[5] > FAR_Z and boxes[k] is not None]
    if far and rng.random() < 0.8:
        seed_k = far[int(rng.integers(0, len(far)))]
        sb = boxes[seed_k]
        sc = np.array([(sb[0] + sb[2]) / 2, (sb[1] + sb[3]) / 2])
        pts = []
        for k in far:
            b = boxes[k]
            cen = np.array([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2])
            if np.abs(cen - sc).max() <= 0.08 * W:
                m = max(2.0, 0.3 * max(b[2] - b[0], b[3] - b[1]))
                pts += [(b[0] - m, b[1] - m), (b[2] + m, b[1] - m), (b[2] + m, b[3] + m),
                        (b[0] - m, b[3] + m)]
        hull = cv2.convexHull(np.round(np.array(pts) * 4).astype(np.int32))
        cv2.fillConvexPoly(region, hull, 1, shift=2)
    else:
        v_h = K.cy + K.fy * road.slope
        uc, hw = rng.uniform(0.1, 0.9) * W, rng.uniform(0.05, 0.15) * W
        hh = rng.uniform(0.01, 0.04) * H
        poly = np.array([(uc - hw, v_h - hh), (uc + hw, v_h - hh * rng.uniform(0.5, 1.5)),
                         (uc + hw * rng.uniform(0.7, 1.0), v_h + 2 * hh), (uc - hw, v_h + hh)])
        cv2.fillConvexPoly(region, np.round(poly * 4).astype(np.int32), 1, shift=2)
    return region.astype(bool) if region.any() else None


def generate_image(index: int, seed: int = 0, scale: float = 0.25,
                   models: Mapping[int, CarModel] | None = None,
                   model_ids: Sequence[int] | None = None, threads: int = 1) -> SynthImage:
    """Image ``index`` of the set with ``seed`` at ``scale`` (what :func:`generate_dataset`
    writes for it), in memory. models / model_ids as there (defaults: built-in corpus,
    KAGGLE_TRAIN_IDS)."""
    corpus = dict(models) if models is not None else builtin_corpus()
    ids = [int(i) for i in (model_ids if model_ids is not None else KAGGLE_TRAIN_IDS)]
    return _generate_image(index, seed, scale, [_model_data(corpus[i]) for i in ids], ids,
                           threads)


def _generate_image(index: int, seed: int, scale: float, mds: Sequence[_ModelData],
                    model_ids: Sequence[int], threads: int = 1) -> SynthImage:
    """Generate image ``index`` (deterministic from (seed, index)); mds: per-model data of
    ``model_ids`` in the same order."""
    K = Intrinsics.kaggle(scale)
    rng = _image_rng(seed, index)
    road = _sample_road(rng)
    groups = _sample_groups(rng, road)
    n_target = int(np.clip(round(rng.triangular(0.5, 12.0, MAX_CARS + 0.5)), 1, MAX_CARS))
    cars: list[_Car] = []
    for _round in range(4):  # top up: cars hidden behind nearer ones do not count
        _place_cars(rng, road, groups, mds, model_ids, K, cars, n_target - len(cars))
        if not cars:
            break
        hr = render_instances([(c.md.verts, c.md.faces) for c in cars],
                              np.stack([c.pose for c in cars]), K, threads)
        counts = np.bincount(hr.instance[0][hr.instance[0] >= 0], minlength=len(cars))
        cars = [c for c, n in zip(cars, counts, strict=True) if n > 0]
        if len(cars) >= n_target:
            break
    H, W = K.height, K.width
    instance = np.zeros((H, W), np.uint16)
    rgb_f, hor = _background(rng, K, road)
    labelled: list[int] = []
    ignored: list[int] = []
    ignore = None
    if cars:
        scene = render_scene([(c.md.verts, c.md.faces) for c in cars],
                             np.stack([c.pose for c in cars]), K, threads)
        inst, fid, alone = scene.instance, scene.face, scene.alone
        n = len(cars)
        counts, bboxes = scene.visible_pixels, scene.bboxes
        present = [k for k in range(n) if counts[k] > 0]
        # ignore regions and the cars they take out of the labels
        region = _ignore_regions(rng, K, road, cars, bboxes)
        S: set[int] = set()
        if region is not None:
            for k in present:
                if region[inst == k].sum() * 2 >= counts[k]:
                    S.add(k)
            changed = bool(S)
            while changed:  # closure: a car occluded by an ignored car is ignored too
                changed = False
                for k in present:
                    if k in S:
                        continue
                    m, u0, v0, _ = alone[k]
                    cover = inst[v0:v0 + m.shape[0], u0:u0 + m.shape[1]][m]
                    if any(int(j) in S for j in np.unique(cover) if j >= 0 and j != k):
                        S.add(k)
                        changed = True
        labelled = [k for k in present if k not in S]
        ignored = [k for k in present if k in S]
        if region is not None and S:
            ign = region.copy()
            for k in ignored:
                ign |= cv2.dilate((inst == k).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            for k in labelled:
                ign &= inst != k
            ignore = ign if ign.any() else None
        elif region is not None:
            ign = region.copy()
            for k in labelled:
                ign &= inst != k
            ignore = ign if ign.any() else None
        instance = scene.instance_png(labelled)
        _shadows(rgb_f, cars, road, K)
        col = _face_colours(rng, cars, hor)
        cov = fid >= 0
        rgb_f[cov] = col[fid[cov]]
    rgb_f = cv2.GaussianBlur(rgb_f, (3, 3), 0.6)
    rgb_f += rng.normal(0, 2.0, rgb_f.shape).astype(np.float32)
    rgb = np.clip(np.round(rgb_f), 0, 255).astype(np.uint8)

    def car_doc(k: int) -> dict[str, Any]:
        c = cars[k]
        return {"model_id": c.model_id, "pose": [float(x) for x in c.pose],
                **scene.visibility(k, scale), "group": c.group}

    iid = image_id_for(seed, index)
    meta = {"format": _FORMAT, "version": _VERSION, "image_id": iid, "index": int(index),
            "seed": int(seed), "scale": float(scale), "width": W, "height": H,
            "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
            "road": {"h0": road.h0, "slope": road.slope}, "has_mask": ignore is not None,
            "cars": [car_doc(k) for k in labelled], "ignored_cars": [car_doc(k) for k in ignored]}
    labels = [CarPose(cars[k].model_id, cars[k].pose) for k in labelled]
    return SynthImage(rgb, instance, ignore, meta, labels)


# --------------------------------------------------------------------------------------------
# The data set
# --------------------------------------------------------------------------------------------


def _write(path: Path, data: bytes) -> None:
    """Atomic, without fsync: safe against an interrupted process, which is what resuming
    needs."""
    atomic_write_bytes(path, data, fsync=False)


def _encode(ext: str, img: np.ndarray, params: Sequence[int] = ()) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    if not ok:
        raise RuntimeError(f"cv2 could not encode a {ext} image")
    return buf.tobytes()


def _write_image_files(out: Path, im: SynthImage) -> None:
    """Write one image's files; the meta JSON last (it marks the image as done)."""
    iid = im.meta["image_id"]
    mask_path = out / "train_masks" / f"{iid}.jpg"
    if im.ignore is not None:
        _write(mask_path, _encode(".jpg", im.ignore.astype(np.uint8) * 255,
                                               [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]))
    elif mask_path.exists():
        mask_path.unlink()
    bgr = cv2.cvtColor(im.rgb, cv2.COLOR_RGB2BGR)
    _write(out / "train_images" / f"{iid}.jpg",
                        _encode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]))
    _write(out / "train_instances" / f"{iid}.png",
                        _encode(".png", im.instance, [cv2.IMWRITE_PNG_COMPRESSION, 3]))
    _write(out / "train_meta" / f"{iid}.json",
                        (json.dumps(im.meta, indent=1) + "\n").encode("utf-8"))


def _done_meta(out: Path, iid: str, index: int, seed: int) -> dict[str, Any] | None:
    """The meta of a finished image, or None when it must be (re)generated."""
    p = out / "train_meta" / f"{iid}.json"
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    if not isinstance(meta, dict) or meta.get("image_id") != iid or meta.get("index") != index \
            or meta.get("seed") != seed or meta.get("version") != _VERSION:
        return None
    need = [out / "train_images" / f"{iid}.jpg", out / "train_instances" / f"{iid}.png"]
    if meta.get("has_mask"):
        need.append(out / "train_masks" / f"{iid}.jpg")
    if not all(q.is_file() for q in need):
        return None
    return meta


def _clean_temps(out: Path) -> None:
    for sub in ("train_images", "train_masks", "train_instances", "train_meta", "camera",
                "car_models_json", "test_images", "test_masks", "."):
        d = out / sub
        if d.is_dir():
            for q in d.iterdir():
                if q.name.startswith(".") and q.name.endswith(".tmp") and q.is_file():
                    q.unlink()


def generate_dataset(out: str | os.PathLike, n_images: int, seed: int = 0,
                     scale: float = 0.25, *, models: Mapping[int, CarModel] | None = None,
                     model_ids: Sequence[int] | None = None, progress: bool = True,
                     threads: int = 1,
                     on_image: Callable[[int, str], None] | None = None,
                     n_test: int = 0) -> Path:
    """Write (or finish) a synthetic Kaggle-format folder ``out`` with ``n_images`` images.

    Args:
        out: the folder (created).
        n_images: images 0..n_images-1 (ids :func:`image_id_for`).
        seed: data-set seed; image k depends on (seed, k) only.
        scale: scale of the 3384 x 2710 Kaggle frame (intrinsics ``Intrinsics.kaggle(scale)``).
        models: the corpus (id -> CarModel); default the built-in one (``builtin_corpus()``). All
            of it is written to ``car_models_json/``.
        model_ids: ids cars are drawn from (uniformly); default ``KAGGLE_TRAIN_IDS``.
        progress: show a tqdm bar.
        threads: rasteriser row bands.
        on_image: called (index, image id) after each image is written (tests use it).
        n_test: also write a test part of this many images: ``test_images/<id>.jpg`` (and
            ``test_masks/``), no labels, image k being index ``TEST_OFFSET + k`` of the same
            generator (ids never collide with the train part's).

    Returns the folder. Reruns resume (see the module docstring); ValueError when the folder
    holds a set generated with another seed, scale, model list or corpus.
    """
    n_images = int(n_images)
    if n_images < 0:
        raise ValueError(f"n_images must be >= 0, got {n_images}")
    if not (math.isfinite(scale) and 0 < scale <= 1.0):
        raise ValueError(f"scale must lie in (0, 1], got {scale!r}")
    corpus = dict(models) if models is not None else builtin_corpus()
    ids = [int(i) for i in (model_ids if model_ids is not None else KAGGLE_TRAIN_IDS)]
    if not ids:
        raise ValueError("model_ids: need at least one model id")
    missing = [i for i in ids if i not in corpus]
    if missing:
        raise ValueError(f"model_ids {missing} are not in the corpus")
    K = Intrinsics.kaggle(scale)
    out = Path(out)
    for sub in ("train_images", "train_masks", "train_instances", "train_meta"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    config = {"format": _FORMAT, "version": _VERSION, "seed": int(seed), "scale": float(scale),
              "width": K.width, "height": K.height, "model_ids": ids,
              "corpus_hash": corpus_hash(corpus)}
    cfg_path = out / "synth_config.json"
    if cfg_path.is_file():
        try:
            old = json.loads(cfg_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            old = None
        if old != config:
            diff = sorted(k for k in config if not isinstance(old, dict) or old.get(k) != config[k])
            raise ValueError(f"{out} holds a synthetic set generated with other settings "
                             f"({', '.join(diff)} differ); use another folder or the same "
                             "settings to resume")
    else:
        formats.atomic_write_text(cfg_path, json.dumps(config, indent=1) + "\n")
    _clean_temps(out)
    cm = out / "car_models_json"
    if not all((cm / f"{m.name}.json").is_file() for m in corpus.values()):
        write_corpus(cm, corpus)
    write_camera_file(out / CAMERA_FILE, K)

    mds = [_model_data(corpus[i]) for i in ids]
    rows: dict[str, list[CarPose]] = {}
    seen: dict[str, int] = {}
    for index in tqdm(range(n_images), desc="synth", unit="img", disable=not progress):
        iid = image_id_for(seed, index)
        if iid in seen:
            raise RuntimeError(f"image id collision: {iid} for images {seen[iid]} and {index}")
        seen[iid] = index
        meta = _done_meta(out, iid, index, int(seed))
        if meta is None:
            im = _generate_image(index, int(seed), float(scale), mds, ids, threads)
            _write_image_files(out, im)
            meta = im.meta
            if on_image is not None:
                on_image(index, iid)
        rows[iid] = [CarPose(c["model_id"], c["pose"]) for c in meta["cars"]]
    formats.write_train_csv(out / "train.csv", rows)
    for k in tqdm(range(int(n_test)), desc="synth test", unit="img", disable=not progress):
        index = TEST_OFFSET + k
        iid = image_id_for(seed, index)
        if (out / "test_images" / f"{iid}.jpg").is_file():
            continue
        im = _generate_image(index, int(seed), float(scale), mds, ids, threads)
        if im.ignore is not None:
            _write(out / "test_masks" / f"{iid}.jpg", _encode(
                ".jpg", im.ignore.astype(np.uint8) * 255, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]))
        _write(out / "test_images" / f"{iid}.jpg", _encode(  # last: marks the image done
            ".jpg", cv2.cvtColor(im.rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY,
                                                               JPEG_QUALITY]))
    return out


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def _parse_ids(text: str) -> list[int] | None:
    if text == "kaggle":
        return None
    if text == "all":
        return list(range(79))
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--models: expected 'kaggle', 'all' or a comma list "
                                         f"of ids, got {text!r}") from None


def _run(args: argparse.Namespace) -> int:
    models = load_corpus(args.corpus) if args.corpus else None
    generate_dataset(args.out, args.images, args.seed, args.scale, models=models,
                     model_ids=args.models, progress=not args.no_progress, threads=args.threads,
                     n_test=args.test_images)
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``synth`` sub-command (sets ``func``)."""
    p = subparsers.add_parser(
        "synth", help="write a synthetic Kaggle-format data set",
        description="Write (or resume) a synthetic Kaggle PKU/Baidu-format folder: train.csv, "
                    "train_images, train_masks, car_models_json, camera, plus train_instances "
                    "(uint16 PNG) and train_meta (JSON) extras.")
    p.add_argument("--out", required=True, help="output folder (a rerun resumes it)")
    p.add_argument("--images", type=int, required=True, help="number of images")
    p.add_argument("--test-images", type=int, default=0,
                   help="also write a test part (test_images/, no labels) of this many images "
                        "(default 0)")
    p.add_argument("--seed", type=int, default=0, help="data-set seed (default 0)")
    p.add_argument("--scale", type=float, default=0.25,
                   help="scale of the 3384x2710 Kaggle frame (default 0.25: 846x678)")
    p.add_argument("--models", type=_parse_ids, default=None,
                   help="model ids to draw from: 'kaggle' (default, the 34 Kaggle train ids), "
                        "'all' or a comma list")
    p.add_argument("--corpus", default=None,
                   help="folder of Kaggle car JSON models (default: the built-in corpus)")
    p.add_argument("--threads", type=int, default=1, help="rasteriser threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="nmr6d")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["synth", *(argv or [])] if argv is not None else None)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
