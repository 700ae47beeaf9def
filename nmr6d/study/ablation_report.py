"""The ablation's report: ``ablation.md`` and the agreement of each step with the paper.

:func:`ablation_markdown` writes the three sections' tables (the paper's numbers beside ours);
:func:`agreement_lines` says per step whether the change in A3DP-Rel has the sign of the
paper's (:data:`PAPER_TABLE4`) and always by how much, ours and the paper's;
:func:`rotation_order_lines` whether the paper's order of NMR with the rotation fixed above
NMR w. R holds, and what section 1 says about why; :func:`mesh_lines` which mesh choices beat
the predicted mesh on both metrics.
"""

from __future__ import annotations

import math
from typing import Any

from nmr6d.study.ablation import HELD_OUT_SEED, VAL_SEED, shrink
from nmr6d.study.gwme_choice import MAIN

# the paper's Table 4 (A3DP-Rel, private LB) and Table 3 (A3DP-Abs mAP, ApolloScape test)
PAPER_TABLE4 = {"DHBM w/o BWL": 0.108, "DHBM": 0.112, "+ GSI": 0.122,
                "+ GSI + NMR (w. R)": 0.127, "+ GSI + NMR": 0.130, "+ GSI + NMR + GWME": 0.142}

PAPER_TABLE3 = {"DHBM": 0.162, "+ GSI": 0.162, "+ GSI + NMR": 0.167,
                "+ GSI + NMR + GWME": 0.173}


STEPS = [("DHBM", "DHBM w/o BWL"), ("+ GSI", "DHBM"), ("+ GSI + NMR (w. R)", "+ GSI"),
         ("+ GSI + NMR", "+ GSI"), ("+ GSI + NMR + GWME", "+ GSI + NMR (w. R)"),
         ("mean ensemble", "+ GSI + NMR (w. R)")]

PAPER_BASE = {"+ GSI + NMR + GWME": "+ GSI + NMR", "mean ensemble": "+ GSI + NMR"}

# What a step compares: two detectors (nothing was moved: no share of moved detections),
# a stage on the same detections (the share it moved), or an ensemble (it keeps and merges
# detections, so a share moved and the mean IoU of what it keeps are not a refinement's)
STEP_KIND = {"DHBM": "detectors", "+ GSI": "stage", "+ GSI + NMR (w. R)": "stage",
             "+ GSI + NMR": "stage", "+ GSI + NMR + GWME": "ensemble",
             "mean ensemble": "ensemble"}


def _pct(delta: float, base: float) -> str:
    return "-" if not base else f"{100 * delta / base:+.1f} %"


def step_verdict(ours: float, ours_base: float, paper: float | None,
                 paper_base: float | None) -> str:
    """Whether a step agrees with the paper, always with both magnitudes: "agrees in sign"
    only when our change and the paper's are both non-zero with the same sign, then how large
    ours is against the paper's (absolute, relative to the row each builds on, and the ratio
    of the relative changes); "**disagrees**" (opposite signs, or one of them zero) with both
    changes; without a paper row, our change alone."""
    o = f"ours {ours:+.4f} ({_pct(ours, ours_base)})"
    if paper is None or paper_base is None:
        return f"no paper row; {o}"
    p = f"the paper's {paper:+.3f} ({_pct(paper, paper_base)})"
    same = ours != 0 and paper != 0 and (ours > 0) == (paper > 0)
    if not same:
        return f"**disagrees**: {o}, {p}"
    ratio = (ours / ours_base) / (paper / paper_base) if ours_base and paper_base else None
    size = "" if ratio is None else f"; ours is {ratio:.1f}x the paper's relative change"
    return f"agrees in sign: {o}, {p}{size}"


