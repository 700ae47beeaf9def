"""The ``nmr6d train`` command: its options and the :class:`TrainConfig` they make.

Importing this module loads neither torch nor OpenCV, so ``nmr6d train --help`` stays light;
the training code loads when the command runs.
"""

from __future__ import annotations

import argparse
import json

from nmr6d.errors import DefaultsHelpFormatter

from .config import TrainConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    from nmr6d.cliargs import (
        add_progress,
        nonneg_int,
        open_fraction,
        positive_float,
        positive_int,
    )

    p.add_argument("--data", required=True,
                   help="Kaggle-format folder with train_instances/ (nmr6d synth, or nmr6d "
                        "prepare for a real download)")
    p.add_argument("--out", required=True, help="checkpoint folder (a rerun resumes it)")
    p.add_argument("--epochs", type=positive_int, default=1, help="passes over the training images")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of weights, data order, jitter")
    p.add_argument("--batch-size", type=positive_int, default=4, help="images per process and step")
    p.add_argument("--lr", type=positive_float, default=1e-3, help="peak learning rate (AdamW)")
    p.add_argument("--val-fraction", type=open_fraction, default=0.0,
                   help="hold out this seeded fraction of the images; scored at the end into "
                        "OUT/val_metrics.json")
    p.add_argument("--fixed-weights", action="store_true",
                   help="fixed loss weights 1, 8, 2 instead of the Bayesian ones (w/o BWL)")
    p.add_argument("--max-steps", type=positive_int, default=None,
                   help="train this many steps at most: shortens the lr schedule (default: "
                        "all epochs)")
    p.add_argument("--input-scale", type=positive_float, default=None,
                   help="network px per data-image px (default: the preset's, 1.0; e.g. 0.25 "
                        "for full-resolution 3384x2710 frames)")
    p.add_argument("--crop-top", type=open_fraction, default=None,
                   help="fraction of the image rows cut at the top (default: the preset's, "
                        "1480/2710 as the paper)")
    p.add_argument("--save-every", type=positive_int, default=200, help="steps between checkpoints")
    p.add_argument("--world-size", type=positive_int, default=1,
                   help="local processes for DistributedDataParallel")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch threads per process (default: torch's)")
    p.add_argument("--model", choices=("base", "tiny"), default="base",
                   help="model preset: base (~1.7 M parameters) or tiny (tests and smoke runs; "
                        "learns little)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="torch device (cuda: checked before any work)")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    add_progress(p)
    p.add_argument("--soft-labels", type=positive_float, default=None, metavar="TAU",
                   help="sub-class soft labels from the data's similarity matrix at "
                        "temperature TAU (e.g. 0.02; default: one-hot labels)")
    p.add_argument("--dims-head", action=argparse.BooleanOptionalAction, default=True,
                   help="train the car-dimensions head (width, height, length; the refine "
                        "stage scales each car's mesh to it)")
    p.add_argument("--shape-weight", type=positive_float, default=None, metavar="W",
                   help="hold the sub-class loss's weight at W while rotation and translation "
                        "keep the Bayesian weighting (default: all three learned)")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(data=args.data, out=args.out, epochs=args.epochs, seed=args.seed,
                       batch_size=args.batch_size, lr=args.lr, val_fraction=args.val_fraction,
                       bayesian=not args.fixed_weights, max_steps=args.max_steps,
                       save_every=args.save_every, world_size=args.world_size,
                       threads=args.threads, model=args.model, device=args.device,
                       restart=args.restart, progress=args.progress,
                       input_scale=args.input_scale, crop_top=args.crop_top,
                       soft_labels=args.soft_labels, dims_head=args.dims_head,
                       shape_weight=args.shape_weight)


def _run(args: argparse.Namespace) -> int:
    from .loop import train

    res = train(config_from_args(args))
    print(json.dumps(res))
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``train`` sub-command (sets ``func``)."""
    p = subparsers.add_parser(
        "train", help="train the dual-heads detector on a Kaggle-format folder",
        description="Train the Dual Heads Base Model (CenterNet detector + mask and 6-DoF RoI "
                    "heads, Bayesian loss weighting) on the CPU; resumes from --out/last.pt.",
        formatter_class=DefaultsHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=_run)
    return p
