"""A trained detector's quality on held-out synthetic images (experiments/train_detector.py).

Metrics (held-out images; data resolution, i.e. quarter scale for the default set):

* Ground truth: every labelled car; its visible mask is ``instance == k`` and its box the
  bounding box of that mask. "Eligible" cars have more than ``--min-visible`` (200) visible
  pixels.
* Matching: detections with score >= the threshold, best first, each takes the unmatched ground
  truth of highest box IoU if that IoU >= 0.5 (all cars take part, so a detection of a small car
  does not count against the recall of the large ones).
* Box recall at IoU 0.5 = matched eligible cars / eligible cars. Precision = matched detections
  / detections (detections centred in an ignore region are left out).
* On the matched eligible cars: mask IoU (the detection's pasted, thresholded mask against the
  visible mask), rotation error (geodesic angle between the rotations, degrees), relative
  translation error |t - t*| / |t*|, absolute translation error (m), sub-class accuracy.
* A3DP-Rel mAP (:func:`nmr6d.metrics.evaluate_rel`) of the detections with score >= the
  threshold on the held-out set, all labelled cars as ground truth.
* A3DP-Abs (:func:`nmr6d.metrics.evaluate_abs`) of the same detections and ground truth, with
  the shape similarity matrix of the built-in corpus (:func:`nmr6d.similarity.similarity_matrix`
  of :func:`nmr6d.corpus.builtin_corpus`, the corpus the synthetic set is rendered from;
  cached). Predictions carry the detector's model id and score; the areas (for the small /
  medium / large ranges) are full-resolution pixel counts: the detection's pasted, thresholded
  mask (predictions) or the instance mask ``instance == k`` (ground truth), counted at the data
  resolution and multiplied by ``(1 / scale)^2`` (16 at quarter scale).
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from nmr6d.corpus import builtin_corpus
from nmr6d.data import KaggleDataset
from nmr6d.detections import ImageDetections, to_submission
from nmr6d.geometry import euler_to_matrix, quat_to_matrix, rotation_angle_deg
from nmr6d.metrics import evaluate_abs, evaluate_rel
from nmr6d.predict import predict_dataset
from nmr6d.similarity import similarity_matrix
from nmr6d.train import box_iou, instance_boxes


def evaluate(ds: KaggleDataset, results: dict[str, ImageDetections], score_threshold: float,
             min_visible: int) -> dict[str, float]:
    """The metrics of the module docs over the images of ``results``."""
    n_elig = n_elig_hit = n_det = n_det_hit = 0
    mask_iou, rot_err, rel_t, abs_t, cls_ok, depth_rel = [], [], [], [], [], []
    size: dict[str, list] = {"top5": [], "head": [], "mesh": []}
    dims_of = _model_dims(ds)
    per_car: list[tuple[int, float, bool]] = []  # eligible cars: (pixels, visible frac, hit)
    for iid, res in results.items():
        inst = ds.instance_mask(iid)
        ign = ds.ignore_mask(iid)
        cars = ds.labels[iid]
        meta = ds.meta(iid) or {}
        vis_frac = [c.get("visible_fraction", float("nan")) for c in meta.get("cars", [])]
        if len(vis_frac) != len(cars):
            vis_frac = [float("nan")] * len(cars)
        gt_boxes, gt_px = instance_boxes(inst, len(cars))
        elig = gt_px > min_visible
        n_elig += int(elig.sum())
        dets = [d for d in res.detections if d.score >= score_threshold]
        if ign is not None:
            keep = []
            for d in dets:
                u = int(np.clip((d.box[0] + d.box[2]) / 2, 0, ign.shape[1] - 1))
                v = int(np.clip((d.box[1] + d.box[3]) / 2, 0, ign.shape[0] - 1))
                if not ign[v, u]:
                    keep.append(d)
            dets = keep
        n_det += len(dets)
        hit = np.zeros(len(cars), bool)
        if dets and len(cars):
            _match(dets, cars, gt_boxes, elig, inst, res, hit, mask_iou, rot_err, rel_t, abs_t,
                   depth_rel, cls_ok, size, dims_of)
        n_det_hit += int(hit.sum())
        n_elig_hit += int((hit & elig).sum())
        per_car += [(int(gt_px[j]), float(vis_frac[j]), bool(hit[j]))
                    for j in range(len(cars)) if elig[j]]
    out = _summary(n_elig, n_elig_hit, n_det, n_det_hit, mask_iou, rot_err, rel_t, abs_t,
                   depth_rel, cls_ok, per_car)
    out["subclass_top5"] = float(np.mean(size["top5"])) if size["top5"] else float("nan")
    for name in ("head", "mesh"):  # median |size / true size - 1| per axis (width, height, length)
        e = np.array(size[name], np.float64).reshape(-1, 3)
        out[f"dims_err_{name}"] = ([float(x) for x in np.median(e, 0)] if len(e) else None)
    return out


def _model_dims(ds: KaggleDataset) -> dict[int, np.ndarray]:
    """The data folder's models' sizes (width, height, length; metres), {} without meshes."""
    from nmr6d.corpus import load_corpus
    from nmr6d.train.samples import model_dims

    folder = Path(ds.root) / "car_models_json"
    return model_dims(load_corpus(folder)) if folder.is_dir() else {}


def _match(dets, cars, gt_boxes, elig, inst, res, hit, mask_iou, rot_err, rel_t, abs_t,
           depth_rel, cls_ok, size, dims_of) -> None:
    """Greedy matching by score (box IoU >= 0.5) and the pose / mask errors of the matched
    eligible cars (appended to the lists); ``hit`` marks the matched ground truths."""
    iou = box_iou(np.array([d.box for d in dets]), gt_boxes)
    for i, d in enumerate(dets):
        cand = np.where(hit, -1.0, iou[i])
        j = int(np.argmax(cand))
        if cand[j] < 0.5:
            continue
        hit[j] = True
        if not elig[j]:
            continue
        g = cars[j]
        pm = d.full_mask(res.width, res.height)
        gm = inst == j + 1
        mask_iou.append(float((pm & gm).sum() / max(1, (pm | gm).sum())))
        rot_err.append(float(rotation_angle_deg(quat_to_matrix(d.quat),
                                                euler_to_matrix(g.angles))))
        tg, tp = g.translation, d.pose[3:]
        rel_t.append(float(np.linalg.norm(tp - tg) / np.linalg.norm(tg)))
        abs_t.append(float(np.linalg.norm(tp - tg)))
        depth_rel.append(float(abs(tp[2] - tg[2]) / tg[2]))
        cls_ok.append(float(d.model_id == g.model_id))
        size["top5"].append(float(int(g.model_id) in d.candidate_models(5)))
        true = dims_of.get(int(g.model_id))
        if true is not None:  # the size error of the head, and of the predicted model's mesh
            if d.dims is not None:
                size["head"].append(np.abs(np.asarray(d.dims) / true - 1.0))
            if int(d.model_id) in dims_of:
                size["mesh"].append(np.abs(dims_of[int(d.model_id)] / true - 1.0))


def _summary(n_elig, n_elig_hit, n_det, n_det_hit, mask_iou, rot_err, rel_t, abs_t, depth_rel,
             cls_ok, per_car) -> dict:
    def med(x: list[float]) -> float:
        return float(np.median(x)) if x else float("nan")

    def q(x: list[float], p: float) -> float:
        return float(np.quantile(x, p)) if x else float("nan")

    return {
        "eligible_cars": n_elig, "eligible_matched": n_elig_hit,
        "box_recall_iou50": n_elig_hit / max(1, n_elig),
        "detections": n_det, "precision_iou50": n_det_hit / max(1, n_det),
        "median_mask_iou": med(mask_iou), "mask_iou_q25": q(mask_iou, 0.25),
        "median_rot_err_deg": med(rot_err), "rot_err_q75_deg": q(rot_err, 0.75),
        "frac_rot_err_below_10deg": float(np.mean(np.array(rot_err) <= 10)) if rot_err else 0.0,
        "median_rel_trans_err": med(rel_t), "rel_trans_err_q75": q(rel_t, 0.75),
        "median_abs_trans_err_m": med(abs_t), "median_rel_depth_err": med(depth_rel),
        "subclass_accuracy": float(np.mean(cls_ok)) if cls_ok else float("nan"),
        "recall_by_pixels": _buckets(per_car, 0, [(200, 500), (500, 2000), (2000, 10 ** 9)]),
        "recall_by_visible_fraction": _buckets(per_car, 1, [(0.0, 0.3), (0.3, 0.6), (0.6, 0.9),
                                                             (0.9, 1.01)]),
    }


def _buckets(per_car, col: int, edges) -> list[dict]:
    out = []
    for lo, hi in edges:
        sel = [c[2] for c in per_car if lo <= c[col] < hi]
        out.append({"lo": lo, "hi": hi, "cars": len(sel),
                    "recall": float(np.mean(sel)) if sel else float("nan")})
    return out


def a3dp_rel(ds: KaggleDataset, results: dict[str, ImageDetections]) -> float | None:
    """A3DP-Rel mAP of the detections."""
    gt = {i: ds.labels[i] for i in results}
    res = evaluate_rel(gt, to_submission(results))
    return float(getattr(res, "mAP", getattr(res, "map", float("nan"))))


def abs_inputs(ds: KaggleDataset, results: dict[str, ImageDetections], area_scale: float
               ) -> tuple[dict, dict]:
    """Ground truth and predictions (ImageId -> CarPose lists, model ids, scores and
    full-resolution areas) for A3DP-Abs, see the module docs; ``area_scale`` multiplies the
    data-resolution pixel counts (16 at quarter scale)."""
    gt, pred = {}, {}
    for iid, r in results.items():
        inst = ds.instance_mask(iid)
        gt[iid] = [replace(c, area=float((inst == k + 1).sum()) * area_scale)
                   for k, c in enumerate(ds.labels[iid])]
        pred[iid] = [replace(d.car_pose(),
                             area=float(d.full_mask(r.width, r.height).sum()) * area_scale)
                     for d in r.detections]
    return gt, pred


def a3dp_abs(gt: dict, pred: dict, score_threshold: float) -> dict | None:
    """A3DP-Abs summary (:meth:`AbsResult.to_dict`) of the predictions with score >= the
    threshold."""
    sim = similarity_matrix(builtin_corpus())
    kept = {i: [c for c in cs if c.score >= score_threshold] for i, cs in pred.items()}
    return evaluate_abs(gt, kept, sim).to_dict()


REFINE_SETTINGS = ((0, 1.0), (1, 1.15), (1, 1.25), (1, 1.4), (2, 1.25))



def refine_sweep(model, ds: KaggleDataset, ids, score_threshold: float, min_visible: int,
                 settings=REFINE_SETTINGS) -> list[dict]:
    """The metrics with each (box_refine passes, grow factor) of ``settings`` (the model's
    own setting is restored afterwards)."""
    keep = model.cfg
    rows = []
    try:
        for passes, grow in settings:
            model.cfg = dataclasses.replace(keep, box_refine=passes, box_refine_grow=grow)
            res = predict_dataset(model, ds, ids, score_threshold=score_threshold,
                                  progress=False)
            e = evaluate(ds, res, score_threshold, min_visible)
            rows.append({"passes": passes, "grow": grow, "default": (passes, grow) == (
                keep.box_refine, keep.box_refine_grow), "eligible": e["eligible_cars"],
                "recall": e["box_recall_iou50"], "precision": e["precision_iou50"],
                "median_mask_iou": e["median_mask_iou"],
                "median_rot_err_deg": e["median_rot_err_deg"],
                "median_rel_trans_err": e["median_rel_trans_err"],
                "a3dp_rel": a3dp_rel(ds, res)})
    finally:
        model.cfg = keep
    return rows


def data_scale(data: Path) -> float:
    """The synthetic set's scale (``synth_config.json``), 1 for other data."""
    try:
        return float(json.loads((data / "synth_config.json").read_text())["scale"])
    except (OSError, KeyError, ValueError):
        return 1.0



