"""The ``nmr6d`` command line: one sub-command per pipeline stage.

Each stage module exposes ``register(subparsers)``, which adds its sub-parser and sets
``func(args) -> int`` on it. Importing a stage happens only when the CLI is built.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# (module, what it adds), in the order they are listed in --help.
STAGES = [
    "nmr6d.demo",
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
