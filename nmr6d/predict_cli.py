"""The ``nmr6d predict`` command line: its options and its run. Kept apart from
:mod:`nmr6d.predict` so that ``nmr6d predict --help`` imports neither numpy's users nor torch:
the stage is imported when the command runs."""

from __future__ import annotations

import argparse


def _run(args: argparse.Namespace) -> int:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    from nmr6d.detections import outputs_line
    from nmr6d.predict import predict

    res = predict(args.data, args.ckpt, args.out, part=args.part, split=args.split,
                  score_threshold=args.score_threshold, progress=args.progress,
                  workers=args.workers, ray=args.ray, input_scale=args.input_scale)
    print(outputs_line(res, args.out))
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``predict`` sub-command (sets ``func``)."""
    from nmr6d.cliargs import (
        add_parallel_arguments,
        add_progress,
        positive_float,
        positive_int,
        probability,
    )
    from nmr6d.errors import DefaultsHelpFormatter

    p = subparsers.add_parser(
        "predict", help="detect cars with a trained detector",
        description="Run the dual-heads detector on a Kaggle-format folder; write a Kaggle "
                    "submission CSV and detections.json (boxes, scores, RLE masks, model ids, "
                    "poses) for the refiner. Images at any scale of the camera frame are "
                    "resized to the resolution the checkpoint was trained at (and cropped as "
                    "it was); outputs are in the folder's own frame.",
        formatter_class=DefaultsHelpFormatter)
    p.add_argument("--data", required=True, help="Kaggle-format folder")
    p.add_argument("--ckpt", required=True, help="checkpoint file or folder (its last.pt)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--part", choices=("train", "test"), default="train",
                   help="which images: train_images or test_images")
    p.add_argument("--split", choices=("train", "val"), default=None,
                   help="only the training run's held-out (val) or trained-on images, on the "
                        "folder it was trained on (another folder is refused; default: all)")
    p.add_argument("--score-threshold", type=probability, default=None,
                   help="minimum detection score, 0 to 1 (default: the checkpoint's, 0.3)")
    p.add_argument("--input-scale", type=positive_float, default=None,
                   help="network px per image px (default: what brings the folder's images to "
                        "the resolution the checkpoint was trained at, e.g. 0.25 for "
                        "full-resolution frames with the shipped detector)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads")
    add_parallel_arguments(p)
    add_progress(p)
    p.set_defaults(func=_run)
    return p