def at_threshold(res: dict[str, ImageDetections], thr: float) -> dict[str, ImageDetections]:
    """The detections with score >= ``thr``."""
    return {i: ImageDetections(r.width, r.height, r.intrinsics,
                               [d for d in r.detections if d.score >= thr])
            for i, r in res.items()}


SWEEP_THRESHOLDS = (0.1, 0.2, 0.25, 0.3, 0.4, 0.5)


def threshold_sweep(ds: KaggleDataset, res: dict[str, ImageDetections], gt_abs: dict,
                    pred_abs: dict, min_visible: int) -> list[dict]:
    """The metrics at each score threshold of :data:`SWEEP_THRESHOLDS`."""
    sweep = []
    for thr in SWEEP_THRESHOLDS:
        e = evaluate(ds, res, thr, min_visible)
        ab = a3dp_abs(gt_abs, pred_abs, thr)
        sweep.append({"threshold": thr, "recall": e["box_recall_iou50"],
                      "precision": e["precision_iou50"], "median_mask_iou": e["median_mask_iou"],
                      "median_rot_err_deg": e["median_rot_err_deg"],
                      "median_rel_trans_err": e["median_rel_trans_err"],
                      "a3dp_rel": a3dp_rel(ds, at_threshold(res, thr)),
                      "a3dp_abs": None if ab is None else ab["AP"]})
    return sweep


