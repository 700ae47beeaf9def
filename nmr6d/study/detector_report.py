"""The detector quality report (``detector_quality.md``) from the content that
:func:`nmr6d.study.detector_quality.assess` gathers.

Sections: the training budget (per part), the held-out quality against the targets (box recall,
mask IoU, rotation error), further numbers (A3DP-Rel / A3DP-Abs of the raw detector), the
score-threshold sweep, recall by visible pixels and fraction, the mask-box refinement sweep and
the independent test set.
"""

from __future__ import annotations

import math


def _fmt(v: float, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{100 * v:.1f} %" if pct else f"{v:.3g}"


def _size_line(m: dict) -> str:
    """The car-size errors (median |size / true size - 1| per axis) of the dimensions head and
    of the predicted model's mesh."""
    def axes(e: list[float] | None) -> str:
        return "n/a" if not e else " / ".join(_fmt(x, True) for x in e)

    return (f"* Car size, median relative error width / height / length: the dimensions head "
            f"{axes(m.get('dims_err_head'))}; the predicted model's mesh "
            f"{axes(m.get('dims_err_mesh'))}.")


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


def _budget(info: dict) -> list[str]:
    """Title, data and the training budget (with the per-part table)."""
    t = info["training"]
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
    return lines


def targets_table(m: dict) -> list[str]:
    """The quality targets (issue 29's for the shipped detector) against the metrics ``m`` of
    :func:`nmr6d.study.detector_quality.evaluate`."""
    ok = lambda c: "yes" if c else "**no**"  # noqa: E731
    nan = float("nan")
    top1, top5 = m.get("subclass_accuracy", nan), m.get("subclass_top5", nan)
    return [
        "| metric | value | target | met |",
        "|---|---|---|---|",
        f"| box recall @ IoU 0.5 (eligible cars: {m['eligible_cars']}) | "
        f"{_fmt(m['box_recall_iou50'], True)} | >= 90 % | {ok(m['box_recall_iou50'] >= 0.9)} |",
        f"| median mask IoU (matched eligible cars) | {_fmt(m['median_mask_iou'])} | >= 0.8 | "
        f"{ok(m['median_mask_iou'] >= 0.8)} |",
        f"| median rotation error | {_fmt(m['median_rot_err_deg'])} deg | <= 7 deg | "
        f"{ok(m['median_rot_err_deg'] <= 7)} |",
        f"| sub-class top-1 (matched eligible cars) | {_fmt(top1, True)} | >= 20 % | "
        f"{ok(top1 >= 0.2)} |",
        f"| true model among the 5 most probable | {_fmt(top5, True)} | >= 60 % | "
        f"{ok(top5 >= 0.6)} |",
        f"| median relative translation error | {_fmt(m['median_rel_trans_err'])} | (report) | |",
    ]


def _quality(info: dict) -> list[str]:
    """The held-out quality against the targets and the further numbers."""
    m = info["metrics"]
    lines: list[str] = []
    lines += [
        "## Quality (held-out split)",
        "",
        f"Detections with score >= {info['score_threshold']}; cars with > {info['min_visible']} "
        "visible pixels are the 'eligible' ones.",
        "",
        *targets_table(m),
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
        f"* Sub-class (model id) accuracy: {_fmt(m['subclass_accuracy'], True)}, the true "
        f"model among the 5 most probable: {_fmt(m.get('subclass_top5'), True)} "
        f"({info['data']['n_models']} model ids in the data).",
        _size_line(m),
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
    return lines


def _sweeps(info: dict) -> list[str]:
    """The score sweep, recall by visible pixels / fraction, the mask-box refinement sweep,
    the test set and the notes."""
    m = info["metrics"]
    lines: list[str] = []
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
        if te.get("metrics"):
            lines += [f"At the shipped settings, against the targets (A3DP-Rel of the raw "
                      f"output {_fmt(te.get('a3dp_rel'))}):", "", *targets_table(te["metrics"]),
                      "", _size_line(te["metrics"]), ""]
        lines += _refine_table(te["rows"]) + [""]
    if info.get("notes"):
        lines += ["## Notes", ""] + [f"* {n}" for n in info["notes"]] + [""]
    return lines


def quality_markdown(info: dict) -> str:
    """The report's markdown."""
    return "\n".join(_budget(info) + _quality(info) + _sweeps(info))
