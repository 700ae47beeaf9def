"""``nmr6d eval``: A3DP-Abs and A3DP-Rel of a prediction set against ground truth.

Usage::

    nmr6d eval [--data DIR] --gt train.csv|apollo_gt_dir --pred submission.csv|results_dir \\
               [--metric abs|rel|both] [--sim-mat F] [--official] [--json OUT]

Inputs (:mod:`nmr6d.formats`): a ``.csv`` ground truth is read as Kaggle ``train.csv``
(``model_id a b c x y z`` per car), a ``.csv`` prediction file as a Kaggle submission
(``a b c x y z confidence`` per car); a folder on either side is an ApolloScape folder of
``<ImageId>.json`` (``car_id``, ``pose``, ``area``, ``score``).

* A3DP-Abs needs the car model of every prediction, which a Kaggle submission does not carry:
  pass ApolloScape-format predictions for ``--metric abs|both``. It also needs the 79 x 79 shape
  similarity matrix, ``--sim-mat`` (``.npy`` or whitespace-separated text, e.g. ApolloScape's
  ``sim_mat.txt``), indexed ``sim_mat[pred_id, gt_id]``, or ``--data DIR``: the matrix of
  ``DIR/car_models_json`` (computed once, then cached, :mod:`nmr6d.similarity`).
  AP/AR for small / medium / large cars need every car's mask ``area`` (full-resolution px).
  A ``train.csv`` has none; with ``--data DIR`` they are counted from ``DIR/train_instances``
  (pixels at the data resolution times ``frame_scale ** -2``, the scale of the folder's camera
  against the Kaggle frame). When some car still has none, those six values are n/a.
* ``--data DIR`` alone makes ``--gt`` default to ``DIR/train.csv``. A folder holding
  ApolloScape's own ``DIR/sim_mat.txt`` is scored with that matrix (validated: 79 x 79,
  symmetric, diagonal 1, values in [0, 1]); ``--sim-mat F`` overrides both. Which matrix was
  used is said on stderr and recorded in the ``--json`` output (``sim_mat``).
* Ground truth is told from predictions by content (:mod:`nmr6d.kinds`): a swapped
  ``--gt`` / ``--pred`` (or predictions given as ground truth, or the reverse) is refused with
  one line saying which is which.
* ``--pred`` may also be an nmr6d detections file or stage folder (its cars with model ids
  and areas); with ``--data`` it must be of that folder's images (:mod:`nmr6d.provenance`).
* ``--official`` reproduces the official ApolloScape evaluator's rotation distance: poses cast
  to float32 first and no clip of the acos argument (``--official-acos``: the missing clip
  alone, in float64).
* Every prediction image must be a ground-truth image (else exit 2); a ground-truth image
  without predictions counts as all missed; no predictions at all is a warning.

Errors (missing file, malformed row, unknown image, bad similarity matrix) print one message
naming the file / line / field on stderr and return exit code 2 (:mod:`nmr6d.errors`).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nmr6d.errors import UsageError
from nmr6d.formats import (
    PoseTable,
    atomic_write_text,
    read_apollo_dir,
    read_submission_csv,
    read_train_csv,
)
from nmr6d.kinds import GT, PRED, sniff
from nmr6d.metrics import evaluate_abs, evaluate_rel
from nmr6d.metrics.simmat import read_sim_mat


class EvalError(UsageError):
    """A user-facing error of ``nmr6d eval`` (exit code 2)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the ``eval`` options to ``p``."""
    p.add_argument("--data", type=Path, default=None, metavar="DIR",
                   help="Kaggle-format folder: similarity matrix from DIR/car_models_json, "
                        "ground-truth areas from DIR/train_instances, --gt default "
                        "DIR/train.csv")
    p.add_argument("--gt", type=Path, default=None,
                   help="ground truth: Kaggle train.csv or an ApolloScape folder of "
                        "<ImageId>.json (default with --data: DIR/train.csv)")
    p.add_argument("--pred", required=True, type=Path,
                   help="predictions: Kaggle submission .csv or an ApolloScape results folder")
    p.add_argument("--metric", choices=("abs", "rel", "both"), default=None,
                   help="A3DP-Abs (ApolloScape), A3DP-Rel (Kaggle) or both (default: both, "
                        "A3DP-Abs left out with a note where the inputs cannot give it)")
    p.add_argument("--sim-mat", type=Path, default=None,
                   help="79x79 shape similarity matrix (.npy or text); abs needs it or --data")
    p.add_argument("--official", action="store_true",
                   help="A3DP-Abs rotation distance exactly as the official ApolloScape code: "
                        "poses cast to float32, acos argument not clipped (so copies of a "
                        "rotation 2 pi apart can give NaN, i.e. no match)")
    p.add_argument("--official-acos", action="store_true",
                   help="only the missing clip, in float64 (identical rotations written with "
                        "+pi and -pi then never match)")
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


def _check_roles(gt_path: Path, pred_path: Path) -> None:
    """Refuse predictions given as ground truth, ground truth given as predictions, or both
    swapped: one line saying what each file is (:func:`nmr6d.kinds.sniff`)."""
    if not (gt_path.exists() and pred_path.exists()):
        return  # the reader names the missing one
    g, p = sniff(gt_path), sniff(pred_path)
    if not (g.readable and p.readable):
        return  # a malformed file: its reader names the file and line first
    if g.role == PRED and p.role == GT:
        raise EvalError(f"--gt and --pred are swapped: --gt {gt_path} is predictions "
                        f"({g.what}) and --pred {pred_path} is ground truth ({p.what}); pass "
                        f"--gt {pred_path} --pred {gt_path}")
    if g.role == PRED:
        raise EvalError(f"--gt {gt_path} is predictions, not ground truth: {g.what}")
    if p.role == GT:
        raise EvalError(f"--pred {pred_path} is ground truth, not predictions: {p.what}")


def _detections_file(path: Path) -> Path | None:
    """The nmr6d detections file that ``path`` is or holds, else None."""
    from nmr6d.detections import DETECTIONS_NAME

    f = path / DETECTIONS_NAME if path.is_dir() else path
    if f.is_file() and f.suffix.lower() == ".json" and sniff(f).role == PRED:
        return f
    return None


def _load_detections(f: Path, data: Path | None) -> PoseTable:
    from nmr6d import provenance
    from nmr6d.detections import read_detections_doc, to_submission

    images, meta = read_detections_doc(f)
    if data is not None:
        provenance.check(images, f, data, meta)
    return PoseTable(to_submission(images))


def _load(path: Path, role: str, data: Path | None = None) -> PoseTable:
    if not path.exists():
        raise EvalError(f"{role} not found: {path}")
    dets = _detections_file(path) if role == "predictions" else None
    if dets is not None:
        return _load_detections(dets, data)
    if path.is_dir():
        return read_apollo_dir(path)
    if path.suffix.lower() != ".csv":
        raise EvalError(f"{role} {path}: expected a .csv file or an ApolloScape folder of "
                        "<ImageId>.json files")
    return read_train_csv(path) if role == "ground truth" else read_submission_csv(path)


def load_sim_mat(path: Path) -> np.ndarray:
    """Read a 79 x 79 shape similarity matrix from ``.npy`` or whitespace-separated text,
    validated (:func:`nmr6d.metrics.simmat.read_sim_mat`: errors name the file and line)."""
    if not path.exists():
        raise EvalError(f"similarity matrix not found: {path}")
    return read_sim_mat(path)


def _say_sim_mat(source: dict[str, str]) -> None:
    how = {"option": "--sim-mat", "file": "the data folder's own (ApolloScape's) file",
           "computed": "computed from the meshes (nmr6d.similarity)"}[source["source"]]
    print(f"nmr6d eval: similarity matrix: {source['path']} ({how})", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Run ``nmr6d eval`` on parsed arguments; returns 0. Mistakes raise :class:`EvalError` /
    ValueError / OSError naming the file, which ``nmr6d.cli`` prints as one line (exit 2)."""
    if args.json is not None:  # never over an input, and writable: checked before any work
        from nmr6d.outdir import check_file_out

        check_file_out(args.json, {"gt": args.gt, "pred": args.pred, "data": args.data,
                                   "sim_mat": args.sim_mat}, flag="--json")
    report = _run(args)
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
    return 0