def training_parts(hist: list[dict], specs: list[str], batch_size: int,
                   n_train: int) -> list[dict]:
    """The budget of each training part ``LAST_STEP:THREADS`` (in order) from the
    checkpoint's per-step history: steps, epochs, threads, minutes, mean step s, lr."""
    parts = []
    prev = 0
    for spec in specs:
        end, threads = (int(x) for x in spec.split(":"))
        rows = [h for h in hist if prev < h["step"] <= end]
        if rows:
            parts.append({"first_step": prev + 1, "last_step": end, "steps": len(rows),
                          "epochs": len(rows) * batch_size / max(1, n_train),
                          "threads": threads,
                          "minutes": sum(h["step_s"] for h in rows) / 60.0,
                          "step_s": float(np.mean([h["step_s"] for h in rows])),
                          "lr_first": rows[0]["lr"], "lr_last": rows[-1]["lr"],
                          "lr_max": max(h["lr"] for h in rows)})
        prev = end
    return parts


def training_summary(ck: dict, model, ds: KaggleDataset, n_train: int, *, batch_size: int,
                     lr: float, bayesian: bool, threads: int, parts: list[dict]) -> dict:
    """The report's ``training`` part: the model, its input, the steps, time and weights."""
    from nmr6d.detector import input_transform

    hist = ck["history"]
    step_s = [h["step_s"] for h in hist]
    W, H = ds.image_size()
    tf = input_transform(model.cfg, W, H)
    return {
        "model": ck["train_config"].get("model", "base"),
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "input": f"{tf.pad_width}x{tf.pad_height}", "crop_rows": tf.top,
        "steps": ck["step"], "batch_size": batch_size,
        "images_seen": ck["step"] * batch_size,
        "epochs_done": ck["step"] * batch_size / max(1, n_train), "lr": lr,
        "bayesian": bayesian, "minutes": sum(step_s) / 60.0,
        "step_s": float(np.mean(step_s)) if step_s else float("nan"),
        "threads": threads if not parts else "+".join(str(q["threads"]) for q in parts),
        "cpu": platform.processor() or platform.machine(), "parts": parts,
        "final_weights": [hist[-1]["w_shape"], hist[-1]["w_rot"], hist[-1]["w_trans"]],
    }


