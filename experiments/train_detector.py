"""Train the dual-heads detector on a synthetic set and measure it on a held-out split.

    python experiments/train_detector.py --data /tmp/nmr6d_det/synth2000 --images 2000 \
        --out /tmp/nmr6d_det/ckpt --epochs 4 --lr 1.5e-3

Generates the synthetic Kaggle-format set first when ``--data`` has none (``nmr6d.synth``,
quarter scale), trains with :func:`nmr6d.train.train` on the seeded ``1 - val_fraction`` part
(resuming an existing checkpoint), predicts the held-out part and writes
``experiments/results/detector_quality.md`` (+ ``.json`` and the weight plot
``detector_weights.png``). A run continued in a second part (e.g. a resume with a larger
``--epochs``) is reported per part with ``--part LAST_STEP:THREADS`` (repeat, in order).

Metrics (held-out images; data resolution, i.e. quarter scale for the default set)
--------------------------------------------------------------------------------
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

import argparse
import dataclasses
import json
import math
import platform
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from nmr6d.data import KaggleDataset, load_kaggle  # noqa: E402
from nmr6d.detections import ImageDetections, to_submission  # noqa: E402
from nmr6d.geometry import euler_to_matrix, quat_to_matrix, rotation_angle_deg  # noqa: E402
from nmr6d.predict import predict_dataset  # noqa: E402
from nmr6d.train import TrainConfig, load_checkpoint, load_detector, train  # noqa: E402

RESULTS = ROOT / "experiments" / "results"


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix of boxes a (n, 4) and b (m, 4), (u0, v0, u1, v1) px."""
    a = a.reshape(-1, 4)[:, None]
    b = b.reshape(-1, 4)[None]
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = iw * ih
    area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])  # noqa: E731
    return inter / np.maximum(area(a) + area(b) - inter, 1e-9)


def evaluate(ds: KaggleDataset, results: dict[str, ImageDetections], score_threshold: float,
             min_visible: int) -> dict[str, float]:
    """The metrics of the module docs over the images of ``results``."""
    n_elig = n_elig_hit = n_det = n_det_hit = 0
    mask_iou, rot_err, rel_t, abs_t, cls_ok, depth_rel = [], [], [], [], [], []
    per_car: list[tuple[int, float, bool]] = []  # eligible cars: (pixels, visible frac, hit)
    for iid, res in results.items():
        inst = ds.instance_mask(iid)
        ign = ds.ignore_mask(iid)
        cars = ds.labels[iid]
        meta = ds.meta(iid) or {}
        vis_frac = [c.get("visible_fraction", float("nan")) for c in meta.get("cars", [])]
        if len(vis_frac) != len(cars):
            vis_frac = [float("nan")] * len(cars)
        gt_boxes, gt_px = [], []
        for k in range(1, len(cars) + 1):
            ys, xs = np.nonzero(inst == k)
            gt_px.append(len(ys))
            gt_boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1] if len(ys) else
                            [0, 0, 0, 0])
        gt_boxes = np.array(gt_boxes, dtype=np.float64).reshape(-1, 4)
        gt_px = np.array(gt_px)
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
                   depth_rel, cls_ok)
        n_det_hit += int(hit.sum())
        n_elig_hit += int((hit & elig).sum())
        per_car += [(int(gt_px[j]), float(vis_frac[j]), bool(hit[j]))
                    for j in range(len(cars)) if elig[j]]
    return _summary(n_elig, n_elig_hit, n_det, n_det_hit, mask_iou, rot_err, rel_t, abs_t,
                    depth_rel, cls_ok, per_car)


def _match(dets, cars, gt_boxes, elig, inst, res, hit, mask_iou, rot_err, rel_t, abs_t,
           depth_rel, cls_ok) -> None:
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
    """A3DP-Rel mAP of the detections (None when the metrics module is unavailable)."""
    try:
        from nmr6d.metrics import evaluate_rel
    except ImportError:
        return None
    gt = {i: ds.labels[i] for i in results}
    res = evaluate_rel(gt, to_submission(results))
    return float(getattr(res, "mAP", getattr(res, "map", float("nan"))))


