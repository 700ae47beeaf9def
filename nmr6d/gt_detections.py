"""Detections made from a labelled data folder's ground truth: each car's visible mask (its
instance mask) and box, its label's model and rotation, and its translation perturbed the way a
regressor errs. The refiner's input where the detector is left out: tests, and the experiments
that compare refiner settings on exact masks.

Poses: a b c (radians, R = Rz(c) Ry(b) Rx(a)) and x y z (metres, OpenCV camera frame); boxes and
masks in the data-image frame (px, corner origin).
"""

from __future__ import annotations

import numpy as np

from nmr6d.data import KaggleDataset, frame_scale
from nmr6d.detections import DetectionRecord, Frame, ImageDetections
from nmr6d.geometry import euler_to_quat


def gt_image_detections(ds: KaggleDataset, image_id: str, rng: np.random.Generator | None = None,
                        z_error: float = 0.0, lateral_error: float = 0.0,
                        min_pixels: int = 1) -> ImageDetections:
    """The ground-truth cars of one image as detections (score 1, best = nearest first).

    Each car with at least ``min_pixels`` visible pixels becomes one detection: its instance
    mask (``train_instances``), the mask's tight box, the label's model (probability 1) and
    rotation, and its translation scaled in depth by ``1 + N(0, z_error)`` and shifted
    sideways by ``N(0, lateral_error)`` metres in x and y (``rng`` required when either is > 0).
    """
    inst = ds.instance_mask(image_id)
    if inst is None:
        raise FileNotFoundError(2, "no instance mask (train_instances/<id>.png)",
                                str(ds.instance_path(image_id)))
    H, W = inst.shape
    K = ds.intrinsics((W, H))
    frame = Frame(frame_scale(K))
    recs = []
    for k, car in enumerate(ds.labels[image_id]):
        m = inst == k + 1
        if int(m.sum()) < min_pixels:
            continue
        rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
        v0, v1, u0, u1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        t = np.array(car.translation, dtype=np.float64)
        if z_error > 0 or lateral_error > 0:
            assert rng is not None, "rng is required for perturbed translations"
            t = t * (1.0 + rng.normal(0.0, z_error)) if z_error > 0 else t
            if lateral_error > 0:
                t[:2] += rng.normal(0.0, lateral_error, 2)
        win = m[v0:v1, u0:u1].copy()
        recs.append(DetectionRecord(
            (float(u0), float(v0), float(u1), float(v1)), 1.0, int(car.model_id), 1.0,
            euler_to_quat(car.angles), np.concatenate([car.angles, t]), win, (u0, v0),
            [(int(car.model_id), 1.0)], float(win.sum()) * frame.area_factor()))
    recs.sort(key=lambda d: d.pose[5])
    return ImageDetections(W, H, K, recs, frame)


def match_ground_truth(ds: KaggleDataset, image_id: str, im: ImageDetections,
                       min_iou: float = 0.5) -> list[int | None]:
    """For each detection of ``im``, the index (into ``ds.labels[image_id]``) of the labelled
    car whose visible mask (instance mask) its mask overlaps best, when that mask IoU is at
    least ``min_iou`` (else None). A fixed pairing of detections and cars, independent of the
    poses, for measuring pose errors before and after refinement."""
    inst = ds.instance_mask(image_id)
    if inst is None:
        raise FileNotFoundError(2, "no instance mask (train_instances/<id>.png)",
                                str(ds.instance_path(image_id)))
    n = len(ds.labels[image_id])
    area = np.bincount(inst.ravel(), minlength=n + 1)[1:n + 1]
    out: list[int | None] = []
    for d in im.detections:
        u, v = d.mask_origin
        h, w = d.mask_window.shape
        win = inst[v:v + h, u:u + w][:d.mask_window.shape[0], :d.mask_window.shape[1]]
        m = d.mask_window[:win.shape[0], :win.shape[1]]
        inter = np.bincount(win[m].ravel(), minlength=n + 1)[1:n + 1]
        iou = inter / np.maximum(area + int(d.mask_window.sum()) - inter, 1)
        k = int(np.argmax(iou)) if n else -1
        out.append(k if n and iou[k] >= min_iou else None)
    return out


__all__ = ["gt_image_detections", "match_ground_truth"]
