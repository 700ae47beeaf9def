"""Train the dual-heads detector on a synthetic set and measure it on a held-out split.

    python experiments/train_detector.py --data /tmp/nmr6d_det/synth2000 --images 2000 \
        --out /tmp/nmr6d_det/ckpt --epochs 4 --lr 1.5e-3

Generates the synthetic Kaggle-format set first when ``--data`` has none (``nmr6d.synth``,
quarter scale), trains with :func:`nmr6d.train.train` on the seeded ``1 - val_fraction`` part
(resuming an existing checkpoint), predicts the held-out part and writes
``experiments/results/detector_quality.md`` (+ ``.json`` and the weight plot
``detector_weights.png``). A run continued in a second part (e.g. a resume with a larger
``--epochs``) is reported per part with ``--part LAST_STEP:THREADS`` (repeat, in order).

The metrics are described in :mod:`nmr6d.study.detector_quality`, which computes them;
:mod:`nmr6d.study.detector_report` writes the report.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import torch

from nmr6d.data import load_kaggle
from nmr6d.study.detector_quality import assess
from nmr6d.study.detector_report import quality_markdown
from nmr6d.synth import generate_dataset
from nmr6d.train import TrainConfig, train

RESULTS = Path(__file__).resolve().parent / "results"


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
    ap.add_argument("--dims-head", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--shape-weight", type=float, default=None)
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
        generate_dataset(data, args.images, seed=args.data_seed, scale=0.25)
    ds = load_kaggle(data)
    cfg = TrainConfig(data=str(data), out=args.out, epochs=args.epochs, seed=args.seed,
                      batch_size=args.batch_size, lr=args.lr, val_fraction=args.val_fraction,
                      bayesian=not args.fixed_weights, max_steps=args.max_steps,
                      threads=args.threads, dims_head=args.dims_head,
                      shape_weight=args.shape_weight)
    if not args.eval_only:
        train(cfg)
    info = assess(ds, data, args.out, data_seed=args.data_seed, val_fraction=args.val_fraction,
                  seed=args.seed, score_threshold=args.score_threshold,
                  min_visible=args.min_visible, batch_size=args.batch_size, lr=args.lr,
                  bayesian=not args.fixed_weights, threads=args.threads, parts=args.part,
                  notes=args.note, test_data=args.test_data)
    RESULTS.mkdir(parents=True, exist_ok=True)
    report = Path(args.report)
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text(quality_markdown(info))
    report.with_suffix(".json").write_text(json.dumps(info, indent=1) + "\n")
    png = Path(args.out) / "weights.png"
    if png.is_file():
        shutil.copyfile(png, report.parent / "detector_weights.png")
    print(json.dumps(info["metrics"], indent=1))
    print(f"A3DP-Rel mAP: {info['a3dp_rel']}")
    print(f"A3DP-Abs: {json.dumps(info['a3dp_abs'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