def agreement_lines(rows: dict[str, Any]) -> list[str]:
    """One line per step: whether the A3DP-Rel change agrees in sign with the paper's and by
    how much (:func:`step_verdict`), our A3DP-Abs change, and what the step measurably did:
    for a stage the share of detections it moved, for a stage or an ensemble the median
    relative translation error and the mean mesh-mask IoU (for an ensemble: of the detections
    it keeps); for two detectors neither share nor IoU (nothing was refined)."""
    out = []
    for row, base in STEPS:
        if row not in rows or base not in rows:
            continue
        ours = rows[row]["rel"] - rows[base]["rel"]
        pb = PAPER_BASE.get(row, base)
        have = row in PAPER_TABLE4 and pb in PAPER_TABLE4
        verdict = step_verdict(ours, rows[base]["rel"],
                               PAPER_TABLE4[row] - PAPER_TABLE4[pb] if have else None,
                               PAPER_TABLE4[pb] if have else None)
        d_abs = rows[row]["abs"]["AP"] - rows[base]["abs"]["AP"]
        kind = STEP_KIND.get(row, "stage")
        e0, e1 = rows[base].get("median_rel_t_error"), rows[row].get("median_rel_t_error")
        why = [f"A3DP-Abs {d_abs:+.4f} ({_pct(d_abs, rows[base]['abs']['AP'])})"]
        if kind == "stage":
            why.append(f"{100 * rows[row].get('moved', 0):.0f} % of the detections moved")
        why.append(f"median rel. t error {_fmt(e0)} -> {_fmt(e1)}")
        i0, i1 = rows[base]["iou"].get("mean_after"), rows[row]["iou"].get("mean_after")
        if i1 is not None and kind != "detectors":
            kept = " (of the detections it keeps)" if kind == "ensemble" else ""
            why.append(f"mean mesh-mask IoU {_fmt(i0)} -> {_fmt(i1)}{kept}")
        out.append(f"- `{row}` vs `{base}` (paper: vs `{pb}`): {verdict}; " +
                   ", ".join(why) + ".")
    return out


def rotation_order_lines(rows: dict[str, Any], sec1: dict[str, Any] | None) -> list[str]:
    """Whether the paper's order of the two NMR rows (the rotation fixed above NMR w. R) holds
    on the held-out ``rows``, and, from section 1 (``sec1``, validation), what refining the
    rotation does on detector masks (start rotations the detector's) and on ground-truth masks
    (start rotations exact), for the paper's SGD and for our settings."""
    fixed, rot = "+ GSI + NMR", "+ GSI + NMR (w. R)"
    if fixed not in rows or rot not in rows:
        return []
    ours = rows[fixed]["rel"] - rows[rot]["rel"]
    paper = PAPER_TABLE4[fixed] - PAPER_TABLE4[rot]
    order = ("as in the paper" if (ours > 0) == (paper > 0) and ours != 0 else
             "**reversed** against the paper")
    out = [f"The order of the two NMR rows is {order}: the paper's NMR with the rotation fixed "
           f"is {paper:+.3f} A3DP-Rel above its NMR w. R ({PAPER_TABLE4[fixed]:.3f} against "
           f"{PAPER_TABLE4[rot]:.3f}); here the rotation fixed is {ours:+.4f} against w. R "
           f"({rows[fixed]['rel']:.4f} against {rows[rot]['rel']:.4f})."]
    pairs = [("paper SGD", "NMR w. R (SGD)"), ("+ depth search", "+ depth search, w. R")]
    if not sec1 or not all(a in sec1.get(c, {}) and b in sec1.get(c, {}) for a, b in pairs
                           for c in ("detector masks", "ground-truth masks")):
        return out
    det, gt = sec1["detector masks"], sec1["ground-truth masks"]
    parts = []
    for a, b in pairs:
        parts.append(f"`{a}` -> `{b}`: {det[a]['rel']:.4f} -> {det[b]['rel']:.4f} on detector "
                     f"masks, {gt[a]['rel']:.4f} -> {gt[b]['rel']:.4f} on ground-truth masks")
    helps = all(det[b]["rel"] > det[a]["rel"] for a, b in pairs)
    costs = all(gt[b]["rel"] < gt[a]["rel"] for a, b in pairs)
    why = ("Why, from section 1 (validation): refining the rotation too (" + "; ".join(parts) +
           ")")
    if helps and costs:
        why += (" pays only where the start rotation is the detector's, and costs where it is "
                "exact (the ground-truth masks start from the labelled rotation), with either "
                "optimiser. The paper fixes the rotation because its regressed rotation \"is "
                "of high accuracy comparing with the regressed translation\" (its refiner "
                "section); ours is not (the shipped detector's rotation errors: "
                "`nmr6d/assets/detector_demo_quality.md`), so here refining it pays, and only "
                "on exact start rotations does it cost, as in the paper.")
    else:
        why += "."
    return out + ["", why]


