"""The predict stage's per-image time and answers, this code beside a baseline checkout.

    git archive <commit> | tar -x -C /tmp/nmr6d_base      # the code to compare with
    python experiments/bench_predict.py --baseline /tmp/nmr6d_base
    python experiments/bench_predict.py --try plain='{"fold_bn": false, "channels_last": false}'

On a fresh quarter-scale synthetic set (``--images`` images, seed ``--data-seed``, made once
under ``--work``) with the shipped detector, each variant is a worker process (one torch
thread, as the stage's workers) that runs :func:`nmr6d.predict.predict_task` (the stage's
per-image work: read the image, detect, paste and encode the masks) on the images it is
sent: ``baseline`` (the package at ``--baseline``), ``this`` (this checkout) and each ``--try
NAME=JSON`` (this checkout, the detector prepared by
:func:`nmr6d.detector.inference.inference_model` with the JSON's keywords). The driver sends
every image to every variant in turn (the order rotating), ``--passes`` times, so a change
of the machine's load hits all variants alike. Per variant: seconds per image (wall and the
worker thread's CPU time, each image's fastest pass, summed), the speed-up over the first
variant, and how its detections.json entries compare with the first variant's (bit-equal, or
the largest difference per field). Table: ``--out`` (default
``experiments/results/bench_predict.{md,json}``) with the CPU and the load average before
and after.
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
FIELDS = ("box", "score", "class_prob", "quat", "pose", "area")


def serve(args: argparse.Namespace) -> int:
    """A worker: per line of stdin (an image id), predict it and answer one JSON line."""
    import torch

    from nmr6d import predict
    from nmr6d.demo import DEMO_CHECKPOINT
    from nmr6d.runner import file_digest

    torch.set_num_threads(1)
    settings = json.loads(args.settings)
    if settings:
        from nmr6d.checkpoint import load_detector
        from nmr6d.detector.inference import inference_model

        model = inference_model(load_detector(DEMO_CHECKPOINT), **settings)
        predict._cached_detector = lambda ckpt, digest="": model  # noqa: SLF001
    ck = str(DEMO_CHECKPOINT)
    context = {"data": args.data, "part": "train", "ckpt": ck, "ckpt_digest": file_digest(ck),
               "score_threshold": 0.3, "camera_scale": 0.25, "input_scale": None}
    for line in sys.stdin:
        iid = line.strip()
        t0, c0 = time.perf_counter(), time.thread_time()
        r = predict.predict_task(context, iid)
        secs, cpu = time.perf_counter() - t0, time.thread_time() - c0
        print(json.dumps({"image": iid, "seconds": secs, "cpu": cpu, "result": r["image"]}),
              flush=True)
    return 0


def compare(a: dict[str, dict], b: dict[str, dict]) -> dict[str, Any]:
    """How detections.json entries ``b`` differ from ``a`` (image id -> entry): bit-equal, the
    images whose detection count differs, the detections whose mask or model id differs, and
    per field the largest absolute difference (``mask_probs_u8`` in steps of 1/255)."""
    out: dict[str, Any] = {"equal": a == b, "count_differs": 0, "masks_differ": 0,
                           "model_ids_differ": 0, "detections": 0}
    mx = dict.fromkeys((*FIELDS, "mask_probs_u8"), 0.0)
    for iid, ea in a.items():
        da, db = ea["detections"], b[iid]["detections"]
        if len(da) != len(db):
            out["count_differs"] += 1
            continue
        for x, y in zip(da, db, strict=True):
            out["detections"] += 1
            out["masks_differ"] += int(x["mask"] != y["mask"])
            out["model_ids_differ"] += int(x["model_id"] != y["model_id"])
            for k in FIELDS:
                if x[k] is not None and y[k] is not None:
                    d = np.abs(np.atleast_1d(np.asarray(x[k], float))
                               - np.atleast_1d(np.asarray(y[k], float)))
                    mx[k] = max(mx[k], float(d.max()))
            if "mask_probs" in x and "mask_probs" in y:
                d = np.abs(np.asarray(x["mask_probs"]["u8"]) - np.asarray(y["mask_probs"]["u8"]))
                mx["mask_probs_u8"] = max(mx["mask_probs_u8"], float(d.max()) if d.size else 0)
    out["max_abs"] = mx
    return out


def describe(c: dict[str, Any]) -> str:
    if c["equal"]:
        return "bit-equal"
    m = c["max_abs"]
    return (f"{c['count_differs']} images' counts, {c['masks_differ']} masks, "
            f"{c['model_ids_differ']} model ids differ; max |d| box {m['box']:.1e} px, score "
            f"{m['score']:.1e}, quat {m['quat']:.1e}, pose {m['pose']:.1e}, mask probs "
            f"{m['mask_probs_u8']:.0f}/255")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=40)
    ap.add_argument("--data-seed", type=int, default=5151)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--work", default="/tmp/nmr6d_bench_predict")
    ap.add_argument("--baseline", default=None, help="a checkout of the code to compare with")
    ap.add_argument("--try", dest="tries", action="append", default=[], metavar="NAME=JSON",
                    help="a variant: this code, inference_model keywords from JSON")
    ap.add_argument("--out", default=str(RESULTS / "bench_predict"))
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--data", default="", help=argparse.SUPPRESS)
    ap.add_argument("--settings", default="{}", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve:
        return serve(args)
    from nmr6d import synth
    from nmr6d.data import load_kaggle
    from nmr6d.fsutil import atomic_write_text
    from nmr6d.study.pipeline_bench import cpu_model

    data = Path(args.work) / f"data_{args.images}_{args.data_seed}"
    if not (data / "train.csv").is_file():
        synth.generate_dataset(data, args.images, args.data_seed, 0.25, progress=False)
    ids = list(load_kaggle(data).image_ids)
    from nmr6d.study.abtest import ServeWorker, interleaved
    from nmr6d.study.abtest import variants as make_variants

    variants = make_variants(args.baseline, HERE, args.tries)
    names = list(variants)
    workers = {n: ServeWorker(__file__, c, ["--data", str(data), "--settings", json.dumps(s)])
               for n, (c, s) in variants.items()}
    vals, results, (load0, load1) = interleaved(workers, ids, args.passes, ("seconds", "cpu"))
    secs, cpus = vals["seconds"], vals["cpu"]
    ref = names[0]
    wall = {n: np.array([min(secs[n][i]) for i in ids]) for n in names}
    cpu = {n: np.array([min(cpus[n][i]) for i in ids]) for n in names}
    comps = {n: compare(results[ref], results[n]) for n in names}
    lines = [f"# Predict stage: {', '.join(names)}; {len(ids)} quarter-scale synthetic images "
             f"(seed {args.data_seed}), the shipped detector", "",
             f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average before {load0[0]:.2f}, "
             f"after {load1[0]:.2f} (1 min; a loaded machine inflates the seconds, the ratios "
             f"are what to read); one torch thread per variant; each image sent to every "
             f"variant in turn, {args.passes} passes, each image's fastest pass.", "",
             f"| variant | settings | wall s / image | CPU s / image | speed-up vs {ref} "
             f"(wall / CPU) | per-image wall ratio: median (quartiles) | detections vs {ref} |",
             "|---" * 7 + "|"]
    for n in names:
        ratio = wall[ref] / wall[n]
        q1, med, q3 = np.percentile(ratio, [25, 50, 75])
        st = json.dumps(variants[n][1]) if variants[n][1] else "default"
        sw, sc = wall[ref].sum() / wall[n].sum(), cpu[ref].sum() / cpu[n].sum()
        lines.append(f"| {n} | `{st}` | {wall[n].mean():.4f} | {cpu[n].mean():.4f} | "
                     f"{sw:.2f}x / {sc:.2f}x | {med:.2f}x ({q1:.2f}-{q3:.2f}) | "
                     f"{describe(comps[n])} |")
    table = "\n".join(lines) + "\n"
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out.with_suffix(".md"), table)
    atomic_write_text(out.with_suffix(".json"), json.dumps(
        {"images": len(ids), "data_seed": args.data_seed, "cpu": cpu_model(),
         "load_before": load0, "load_after": load1, "passes": args.passes, "reference": ref,
         "variants": {n: {"code": str(c), "settings": s} for n, (c, s) in variants.items()},
         "compare": comps, "seconds": secs, "cpu_seconds": cpus}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
