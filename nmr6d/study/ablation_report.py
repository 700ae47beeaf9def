"""The ablation's report: ``ablation.md`` and the agreement of each step with the paper.

:func:`ablation_markdown` writes the three sections' tables (the paper's numbers beside ours);
:func:`agreement_lines` says per step whether the change in A3DP-Rel agrees in sign with the
paper's (:data:`PAPER_TABLE4`).
"""

from __future__ import annotations

import math
from typing import Any

from nmr6d.study.ablation import HELD_OUT_SEED, VAL_SEED, shrink

# the paper's Table 4 (A3DP-Rel, private LB) and Table 3 (A3DP-Abs mAP, ApolloScape test)
PAPER_TABLE4 = {"DHBM w/o BWL": 0.108, "DHBM": 0.112, "+ GSI": 0.122,
                "+ GSI + NMR (w. R)": 0.127, "+ GSI + NMR": 0.130, "+ GSI + NMR + GWME": 0.142}

PAPER_TABLE3 = {"DHBM": 0.162, "+ GSI": 0.162, "+ GSI + NMR": 0.167,
                "+ GSI + NMR + GWME": 0.173}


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


def _fmt(v: float | None) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"


ABS_COLS = [("mAP", "AP"), ("c0", "AP_c0"), ("c5", "AP_c5"), ("AP^S", "AP_small"),
            ("AP^M", "AP_medium"), ("AP^L", "AP_large"), ("AR^1", "AR_1"), ("AR^10", "AR_10"),
            ("AR^100", "AR_100"), ("AR^S", "AR_small"), ("AR^M", "AR_medium"),
            ("AR^L", "AR_large")]



def _row_line(name: str, r: dict[str, Any], paper: dict[str, float]) -> str:
    a = r["abs"]
    cells = [_fmt(r["rel"])] + [_fmt(a.get(k)) for _, k in ABS_COLS]
    return (f"| {name} | {_fmt(paper.get(name))} | " + " | ".join(cells) +
            f" | {_fmt(r.get('median_rel_t_error'))} | {_fmt(r.get('seconds'))} |")


def ablation_markdown(report: dict[str, Any]) -> str:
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
        if s1.get("fused"):
            start = s1["detector masks"]["start (DHBM + GSI)"]
            L += ["### On detector masks, with fusion (2-fold cross-fitted)", "",
                  "Each setting's refined translations fused with the start by weights "
                  "measured on the other half of the validation images (`nmr6d.refine.fusion`;"
                  " `nmr6d refine --fusion FILE`).", "", head.replace("| paper ", "| shrink "),
                  sep, _row_line("start (DHBM + GSI)", start, {}).replace("| - |", "| 1.0000 |",
                                                                          1)]
            for n, r in s1["fused"].items():
                sh = shrink(start, r)
                L.append(_row_line(f"{n} + fusion", r, {}).replace("| - |", f"| {_fmt(sh)} |",
                                                                   1))
            L.append("")
            bs = s1.get("below start", {})
            L += ["Settings that end below the start (DHBM + GSI) on A3DP-Rel or A3DP-Abs: "
                  f"without fusion {', '.join(bs.get('plain', [])) or 'none'}; with fusion "
                  f"{', '.join(bs.get('fused', [])) or 'none'}.", ""]
        ch = s1["chosen"]
        fus = "" if "fusion" not in ch else (", with fusion" if ch["fusion"] else
                                             ", without fusion")
        L += [f"**Chosen default: {ch['name']}{fus}** ({ch['rule']}; eligible: "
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
    return "\n".join(L) + "\n"