def mesh_lines(sec2: dict[str, Any]) -> list[str]:
    """Which rows of section 2 are above the predicted mesh (``top-1``) on both metrics, and
    by how much."""
    if "top-1" not in sec2:
        return []
    b = sec2["top-1"]
    both = [n for n, r in sec2.items() if n != "top-1" and "oracle" not in n
            and r["rel"] > b["rel"] and r["abs"]["AP"] > b["abs"]["AP"]]
    if not both:
        return ["No choice is above the predicted mesh (top-1) on both metrics."]
    parts = []
    for n in both:
        dr, da = sec2[n]["rel"] - b["rel"], sec2[n]["abs"]["AP"] - b["abs"]["AP"]
        parts.append(f"{n}: A3DP-Rel {dr:+.4f} ({_pct(dr, b['rel'])}), A3DP-Abs {da:+.4f} "
                     f"({_pct(da, b['abs']['AP'])})")
    txt = "; ".join(parts)
    return [f"Above the predicted mesh (top-1) on both metrics: {txt}."]


def early_stop_lines(s1: dict[str, Any]) -> list[str]:
    """The reference rows (the early stop's setting with every step run) beside the setting
    they differ from: A3DP-Rel / -Abs apart (relative) and the time ratio."""
    L: list[str] = []
    for name, r in s1.get("reference", {}).items():
        base = name.removesuffix(", every step")
        b = s1["detector masks"].get(base)
        if b is None:
            continue
        dr, da = b["rel"] - r["rel"], b["abs"]["AP"] - r["abs"]["AP"]
        t = (f"{r['seconds'] / b['seconds']:.2f}x the time" if r.get("seconds")
             and b.get("seconds") else "time n/a")
        L += [f"**The early stop** (`settings.STOP_RULES`, in every rprop row): {base} against "
              f"the same with every step run (A3DP-Rel {_fmt(r['rel'])}, A3DP-Abs "
              f"{_fmt(r['abs']['AP'])}, {t}): A3DP-Rel {dr:+.4f} ({_pct(dr, r['rel'])}), "
              f"A3DP-Abs {da:+.4f} ({_pct(da, r['abs']['AP'])}).", ""]
    return L


def _partners(report: dict[str, Any]) -> dict[str, str] | None:
    """GWME's partners as the report records them (section 2b's members but DHBM, else
    section 3's), or None for a report from before they were recorded."""
    sec = report["sections"]
    if "2b" in sec:
        return {n: m["checkpoint"] for n, m in sec["2b"]["members"].items() if n != MAIN}
    if "gwme" in sec.get("3", {}):
        return dict(sec["3"]["gwme"]["partners"])
    return None


def _trained_line(report: dict[str, Any]) -> str:
    """How the ablation's detectors were made: the old seeds' recipe, or the partners given."""
    p = _partners(report)
    if p is None or set(p) == {"DHBM seed 1", "DHBM seed 2"}:
        return ("GWME's partners: DHBM seed 1 and seed 2, the same recipe with `--seed 1` "
                "(`ckpt_s1`) and `--seed 2` (`ckpt_s2`).")
    named = ", ".join(f"{n} (`{c}`)" for n, c in p.items()) or "none"
    return f"GWME's partners (`--partner NAME=PATH`, their own recipes): {named}."


def _variant_cells(r: dict[str, Any]) -> str:
    w = {"single": "-", "gwme": "GWME (IoU)", "mean": "mean"}[r["kind"]]
    return (f"| {r['name']} | {len(r['members'])} | {r['votes'] if r['kind'] != 'single' else '-'}"
            f" | {w} | {_fmt(r['rel'])} | {_fmt(r['abs']['AP'])} | "
            f"{_fmt(r.get('median_rel_t_error'))} | {_fmt(r.get('seconds'))} |")


