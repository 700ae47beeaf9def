"""One synthetic image: its id and seeded generator, the cars placed, rendered and shaded, the
ignore regions and the per-car labels and meta (:class:`SynthImage`, :func:`generate_image`).
Poses as the labels: a b c radians, x y z metres, OpenCV camera frame.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from nmr6d.corpus import KAGGLE_TRAIN_IDS, CarModel, builtin_corpus
from nmr6d.formats import CarPose
from nmr6d.geometry import Intrinsics

from .appearance import background, face_colours, shadows
from .common import FORMAT, VERSION, ModelData, model_data
from .layout import Car, Road, place_cars, sample_groups, sample_road
from .render import render_instances, render_scene

_SALT = 0x53594E54  # "SYNT"
MAX_CARS = 15
FAR_Z = 40.0  # metres: cars beyond may be put in an ignore region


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


def _ignore_regions(rng: np.random.Generator, K: Intrinsics, road: Road, cars: Sequence[Car],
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
    return build_image(index, seed, scale, [model_data(corpus[i]) for i in ids], ids,
                       threads)


def build_image(index: int, seed: int, scale: float, mds: Sequence[ModelData],
                model_ids: Sequence[int], threads: int = 1) -> SynthImage:
    """Generate image ``index`` (deterministic from (seed, index)); mds: per-model data of
    ``model_ids`` in the same order."""
    K = Intrinsics.kaggle(scale)
    rng = _image_rng(seed, index)
    road = sample_road(rng)
    groups = sample_groups(rng, road)
    n_target = int(np.clip(round(rng.triangular(0.5, 12.0, MAX_CARS + 0.5)), 1, MAX_CARS))
    cars: list[Car] = []
    for _round in range(4):  # top up: cars hidden behind nearer ones do not count
        place_cars(rng, road, groups, mds, model_ids, K, cars, n_target - len(cars))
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
    rgb_f, hor = background(rng, K, road)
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
        shadows(rgb_f, cars, road, K)
        col = face_colours(rng, cars, hor)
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
    meta = {"format": FORMAT, "version": VERSION, "image_id": iid, "index": int(index),
            "seed": int(seed), "scale": float(scale), "width": W, "height": H,
            "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
            "road": {"h0": road.h0, "slope": road.slope}, "has_mask": ignore is not None,
            "cars": [car_doc(k) for k in labelled], "ignored_cars": [car_doc(k) for k in ignored]}
    labels = [CarPose(cars[k].model_id, cars[k].pose) for k in labelled]
    return SynthImage(rgb, instance, ignore, meta, labels)
