"""Measure the detector's translation uncertainty per car size, for the refiner's prior.

    python experiments/calibrate_prior.py --data VAL_DATA --detections VAL_GSI_STAGE

Matches each detection of a stage (normally the validation split after GSI, the refiner's
start) to its labelled car by mask (IoU >= 0.5), takes its translation error in the refiner's
image-aligned coordinates q = (u_c / S, v_c / S, ln z) with S the car's size on the image
(px), and fits per size bin (quartiles) a robust sigma (:func:`nmr6d.refine.prior.
fit_calibration`). Writes the calibration (``--out``, for ``nmr6d refine --prior-calibration``)
and a table beside it (``.md``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from nmr6d.data import load_kaggle
from nmr6d.detections import read_detections
from nmr6d.fsutil import atomic_write_text
from nmr6d.gt_detections import match_ground_truth
from nmr6d.refine import RefineConfig
from nmr6d.refine.prior import fit_calibration, q_residuals
from nmr6d.refine.records import refinable_cars
from nmr6d.refine.stage import load_models
from nmr6d.refine.windows import image_sizes

RESULTS = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="/tmp/nmr6d_ablation/val/data",
                    help="labelled data folder (the validation split)")
    ap.add_argument("--detections", default="/tmp/nmr6d_ablation/val/gsi",
                    help="the stage to measure (detections.json or its folder)")
    ap.add_argument("--bins", type=int, default=4, help="size bins (quantiles)")
    ap.add_argument("--out", default=str(RESULTS / "prior_calibration.json"))
    args = ap.parse_args(argv)
    ds, models = load_kaggle(args.data), load_models(args.data)
    res = read_detections(args.detections)
    znear = RefineConfig().raster.znear
    resid, sizes = [], []
    for iid, im in res.items():
        labels = ds.labels[iid]
        matched = match_ground_truth(ds, iid, im)
        idx, cars = refinable_cars(im, models)
        keep = [k for k, j in enumerate(idx) if matched[j] is not None]
        if not keep:
            continue
        cars = [cars[k] for k in keep]
        s = image_sizes(cars, im.intrinsics, znear=znear)
        t_true = np.stack([labels[matched[idx[k]]].translation for k in keep])
        resid.append(q_residuals(im.intrinsics, s, np.stack([c.t for c in cars]), t_true))
        sizes.append(s)
    r, s = np.concatenate(resid), np.concatenate(sizes)
    cal = fit_calibration(r, s, args.bins)
    out = Path(args.out)
    cal.save(out)
    bounds = [0.0, *cal.edges, float("inf")]
    lines = ["# Translation prior, measured", "",
             f"Command: `python experiments/calibrate_prior.py --data {args.data} "
             f"--detections {args.detections}`", "",
             f"{len(r)} detections matched to a labelled car. Robust sigma (1.4826 x median "
             "|error|) of the error in q = (u_c / S, v_c / S, ln z), per car size S (px); the "
             "refiner's default prior_sigma is (0.1, 0.1, 0.07).", "",
             "| size S (px) | cars | sigma u_c / S | sigma v_c / S | sigma ln z |",
             "|---|---|---|---|---|"]
    for k, (sig, n) in enumerate(zip(cal.sigma, cal.counts, strict=True)):
        lines.append(f"| {bounds[k]:.0f} - {bounds[k + 1]:.0f} | {n} | {sig[0]:.3f} | "
                     f"{sig[1]:.3f} | {sig[2]:.3f} |")
    atomic_write_text(out.with_suffix(".md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