def _run(args: argparse.Namespace) -> dict[str, Any]:
    metric = args.metric or "both"
    want_abs = metric in ("abs", "both")
    want_rel = metric in ("rel", "both")
    data = args.data
    if data is not None and not data.is_dir():
        raise EvalError(f"--data {data}: no such folder")
    gt_path = args.gt if args.gt is not None else (data / "train.csv" if data else None)
    if gt_path is None:
        raise EvalError("--gt is required (or --data DIR, whose train.csv is the default)")
    sim_mat, sim_source = None, None
    if want_abs:
        if args.sim_mat is not None:
            sim_mat = load_sim_mat(args.sim_mat)
            sim_source = {"source": "option", "path": str(args.sim_mat)}
        elif data is not None:
            from nmr6d.similarity import data_similarity

            sim_mat, sim_source = data_similarity(data)
        elif args.metric is None:  # the default asked for both: the one it can give
            want_abs = False
            print("nmr6d eval: note: A3DP-Abs left out: it needs --data DIR or --sim-mat F "
                  "(--metric abs asks for it)", file=sys.stderr)
        else:
            raise EvalError(
                "A3DP-Abs needs the 79x79 shape similarity matrix: --data DIR (computed from "
                "DIR/car_models_json and cached) or --sim-mat F (.npy or text, e.g. "
                "ApolloScape's sim_mat.txt). Use --metric rel to evaluate without it.")
    _check_roles(gt_path, args.pred)
    gt = _load(gt_path, "ground truth")
    pred = _load(args.pred, "predictions", data)
    if not any(pred.values()):
        print(f"nmr6d eval: warning: {args.pred} holds no predictions "
              f"({'no <ImageId>.json file' if not pred else 'no car'}); every ground-truth car "
              "counts as missed", file=sys.stderr)
    unknown = sorted(set(pred) - set(gt))
    if unknown:
        shown = ", ".join(unknown[:5]) + (", ..." if len(unknown) > 5 else "")
        raise EvalError(f"{len(unknown)} prediction image(s) of {args.pred} are not in the "
                        f"ground truth {gt_path}: {shown}")
    if want_abs and args.metric is None and any(
            c.model_id is None for cars in pred.values() for c in cars):
        want_abs, sim_source = False, None
        print(f"nmr6d eval: note: A3DP-Abs left out: {args.pred} has no car model ids (a "
              "Kaggle submission); pass an ApolloScape results folder for it", file=sys.stderr)
    report: dict[str, Any] = {"gt": str(gt_path), "pred": str(args.pred)}
    if sim_source is not None:
        _say_sim_mat(sim_source)
        report["sim_mat"] = sim_source
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # absurd poses: no match
        if want_abs:
            report["abs"] = {**_abs(args, data, gt, pred, sim_mat), "sim_mat": sim_source}
        if want_rel:
            if want_abs:
                print()
            res_rel = evaluate_rel(gt, pred)
            print(res_rel.table())
            report["rel"] = res_rel.to_dict()
    return report


