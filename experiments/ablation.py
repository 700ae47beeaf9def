"""The paper's ablation (Tables 3 and 4) on detector output, and the refiner's settings chosen by
data.

    python experiments/ablation.py            # detectors: python experiments/make_demo_detector.py
                                              # and --fixed-weights / --seed 1 / --seed 2 (below)

Data (quarter-scale synthetic, seeds used for nothing else): a validation set
(``--val-images``, seed ``VAL_SEED``) on which every choice is made, and a held-out set
(``--images``, seed ``HELD_OUT_SEED``) that is only reported. Detectors: DHBM (Bayesian
weighting, seed 0: the one shipped for the demo), DHBM w/o BWL (``--fixed-weights``), two more
DHBM seeds for GWME; all trained the same way (``experiments/train_detector.py`` with
``make_demo_detector.TRAIN_ARGS``; checkpoints outside the repository under ``--ckpts``).

Sections of ``experiments/results/ablation.md`` (+ ``.json``, plots):
1. The refiner's settings on the validation set, on detector masks (DHBM + GSI output) and on
   ground-truth masks (the labelled cars' instance masks, translation perturbed 7 % in depth and
   0.1 m sideways): paper SGD; NMR w. R; rprop with sigma annealing; + occlusion weights; + the
   translation prior; + depth search. The default is the best A3DP-Rel on detector masks that
   does not lose to rprop with annealing on exact masks by more than 10 % (error shrink).
2. Which mesh, on the validation set: the predicted model; the best of the top-k (k = 3, 5) by
   refined mesh-mask IoU; the ground-truth model (an oracle, for reference only).
3. Table 4 / Table 3 rows on the held-out set with the chosen settings, the paper's numbers
   beside ours; the confidence-threshold observation (0.1 vs 0.9); seconds per image per stage.
4. Figures: translation-error distributions before / after per row, Fig. 5-style overlays.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from nmr6d import synth
from nmr6d.checkpoint import checkpoint_file
from nmr6d.data import load_kaggle
from nmr6d.demo import DEMO_CHECKPOINT
from nmr6d.detections import (
    ImageDetections,
    read_detections,
    read_detections_meta,
    write_stage_outputs,
)
from nmr6d.ensemble import ensemble
from nmr6d.gt_detections import gt_image_detections, match_ground_truth
from nmr6d.overlay import write_overlays
from nmr6d.pipeline import Scorer
from nmr6d.predict import predict
from nmr6d.refine import ours_settings
from nmr6d.refine.stage import (
    DEFAULT_PRESET,
    PRESET_MESH,
    PRESETS,
    StageConfig,
    load_models,
    refine,
)

RESULTS = Path(__file__).resolve().parent / "results"
VAL_SEED, HELD_OUT_SEED = 18017, 18018
OURS = ours_settings("rprop")
SETTINGS: dict[str, dict[str, Any]] = {
    "paper SGD": {},
    "NMR w. R (SGD)": {"rotation": True},
    "rprop + annealing": {"optimizer": "rprop", **OURS},
    "+ occlusion": {"optimizer": "rprop", **OURS, "occlusion": True},
    "+ prior": {"optimizer": "rprop", **OURS, "occlusion": True, "prior_weight": 0.04},
    "+ depth search": {"optimizer": "rprop", **OURS, "occlusion": True, "prior_weight": 0.04,
                       "depth_search": 0.12},
    "+ depth search, w. R": {"optimizer": "rprop", **OURS, "occlusion": True,
                             "prior_weight": 0.04, "depth_search": 0.12, "rotation": True},
}
PAPER_TABLE4 = {"DHBM w/o BWL": 0.108, "DHBM": 0.112, "+ GSI": 0.122,
                "+ GSI + NMR (w. R)": 0.127, "+ GSI + NMR": 0.130, "+ GSI + NMR + GWME": 0.142}
PAPER_TABLE3 = {"DHBM": 0.162, "+ GSI": 0.162, "+ GSI + NMR": 0.167,
                "+ GSI + NMR + GWME": 0.173}


def errors(ds, res: dict[str, ImageDetections]) -> np.ndarray:
    """Relative translation errors |t - t*| / |t*| of the detections matched to a labelled car
    by mask (:func:`match_ground_truth`), in detection order over the images."""
    out = []
    for iid, im in res.items():
        cars = ds.labels[iid]
        for d, k in zip(im.detections, match_ground_truth(ds, iid, im), strict=True):
            if k is not None:
                t = cars[k].translation
                out.append(np.linalg.norm(d.t - t) / np.linalg.norm(t))
    return np.array(out)


def summary(scorer: Scorer, ds, res: dict[str, ImageDetections], seconds: float | None = None
            ) -> dict[str, Any]:
    s = scorer.score(res)
    e = errors(ds, res)
    dets = [d for im in res.values() for d in im.detections]
    moved = sum(d.refine.status in ("refined", "ensembled") for d in dets)
    return {"rel": s["rel"]["mAP"], "abs": s["abs"], "iou": s["iou"],
            "moved": moved / max(1, len(dets)),
            "median_rel_t_error": float(np.median(e)) if e.size else None,
            "errors": e.tolist(), "seconds": seconds}


def stage_seconds(out: Path) -> float:
    """A stage's seconds per image of per-image work, as its output records them (kept when a
    rerun resumes the stage, so cached stages report the time they took)."""
    per = read_detections_meta(out).get("seconds_per_image", 0.0)
    return float(per.get("total", 0.0) if isinstance(per, dict) else per)


def run_refine(data: Path, src: Path, out: Path, settings: dict[str, Any], gsi: str, nmr: bool,
               workers: int, top_k: int = 1, mesh_choice: str = "refined"
               ) -> tuple[dict[str, ImageDetections], float]:
    res = refine(data, src, out, StageConfig(gsi=gsi, nmr=nmr, refine=settings, top_k=top_k,
                                             mesh_choice=mesh_choice),
                 workers=workers, progress=False)
    return res, stage_seconds(out)


def oracle_models(ds, res: dict[str, ImageDetections]) -> dict[str, ImageDetections]:
    """The detections with each matched car's model replaced by its ground-truth model."""
    out = {}
    for iid, im in res.items():
        cars = ds.labels[iid]
        dets = [d if k is None else dataclasses.replace(d, model_id=int(cars[k].model_id))
                for d, k in zip(im.detections, match_ground_truth(ds, iid, im), strict=True)]
        out[iid] = im.replace_detections(dets)
    return out