def gwme_validation_lines(s2b: dict[str, Any]) -> list[str]:
    """Section 2b: each member's rows, every GWME variant, the rule and its choice, and how
    the choice stands against the paper's N_v = N_m and the stage's majority default."""
    L = [f"## 2b. GWME: which ensemble (validation set, {s2b['images']} images, seed "
         f"{s2b['seed']})", "",
         "Each member's predictions, + GSI and + the default NMR (the DHBM row's settings and "
         "mesh choice); s / image of each stage.", "",
         "| member | checkpoint | predict Rel / Abs | + GSI Rel / Abs | + GSI + NMR Rel / Abs "
         "| s / image (predict + GSI + NMR) |", "|---|---|---|---|---|---|"]
    for n, m in s2b["members"].items():
        cells = " | ".join(f"{_fmt(r['rel'])} / {_fmt(r['abs']['AP'])}"
                           for r in m["rows"].values())
        t = sum(v or 0.0 for v in m["seconds"].values())
        L.append(f"| {n} | `{m['checkpoint']}` | {cells} | {t:.3f} |")
    L += ["", "Every variant over the members' default NMR outputs; s / image is every stage "
          "the variant needs (each member's predict + GSI + NMR, and the ensemble's own).", "",
          "| variant | models | N_v | weights | A3DP-Rel | A3DP-Abs mAP | median rel. t error "
          "| s / image |", "|---|---|---|---|---|---|---|---|"]
    L += [_variant_cells(r) for r in s2b["variants"].values()] + [""]
    ch = s2b["chosen"]
    L += [f"**Chosen: {ch['name']}** (A3DP-Rel {_fmt(ch['rel'])}, A3DP-Abs {_fmt(ch['abs'])}; "
          f"rule: {ch['rule']}). Section 3 reports this variant only.", ""]
    paper = s2b.get("paper")
    if paper and paper in s2b["variants"]:
        p = s2b["variants"][paper]
        if ch["name"] == paper:
            L += ["The choice is the paper's GWME (N_v = N_m: every model must see the car).",
                  ""]
        else:
            dr, da = ch["rel"] - p["rel"], ch["abs"] - p["abs"]["AP"]
            L += [f"This differs from the paper, which merges with GWME and N_v = N_m "
                  f"(`{paper}`: A3DP-Rel {_fmt(p['rel'])}, A3DP-Abs {_fmt(p['abs']['AP'])}); "
                  f"the choice is A3DP-Rel {dr:+.4f} ({_pct(dr, p['rel'])}), A3DP-Abs "
                  f"{da:+.4f} ({_pct(da, p['abs']['AP'])}) against it on validation.", ""]
        d = s2b.get("stage default")
        if d and d in s2b["variants"] and d != ch["name"]:
            r = s2b["variants"][d]
            L += [f"The `ensemble` stage's default (a majority, `{d}`): A3DP-Rel "
                  f"{_fmt(r['rel'])}, A3DP-Abs {_fmt(r['abs']['AP'])}.", ""]
    return L


def gwme_held_out_lines(gw: dict[str, Any]) -> list[str]:
    """Section 3's GWME note: the variant section 2b chose (nothing chosen on held-out), what
    its seconds per image sum, and where it differs from the paper."""
    ch, t = gw["chosen"], gw["seconds"]
    parts = ", ".join(f"{n} {v:.3f}" for n, v in t["members"].items())
    if ch["kind"] == "single":
        L = [f"GWME: section 2b chose `{ch['name']}` on the validation set (no ensemble ranks "
             f"above it by the rule), so no ensemble row; the final system is "
             f"`{gw['final']}` ({t['total']:.3f} s / image: predict + GSI + NMR). Nothing is "
             f"chosen on the held-out set.", ""]
    else:
        L = [f"`{gw['row']}` is the variant section 2b chose on the validation set, "
             f"`{ch['name']}` over {', '.join(ch['members'])}; nothing is chosen on the "
             f"held-out set, and each model it merges has its single-model rows above. Its "
             f"s / image ({t['total']:.3f}) is the sum over the models it merges of their "
             f"predict + GSI + NMR stage seconds per image ({parts}) plus the ensemble's own "
             f"({_fmt(t['ensemble'])}).", ""]
    n_m = len(ch["members"])
    if ch["kind"] != "gwme" or ch["votes"] != n_m:
        L += [f"The paper merges with GWME and N_v = N_m (every model must see the car); the "
              f"variant used here is {ch['name']} (chosen on validation).", ""]
    return L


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


