"""The ``nmr6d`` command line: one sub-command per pipeline stage.

Each stage module exposes ``register(subparsers)``, which adds its sub-parser and sets
``func(args) -> int`` on it. Only the invoked command's module is imported (``nmr6d --help``
imports no stage, so neither torch nor Warp; a command's ``--help`` imports torch or Warp
only where its options need them, i.e. nowhere), and every command shares one error path
(:mod:`nmr6d.errors`): a user's mistake is one line on stderr and exit code 2, a parse error
too (:class:`nmr6d.cliargs.Parser`).

Conventions: ``nmr6d --version``; ``python -m nmr6d`` is ``nmr6d``; bare ``nmr6d`` prints the
help on stderr with exit code 2 (no command given is a usage error); ``-v`` and ``--debug`` go
before or after the command; exit codes 0 (done), 2 (a usage error: nothing or only what was
finished is written), 130 (interrupted).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback

from nmr6d import __version__
from nmr6d.cliargs import Parser, add_common
from nmr6d.errors import EXIT_USAGE, is_user_error, user_message

# command -> (module, one-line help), in the order --help lists them.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("nmr6d.demo", "refine one built-in car's translation and show the result"),
    "synth": ("nmr6d.synth.cli", "write a synthetic Kaggle-format data set"),
    "prepare": ("nmr6d.prepare", "render instance masks of a real Kaggle / ApolloScape set"),
    "train": ("nmr6d.train.cli", "train the dual-heads detector on a Kaggle-format folder"),
    "train-identity": ("nmr6d.train.identity_cli", "train an identity (sub-class) head on "
                       "a trained detector"),
    "predict": ("nmr6d.predict_cli", "detect cars with a trained detector"),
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
    parser = Parser(
        prog="nmr6d",
        description="Neural Mesh Refiner: 6-DoF car pose refinement by differentiable "
        "silhouette rendering (Warp kernels on the CPU).",
        epilog="'nmr6d COMMAND --help' shows a command's options. Exit codes: 0 done, 2 a "
        "usage error (one line on stderr), 130 interrupted.")
    parser.add_argument("--version", action="version", version=f"nmr6d {__version__}")
    add_common(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    want = None if argv is None else _command(argv)
    for name, (module, help_) in COMMANDS.items():
        if argv is None or name == want:
            importlib.import_module(module).register(sub)
            add_common(sub.choices[name])
        else:  # listed in --help, parsed only when invoked (then its module is loaded)
            sub.add_parser(name, help=help_)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    if not argv:  # bare ``nmr6d``: what it can do, as a usage error
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    args, extra = parser.parse_known_args(argv)
    if extra:  # said by the command's parser: "nmr6d run: error: unrecognized arguments: ..."
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        sub.choices[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    if args.verbose:
        os.environ["NMR6D_VERBOSE"] = "1"
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"nmr6d {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout closed by the reader (e.g. ``| head``)
        return 0
    except Exception as e:
        if not is_user_error(e):
            raise  # a bug: its traceback
        if args.debug or os.environ.get("NMR6D_DEBUG"):
            traceback.print_exc()
        print(f"nmr6d {args.command}: error: {user_message(e)}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
