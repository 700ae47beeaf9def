"""Scoring the detector on held-out images with instance masks (:func:`score_validation`):
box recall at IoU 0.5, precision, median mask IoU, median rotation error, A3DP-Rel; and the
box helpers it matches with (:func:`box_iou`, :func:`instance_boxes`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # the detector (torch) and the data load where there is work
    from nmr6d.data import KaggleDataset
    from nmr6d.detector import DualHeadsDetector


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix of boxes a (n, 4) and b (m, 4), (u0, v0, u1, v1) px."""
    a, b = a.reshape(-1, 4)[:, None], b.reshape(-1, 4)[None]
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = iw * ih
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return inter / np.maximum(area_a + area_b - inter, 1e-9)


def instance_boxes(inst: np.ndarray, n_cars: int) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth boxes (n, 4) (u0, v0, u1, v1) px, float64, of the cars ``1..n_cars`` of an
    instance image (the tight box of ``inst == k``; zeros for a car with no pixel) and their
    visible pixel counts (n,)."""
    boxes, px = [], []
    for k in range(1, n_cars + 1):
        ys, xs = np.nonzero(inst == k)
        px.append(len(ys))
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1] if len(ys) else
                     [0, 0, 0, 0])
    return np.array(boxes, dtype=np.float64).reshape(-1, 4), np.array(px)


def score_validation(model: DualHeadsDetector, ds: KaggleDataset, min_pixels: int = 200,
                     progress: bool = False) -> dict[str, Any]:
    """Score the detector on the images of ``ds`` (with instance masks).

    Detections (the model's score threshold) are matched greedily by score to ground-truth
    boxes (tight boxes of the instance masks) at box IoU >= 0.5. Reported: ``box_recall`` of
    cars with more than ``min_pixels`` visible pixels (data resolution), ``precision``,
    ``median_mask_iou`` and ``median_rot_err_deg`` (geodesic angle between the rotations) of
    the matched such cars, and ``a3dp_rel`` (:func:`nmr6d.metrics.evaluate_rel` mAP over all
    detections and labelled cars), plus the counts.
    """
    from nmr6d.detections import to_submission
    from nmr6d.geometry import euler_to_matrix, quat_to_matrix, rotation_angle_deg
    from nmr6d.metrics import evaluate_rel
    from nmr6d.predict import predict_dataset

    res = predict_dataset(model, ds, progress=progress)
    n_elig = n_hit = n_det = n_det_hit = 0
    mask_iou: list[float] = []
    rot_err: list[float] = []
    for iid, r in res.items():
        inst = ds.instance_mask(iid)
        cars = ds.labels[iid]
        if inst is None:
            raise FileNotFoundError(f"{ds.instance_path(iid)}: instance mask not found")
        boxes, px = instance_boxes(inst, len(cars))
        elig = px > min_pixels
        n_elig += int(elig.sum())
        n_det += len(r.detections)
        hit = np.zeros(len(cars), bool)
        if r.detections and cars:
            iou = box_iou(np.array([d.box for d in r.detections]), boxes)
            for i, d in enumerate(r.detections):
                cand = np.where(hit, -1.0, iou[i])
                j = int(np.argmax(cand))
                if cand[j] < 0.5:
                    continue
                hit[j] = True
                if elig[j]:
                    pm, gm = d.full_mask(r.width, r.height), inst == j + 1
                    mask_iou.append(float((pm & gm).sum() / max(1, (pm | gm).sum())))
                    rot_err.append(float(rotation_angle_deg(
                        quat_to_matrix(d.quat), euler_to_matrix(cars[j].angles))))
        n_hit += int((hit & elig).sum())
        n_det_hit += int(hit.sum())
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        rel = evaluate_rel({i: ds.labels[i] for i in res}, to_submission(res))

    def med(x: list[float]) -> float | None:
        return float(np.median(x)) if x else None

    return {"images": len(res), "eligible_cars": n_elig, "detections": n_det,
            "box_recall": n_hit / n_elig if n_elig else None,
            "precision": n_det_hit / n_det if n_det else None,
            "median_mask_iou": med(mask_iou), "median_rot_err_deg": med(rot_err),
            "a3dp_rel": float(rel.map), "min_pixels": min_pixels}