def cdf_plot(series: dict[str, np.ndarray], title: str, xmax: float = 0.2) -> np.ndarray:
    """Cumulative distributions of relative translation errors, one line per series."""
    W, H, ml, mb, mt = 760, 460, 60, 60, 40
    img = np.full((H + 22 * ((len(series) + 1) // 2) + 10, W, 3), 255, np.uint8)
    X0, X1, Y0, Y1 = ml, W - 20, mt, H - mb
    cv2.rectangle(img, (X0, Y0), (X1, Y1), (80, 80, 80), 1)
    for k in range(5):
        x = X0 + (X1 - X0) * k / 4
        cv2.putText(img, f"{xmax * k / 4:.2f}", (int(x) - 14, Y1 + 18), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (60, 60, 60), 1, cv2.LINE_AA)
        y = Y1 - (Y1 - Y0) * k / 4
        cv2.putText(img, f"{k / 4:.2f}", (14, int(y) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, title, (X0, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "relative translation error |t - t*| / |t*|", (X0 + 180, Y1 + 40),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    rng = np.random.default_rng(0)
    for n, (name, e) in enumerate(series.items()):
        colour = tuple(int(c) for c in rng.integers(30, 220, 3))
        e = np.sort(e)
        if e.size:
            xs = X0 + (X1 - X0) * np.clip(e / xmax, 0, 1)
            ys = Y1 - (Y1 - Y0) * np.arange(1, e.size + 1) / e.size
            cv2.polylines(img, [np.stack([xs, ys], 1).astype(np.int32)], False, colour, 2,
                          cv2.LINE_AA)
        lx, ly = 20 + (n % 2) * 370, H + 10 + 22 * (n // 2)
        cv2.line(img, (lx, ly), (lx + 30, ly), colour, 3)
        cv2.putText(img, name, (lx + 38, ly + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return img


def save(report: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1) + "\n")


def shrink(start: dict[str, Any], row: dict[str, Any]) -> float | None:
    """How many times smaller the median relative translation error got."""
    a, b = start.get("median_rel_t_error"), row.get("median_rel_t_error")
    return None if not a or not b else a / b


def choose(sec1: dict[str, Any]) -> dict[str, Any]:
    """The default: the best A3DP-Rel on detector masks among the settings whose error shrink
    on exact masks is at least 90 % of rprop + annealing's."""
    gt, det = sec1["ground-truth masks"], sec1["detector masks"]
    ref = shrink(gt["start"], gt["rprop + annealing"]) or 0.0
    ok = [n for n in SETTINGS if (shrink(gt["start"], gt[n]) or 0.0) >= 0.9 * ref]
    pool = ok or list(SETTINGS)
    best = max(pool, key=lambda n: det[n]["rel"])
    return {"name": best, "settings": SETTINGS[best], "eligible": ok,
            "rule": "best A3DP-Rel on detector masks among the settings whose error shrink on "
                    "exact masks is >= 90 % of rprop + annealing's"}


def held_out(args: argparse.Namespace, work: Path, ckpts: dict[str, Path],
             report: dict[str, Any], W: int) -> dict[str, Any]:
    """Table 4 / Table 3 rows on the held-out set with the chosen settings (figures beside
    ``--out``)."""
    figs = Path(args.out).parent
    hdata = synth.generate_dataset(work / "held" / "data", args.images, HELD_OUT_SEED, 0.25,
                                   progress=False)
    hds, hsc = load_kaggle(hdata), Scorer(hdata)
    chosen = PRESETS[DEFAULT_PRESET]  # section 1's choice, as the package's default holds it
    rot = dict(chosen, rotation=True)
    fixed = dict(chosen, rotation=False)
    rows: dict[str, Any] = {}
    have = {n: p for n, p in ckpts.items() if checkpoint_file(p).is_file()}
    secs: dict[str, float] = {}
    for name, ck in have.items():
        out = work / "held" / f"predict_{_tag(name)}"
        predict(hdata, ck, out, workers=W, progress=False)
        secs[f"predict {name}"] = stage_seconds(out)
    pdir = work / "held" / "predict_dhbm"
    if "DHBM w/o BWL" in have:
        rows["DHBM w/o BWL"] = summary(hsc, hds, read_detections(
            work / "held" / f"predict_{_tag('DHBM w/o BWL')}"))
    rows["DHBM"] = summary(hsc, hds, read_detections(pdir))
    g, s = run_refine(hdata, pdir, work / "held" / "gsi_dhbm", {}, "paper", False, W)
    rows["+ GSI"] = summary(hsc, hds, g, s)
    mesh = PRESET_MESH[DEFAULT_PRESET]  # chosen on the validation set (section 2)
    r, s = run_refine(hdata, work / "held" / "gsi_dhbm", work / "held" / "nmr_paper_dhbm", {},
                      "off", True, W)
    rows["+ GSI + NMR (paper's SGD settings)"] = summary(hsc, hds, r, s)
    r, s = run_refine(hdata, work / "held" / "gsi_dhbm", work / "held" / "nmr_r_dhbm", rot,
                      "off", True, W, **mesh)
    rows["+ GSI + NMR (w. R)"] = summary(hsc, hds, r, s)
    r, s = run_refine(hdata, work / "held" / "gsi_dhbm", work / "held" / "nmr_dhbm", fixed,
                      "off", True, W, **mesh)
    rows["+ GSI + NMR"] = summary(hsc, hds, r, s)
    # GWME merges the default NMR's outputs (the default refines the rotation too: section 1)
    dflt, dtag = (rot, "nmr_r") if chosen.get("rotation") else (fixed, "nmr")
    nmr_rows = {"DHBM": work / "held" / f"{dtag}_dhbm"}
    for name in ("DHBM seed 1", "DHBM seed 2"):
        if name in have:
            t = _tag(name)
            run_refine(hdata, work / "held" / f"predict_{t}", work / "held" / f"gsi_{t}", {},
                       "paper", False, W)
            run_refine(hdata, work / "held" / f"gsi_{t}", work / "held" / f"{dtag}_{t}", dflt,
                       "off", True, W, **mesh)
            nmr_rows[name] = work / "held" / f"{dtag}_{t}"
    if len(nmr_rows) >= 2:
        for label, mean in (("+ GSI + NMR + GWME", False), ("mean ensemble", True)):
            out = work / "held" / f"ens_{int(mean)}"
            res = ensemble(list(nmr_rows.values()), hdata, out, mean=mean, workers=W,
                           progress=False)
            rows[label] = summary(hsc, hds, res, stage_seconds(out))
    # the paper's confidence-threshold observation, on the final row's detections
    final = "+ GSI + NMR + GWME" if "+ GSI + NMR + GWME" in rows else "+ GSI + NMR (w. R)"
    src = work / "held" / ("ens_0" if final.endswith("GWME") else f"{dtag}_dhbm")
    thr = {}
    for t in (0.1, 0.3, 0.5, 0.9):
        res = {i: im.replace_detections([d for d in im.detections if d.score >= t])
               for i, im in read_detections(src).items()}
        sc = hsc.score(res)
        thr[str(t)] = {"rel": sc["rel"]["mAP"], "abs": sc["abs"]["AP"],
                       "n": sum(len(r.detections) for r in res.values())}
    # figures: error distributions, overlays of a few images
    fig = cdf_plot({n: np.array(r["errors"]) for n, r in rows.items()},
                   f"held-out set ({args.images} images): relative translation error CDF")
    figs.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(figs / "ablation_errors.png"), fig)
    ids = hds.image_ids[:4]
    write_overlays(figs / "ablation_overlays", {i: hds.load_image(i) for i in ids},
                   read_detections(pdir), read_detections(work / "held" / f"{dtag}_dhbm"),
                   load_models(str(hdata)), {i: hds.cars(i) for i in ids})
    return {"images": args.images, "seed": HELD_OUT_SEED, "detectors": list(have),
            "settings": {"NMR": fixed, "NMR (w. R)": rot, "mesh": mesh}, "rows": rows,
            "score_thresholds": {"rows_of": final, "by_threshold": thr},
            "seconds_predict": secs}


STEPS = [("DHBM", "DHBM w/o BWL"), ("+ GSI", "DHBM"), ("+ GSI + NMR (w. R)", "+ GSI"),
         ("+ GSI + NMR", "+ GSI"), ("+ GSI + NMR + GWME", "+ GSI + NMR (w. R)"),
         ("mean ensemble", "+ GSI + NMR (w. R)")]
PAPER_BASE = {"+ GSI + NMR + GWME": "+ GSI + NMR", "mean ensemble": "+ GSI + NMR"}


def agreement_lines(rows: dict[str, Any]) -> list[str]:
    """One line per step: our A3DP-Rel change, the paper's, whether the sign agrees, and what
    the refiner measurably did (mean mesh-mask IoU, median relative translation error)."""
    out = []
    for row, base in STEPS:
        if row not in rows or base not in rows:
            continue
        ours = rows[row]["rel"] - rows[base]["rel"]
        pb = PAPER_BASE.get(row, base)
        paper = (PAPER_TABLE4[row] - PAPER_TABLE4[pb]
                 if row in PAPER_TABLE4 and pb in PAPER_TABLE4 else None)
        agree = "-" if paper is None else ("agrees" if (ours > 0) == (paper > 0) else
                                           "**disagrees**")
        e0, e1 = rows[base].get("median_rel_t_error"), rows[row].get("median_rel_t_error")
        i0, i1 = rows[base]["iou"].get("mean_after"), rows[row]["iou"].get("mean_after")
        why = (f"{100 * rows[row].get('moved', 0):.0f} % of the detections moved, median rel. "
               f"t error {_fmt(e0)} -> {_fmt(e1)}")
        if i1 is not None:
            why += f", mean mesh-mask IoU {_fmt(i0)} -> {_fmt(i1)}"
        ptxt = "-" if paper is None else f"{paper:+.3f}"
        out.append(f"- `{row}` vs `{base}`: {ours:+.4f} (paper {ptxt} vs `{pb}`): {agree}; "
                   f"{why}.")
    return out


def _tag(name: str) -> str:
    return {"DHBM": "dhbm", "DHBM w/o BWL": "fixed", "DHBM seed 1": "s1",
            "DHBM seed 2": "s2"}[name]


def _row_line(name: str, r: dict[str, Any], paper: dict[str, float]) -> str:
    a = r["abs"]
    cells = [_fmt(r["rel"])] + [_fmt(a.get(k)) for _, k in ABS_COLS]
    return (f"| {name} | {_fmt(paper.get(name))} | " + " | ".join(cells) +
            f" | {_fmt(r.get('median_rel_t_error'))} | {_fmt(r.get('seconds'))} |")


def write_markdown(report: dict[str, Any], path: Path) -> None:
    """The results as ``ablation.md``."""
    L = ["# Ablation on detector output", "", f"Command: `{report['commands']}`", "",
         "The detectors (checkpoints kept outside the repository, under `--ckpts`): DHBM is "
         "the shipped `nmr6d/assets/detector_demo.pt` (`python "
         "experiments/make_demo_detector.py`); the others are trained the same way, "
         "`python experiments/train_detector.py --data /tmp/nmr6d_det/synth1500 --images 1500 "
         "--data-seed 7 --epochs 4 --lr 1.5e-3 --threads 2 --out /tmp/nmr6d_det/ckpt_X` with "
         "`--seed 0 --fixed-weights` (DHBM w/o BWL, `ckpt_fixed`), `--seed 1` (`ckpt_s1`) and "
         "`--seed 2` (`ckpt_s2`); about 20 minutes each on 2 cores.", "",
         "Quarter-scale synthetic data; every choice made on the validation set (seed "
         f"{VAL_SEED}), the held-out set (seed {HELD_OUT_SEED}) only reported. A3DP-Abs with "
         "the data folder's own similarity matrix, ground-truth areas from its meta; median "
         "relative translation error over the detections matched to a labelled car by mask "
         "(IoU >= 0.5); seconds per image of the stage's per-image work on one process.", ""]
    head = ("| row | paper | A3DP-Rel | " + " | ".join(f"Abs {c}" for c, _ in ABS_COLS) +
            " | median rel. t error | s / image |")
    sep = "|" + "---|" * (len(ABS_COLS) + 5)
    sec = report["sections"]
    if "1" in sec:
        s1 = sec["1"]
        L += ["## 1. The refiner's settings (validation set)", ""]
        for cond in ("detector masks", "ground-truth masks"):
            start = s1[cond][next(iter(s1[cond]))]
            L += [f"### On {cond}", "", head.replace("| paper ", "| shrink "), sep]
            for n, r in s1[cond].items():
                sh = shrink(start, r)
                L.append(_row_line(n, r, {}).replace("| - |", f"| {_fmt(sh)} |", 1))
            L.append("")
        ch = s1["chosen"]
        L += [f"**Chosen default: {ch['name']}** ({ch['rule']}; eligible: "
              f"{', '.join(ch['eligible']) or 'none'}).", ""]
    if "2" in sec:
        L += ["## 2. Which mesh (validation set, the chosen settings)", "", head, sep]
        L += [_row_line(n, r, {}) for n, r in sec["2"].items()] + [""]
    if "3" in sec:
        s3 = sec["3"]
        L += [f"## 3. Table 4 / Table 3 rows (held-out set, {s3['images']} images)", "",
              f"Detectors: {', '.join(s3['detectors'])}. Paper column: its Table 4 A3DP-Rel "
              "(private LB; Table 3's A3DP-Abs mAP in the notes).", "", head, sep]
        L += [_row_line(n, r, PAPER_TABLE4) for n, r in s3["rows"].items()] + [""]
        L += ["Paper, Table 3 (A3DP-Abs mAP, ApolloScape test set): " + ", ".join(
            f"{k} {v:.3f}" for k, v in PAPER_TABLE3.items()) + "; ours are on synthetic data "
            "with a small CPU-trained detector, so compare the ordering, not the values.", ""]
        L += ["The refiner's default (section 1's choice) refines the rotation too, so our full "
              "system is `+ GSI + NMR (w. R)` and GWME merges that; `+ GSI + NMR` keeps the "
              "rotation fixed, as the paper's row of that name.", ""]
        L += ["Does each step agree with the paper (the change in A3DP-Rel from the row it "
              "builds on)?", ""] + agreement_lines(s3["rows"]) + [""]
        st = s3["score_thresholds"]
        L += [f"Score threshold on `{st['rows_of']}`:", "",
              "| score >= | detections | A3DP-Rel | A3DP-Abs |", "|---|---|---|---|"]
        L += [f"| {t} | {v['n']} | {_fmt(v['rel'])} | {_fmt(v['abs'])} |"
              for t, v in st["by_threshold"].items()] + [""]
        L += ["Seconds per image of prediction: " + ", ".join(
            f"{k} {v:.3f}" for k, v in s3["seconds_predict"].items()), "",
              "Figures: `ablation_errors.png` (error CDF per row), `ablation_overlays/` "
              "(Fig. 5 style, DHBM before and after + GSI + the default NMR).", ""]
    path.write_text("\n".join(L) + "\n")


def _fmt(v: float | None) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"


ABS_COLS = [("mAP", "AP"), ("c0", "AP_c0"), ("c5", "AP_c5"), ("AP^S", "AP_small"),
            ("AP^M", "AP_medium"), ("AP^L", "AP_large"), ("AR^1", "AR_1"), ("AR^10", "AR_10"),
            ("AR^100", "AR_100"), ("AR^S", "AR_small"), ("AR^M", "AR_medium"),
            ("AR^L", "AR_large")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=300, help="held-out images")
    ap.add_argument("--val-images", type=int, default=100, help="validation images")
    ap.add_argument("--work", default="/tmp/nmr6d_ablation")
    ap.add_argument("--ckpts", default="/tmp/nmr6d_det",
                    help="folder of ckpt_fixed/, ckpt_s1/, ckpt_s2/ (DHBM seed 0: the shipped "
                         "demo detector)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(RESULTS / "ablation"))
    ap.add_argument("--sections", default="1,2,3", help="which sections to run")
    args = ap.parse_args(argv)
    work, ck = Path(args.work), Path(args.ckpts)
    sections = {int(x) for x in args.sections.split(",")}
    ckpts = {"DHBM": DEMO_CHECKPOINT, "DHBM w/o BWL": ck / "ckpt_fixed",
             "DHBM seed 1": ck / "ckpt_s1", "DHBM seed 2": ck / "ckpt_s2"}
    report: dict[str, Any] = {"commands": " ".join(["python", *sys.argv]), "sections": {}}
    out_json = Path(args.out).with_suffix(".json")
    if out_json.is_file():  # sections run separately accumulate in one report
        report["sections"] = json.loads(out_json.read_text()).get("sections", {})
    W = args.workers

    def dataset(name: str, n: int, seed: int) -> tuple[Path, Any, Scorer]:
        d = synth.generate_dataset(work / name / "data", n, seed, 0.25, progress=False)
        return d, load_kaggle(d), Scorer(d)

    # ---------------------------------------------------------------- 1: settings (val)
    vdata, vds, vsc = dataset("val", args.val_images, VAL_SEED)
    vpred = work / "val" / "predict_dhbm"
    predict(vdata, DEMO_CHECKPOINT, vpred, workers=W, progress=False)
    vgsi, _ = run_refine(vdata, vpred, work / "val" / "gsi", {}, "paper", False, W)
    if 1 in sections:
        rng = np.random.default_rng(VAL_SEED)
        gt_res = {i: gt_image_detections(vds, i, rng, 0.07, 0.1, 30) for i in vds.image_ids}
        write_stage_outputs(work / "val" / "gt_masks", gt_res, {"stage": "gt"})
        sec1: dict[str, Any] = {"detector masks": {"start (DHBM + GSI)": summary(vsc, vds, vgsi)},
                                "ground-truth masks": {"start": summary(vsc, vds, gt_res)}}
        for name, st in SETTINGS.items():
            tag = name.replace(" ", "_").replace("+", "p").replace(".", "").replace(",", "")
            r, s = run_refine(vdata, work / "val" / "gsi", work / "val" / f"nmr_{tag}", st, "off",
                              True, W)
            sec1["detector masks"][name] = summary(vsc, vds, r, s)
            r, s = run_refine(vdata, work / "val" / "gt_masks", work / "val" / f"gt_{tag}", st,
                              "off", True, W)
            sec1["ground-truth masks"][name] = summary(vsc, vds, r, s)
        sec1["chosen"] = choose(sec1)
        report["sections"]["1"] = sec1
        save(report, out_json)
    # ---------------------------------------------------------------- 2: which mesh (val)
    if 2 in sections:
        sec2: dict[str, Any] = {}
        base = report["sections"].get("1", {}).get("chosen", {}).get("settings", {})
        for k in (1, 3, 5):
            r, s = run_refine(vdata, work / "val" / "gsi", work / "val" / f"mesh_top{k}", base,
                              "off", True, W, top_k=k)
            sec2[f"top-{k}" if k == 1 else f"top-{k}, every candidate refined"] = summary(
                vsc, vds, r, s)
        for k in (3, 5):
            r, s = run_refine(vdata, work / "val" / "gsi", work / "val" / f"mesh_screen{k}",
                              base, "off", True, W, top_k=k, mesh_choice="screened")
            sec2[f"top-{k}, screened at the start pose"] = summary(vsc, vds, r, s)
        orc = oracle_models(vds, read_detections(work / "val" / "gsi"))
        write_stage_outputs(work / "val" / "gsi_oracle", orc, {"stage": "oracle"})
        r, s = run_refine(vdata, work / "val" / "gsi_oracle", work / "val" / "mesh_oracle", base,
                          "off", True, W)
        sec2["oracle (ground-truth model)"] = summary(vsc, vds, r, s)
        report["sections"]["2"] = sec2
        save(report, out_json)
    # ---------------------------------------------------------------- 3: Table 4 (held out)
    if 3 in sections:
        report["sections"]["3"] = held_out(args, work, ckpts, report, W)
        save(report, out_json)
    write_markdown(report, Path(args.out).with_suffix(".md"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