def _abs(args: argparse.Namespace, data: Path | None, gt: PoseTable, pred: PoseTable,
         sim_mat: np.ndarray) -> dict[str, Any]:
    no_model = [i for i, cars in pred.items() if any(c.model_id is None for c in cars)]
    if no_model:
        raise EvalError(
            f"A3DP-Abs needs the car model of every prediction, and {args.pred} has none "
            f"(image {no_model[0]}): Kaggle submission rows carry no model id; pass an "
            "ApolloScape results folder (<ImageId>.json with car_id, pose, area, score)")
    if data is not None:
        from nmr6d.data import gt_areas_from_instances

        gt_areas_from_instances(data, gt)
    missing = any(c.area is None for t in (gt, pred) for cars in t.values() for c in cars)
    if missing:
        print("nmr6d eval: note: some cars have no mask area; AP/AR small/medium/large are "
              "not computed (ApolloScape-format files with 'area', or --data DIR with "
              "train_instances/, provide them)", file=sys.stderr)
    res = evaluate_abs(gt, pred, sim_mat, official_acos=args.official or args.official_acos,
                       official_float32=args.official, require_area=not missing)
    print(res.table())
    return res.to_dict()


def main(argv: Sequence[str] | None = None) -> int:
    """Standalone entry point: ``python -m nmr6d.evaluate --gt ... --pred ...`` (the same
    error path as ``nmr6d eval``)."""
    from nmr6d.cli import main as cli_main

    return cli_main(["eval", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
