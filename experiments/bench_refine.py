"""The refine stage's answers and time, this code beside a baseline checkout, side by side.

    git archive <commit> | tar -x -C /tmp/nmr6d_base      # the code to compare with
    python experiments/bench_refine.py --baseline /tmp/nmr6d_base
    python experiments/bench_refine.py --try patience5='{"stop_patience": 5}'

On a subset of the ablation's VALIDATION set (``--images`` images of seed
:data:`nmr6d.study.ablation.VAL_SEED`: the shipped detector's predictions, then GSI, made once
under ``--work``; never the held-out set) it runs the default refiner (NMR after GSI, as the
ablation runs it: ``PRESETS["default"]``, top-1, the mask head's probabilities) for each
variant: ``baseline`` (the package at ``--baseline``, the default settings), ``this`` (this
checkout, the default settings) and each ``--try NAME=JSON`` (this checkout, the default
settings updated with the JSON's refiner keywords). Each variant runs in a fresh process,
one worker, one thread; the passes interleave the variants (pass 1: all variants, pass 2: all
variants, ...) so that a load change hits them alike, and each variant's time is its stage's
per-image work (mean over images). Prints and saves a table (``--out``, default
``experiments/results/bench_refine.{md,json}``): A3DP-Rel / A3DP-Abs and their change
relative to ``baseline`` (or to ``this`` without one), soft calls (gradient steps) per car,
seconds per image per pass, and the ratio of each pass's time to the reference's in the same
pass (the speed-up: the median over passes), with the CPU and the load before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
HERE = Path(__file__).resolve().parent.parent


def worker(args: argparse.Namespace) -> int:
    """One variant's run: refine the GSI output, score it, write a JSON line to ``--result``."""
    from nmr6d.data import load_kaggle
    from nmr6d.pipeline import Scorer
    from nmr6d.refine.settings import DEFAULT_PRESET, PRESETS
    from nmr6d.study.ablation import run_refine, summary

    work = Path(args.work)
    vdata = work / "val" / "data"
    settings = dict(PRESETS[DEFAULT_PRESET], **json.loads(args.settings))
    out = Path(args.result).with_suffix("")
    shutil.rmtree(out, ignore_errors=True)  # a stage output resumes: start from nothing
    res, secs = run_refine(vdata, work / "val" / "gsi", out, settings, "off", True, 1)
    s = summary(Scorer(vdata), load_kaggle(vdata), res, secs)
    dets = [d for im in res.values() for d in im.detections]
    steps = [d.refine.iterations for d in dets if d.refine.status != "skipped"]
    reasons: dict[str, int] = {}
    for d in dets:
        reasons[d.refine.reason] = reasons.get(d.refine.reason, 0) + 1
    Path(args.result).write_text(json.dumps({
        "rel": s["rel"], "abs": s["abs"]["AP"], "iou": s["iou"], "seconds": secs,
        "median_rel_t_error": s["median_rel_t_error"], "moved": s["moved"],
        "steps_per_car": float(np.mean(steps)) if steps else 0.0, "reasons": reasons,
        "poses": {iid: [list(map(float, d.t)) for d in im.detections]
                  for iid, im in res.items()}}) + "\n")
    shutil.rmtree(out, ignore_errors=True)
    return 0


def run_variant(code: Path, settings: dict[str, Any], args: argparse.Namespace,
                result: Path) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(code))
    subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", "--work",
                    args.work, "--settings", json.dumps(settings), "--result", str(result)],
                   env=env, check=True, cwd=str(code))
    return json.loads(result.read_text())


