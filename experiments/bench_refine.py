"""The refine stage's answers and time, this code beside a baseline checkout, image by image.

    git archive <commit> | tar -x -C /tmp/nmr6d_base      # the code to compare with
    python experiments/bench_refine.py --baseline /tmp/nmr6d_base
    python experiments/bench_refine.py --try patience5='{"stop_patience": 5}'

On a subset of the ablation's VALIDATION set (``--images`` images of seed
:data:`nmr6d.study.ablation.VAL_SEED`: the shipped detector's predictions, then GSI, made once
under ``--work``; never the held-out set) it runs the default refiner (NMR after GSI, as the
ablation runs it: ``PRESETS["default"]`` and ``PRESET_MESH["default"]``, the predicted
sub-class's mesh at the predicted size, top-1, the mask head's probabilities) for each
variant: ``baseline`` (the package at ``--baseline``, the default settings), ``this`` (this
checkout, the default settings) and each ``--try NAME=JSON`` (this checkout, the default
settings updated with the JSON's refiner keywords).

Each variant is a worker process (one thread) that refines the images it is sent
(:func:`nmr6d.refine.stage.refine_task`, the stage's per-image work) and times each; the
driver sends every image to every variant in turn (the order rotating from image to image),
``--passes`` times, so a change of the machine's load hits all variants alike, and compares
the variants image by image. Prints and saves a table (``--out``, default
``experiments/results/bench_refine.{md,json}``): A3DP-Rel / A3DP-Abs and their change
relative to the first variant, the largest translation difference from it, gradient steps
per car, seconds per image (the sum over images of each image's fastest pass) and the
speed-up (the first variant's time over this one's, of those sums; the median and quartiles
of the per-image ratios beside it), with the CPU and the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
HERE = Path(__file__).resolve().parent.parent


def serve(args: argparse.Namespace) -> int:
    """A worker: per line of stdin (an image id), refine it and answer one JSON line."""
    from nmr6d.refine import settings as stage_settings
    from nmr6d.refine.settings import DEFAULT_PRESET, PRESETS, StageConfig
    from nmr6d.refine.stage import refine_task
    from nmr6d.runner import file_digest

    work = Path(args.work)
    src = work / "val" / "gsi" / "detections.json"
    settings = dict(PRESETS[DEFAULT_PRESET], **json.loads(args.settings))
    # the default's mesh (the predicted sub-class at the predicted size), where the checkout
    # has the setting
    mesh = getattr(stage_settings, "PRESET_MESH", {}).get(DEFAULT_PRESET, {})
    context = {"data": str(work / "val" / "data"), "detections": str(src),
               "digest": file_digest(src),
               "config": StageConfig(gsi="off", nmr=True, refine=settings, **mesh).to_json()}
    for line in sys.stdin:
        iid = line.strip()
        t0 = time.perf_counter()
        r = refine_task(context, iid)
        secs = time.perf_counter() - t0
        print(json.dumps({"image": iid, "seconds": secs, "result": r["image"]}), flush=True)
    return 0


def score(vdata: Path, results: dict[str, dict]) -> dict[str, Any]:
    from nmr6d.data import load_kaggle
    from nmr6d.detections import image_from_json
    from nmr6d.pipeline import Scorer
    from nmr6d.study.ablation import summary

    res = {iid: image_from_json(r, f"image {iid}") for iid, r in results.items()}
    s = summary(Scorer(vdata), load_kaggle(vdata), res)
    dets = [d for im in res.values() for d in im.detections]
    steps = [d.refine.iterations for d in dets if d.refine.status != "skipped"]
    reasons: dict[str, int] = {}
    for d in dets:
        reasons[d.refine.reason] = reasons.get(d.refine.reason, 0) + 1
    return {"rel": s["rel"], "abs": s["abs"]["AP"], "iou": s["iou"],
            "median_rel_t_error": s["median_rel_t_error"], "moved": s["moved"],
            "steps_per_car": float(np.mean(steps)) if steps else 0.0, "reasons": reasons,
            "t": {iid: [list(map(float, d.t)) for d in im.detections]
                  for iid, im in res.items()}}


def max_shift(a: dict, b: dict) -> float:
    """The largest translation difference (m) between two runs' detections."""
    d = [np.max(np.abs(np.array(a[i]) - np.array(b[i]))) for i in a if len(a[i])]
    return float(max(d)) if d else 0.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=40, help="validation images (a subset)")
    ap.add_argument("--passes", type=int, default=2)
    ap.add_argument("--work", default="/tmp/nmr6d_bench_refine")
    ap.add_argument("--baseline", default=None, help="a checkout of the code to compare with")
    ap.add_argument("--try", dest="tries", action="append", default=[],
                    metavar="NAME=JSON", help="a variant: this code, settings updated by JSON")
    ap.add_argument("--no-this", action="store_true",
                    help="leave out this code's default (only --baseline and --try)")
    ap.add_argument("--out", default=str(RESULTS / "bench_refine"))
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--settings", default="{}", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve:
        return serve(args)
    from nmr6d.demo import DEMO_CHECKPOINT
    from nmr6d.detections import read_detections
    from nmr6d.fsutil import atomic_write_text
    from nmr6d.study.ablation import VAL_SEED, validation_start
    from nmr6d.study.pipeline_bench import cpu_model

    work = Path(args.work)
    vdata = validation_start(work, args.images, DEMO_CHECKPOINT, 1)[0]
    ids = sorted(read_detections(work / "val" / "gsi"))
    from nmr6d.study.abtest import ServeWorker, interleaved
    from nmr6d.study.abtest import variants as make_variants

    variants = make_variants(args.baseline, HERE, args.tries, this=not args.no_this)
    names = list(variants)
    workers = {n: ServeWorker(__file__, c, ["--work", args.work, "--settings", json.dumps(s)])
               for n, (c, s) in variants.items()}
    vals, results, (load0, load1) = interleaved(workers, ids, args.passes, progress=True)
    secs = vals["seconds"]
    scores = {n: score(vdata, results[n]) for n in names}
    ref = names[0]
    base = scores[ref]
    best = {n: np.array([min(secs[n][i]) for i in ids]) for n in names}
    lines = [f"# Refine stage: {', '.join(names)}; {len(ids)} validation images (seed "
             f"{VAL_SEED}), the default settings", "",
             f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average before "
             f"{load0[0]:.2f}, after {load1[0]:.2f} (1 min; a loaded machine inflates the "
             f"seconds, the ratios are what to read); one thread per variant; each image sent "
             f"to every variant in turn, {args.passes} passes, each image's fastest pass.", "",
             f"| variant | settings | A3DP-Rel | A3DP-Abs | vs {ref} (Rel / Abs) | max |dt| "
             f"vs {ref}, m | steps / car | s / image | speed-up vs {ref} | per-image ratio: "
             "median (quartiles) |", "|---" * 10 + "|"]
    for n in names:
        r = scores[n]
        drel = 100 * (r["rel"] - base["rel"]) / base["rel"] if base["rel"] else float("nan")
        dabs = 100 * (r["abs"] - base["abs"]) / base["abs"] if base["abs"] else float("nan")
        ratio = best[ref] / best[n]
        q1, med, q3 = np.percentile(ratio, [25, 50, 75])
        st = json.dumps(variants[n][1]) if variants[n][1] else "default"
        lines.append(
            f"| {n} | `{st}` | {r['rel']:.4f} | {r['abs']:.4f} | {drel:+.2f} % / {dabs:+.2f} % "
            f"| {max_shift(r['t'], base['t']):.2g} | {r['steps_per_car']:.1f} | "
            f"{best[n].mean():.3f} | {best[ref].sum() / best[n].sum():.2f}x | "
            f"{med:.2f}x ({q1:.2f}-{q3:.2f}) |")
    table = "\n".join(lines) + "\n"
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out.with_suffix(".md"), table)
    atomic_write_text(out.with_suffix(".json"), json.dumps(
        {"images": len(ids), "seed": VAL_SEED, "cpu": cpu_model(), "load_before": load0,
         "load_after": load1, "passes": args.passes, "reference": ref,
         "variants": {n: {"code": str(c), "settings": s} for n, (c, s) in variants.items()},
         "scores": {n: {k: v for k, v in s.items() if k != "t"} for n, s in scores.items()},
         "seconds": secs}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