def _has_fixed(report: dict[str, Any]) -> bool:
    """Whether the held-out section has the DHBM w/o BWL row."""
    return "DHBM w/o BWL" in report.get("sections", {}).get("3", {}).get("rows", {})


def ablation_markdown(report: dict[str, Any]) -> str:
    """The results as ``ablation.md``."""
    L = ["# Ablation on detector output", "", f"Command: `{report['commands']}`", "",
         "The detectors (checkpoints kept outside the repository, under `--ckpts`): DHBM is "
         "the shipped `nmr6d/assets/detector_demo.pt` (`python "
         "experiments/make_demo_detector.py`); DHBM w/o BWL, when present, is trained with "
         "its recipe (`make_demo_detector.TRAIN_ARGS`) and `--fixed-weights` into "
         "`--ckpts/ckpt_fixed` (this run: " + ("present" if _has_fixed(report) else
                                               "not trained, no row") + "). " + _trained_line(
             report), "",
         "Sections run separately accumulate in one report; the command above is the last "
         "run's.", "",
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
        L += early_stop_lines(s1)
        ch = s1["chosen"]
        fus = "" if "fusion" not in ch else (", with fusion" if ch["fusion"] else
                                             ", without fusion")
        L += [f"**Chosen default: {ch['name']}{fus}** ({ch['rule']}; eligible: "
              f"{', '.join(ch['eligible']) or 'none'}).", ""]
    if "2" in sec:
        L += ["## 2. Which mesh (validation set, the chosen settings)", "", head, sep]
        L += [_row_line(n, r, {}) for n, r in sec["2"].items()] + [""]
        L += mesh_lines(sec["2"]) + [""]
    if "2b" in sec:
        L += gwme_validation_lines(sec["2b"])
    if "3" in sec:
        s3 = sec["3"]
        L += [f"## 3. Table 4 / Table 3 rows (held-out set, {s3['images']} images)", "",
              f"Detectors: {', '.join(s3['detectors'])}. Paper column: its Table 4 A3DP-Rel "
              "(private LB; Table 3's A3DP-Abs mAP in the notes).", "", head, sep]
        L += [_row_line(n, r, PAPER_TABLE4) for n, r in s3["rows"].items()] + [""]
        if "gwme" in s3:
            L += gwme_held_out_lines(s3["gwme"])
        L += ["Paper, Table 3 (A3DP-Abs mAP, ApolloScape test set): " + ", ".join(
            f"{k} {v:.3f}" for k, v in PAPER_TABLE3.items()) + "; ours are on synthetic data "
            "with a small CPU-trained detector, so compare the ordering, not the values.", ""]
        L += ["The refiner's default (section 1's choice) refines the rotation too, so our full "
              "system is `+ GSI + NMR (w. R)` and GWME merges that; `+ GSI + NMR` keeps the "
              "rotation fixed, as the paper's row of that name.", ""]
        L += ["Does each step agree with the paper? A step agrees when its change in A3DP-Rel "
              "from the row it builds on has the sign of the paper's; each line gives both "
              "changes, absolute and relative to that row, and the ratio of the relative "
              "changes (the paper's values are on the real Kaggle data, ours on synthetic "
              "data).", ""] + agreement_lines(s3["rows"]) + [""]
        L += rotation_order_lines(s3["rows"], sec.get("1")) + [""]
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
