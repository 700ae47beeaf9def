"""Time A3DP-Abs and A3DP-Rel on a synthetic set of 2,000 images x 12 cars, on one core.

    python experiments/bench_metrics.py [--images 2000] [--cars 12] [--seed 0] [--repeats 3]

The synthetic set (seeded) resembles Kaggle scenes; :mod:`nmr6d.study.metrics_bench` makes it
and times the metrics. Writes ``experiments/results/bench_metrics.md`` and ``.json``; the budget
is 10 s for both metrics together.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from nmr6d.study.metrics_bench import synthetic_set, time_metrics  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
BUDGET_S = 10.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=2000)
    ap.add_argument("--cars", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core

    t0 = time.perf_counter()
    gt, pred, sim = synthetic_set(args.images, args.cars, args.seed)
    t_gen = time.perf_counter() - t0
    n_gt = sum(map(len, gt.values()))
    n_pred = sum(map(len, pred.values()))

    tm = time_metrics(gt, pred, sim, args.repeats)
    times_abs, times_rel, t_off, worst = (tm["abs_s"], tm["rel_s"], tm["abs_official_acos_s"],
                                          tm["both_worst_s"])
    res_abs, res_rel, res_off = tm["res_abs"], tm["res_rel"], tm["res_off"]
    record = {
        "images": args.images, "cars_per_image": args.cars, "seed": args.seed,
        "n_gt": n_gt, "n_pred": n_pred, "repeats": args.repeats,
        "generate_s": round(t_gen, 3),
        "abs_s": [round(x, 4) for x in times_abs], "rel_s": [round(x, 4) for x in times_rel],
        "abs_official_acos_s": round(t_off, 4),
        "both_worst_s": round(worst, 4), "budget_s": BUDGET_S, "within_budget": worst < BUDGET_S,
        "abs": res_abs.to_dict(), "abs_official_acos_AP": res_off.ap, "rel": res_rel.to_dict(),
        "cpu_affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
        else None,
        "python": platform.python_version(), "numpy": np.__version__,
        "machine": platform.machine(), "processor": platform.processor(),
    }
    md = "\n".join([
        f"# Metric benchmark: {args.images} images x {args.cars} cars (seed {args.seed})",
        "",
        f"{n_gt} ground-truth cars, {n_pred} predictions; one core "
        f"(affinity {record['cpu_affinity']}), Python {record['python']}, "
        f"numpy {record['numpy']}. Times in seconds, {args.repeats} repeats.",
        "",
        "| metric | min | max |",
        "|---|---|---|",
        f"| A3DP-Abs | {min(times_abs):.3f} | {max(times_abs):.3f} |",
        f"| A3DP-Rel | {min(times_rel):.3f} | {max(times_rel):.3f} |",
        f"| A3DP-Abs, official acos | {t_off:.3f} | {t_off:.3f} |",
        f"| both (worst repeat) | {worst:.3f} | budget {BUDGET_S:.0f} |",
        "",
        res_abs.table(),
        "",
        res_rel.table(),
        "",
    ])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_metrics.md").write_text(md)
    (args.out / "bench_metrics.json").write_text(json.dumps(record, indent=2) + "\n")
    print(md)
    return 0 if worst < BUDGET_S else 1


if __name__ == "__main__":
    sys.exit(main())
