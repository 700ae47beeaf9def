"""``nmr6d eval``: A3DP-Abs and A3DP-Rel of a prediction set against ground truth.

Usage::

    nmr6d eval --gt train.csv|apollo_gt_dir --pred submission.csv|results_dir \\
               --metric abs|rel|both [--sim-mat F] [--official-acos] [--json OUT]

Inputs (:mod:`nmr6d.formats`): a ``.csv`` ground truth is read as Kaggle ``train.csv``
(``model_id a b c x y z`` per car), a ``.csv`` prediction file as a Kaggle submission
(``a b c x y z confidence`` per car); a folder on either side is an ApolloScape folder of
``<ImageId>.json`` (``car_id``, ``pose``, ``area``, ``score``).

* A3DP-Abs needs the car model of every prediction, which a Kaggle submission does not carry:
  pass ApolloScape-format predictions for ``--metric abs|both``. It also needs the 79 x 79 shape
  similarity matrix, ``--sim-mat`` (``.npy`` or whitespace-separated text, e.g. ApolloScape's
  ``sim_mat.txt``), indexed ``sim_mat[pred_id, gt_id]``. AP/AR for small / medium / large cars
  need every car's mask ``area``; when some car has none (a ``train.csv`` ground truth never
  has), those six values are reported as n/a and the rest is computed.
* Every prediction image must be a ground-truth image (else exit 2); a ground-truth image
  without predictions counts as all missed.

Errors (missing file, malformed row, unknown image, bad similarity matrix) print one message
naming the file / line / field on stderr and return exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nmr6d.formats import (
    N_CAR_MODELS,
    PoseTable,
    atomic_write_text,
    read_apollo_dir,
    read_submission_csv,
    read_train_csv,
)
from nmr6d.metrics import check_sim_mat, evaluate_abs, evaluate_rel

EXIT_ERROR = 2


class EvalError(Exception):
    """A user-facing error of ``nmr6d eval`` (exit code 2)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the ``eval`` options to ``p``."""
    p.add_argument("--gt", required=True, type=Path,
                   help="ground truth: Kaggle train.csv or an ApolloScape folder of <ImageId>.json")
    p.add_argument("--pred", required=True, type=Path,
                   help="predictions: Kaggle submission .csv or an ApolloScape results folder")
    p.add_argument("--metric", choices=("abs", "rel", "both"), required=True,
                   help="A3DP-Abs (ApolloScape), A3DP-Rel (Kaggle) or both")
    p.add_argument("--sim-mat", type=Path, default=None,
                   help="79x79 shape similarity matrix (.npy or text), required for abs")
    p.add_argument("--official-acos", action="store_true",
                   help="A3DP-Abs rotation distance exactly as the official code (no clip of "
                        "the acos argument: NaN, i.e. no match, for some +pi/-pi pairs)")
    p.add_argument("--json", type=Path, default=None, metavar="OUT",
                   help="also write the results as JSON to OUT")


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``eval`` sub-command to an ``argparse`` subparsers object.

    The parsed namespace gets ``func=run``; ``args.func(args)`` returns the exit code.
    """
    p = subparsers.add_parser(
        "eval", help="A3DP-Abs / A3DP-Rel of predictions against ground truth",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=run)
    return p


def _load(path: Path, role: str) -> PoseTable:
    if not path.exists():
        raise EvalError(f"{role} not found: {path}")
    if path.is_dir():
        return read_apollo_dir(path)
    if path.suffix.lower() != ".csv":
        raise EvalError(f"{role} {path}: expected a .csv file or an ApolloScape folder of "
                        "<ImageId>.json files")
    return read_train_csv(path) if role == "ground truth" else read_submission_csv(path)


def load_sim_mat(path: Path) -> np.ndarray:
    """Read a 79 x 79 shape similarity matrix from ``.npy`` or whitespace-separated text."""
    if not path.exists():
        raise EvalError(f"similarity matrix not found: {path}")
    try:
        m = np.load(path) if path.suffix.lower() == ".npy" else np.loadtxt(path, ndmin=2)
    except (ValueError, OSError) as e:
        raise EvalError(f"{path}: cannot read a similarity matrix ({e})") from None
    try:
        return check_sim_mat(m)
    except ValueError as e:
        raise EvalError(f"{path}: {e} ({N_CAR_MODELS}x{N_CAR_MODELS} expected)") from None


def run(args: argparse.Namespace) -> int:
    """Run ``nmr6d eval`` on parsed arguments; returns the exit code (0 ok, 2 error)."""
    try:
        report = _run(args)
    except BrokenPipeError:  # stdout closed by the reader (e.g. ``| head``)
        return 0
    except (EvalError, ValueError, OSError) as e:
        print(f"nmr6d eval: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    if args.json is not None:
        try:
            atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
        except OSError as e:
            print(f"nmr6d eval: error: cannot write {args.json}: {e}", file=sys.stderr)
            return EXIT_ERROR
    return 0


def _run(args: argparse.Namespace) -> dict[str, Any]:
    want_abs = args.metric in ("abs", "both")
    want_rel = args.metric in ("rel", "both")
    sim_mat = None
    if want_abs:
        if args.sim_mat is None:
            raise EvalError(
                "A3DP-Abs needs the 79x79 shape similarity matrix (--sim-mat F, .npy or text; "
                "sim_mat[pred_id, gt_id] = mean silhouette IoU of the two car models over 10 "
                "views, ApolloScape's sim_mat.txt; an nmr6d module will compute it). "
                "Use --metric rel to evaluate without it.")
        sim_mat = load_sim_mat(args.sim_mat)
    gt = _load(args.gt, "ground truth")
    pred = _load(args.pred, "predictions")
    unknown = sorted(set(pred) - set(gt))
    if unknown:
        shown = ", ".join(unknown[:5]) + (", ..." if len(unknown) > 5 else "")
        raise EvalError(f"{len(unknown)} prediction image(s) of {args.pred} are not in the "
                        f"ground truth {args.gt}: {shown}")
    report: dict[str, Any] = {"gt": str(args.gt), "pred": str(args.pred)}
    if want_abs:
        no_model = [i for i, cars in pred.items() if any(c.model_id is None for c in cars)]
        if no_model:
            raise EvalError(
                f"A3DP-Abs needs the car model of every prediction, and {args.pred} has none "
                f"(image {no_model[0]}): Kaggle submission rows carry no model id; pass an "
                "ApolloScape results folder (<ImageId>.json with car_id, pose, area, score)")
        missing = any(c.area is None for t in (gt, pred) for cars in t.values() for c in cars)
        if missing:
            print("nmr6d eval: note: some cars have no mask area; AP/AR small/medium/large are "
                  "not computed (ApolloScape-format files with 'area' provide them)",
                  file=sys.stderr)
        res = evaluate_abs(gt, pred, sim_mat, official_acos=args.official_acos,
                           require_area=not missing)
        print(res.table())
        report["abs"] = res.to_dict()
    if want_rel:
        if want_abs:
            print()
        res_rel = evaluate_rel(gt, pred)
        print(res_rel.table())
        report["rel"] = res_rel.to_dict()
    return report


def main(argv: Sequence[str] | None = None) -> int:
    """Standalone entry point: ``python -m nmr6d.evaluate --gt ... --pred ...``."""
    p = argparse.ArgumentParser(prog="nmr6d eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run(p.parse_args(None if argv is None else list(argv)))


if __name__ == "__main__":
    sys.exit(main())