def max_shift(a: dict, b: dict) -> float:
    """The largest translation difference (m) between two runs' detections."""
    d = [np.max(np.abs(np.array(a[i]) - np.array(b[i]))) for i in a if len(a[i])]
    return float(max(d)) if d else 0.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=40, help="validation images (a subset)")
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--work", default="/tmp/nmr6d_bench_refine")
    ap.add_argument("--baseline", default=None, help="a checkout of the code to compare with")
    ap.add_argument("--try", dest="tries", action="append", default=[],
                    metavar="NAME=JSON", help="a variant: this code, settings updated by JSON")
    ap.add_argument("--no-this", action="store_true",
                    help="leave out this code's default (only --baseline and --try)")
    ap.add_argument("--out", default=str(RESULTS / "bench_refine"))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--settings", default="{}", help=argparse.SUPPRESS)
    ap.add_argument("--result", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)
    from nmr6d.demo import DEMO_CHECKPOINT
    from nmr6d.fsutil import atomic_write_text
    from nmr6d.study.ablation import VAL_SEED, validation_start
    from nmr6d.study.pipeline_bench import cpu_model

    work = Path(args.work)
    validation_start(work, args.images, DEMO_CHECKPOINT, 1)
    variants: dict[str, tuple[Path, dict[str, Any]]] = {}
    if args.baseline:
        variants["baseline"] = (Path(args.baseline).resolve(), {})
    if not args.no_this:
        variants["this"] = (HERE, {})
    for t in args.tries:
        name, js = t.split("=", 1)
        variants[name] = (HERE, json.loads(js))
    ref = next(iter(variants))
    # warm-up: every code's kernels compiled and cached before the timed passes
    for name, (code, st) in variants.items():
        if code != HERE or name == ref:
            run_variant(code, st, args, work / f"warm_{name}.json")
    load0 = os.getloadavg()
    runs: dict[str, list[dict]] = {n: [] for n in variants}
    for p in range(args.passes):
        for name, (code, st) in variants.items():
            runs[name].append(run_variant(code, st, args, work / f"{name}_{p}.json"))
            print(f"pass {p} {name}: {runs[name][-1]['seconds']:.3f} s / image", flush=True)
    load1 = os.getloadavg()
    base = runs[ref][0]
    lines = [f"# Refine stage: this code beside {'the baseline' if args.baseline else ref}, "
             f"{args.images} validation images (seed {VAL_SEED}), the default settings", "",
             f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average before "
             f"{load0[0]:.2f}, after {load1[0]:.2f} (1 min); one process, one thread per "
             f"variant; {args.passes} interleaved passes; speed-up: the median over passes of "
             f"{ref}'s time over the variant's in the same pass.", "",
             "| variant | settings | A3DP-Rel | A3DP-Abs | vs " + ref + " | max |dt| m | "
             "steps / car | s / image (passes) | speed-up |", "|---" * 9 + "|"]
    for name, rs in runs.items():
        r = rs[0]
        secs = [x["seconds"] for x in rs]
        ratio = float(np.median([b["seconds"] / x["seconds"]
                                 for b, x in zip(runs[ref], rs, strict=True)]))
        drel = 100 * (r["rel"] - base["rel"]) / base["rel"] if base["rel"] else float("nan")
        dabs = 100 * (r["abs"] - base["abs"]) / base["abs"] if base["abs"] else float("nan")
        st = json.dumps(variants[name][1]) if variants[name][1] else "default"
        lines.append(f"| {name} | `{st}` | {r['rel']:.4f} | {r['abs']:.4f} | {drel:+.2f} % / "
                     f"{dabs:+.2f} % | {max_shift(r['poses'], base['poses']):.2g} | "
                     f"{r['steps_per_car']:.1f} | {', '.join(f'{s:.3f}' for s in secs)} | "
                     f"{ratio:.2f}x |")
    table = "\n".join(lines) + "\n"
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out.with_suffix(".md"), table)
    atomic_write_text(out.with_suffix(".json"), json.dumps(
        {"images": args.images, "seed": VAL_SEED, "cpu": cpu_model(), "load_before": load0,
         "load_after": load1, "reference": ref,
         "variants": {n: {"code": str(c), "settings": s} for n, (c, s) in variants.items()},
         "runs": {n: [{k: v for k, v in x.items() if k != "poses"} for x in rs]
                  for n, rs in runs.items()}}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
