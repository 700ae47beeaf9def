"""The ``nmr6d`` command line: one sub-command per pipeline stage.

Each stage module exposes ``register(subparsers)``, which adds its sub-parser and sets
``func(args) -> int`` on it. Importing a stage happens only when the CLI is built.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Stage modules, in the order --help lists them.
STAGES = [
    "nmr6d.demo",  # demo: refine one built-in car
    "nmr6d.synth",  # synth: synthetic Kaggle-format scenes
    "nmr6d.train",  # train: the Dual Heads detector
    "nmr6d.predict",  # predict: detections + Kaggle submission
    "nmr6d.evaluate",  # eval: A3DP-Abs / A3DP-Rel
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nmr6d",
        description="Neural Mesh Refiner: 6-DoF car pose refinement by differentiable "
        "silhouette rendering (Warp kernels on the CPU).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name in STAGES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