def assess(ds: KaggleDataset, data: Path, ckpt: str | Path, *, data_seed: int,
           val_fraction: float, seed: int, score_threshold: float, min_visible: int,
           batch_size: int, lr: float, bayesian: bool, threads: int, parts: list[str],
           notes: list[str], test_data: str | None = None) -> dict:
    """The quality report's content for the checkpoint ``ckpt`` trained on ``ds`` (folder
    ``data``): the seeded held-out split (``val_fraction``, ``seed``) is predicted and scored
    (module docstring), with the score sweep, the training budget (``parts``:
    ``LAST_STEP:THREADS`` specs), the mask-box refinement sweep and, with ``test_data``, the
    same on an independent set."""
    from nmr6d.data import load_kaggle
    from nmr6d.train import load_checkpoint, load_detector

    ck = load_checkpoint(ckpt)
    model = load_detector(ckpt)
    tr, va = ds.split(val_fraction, seed)
    t0 = time.perf_counter()
    res = predict_dataset(model, ds, va.image_ids, score_threshold=min(0.1, score_threshold),
                          progress=False)
    inf = (time.perf_counter() - t0) / max(1, len(va))
    metrics = evaluate(ds, res, score_threshold, min_visible)
    area_scale = 1.0 / data_scale(data) ** 2
    gt_abs, pred_abs = abs_inputs(ds, res, area_scale)
    sweep = threshold_sweep(ds, res, gt_abs, pred_abs, min_visible)
    rel = a3dp_rel(ds, at_threshold(res, score_threshold))
    abs_res = a3dp_abs(gt_abs, pred_abs, score_threshold)
    W, H = ds.image_size()
    n_models = len({c.model_id for i in ds.image_ids for c in ds.labels[i]})
    info = {
        "date": time.strftime("%Y-%m-%d"),
        "data": {"path": str(data), "images": len(ds), "seed": data_seed, "width": W,
                 "height": H, "val_fraction": val_fraction, "train_images": len(tr),
                 "val_images": len(va), "n_models": n_models},
        "training": training_summary(
            ck, model, ds, len(tr), batch_size=batch_size, lr=lr, bayesian=bayesian,
            threads=threads, parts=training_parts(ck["history"], parts, batch_size, len(tr))),
        "inference_s_per_image": inf, "score_threshold": score_threshold,
        "min_visible": min_visible, "metrics": metrics, "a3dp_rel": rel, "a3dp_abs": abs_res,
        "area_scale": area_scale, "sweep": sweep,
        "notes": notes,
    }
    info["box_refine"] = refine_sweep(model, ds, va.image_ids, score_threshold, min_visible)
    if test_data:
        tds = load_kaggle(test_data)
        tres = predict_dataset(model, tds, tds.image_ids, score_threshold=score_threshold,
                               progress=False)
        info["test"] = {"path": test_data, "images": len(tds), "rows": refine_sweep(
            model, tds, tds.image_ids, score_threshold, min_visible,
            settings=((0, 1.0), (model.cfg.box_refine, model.cfg.box_refine_grow))),
            "metrics": evaluate(tds, tres, score_threshold, min_visible),
            "a3dp_rel": a3dp_rel(tds, tres)}
    return info
