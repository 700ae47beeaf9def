"""Measure the fusion weights of one refiner setting on a labelled validation split.

    python experiments/calibrate_fusion.py --data VAL_DATA --start VAL_GSI_STAGE \
        --refined VAL_NMR_STAGE [--out fusion.json]

``--start`` is the stage the refiner started from (normally GSI's output) and ``--refined`` a
``nmr6d refine --gsi off`` run on it; the refiner settings are read from the refined stage's
own record. Matches each detection to its labelled car by mask (IoU >= 0.5) and fits per box
size bin (terciles) and image-aligned coordinate q = (u_c / S, v_c / S, ln z) the weight of the
refined coordinate that minimises the fused squared error (:func:`nmr6d.refine.fusion.
fit_fusion`). Prints and writes the calibration (``--out``, for ``nmr6d refine --fusion``; the
same settings only) and a table beside it (``.md``) with the validation scores before and
after fusion, 2-fold cross-fitted (:func:`nmr6d.study.fusion.cross_fitted`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nmr6d.detections import read_detections, read_detections_meta
from nmr6d.fsutil import atomic_write_text
from nmr6d.pipeline import Scorer
from nmr6d.refine.settings import StageConfig
from nmr6d.refine.stage import load_models
from nmr6d.study.fusion import calibrate, cross_fitted

RESULTS = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="/tmp/nmr6d_ablation/val/data",
                    help="labelled data folder (the validation split)")
    ap.add_argument("--start", default="/tmp/nmr6d_ablation/val/gsi",
                    help="the refiner's input stage (detections.json or its folder)")
    ap.add_argument("--refined", default="/tmp/nmr6d_ablation/val/nmr_p_depth_search_w_R",
                    help="the refine stage (--gsi off) run on --start")
    ap.add_argument("--bins", type=int, default=3, help="box size bins (quantiles)")
    ap.add_argument("--out", default=str(RESULTS / "fusion_calibration.json"))
    args = ap.parse_args(argv)
    try:
        return _calibrate(args)
    except (OSError, ValueError) as e:  # a missing or unreadable input: one line, exit 2
        print(f"calibrate_fusion: {e}", file=sys.stderr)
        return 2


def _calibrate(args: argparse.Namespace) -> int:
    meta = read_detections_meta(args.refined)
    cfg = StageConfig.from_json(meta["config"])
    if cfg.gsi != "off" or cfg.fusion is not None:
        raise SystemExit(f"{args.refined}: needs a refine stage run with --gsi off and no "
                         f"--fusion (its record says gsi {cfg.gsi!r}, fusion {cfg.fusion!r})")
    sc = Scorer(args.data)
    start, refined = read_detections(args.start), read_detections(args.refined)
    cal = calibrate(sc.ds, start, refined, cfg.refine, bins=args.bins)
    out = Path(args.out)
    cal.save(out)
    rows = {"start": sc.score(start), "refined": sc.score(refined),
            "refined + fusion (2-fold cross-fitted)": sc.score(
                cross_fitted(sc.ds, start, refined, cfg.refine, load_models(args.data),
                             args.bins))}
    bounds = [0.0, *cal.edges, float("inf")]
    lines = ["# Fusion weights, measured", "",
             f"Command: `python experiments/calibrate_fusion.py --data {args.data} --start "
             f"{args.start} --refined {args.refined}`", "",
             f"Refiner settings: `{dict(cfg.refine)}`. {sum(cal.counts)} detections matched "
             "to a labelled car. Weight of the refined coordinate in q = (u_c / S, v_c / S, "
             "ln z) per box size S (px): 1 keeps the refined value, 0 the start.", "",
             "| size S (px) | cars | w u_c / S | w v_c / S | w ln z |", "|---|---|---|---|---|"]
    for k, (w, n) in enumerate(zip(cal.weight, cal.counts, strict=True)):
        lines.append(f"| {bounds[k]:.0f} - {bounds[k + 1]:.0f} | {n} | {w[0]:.3f} | "
                     f"{w[1]:.3f} | {w[2]:.3f} |")
    lines += ["", "| detections | A3DP-Rel | A3DP-Abs |", "|---|---|---|"]
    lines += [f"| {n} | {r['rel']['mAP']:.4f} | {r['abs']['AP']:.4f} |" for n, r in rows.items()]
    atomic_write_text(out.with_suffix(".md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