def abs_inputs(ds: KaggleDataset, results: dict[str, ImageDetections], area_scale: float
               ) -> tuple[dict, dict]:
    """Ground truth and predictions (ImageId -> CarPose lists, model ids, scores and
    full-resolution areas) for A3DP-Abs, see the module docs; ``area_scale`` multiplies the
    data-resolution pixel counts (16 at quarter scale)."""
    from dataclasses import replace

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
    threshold (None when the metrics module is unavailable)."""
    try:
        from nmr6d.corpus import builtin_corpus
        from nmr6d.metrics import evaluate_abs
        from nmr6d.similarity import similarity_matrix
    except ImportError:
        return None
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


def _refine_table(rows: list[dict]) -> list[str]:
    out = ["| mask-box passes | grow | eligible cars | box recall | precision | median mask IoU "
           "| median rot err (deg) | median rel trans err | A3DP-Rel |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        tag = " (default)" if r["default"] else ""
        out.append(f"| {r['passes']}{tag} | {r['grow']} | {r['eligible']} | "
                   f"{_fmt(r['recall'], True)} | {_fmt(r['precision'], True)} | "
                   f"{_fmt(r['median_mask_iou'])} | {_fmt(r['median_rot_err_deg'])} | "
                   f"{_fmt(r['median_rel_trans_err'])} | {_fmt(r['a3dp_rel'])} |")
    return out


def _data_scale(data: Path) -> float:
    """The synthetic set's scale (``synth_config.json``), 1 for other data."""
    try:
        return float(json.loads((data / "synth_config.json").read_text())["scale"])
    except (OSError, KeyError, ValueError):
        return 1.0


