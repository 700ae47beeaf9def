"""Time the whole pipeline per image and per stage, ``--workers 1`` beside ``--workers 2``.

    python experiments/bench_pipeline.py            # about 5 minutes on 2 cores
    python experiments/bench_pipeline.py --top-k 3  # each car's 3 most probable meshes
    python experiments/bench_pipeline.py --top-k 3 --mesh-choice screened

On a fresh quarter-scale synthetic set (``--images``, seed ``--data-seed``), with the detector
shipped in the package: ``nmr6d run`` (predict, GSI, NMR) from scratch, ``--passes`` times for
each worker count, each pass in a new output folder; then GWME over two refined outputs (the
ensemble stage's own cost: the same refined detections twice). Seconds per image per stage are
the per-image work (mean over images) and the stage's wall time over its images (start-up of
the worker processes and writing the outputs included); the whole pipeline's time per image is
the sum of the stages' wall times. Also the start-up of ``nmr6d --help`` and ``nmr6d eval
--help``. Tables: ``experiments/results/bench_pipeline.md`` / ``.json`` (``--top-k K``:
``bench_pipeline_topK``, ``_topK_screened``), with the CPU model, the load average before
and after, and every pass (the spread).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

import numpy as np

from nmr6d import synth
from nmr6d.demo import DEMO_CHECKPOINT
from nmr6d.refine.settings import MESH_CHOICES, default_config
from nmr6d.study.pipeline_bench import cpu_model, help_seconds, one_pass

RESULTS = Path(__file__).resolve().parent / "results"
TARGET_S, STRETCH_S, SPEEDUP, HELP_S = 0.5, 0.33, 1.8, 1.0
# issue 30 ("twice as fast"): the whole pipeline (--workers 2) and the refine stage's work on
# one process, seconds per image
FAST_PIPELINE_S, FAST_REFINE_S = 0.15, 0.20


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=40)
    ap.add_argument("--data-seed", type=int, default=5151)
    ap.add_argument("--passes", type=int, default=4,
                    help="timed passes per worker count (the first --workers 2 pass also starts "
                         "the worker processes)")
    ap.add_argument("--work", default="/tmp/nmr6d_bench_pipeline")
    ap.add_argument("--top-k", type=int, default=1,
                    help="sub-class meshes refined per car (the default settings otherwise)")
    ap.add_argument("--mesh-choice", choices=MESH_CHOICES, default="refined",
                    help="with --top-k > 1: refine every candidate, or the screened one")
    ap.add_argument("--out", default=None,
                    help="table path without suffix (default results/bench_pipeline, "
                         "results/bench_pipeline_top<K>[_screened] with --top-k K > 1)")
    args = ap.parse_args(argv)
    cfg = dataclasses.replace(default_config(), top_k=args.top_k, mesh_choice=args.mesh_choice)
    topk = "" if args.top_k == 1 else f"_top{args.top_k}" + (
        "_screened" if args.mesh_choice == "screened" else "")
    if args.out is None:
        args.out = str(RESULTS / f"bench_pipeline{topk}")
    work = Path(args.work)
    data = synth.generate_dataset(work / "data", args.images, args.data_seed, 0.25,
                                  progress=False)
    load0 = os.getloadavg()
    helps = {"nmr6d --help": help_seconds(["--help"]),
             "nmr6d eval --help": help_seconds(["eval", "--help"])}
    # a warm-up pass compiles / loads the kernels once, so every timed pass finds them cached
    one_pass(data, DEMO_CHECKPOINT, work / "warm", 1, args.images, cfg)
    passes: dict[int, list[dict]] = {1: [], 2: []}
    for p in range(args.passes):
        for w in (1, 2):
            passes[w].append(one_pass(data, DEMO_CHECKPOINT, work / f"w{w}_p{p}", w,
                                     args.images, cfg))
    load1 = os.getloadavg()

    def best(w: int, kind: str, key: str) -> float:
        return min(r[kind].get(key, float("nan")) for r in passes[w])

    lines = [f"# Pipeline speed: {args.images} quarter-scale synthetic images (seed "
             f"{args.data_seed}), the shipped detector, the default settings"
             + ("" if args.top_k == 1 else f" with --top-k {args.top_k} --mesh-choice "
                                           f"{args.mesh_choice}"), "",
             f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average before "
             f"{load0[0]:.2f}, after {load1[0]:.2f} (1 min); {args.passes} passes per worker "
             "count, best pass shown, every pass in the JSON.", "",
             "| stage | work s / image (w1) | wall s / image, --workers 1 | "
             "wall s / image, --workers 2 | speed-up |", "|---|---|---|---|---|"]
    for kind in ("predict", "gsi", "refine", "ensemble", "pipeline"):
        work1 = best(1, kind, "total") if kind in ("gsi", "refine") else best(1, kind, "work")
        w1, w2 = best(1, kind, "wall"), best(2, kind, "wall")
        lines.append(f"| {kind} | {'-' if np.isnan(work1) else f'{work1:.3f}'} | {w1:.3f} | "
                     f"{w2:.3f} | {w1 / w2:.2f}x |")
    pipe2 = best(2, "pipeline", "wall")
    refine1 = best(1, "refine", "total")
    speed = best(1, "pipeline", "wall") / pipe2
    spread = {w: [round(r["pipeline"]["wall"], 3) for r in passes[w]] for w in (1, 2)}
    lines += ["", f"Whole pipeline, one model (predict + GSI + NMR, writing included): "
              f"{pipe2:.3f} s per image with --workers 2 (passes: {spread[2]}; --workers 1: "
              f"{spread[1]}).", "",
              "| target | measured | |", "|---|---|---|",
              f"| pipeline <= {TARGET_S} s / image (--workers 2) | {pipe2:.3f} s | "
              f"{'met' if pipe2 <= TARGET_S else 'missed'} |",
              f"| stretch <= {STRETCH_S} s / image | {pipe2:.3f} s | "
              f"{'met' if pipe2 <= STRETCH_S else 'missed'} |",
              f"| --workers 2 >= {SPEEDUP}x --workers 1 | {speed:.2f}x | "
              f"{'met' if speed >= SPEEDUP else 'missed'} |",
              f"| twice as fast: pipeline <= {FAST_PIPELINE_S} s / image (--workers 2) | "
              f"{pipe2:.3f} s | {'met' if pipe2 <= FAST_PIPELINE_S else 'missed'} |",
              f"| twice as fast: refine work <= {FAST_REFINE_S} s / image (--workers 1) | "
              f"{refine1:.3f} s | {'met' if refine1 <= FAST_REFINE_S else 'missed'} |"]
    for name, ts in helps.items():
        med = float(np.median(ts))
        lines.append(f"| `{name}` <= {HELP_S} s | {med:.2f} s (median of {len(ts)}, max "
                     f"{max(ts):.2f}) | {'met' if med <= HELP_S else 'missed'} |")
    table = "\n".join(lines) + "\n"
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(table)
    out.with_suffix(".json").write_text(json.dumps(
        {"images": args.images, "data_seed": args.data_seed, "top_k": args.top_k,
         "mesh_choice": args.mesh_choice, "cpu": cpu_model(),
         "load_before": load0, "load_after": load1, "help_seconds": helps,
         "passes": {str(w): v for w, v in passes.items()}}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
