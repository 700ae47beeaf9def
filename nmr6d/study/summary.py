"""The study's summaries: per condition and pipeline, errors, IoUs, A3DP, timing, convergence.

:func:`summarise` turns the per-car records into the ``summary`` of the result (one row per
condition and pipeline: median / mean translation errors, by visible fraction too, rotation
error, mean hard IoUs, A3DP-Abs and A3DP-Rel with every prediction at score 1, time per image
and car, IoU-versus-iteration curves and "it->95%" medians); :func:`data_summary` and
:func:`car_rows` the ``data`` and ``cars`` parts.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from nmr6d.formats import CarPose
from nmr6d.geometry import Intrinsics
from nmr6d.metrics import evaluate_abs, evaluate_rel, mesh_area
from nmr6d.study.pipelines import Pipeline
from nmr6d.study.records import CarRecord, car_errors, error_text, mean, median
from nmr6d.synth import canonical_euler


def iters_to_fraction(h: np.ndarray, frac: float = 0.95) -> tuple[int, int]:
    """(first step whose IoU >= frac x best IoU, first step reaching frac of the best gain)."""
    best = float(h.max())
    k_iou = int(np.argmax(h >= frac * best))
    gain = best - float(h[0])
    k_gain = 0 if gain <= 0 else int(np.argmax(h - h[0] >= frac * gain))
    return k_iou, k_gain


def pred_cars(records: list[CarRecord], cond: str, name: str, K_full: Intrinsics,
              corpus: dict, area_cache: dict) -> dict[str, list[CarPose]]:
    """ImageId -> predicted cars (GT model id, score 1, area of the rendered mesh at full
    resolution)."""
    out: dict[str, list[CarPose]] = {}
    for rec in records:
        o = rec.out.get(cond, {}).get(name)
        if o is None:
            continue
        key = (rec.image_id, rec.car_index, o["t"].tobytes(), o["R"].tobytes())
        if key not in area_cache:
            m = corpus[rec.model_id]
            area_cache[key] = float(mesh_area(m.pose_vertices(), m.faces, o["R"], o["t"],
                                              K_full))
        pose = np.concatenate([canonical_euler(o["R"]), o["t"]])
        out.setdefault(rec.image_id, []).append(CarPose(rec.model_id, pose, 1.0,
                                                        area_cache[key]))
    return out


def gt_cars(records: list[CarRecord]) -> dict[str, list[CarPose]]:
    """ImageId -> the ground-truth cars (score 1, visible area at full resolution)."""
    gt: dict[str, list[CarPose]] = {r.image_id: [] for r in records}
    for r in records:
        gt[r.image_id].append(CarPose(r.model_id, np.concatenate(
            [canonical_euler(r.R_gt), r.t_gt]), 1.0, r.area))
    return gt


def curves_and_speed(records: list[CarRecord], cond: str, name: str,
                     iterations: int) -> dict[str, Any]:
    """Mean IoU per iteration (histories held at their last value) and it->95% medians."""
    hs, k_iou, k_gain, its = [], [], [], []
    for rec in records:
        o = rec.out.get(cond, {}).get(name)
        if o is None or not o.get("history"):
            continue
        h = np.asarray(o["history"], dtype=np.float64)
        its.append(o["iterations"])
        a, b = iters_to_fraction(h)
        k_iou.append(a)
        k_gain.append(b)
        if len(h) < iterations + 1:
            h = np.concatenate([h, np.full(iterations + 1 - len(h), h[-1])])
        hs.append(h[:iterations + 1])
    if not hs:
        return {"n_cars": 0}
    H = np.stack(hs)
    return {"n_cars": len(hs), "mean_iou_per_iteration": H.mean(0).tolist(),
            "it95_iou_median": median(k_iou), "it95_gain_median": median(k_gain),
            "iterations_mean": mean(its), "iterations_median": median(its),
            "stopped_early_fraction": float(np.mean(np.asarray(its) < iterations))}


#: Car groups of the breakdown table: visible fraction (and mask size, px at the data scale).
VIS_BUCKETS = {
    "vis>=0.9": lambda r: _vis(r) >= 0.9,
    "0.5<=vis<0.9": lambda r: 0.5 <= _vis(r) < 0.9,
    "vis<0.5": lambda r: _vis(r) < 0.5,
    "vis>=0.9 & <600 px": lambda r: _vis(r) >= 0.9 and r.mask_px < 600,
    "vis>=0.9 & >=2000 px": lambda r: _vis(r) >= 0.9 and r.mask_px >= 2000,
}


def _vis(r: CarRecord) -> float:
    """Visible fraction (visible / alone pixels inside the frame; 1 when unknown)."""
    return 1.0 if r.visible_fraction is None else float(r.visible_fraction)


def error_row(p: Pipeline, recs: list[CarRecord], cond: str, name: str) -> dict[str, Any]:
    """The error and IoU part of one summary row (``recs``: the cars the pipeline ran on)."""
    errs = [car_errors(r, r.out[cond][name]) for r in recs]
    row: dict[str, Any] = {
        "label": p.label, "n_cars": len(recs),
        "trans_abs_median_m": median([e["abs"] for e in errs]),
        "trans_abs_mean_m": mean([e["abs"] for e in errs]),
        "trans_rel_median": median([e["rel"] for e in errs]),
        "trans_rel_mean": mean([e["rel"] for e in errs]),
        "z_rel_median": median([e["z_rel"] for e in errs]),
        "rot_median_deg": median([e["rot_deg"] for e in errs]),
        "iou_given_mean": mean([r.out[cond][name]["iou_given"] for r in recs]),
        "iou_gt_mean": mean([r.out[cond][name]["iou_gt"] for r in recs]),
        "gsi_replaced_fraction": (float(np.mean([r.out[cond][name]["gsi_replaced"]
                                                 for r in recs]))
                                  if p.gsi is not None else None),
    }
    row["by_visibility"] = {}
    for b, pred in VIS_BUCKETS.items():
        sel = [e["rel"] for r, e in zip(recs, errs, strict=True) if pred(r)]
        row["by_visibility"][b] = {"n": len(sel), "trans_rel_median": median(sel)}
    return row


def timing_row(tm: dict | None) -> dict[str, float]:
    """Time per image (mean, median, s) and per car (wall and CPU ms) of one pipeline."""
    if not tm or not tm["wall"]:
        return {}
    ncars = float(np.sum(tm["cars"]))
    return {"time_per_image_mean_s": mean(tm["wall"]),
            "time_per_image_median_s": median(tm["wall"]),
            "time_per_car_ms": 1e3 * float(np.sum(tm["wall"])) / max(ncars, 1.0),
            "cpu_per_car_ms": 1e3 * float(np.sum(tm["cpu"])) / max(ncars, 1.0)}


def summarise(records: list[CarRecord], pipes: dict[str, Pipeline], conditions: tuple[str, ...],
              timing: dict, sim: np.ndarray, corpus: dict, iterations: int,
              errors: list[str]) -> dict[str, Any]:
    """condition -> pipeline -> summary row (``{"n_cars": 0}`` where the pipeline has no car).
    ``sim``: the corpus's similarity matrix for A3DP-Abs; a failing metric is recorded."""
    K_full = Intrinsics.kaggle()
    area_cache: dict = {}
    summary: dict[str, Any] = {}
    for cond in conditions:
        summary[cond] = {}
        for name, p in pipes.items():
            recs = [r for r in records if name in r.out.get(cond, {})]
            if not recs:
                summary[cond][name] = {"n_cars": 0}
                continue
            row = error_row(p, recs, cond, name)
            try:
                pred = pred_cars(recs, cond, name, K_full, corpus, area_cache)
                gt_c = gt_cars(recs)
                row["a3dp_abs"] = evaluate_abs(gt_c, pred, sim).to_dict()
                row["a3dp_rel"] = evaluate_rel(gt_c, pred).to_dict()
            except Exception as e:  # noqa: BLE001
                errors.append(f"metrics {cond}/{name}: {error_text(e)}")
            row.update(timing_row(timing.get(cond, {}).get(name)))
            if p.config is not None:
                row["convergence"] = curves_and_speed(recs, cond, name, iterations)
            summary[cond][name] = row
    return summary


