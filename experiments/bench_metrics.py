"""Time A3DP-Abs and A3DP-Rel on a synthetic set of 2,000 images x 12 cars, on one core.

    python experiments/bench_metrics.py [--images 2000] [--cars 12] [--seed 0] [--repeats 3]

The synthetic set (seeded) resembles Kaggle scenes (REFERENCE.md, "What real scenes look
like"): ground-truth cars with a ~ 0.14-0.29 rad, any heading b, c near +-pi, x in [-10, 10] m,
y on the road surface 1.5 + 0.17 z, z in [10, 130] m, areas from the mask-area spread, ids from
the 34 Kaggle models. Predictions: 85 % of the cars detected with translation noise growing with
distance and a few degrees of rotation noise, the right model 70 % of the time, plus two false
positives per image; confidences correlate with the error. The shape similarity matrix is a
random symmetric one (diagonal 1), as the real one is not needed for timing.

Writes ``experiments/results/bench_metrics.md`` and ``.json``; the budget is 10 s for both
metrics together.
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nmr6d.formats import CarPose  # noqa: E402
from nmr6d.metrics import evaluate_abs, evaluate_rel  # noqa: E402

KAGGLE_IDS = [2, 6, 7, 8, 9, 12, 14, 16, 18, 19, 20, 23, 25, 27, 28, 31, 32, 35, 37, 40, 43, 46,
              47, 48, 50, 51, 54, 56, 60, 61, 66, 70, 71, 76]
BUDGET_S = 10.0


def synthetic_set(n_images: int, n_cars: int, seed: int
                  ) -> tuple[dict[str, list[CarPose]], dict[str, list[CarPose]], np.ndarray]:
    """Seeded (ground truth, predictions, sim_mat) as described in the module docstring."""
    rng = np.random.default_rng(seed)
    sim = rng.uniform(0.5, 1.0, (79, 79))
    sim = (sim + sim.T) / 2
    np.fill_diagonal(sim, 1.0)
    gt: dict[str, list[CarPose]] = {}
    pred: dict[str, list[CarPose]] = {}
    for i in range(n_images):
        image_id = f"ID_{i:09x}"
        z = rng.uniform(10, 130, n_cars)
        x = rng.uniform(-10, 10, n_cars)
        y = 1.5 + 0.17 * z + rng.normal(0, 0.3, n_cars)
        a = rng.uniform(0.14, 0.29, n_cars)
        b = rng.uniform(-np.pi, np.pi, n_cars)
        c = np.where(rng.random(n_cars) < 0.5, np.pi, -np.pi) + rng.normal(0, 0.03, n_cars)
        area = np.clip(1.2e7 / z ** 2 * rng.uniform(0.5, 1.5, n_cars), 50, 3e5)
        ids = rng.choice(KAGGLE_IDS, n_cars)
        g = [CarPose(int(ids[k]), [a[k], b[k], c[k], x[k], y[k], z[k]], 1.0, float(area[k]))
             for k in range(n_cars)]
        p = []
        for k in range(n_cars):
            if rng.random() > 0.85:
                continue
            err_t = rng.normal(0, 0.02 * z[k], 3)
            err_r = rng.normal(0, np.radians(4), 3)
            mid = int(ids[k]) if rng.random() < 0.7 else int(rng.choice(KAGGLE_IDS))
            pose = np.r_[np.array([a[k], b[k], c[k]]) + err_r, np.array([x[k], y[k], z[k]]) + err_t]
            quality = np.linalg.norm(err_t) / z[k] + np.linalg.norm(err_r)
            score = float(np.clip(1.0 - 3 * quality + rng.normal(0, 0.1), 0.01, 1.0))
            p.append(CarPose(mid, pose, score, float(area[k] * rng.uniform(0.8, 1.2))))
        for _ in range(2):
            zf = rng.uniform(10, 130)
            p.append(CarPose(int(rng.choice(KAGGLE_IDS)),
                             [0.2, rng.uniform(-np.pi, np.pi), np.pi, rng.uniform(-10, 10),
                              1.5 + 0.17 * zf, zf], float(rng.uniform(0.01, 0.6)),
                             float(1.2e7 / zf ** 2)))
        gt[image_id] = g
        pred[image_id] = p
    return gt, pred, sim


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=2000)
    ap.add_argument("--cars", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    args = ap.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core

    t0 = time.perf_counter()
    gt, pred, sim = synthetic_set(args.images, args.cars, args.seed)
    t_gen = time.perf_counter() - t0
    n_gt = sum(map(len, gt.values()))
    n_pred = sum(map(len, pred.values()))

    times_abs, times_rel = [], []
    for _ in range(args.repeats):
        t = time.perf_counter()
        res_abs = evaluate_abs(gt, pred, sim)
        times_abs.append(time.perf_counter() - t)
        t = time.perf_counter()
        res_rel = evaluate_rel(gt, pred)
        times_rel.append(time.perf_counter() - t)
    t = time.perf_counter()
    res_off = evaluate_abs(gt, pred, sim, official_acos=True)
    t_off = time.perf_counter() - t

    worst = max(a + r for a, r in zip(times_abs, times_rel, strict=True))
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