def _fmt(v: float, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{100 * v:.1f} %" if pct else f"{v:.3g}"


def write_report(path: Path, info: dict) -> None:
    m, t = info["metrics"], info["training"]
    ok = lambda c: "yes" if c else "**no**"  # noqa: E731
    lines = [
        "# Dual Heads Base Model: detector quality on synthetic data",
        "",
        f"Produced by `experiments/train_detector.py` ({info['date']}). Data: `nmr6d synth` "
        f"set of {info['data']['images']} images (seed {info['data']['seed']}, quarter scale "
        f"{info['data']['width']}x{info['data']['height']}), seeded held-out split "
        f"(val_fraction {info['data']['val_fraction']}): {info['data']['train_images']} "
        f"training / {info['data']['val_images']} held-out images. All numbers below are on "
        "the held-out images, at the data (quarter) resolution.",
        "",
        "## Training budget",
        "",
        f"* Model: `{t['model']}` preset, {t['params_m']:.2f} M parameters, random init; "
        f"input {t['input']} (road strip: the top {t['crop_rows']} rows cropped).",
        f"* {t['steps']} steps x batch {t['batch_size']} = {t['images_seen']} images "
        f"({t['epochs_done']:.2f} epochs), AdamW lr {t['lr']} (warm-up + cosine), "
        f"Bayesian weighting {'on' if t['bayesian'] else 'off (fixed 1, 8, 2)'}.",
        f"* Wall time {t['minutes']:.1f} min (sum of the logged step times) on "
        f"{t['threads']} CPU thread(s) on a 2-core machine ({t['cpu']}); mean step time "
        f"{t['step_s']:.2f} s (batch {t['batch_size']}: {t['step_s'] / t['batch_size']:.3f} s "
        "per image, forward + backward + data loading). Inference: "
        f"{info['inference_s_per_image']:.3f} s per image.",
        f"* Final Bayesian weights 1/sigma^2 (shape, rot, trans): start 1, 8, 2 -> "
        f"{t['final_weights'][0]:.3g}, {t['final_weights'][1]:.3g}, {t['final_weights'][2]:.3g}"
        " (plot: `detector_weights.png`, per-step log in the checkpoint folder's "
        "`weights.csv`).",
        "",
    ]
    if t.get("parts"):
        head = ("Training parts (one run each, each resuming the previous one's checkpoint):"
                if len(t["parts"]) > 1 else "One uninterrupted run:")
        lines += [head, "", "| part | steps | epochs | threads | wall time (min) | mean step (s) | "
                  "lr first / max / last |", "|---|---|---|---|---|---|---|"]
        for k, q in enumerate(t["parts"], 1):
            lines.append(f"| {k} | {q['first_step']}-{q['last_step']} | {q['epochs']:.2f} | "
                         f"{q['threads']} | {q['minutes']:.1f} | {q['step_s']:.2f} | "
                         f"{q['lr_first']:.2g} / {q['lr_max']:.2g} / {q['lr_last']:.2g} |")
        lines.append("")
    lines += [
        "## Quality (held-out split)",
        "",
        f"Detections with score >= {info['score_threshold']}; cars with > {info['min_visible']} "
        "visible pixels are the 'eligible' ones.",
        "",
        "| metric | value | target | met |",
        "|---|---|---|---|",
        f"| box recall @ IoU 0.5 (eligible cars: {m['eligible_cars']}) | "
        f"{_fmt(m['box_recall_iou50'], True)} | >= 90 % | {ok(m['box_recall_iou50'] >= 0.9)} |",
        f"| median mask IoU (matched eligible cars) | {_fmt(m['median_mask_iou'])} | >= 0.8 | "
        f"{ok(m['median_mask_iou'] >= 0.8)} |",
        f"| median rotation error | {_fmt(m['median_rot_err_deg'])} deg | <= 10 deg | "
        f"{ok(m['median_rot_err_deg'] <= 10)} |",
        f"| median relative translation error | {_fmt(m['median_rel_trans_err'])} | (report) | |",
        "",
        "Further numbers:",
        "",
        f"* Box precision @ IoU 0.5: {_fmt(m['precision_iou50'], True)} "
        f"({m['detections']} detections).",
        f"* Mask IoU lower quartile: {_fmt(m['mask_iou_q25'])}.",
        f"* Rotation error 75th percentile: {_fmt(m['rot_err_q75_deg'])} deg; share within 10 deg:"
        f" {_fmt(m['frac_rot_err_below_10deg'], True)}.",
        f"* Translation: relative error 75th percentile {_fmt(m['rel_trans_err_q75'])}; median "
        f"absolute error {_fmt(m['median_abs_trans_err_m'])} m; median relative depth error "
        f"{_fmt(m['median_rel_depth_err'])}.",
        f"* Sub-class (model id) accuracy: {_fmt(m['subclass_accuracy'], True)} "
        f"({info['data']['n_models']} model ids in the data).",
        f"* A3DP-Rel mAP of the detector's output (score >= {info['score_threshold']}, no "
        f"refiner): {_fmt(info['a3dp_rel'])}.",
    ]
    ab = info.get("a3dp_abs")
    if ab:
        lines += [
            f"* A3DP-Abs of the same detections (no refiner; similarity matrix of the built-in "
            f"corpus; {ab['n_images']} images, {ab['n_gt']} ground-truth cars, {ab['n_pred']} "
            f"detections): mAP {_fmt(ab['AP'])}, AP c0 {_fmt(ab['AP_c0'])}, AP c5 "
            f"{_fmt(ab['AP_c5'])}, AP S / M / L {_fmt(ab['AP_small'])} / "
            f"{_fmt(ab['AP_medium'])} / {_fmt(ab['AP_large'])}, AR 1 / 10 / 100 "
            f"{_fmt(ab['AR_1'])} / {_fmt(ab['AR_10'])} / {_fmt(ab['AR_100'])}. Areas for the S / "
            "M / L ranges: mask pixels at the data resolution x "
            f"{info['area_scale']:g} (full-resolution scale): the predicted, pasted mask of each "
            "detection and the instance mask of each ground-truth car.",
            "* A3DP-Abs AP per criterion c0..c9: "
            + ", ".join(_fmt(v) for v in ab["AP_per_criterion"]) + ".",
        ]
    lines += [
        "",
        "Score threshold sweep (same model and images):",
        "",
        "| score >= | box recall | precision | median mask IoU | median rot err (deg) | "
        "median rel trans err | A3DP-Rel | A3DP-Abs |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in info["sweep"]:
        lines.append(f"| {r['threshold']} | {_fmt(r['recall'], True)} | "
                     f"{_fmt(r['precision'], True)} | {_fmt(r['median_mask_iou'])} | "
                     f"{_fmt(r['median_rot_err_deg'])} | {_fmt(r['median_rel_trans_err'])} | "
                     f"{_fmt(r.get('a3dp_rel'))} | {_fmt(r.get('a3dp_abs'))} |")
    lines += ["", f"Box recall of the eligible cars by visible pixels and by visible fraction "
              f"(score >= {info['score_threshold']}):", "",
              "| visible pixels | cars | recall |", "|---|---|---|"]
    for b in m["recall_by_pixels"]:
        hi = "inf" if b["hi"] >= 10 ** 9 else b["hi"]
        lines.append(f"| {b['lo']}-{hi} | {b['cars']} | {_fmt(b['recall'], True)} |")
    lines += ["", "| visible fraction | cars | recall |", "|---|---|---|"]
    for b in m["recall_by_visible_fraction"]:
        lines.append(f"| {b['lo']}-{min(1.0, b['hi'])} | {b['cars']} | "
                     f"{_fmt(b['recall'], True)} |")
    lines.append("")
    if info.get("box_refine"):
        lines += ["Mask-box refinement (`DetectorConfig.box_refine`: the mask head run on the "
                  "regressed box grown by the factor, the box replaced by that mask's tight box; "
                  f"score >= {info['score_threshold']}, held-out split):", ""]
        lines += _refine_table(info["box_refine"]) + [""]
    if info.get("test"):
        te = info["test"]
        lines += [f"Independent test set: `{te['path']}`, {te['images']} images generated with "
                  "another seed, never used to choose a setting (all its images; score >= "
                  f"{info['score_threshold']}):", ""]
        lines += _refine_table(te["rows"]) + [""]
    if info.get("notes"):
        lines += ["## Notes", ""] + [f"* {n}" for n in info["notes"]] + [""]
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="/tmp/nmr6d_det/synth2000")
    ap.add_argument("--images", type=int, default=2000, help="images to generate if missing")
    ap.add_argument("--data-seed", type=int, default=7)
    ap.add_argument("--out", default="/tmp/nmr6d_det/ckpt")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1.5e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--val-fraction", type=float, default=0.1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--fixed-weights", action="store_true")
    ap.add_argument("--score-threshold", type=float, default=0.3)
    ap.add_argument("--min-visible", type=int, default=200)
    ap.add_argument("--eval-only", action="store_true")
    ap.add_argument("--test-data", default=None,
                    help="a second, independently generated synthetic folder: every image is "
                         "evaluated too (data never used to choose any setting)")
    ap.add_argument("--report", default=str(RESULTS / "detector_quality.md"))
    ap.add_argument("--note", action="append", default=[], help="a line for the report's notes")
    ap.add_argument("--part", action="append", default=[], metavar="LAST_STEP:THREADS",
                    help="a training part (run) ending at LAST_STEP with THREADS threads, for "
                         "the budget table; repeat in order (default: one part)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    data = Path(args.data)
    if not (data / "train.csv").is_file():
        from nmr6d.synth import generate_dataset

        generate_dataset(data, args.images, seed=args.data_seed, scale=0.25)
    ds = load_kaggle(data)
    cfg = TrainConfig(data=str(data), out=args.out, epochs=args.epochs, seed=args.seed,
                      batch_size=args.batch_size, lr=args.lr, val_fraction=args.val_fraction,
                      bayesian=not args.fixed_weights, max_steps=args.max_steps,
                      threads=args.threads)
    if not args.eval_only:
        train(cfg)
    ck = load_checkpoint(args.out)
    hist = ck["history"]
    model = load_detector(args.out)
    tr, va = ds.split(args.val_fraction, args.seed)
    t0 = time.perf_counter()
    res = predict_dataset(model, ds, va.image_ids, score_threshold=min(0.1, args.score_threshold),
                          progress=False)
    inf = (time.perf_counter() - t0) / max(1, len(va))
    metrics = evaluate(ds, res, args.score_threshold, args.min_visible)

    def at(thr: float) -> dict[str, ImageDetections]:
        return {i: ImageDetections(r.width, r.height, r.intrinsics,
                                   [d for d in r.detections if d.score >= thr])
                for i, r in res.items()}

    scale = _data_scale(data)
    area_scale = 1.0 / scale ** 2
    gt_abs, pred_abs = abs_inputs(ds, res, area_scale)
    sweep = []
    for thr in (0.1, 0.2, 0.25, 0.3, 0.4, 0.5):
        e = evaluate(ds, res, thr, args.min_visible)
        ab = a3dp_abs(gt_abs, pred_abs, thr)
        sweep.append({"threshold": thr, "recall": e["box_recall_iou50"],
                      "precision": e["precision_iou50"], "median_mask_iou": e["median_mask_iou"],
                      "median_rot_err_deg": e["median_rot_err_deg"],
                      "median_rel_trans_err": e["median_rel_trans_err"],
                      "a3dp_rel": a3dp_rel(ds, at(thr)),
                      "a3dp_abs": None if ab is None else ab["AP"]})
    rel = a3dp_rel(ds, at(args.score_threshold))
    abs_res = a3dp_abs(gt_abs, pred_abs, args.score_threshold)
    parts = []
    prev = 0
    for spec in args.part:
        end, threads = (int(x) for x in spec.split(":"))
        rows = [h for h in hist if prev < h["step"] <= end]
        if rows:
            parts.append({"first_step": prev + 1, "last_step": end, "steps": len(rows),
                          "epochs": len(rows) * args.batch_size / max(1, len(tr)),
                          "threads": threads,
                          "minutes": sum(h["step_s"] for h in rows) / 60.0,
                          "step_s": float(np.mean([h["step_s"] for h in rows])),
                          "lr_first": rows[0]["lr"], "lr_last": rows[-1]["lr"],
                          "lr_max": max(h["lr"] for h in rows)})
        prev = end
    step_s = [h["step_s"] for h in hist]
    W, H = ds.image_size()
    from nmr6d.detector import input_transform

    tf = input_transform(model.cfg, W, H)
    n_models = len({c.model_id for i in ds.image_ids for c in ds.labels[i]})
    info = {
        "date": time.strftime("%Y-%m-%d"),
        "data": {"path": str(data), "images": len(ds), "seed": args.data_seed, "width": W,
                 "height": H, "val_fraction": args.val_fraction, "train_images": len(tr),
                 "val_images": len(va), "n_models": n_models},
        "training": {
            "model": ck["train_config"].get("model", "base"),
            "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
            "input": f"{tf.pad_width}x{tf.pad_height}", "crop_rows": tf.top,
            "steps": ck["step"], "batch_size": args.batch_size,
            "images_seen": ck["step"] * args.batch_size,
            "epochs_done": ck["step"] * args.batch_size / max(1, len(tr)), "lr": args.lr,
            "bayesian": not args.fixed_weights, "minutes": sum(step_s) / 60.0,
            "step_s": float(np.mean(step_s)) if step_s else float("nan"),
            "threads": args.threads if not parts else
            "+".join(str(q["threads"]) for q in parts),
            "cpu": platform.processor() or platform.machine(), "parts": parts,
            "final_weights": [hist[-1]["w_shape"], hist[-1]["w_rot"], hist[-1]["w_trans"]],
        },
        "inference_s_per_image": inf, "score_threshold": args.score_threshold,
        "min_visible": args.min_visible, "metrics": metrics, "a3dp_rel": rel, "a3dp_abs": abs_res,
        "area_scale": area_scale, "sweep": sweep,
        "notes": args.note,
    }
    info["box_refine"] = refine_sweep(model, ds, va.image_ids, args.score_threshold,
                                      args.min_visible)
    if args.test_data:
        tds = load_kaggle(args.test_data)
        info["test"] = {"path": args.test_data, "images": len(tds), "rows": refine_sweep(
            model, tds, tds.image_ids, args.score_threshold, args.min_visible,
            settings=((0, 1.0), (model.cfg.box_refine, model.cfg.box_refine_grow)))}
    RESULTS.mkdir(parents=True, exist_ok=True)
    report = Path(args.report)
    report.parent.mkdir(parents=True, exist_ok=True)
    write_report(report, info)
    report.with_suffix(".json").write_text(json.dumps(info, indent=1) + "\n")
    png = Path(args.out) / "weights.png"
    if png.is_file():
        shutil.copyfile(png, report.parent / "detector_weights.png")
    print(json.dumps(info["metrics"], indent=1))
    print(f"A3DP-Rel mAP: {rel}")
    print(f"A3DP-Abs: {json.dumps(abs_res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
