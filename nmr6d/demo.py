"""``nmr6d demo``: the whole system on built-in data (no download).

Generates a fresh held-out synthetic set (``--images``, default 20, seed ``DEMO_SEED``, which
nothing else uses) and runs ``nmr6d run`` over it with the small pretrained detector shipped in
the package (``nmr6d/assets/``, how it was made: ``nmr6d/assets/README.md``): predict, GSI, NMR,
outputs, metrics; then writes one overlay per image in the manner of the paper's Fig. 5 and
prints the metrics table. ``--one-car`` instead refines a single car's translation and compares
the paper's SGD with our rprop (:mod:`nmr6d.demo_one_car`).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nmr6d.errors import DefaultsHelpFormatter

ASSETS = Path(__file__).resolve().parent / "assets"
DEMO_CHECKPOINT = ASSETS / "detector_demo.pt"
DEMO_SEED = 424242  # the demo's held-out set: used for nothing else
# the shipped detector's training set (experiments/make_demo_detector.py; the identity head's
# training and the identity diagnosis regenerate it): images and data seed
DEMO_TRAIN_IMAGES = 3000
DEMO_TRAIN_SEED = 7
DEMO_SCALE = 0.25


@dataclass
class PipelineDemo:
    """What the pipeline demo made: the data folder, the run's folder, its stages and
    metrics (``nmr6d.pipeline.run``), the overlay files and the wall time (s)."""

    data: Path
    run: Path
    stages: list[Any]
    metrics: dict[str, Any] | None
    overlays: list[Path]
    seconds: float


def run_pipeline_demo(out: Path = Path("demo_out"), images: int = 20, seed: int = DEMO_SEED,
                      ckpt: Path = DEMO_CHECKPOINT, workers: int = 2, progress: bool = True,
                      refine_config: Any = None) -> PipelineDemo:
    """Synthesize the held-out set, run the pipeline, write the overlays (see module docs)."""
    from nmr6d import synth
    from nmr6d.overlay import write_stage_overlays
    from nmr6d.pipeline import run

    tic = time.perf_counter()
    out = Path(out)
    data = synth.generate_dataset(out / "data", images, seed, DEMO_SCALE, progress=progress)
    stages, metrics = run(data, [ckpt], out / "run", refine_config=refine_config,
                          workers=workers, progress=progress)
    paths = write_stage_overlays(data, out / "run" / "predict_0", out / "run" / "refine_0",
                                 out / "overlays")
    return PipelineDemo(data, out / "run", stages, metrics, paths, time.perf_counter() - tic)


def _report(d: PipelineDemo) -> str:
    from nmr6d.overlay import legend
    from nmr6d.pipeline import metrics_table, timing_table

    lines = [f"data     : {d.data} ({len(d.overlays)} held-out synthetic images)",
             f"outputs  : {d.run}/<stage>/ (detections.json, submission.csv, results/)", "",
             timing_table(d.stages), ""]
    if d.metrics is not None:
        lines += [metrics_table(d.metrics, d.stages), ""]
    lines += [f"overlays : {d.overlays[0].parent}/<ImageId>.png ({legend()})" if d.overlays
              else "overlays : none", f"wall time: {d.seconds:.0f} s"]
    return "\n".join(lines)


def register(sub: argparse._SubParsersAction) -> None:
    from nmr6d.cliargs import add_progress, nonneg_int, positive_int
    from nmr6d.demo_one_car import add_arguments

    p = sub.add_parser("demo", help="the whole pipeline on built-in data (--one-car: one car)",
                       description=__doc__.split("\n\n")[1],
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("--one-car", action="store_true",
                   help="refine one car's translation instead (SGD vs rprop)")
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder")
    p.add_argument("--images", type=positive_int, default=20, help="held-out synthetic images")
    p.add_argument("--seed", type=nonneg_int, default=None,
                   help=f"data seed (default {DEMO_SEED}; --one-car: 0)")
    p.add_argument("--ckpt", type=Path, default=DEMO_CHECKPOINT, help="detector checkpoint")
    p.add_argument("--workers", type=positive_int, default=2,
                   help="processes for the per-image work")
    add_progress(p)
    add_arguments(p)
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    if args.one_car:
        from nmr6d.demo_one_car import main

        return main(args)
    d = run_pipeline_demo(args.out, args.images, DEMO_SEED if args.seed is None else args.seed,
                          args.ckpt, args.workers, args.progress)
    print(_report(d))
    return 0


__all__ = ["DEMO_CHECKPOINT", "DEMO_SEED", "PipelineDemo", "register", "run_pipeline_demo"]
