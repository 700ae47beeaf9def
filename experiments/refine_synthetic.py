"""The Neural 6-DoF Mesh Refiner and GSI on a synthetic validation set (issue section 3).

Run: ``nice -n 19 python experiments/refine_synthetic.py`` (defaults: 20 images, about 6-8
minutes on 2 busy cores; ``--images N`` for more, ``--quick`` for a smoke run). Prints markdown
tables and the PASS/MISS lines of the targets and writes, atomically (temp file + os.replace),
``experiments/results/refine_synthetic.{md,json}``, ``refine_iou_curves.png`` and
``refine_overlays.png`` (``--out`` for another folder; ``--tag T`` names them
``refine_synthetic_T*``).

What it measures: on a synthetic Kaggle-format set whose cars start from regressor-like poses
(depth +-7 %, lateral and rotation errors) and carry ground-truth or detector-like degraded
masks, how far GSI and each refiner (the paper's SGD; ours: rprop / adam in image-aligned
coordinates, with occlusion, depth search and a translation prior) cut the translation and
rotation errors, the hard IoU, A3DP-Abs / A3DP-Rel, the time per car and image, and the
IoU-versus-iteration curves; and whether the three targets hold (one car in <= 100 ms, an
image of 10 cars in <= 0.5 s, the median relative translation error at least halved).

The work is done by :mod:`nmr6d.study` (:func:`nmr6d.study.experiment.run_study`); the
protocol, the pipelines and the ablations are described in ``docs/experiments.md``.
"""

from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path
from typing import Any

from nmr6d.fsutil import atomic_write_bytes, atomic_write_image
from nmr6d.study.config import StudyConfig
from nmr6d.study.experiment import run_study
from nmr6d.study.pipelines import PRIOR_WEIGHT
from nmr6d.study.records import error_text
from nmr6d.study.report import output_names, result_json, tables

RESULTS = Path(__file__).resolve().parent / "results"


def run_experiment(args: argparse.Namespace) -> dict[str, Any]:
    """Run the study with the parsed flags and save its tables, JSON and figures in
    ``args.out``; returns the result (with its ``markdown``)."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    study = StudyConfig(**{f.name: getattr(args, f.name) for f in fields(StudyConfig)})
    names = output_names(study.tag)
    result, figures = run_study(study)
    for key, img in figures.items():
        try:
            atomic_write_image(out / names[key], img)
        except Exception as e:  # noqa: BLE001
            result["errors"].append(f"plot_{key}: {error_text(e)}")
    md = tables(result)
    atomic_write_bytes(out / names["json"], result_json(result).encode("utf-8"))
    atomic_write_bytes(out / names["md"], md.encode("utf-8"))
    result["markdown"] = md
    return result


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--images", type=int, default=20, help="validation images (default 20)")
    p.add_argument("--data", default=None,
                   help="a synthetic Kaggle-format folder with train_instances (default: "
                        "generated into a temp folder)")
    p.add_argument("--data-seed", type=int, default=1001, help="synthetic set seed (1001)")
    p.add_argument("--scale", type=float, default=0.25, help="image scale (0.25)")
    p.add_argument("--seed", type=int, default=0, help="perturbation / degradation seed (0)")
    p.add_argument("--z-error", type=float, default=0.07, help="relative depth error (0.07)")
    p.add_argument("--lateral", type=float, default=0.02,
                   help="lateral error sd as a fraction of z (0.02)")
    p.add_argument("--rot-deg", type=float, default=3.0, help="rotation error, degrees (3)")
    p.add_argument("--mask-offset", type=float, default=0.04,
                   help="degraded masks: erosion/dilation, fraction of the long side (0.04)")
    p.add_argument("--mask-noise", type=float, default=0.04,
                   help="degraded masks: boundary noise, fraction of the long side (0.04)")
    p.add_argument("--iterations", type=int, default=20, help="refiner iterations (20)")
    p.add_argument("--stop-iou", type=float, default=0.95,
                   help="refiners stop once the hard IoU exceeds this (0.95, the paper's; "
                        "1: never; must lie in (0, 1])")
    p.add_argument("--prior-weight", type=float, default=PRIOR_WEIGHT,
                   help=f"translation prior weight of the *_p pipelines ({PRIOR_WEIGHT})")
    p.add_argument("--pipelines", default="", help="comma list (default all)")
    p.add_argument("--conditions", default="gt,degraded", help="gt,degraded")
    p.add_argument("--threads", type=int, default=1, help="rasteriser threads (1)")
    p.add_argument("--out", default=str(RESULTS), help="results folder")
    p.add_argument("--tag", default="",
                   help="name the outputs refine_synthetic_<tag>{.md,.json,_iou_curves.png,"
                        "_overlays.png} (for ablations)")
    p.add_argument("--no-bench", action="store_true", help="skip the timing benchmarks")
    p.add_argument("--bench-cars", type=int, default=8, help="cars for the 128^2 benchmark")
    p.add_argument("--bench-images", type=int, default=5, help="images for the 10-car timing")
    p.add_argument("--bench-iterations", type=int, default=20, help="iterations timed (20)")
    p.add_argument("--bench-reps", type=int, default=3, help="repeats per benchmark car (3)")
    p.add_argument("--overlay-cars", type=int, default=5, help="cars in the overlay figure")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: 2 images, 5 iterations, small benchmarks")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    if args.quick:
        args.images, args.iterations = 2, 5
        args.bench_cars, args.bench_images, args.bench_iterations, args.bench_reps = 1, 1, 5, 1
    result = run_experiment(args)
    print(result["markdown"])
    print("\n".join(result["targets_text"]))
    return result


if __name__ == "__main__":
    main()
