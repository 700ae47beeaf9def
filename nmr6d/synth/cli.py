"""The ``nmr6d synth`` command: its options and the call of :func:`.dataset.generate_dataset`.
Light to import (argparse only), so ``nmr6d synth --help`` loads neither Warp nor trimesh."""

from __future__ import annotations

import argparse

from nmr6d.cliargs import Parser, add_progress, float_in, nonneg_int, positive_int

N_MODELS = 79  # ids 0..78 of the ApolloScape / Kaggle corpus


def _parse_ids(text: str) -> list[int] | None:
    if text == "kaggle":
        return None
    if text == "all":
        return list(range(N_MODELS))
    try:
        ids = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'kaggle', 'all' or a comma list of ids, "
                                         f"got {text!r}") from None
    bad = [i for i in ids if not 0 <= i < N_MODELS]
    if bad or not ids:
        raise argparse.ArgumentTypeError(f"model ids are 0..{N_MODELS - 1}, got {text!r}")
    return ids


def _run(args: argparse.Namespace) -> int:
    from nmr6d.corpus import load_corpus

    from .dataset import generate_dataset

    models = load_corpus(args.corpus) if args.corpus else None
    generate_dataset(args.out, args.images, args.seed, args.scale, models=models,
                     model_ids=args.models, progress=args.progress, threads=args.threads,
                     n_test=args.test_images)
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``synth`` sub-command (sets ``func``)."""
    p = subparsers.add_parser(
        "synth", help="write a synthetic Kaggle-format data set",
        description="Write (or resume) a synthetic Kaggle PKU/Baidu-format folder: train.csv, "
                    "train_images, train_masks, car_models_json, camera, plus train_instances "
                    "(uint16 PNG) and train_meta (JSON) extras.")
    p.add_argument("--out", required=True, help="output folder (a rerun resumes it)")
    p.add_argument("--images", type=positive_int, required=True, help="number of images")
    p.add_argument("--test-images", type=nonneg_int, default=0,
                   help="also write a test part (test_images/, no labels) of this many images "
                        "(default 0)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="data-set seed (default 0)")
    p.add_argument("--scale", type=float_in(0.0, 1.0, lo_open=True), default=0.25,
                   help="scale of the 3384x2710 Kaggle frame, in (0, 1] (default 0.25: "
                        "846x678)")
    p.add_argument("--models", type=_parse_ids, default=None,
                   help="model ids to draw from: 'kaggle' (default, the 34 Kaggle train ids), "
                        "'all' or a comma list")
    p.add_argument("--corpus", default=None,
                   help="folder of Kaggle car JSON models (default: the built-in corpus)")
    p.add_argument("--threads", type=positive_int, default=1,
                   help="rasteriser threads (default 1)")
    add_progress(p)
    p.set_defaults(func=_run)
    return p


def main(argv: list[str] | None = None) -> int:
    """``nmr6d synth`` alone (the same parser)."""
    parser = Parser(prog="nmr6d")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["synth", *(argv or [])] if argv is not None else None)
    return int(args.func(args) or 0)


__all__ = ["main", "register"]