def data_summary(n_images: int, records: list[CarRecord]) -> dict[str, Any]:
    """The ``data`` part of the result: counts, median mask size and depth, degraded masks."""
    return {"n_images": n_images, "n_cars": len(records),
            "cars_per_image_mean": len(records) / max(n_images, 1),
            "mask_px_median": median([r.mask_px for r in records]),
            "z_median_m": median([r.t_gt[2] for r in records]),
            "degraded_fallbacks": int(sum(r.degraded_fallback for r in records)),
            "degraded_vs_gt_iou_mean": mean([r.degraded_iou for r in records])}


def car_rows(records: list[CarRecord]) -> list[dict[str, Any]]:
    """The ``cars`` part of the result: per car its truth, start and each pipeline's output."""
    return [
        {"image_id": r.image_id, "car": r.car_index, "model_id": r.model_id,
         "t_gt": r.t_gt, "t_start": r.t_start, "mask_px": r.mask_px,
         "degraded_px": r.degraded_px, "visible_fraction": r.visible_fraction,
         "out": {c: {n: {"t": o["t"], "trans_rel": car_errors(r, o)["rel"],
                         "rot_deg": car_errors(r, o)["rot_deg"], "iou_given": o["iou_given"],
                         "iou_gt": o["iou_gt"], "iterations": o.get("iterations"),
                         "reason": o.get("reason")}
                     for n, o in d.items()} for c, d in r.out.items()}}
        for r in records]
