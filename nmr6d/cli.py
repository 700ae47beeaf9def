"""The ``nmr6d`` command line: one sub-command per pipeline stage.

Each stage module exposes ``register(subparsers)``, which adds its sub-parser and sets
``func(args) -> int`` on it. Only the invoked command's module is imported (``nmr6d --help``
imports no stage, so neither torch nor Warp), and every command shares one error path
(:mod:`nmr6d.errors`): a user's mistake is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback

from nmr6d.errors import EXIT_USAGE, USER_ERRORS, user_message

# command -> (module, one-line help), in the order --help lists them.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("nmr6d.demo", "refine one built-in car's translation and show the result"),
    "synth": ("nmr6d.synth", "write a synthetic Kaggle-format data set"),
    "prepare": ("nmr6d.prepare", "render instance masks of a real Kaggle / ApolloScape set"),
    "train": ("nmr6d.train", "train the dual-heads detector on a Kaggle-format folder"),
    "predict": ("nmr6d.predict", "detect cars with a trained detector"),
    "refine": ("nmr6d.refine.cli", "GSI + NMR: refine detections' translations against "
               "their masks"),
    "ensemble": ("nmr6d.ensemble", "merge several models' detections (Geometric Weighted "
                 "Model Ensemble)"),
    "run": ("nmr6d.pipeline", "the whole pipeline: predict, GSI, NMR, GWME, outputs, metrics"),
    "eval": ("nmr6d.evaluate", "A3DP-Abs / A3DP-Rel of predictions against ground truth"),
}


def _command(argv: list[str]) -> str | None:
    """The sub-command named in ``argv`` (its first non-option word), if it is one of ours."""
    for a in argv:
        if not a.startswith("-"):
            return a if a in COMMANDS else None
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; the full sub-parser (and its module) only for the command in ``argv``
    (all commands' modules when ``argv`` is None)."""
    parser = argparse.ArgumentParser(
        prog="nmr6d",
        description="Neural Mesh Refiner: 6-DoF car pose refinement by differentiable "
        "silhouette rendering (Warp kernels on the CPU).")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="say more (e.g. which Warp device runs)")
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error (also NMR6D_DEBUG=1)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    want = None if argv is None else _command(argv)
    for name, (module, help_) in COMMANDS.items():
        if argv is None or name == want:
            importlib.import_module(module).register(sub)
        else:  # listed in --help, parsed only when invoked (then its module is loaded)
            sub.add_parser(name, help=help_)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(argv).parse_args(argv)
    if args.verbose:
        os.environ["NMR6D_VERBOSE"] = "1"
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"nmr6d {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout closed by the reader (e.g. ``| head``)
        return 0
    except USER_ERRORS as e:
        if args.debug or os.environ.get("NMR6D_DEBUG"):
            traceback.print_exc()
        print(f"nmr6d {args.command}: error: {user_message(e)}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
