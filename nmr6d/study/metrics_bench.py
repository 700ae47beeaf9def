"""A seeded A3DP workload like Kaggle scenes, and the metrics' timings on it.

:func:`synthetic_set` (the spread of real Kaggle scenes): ground-truth cars with
a ~ 0.14-0.29 rad, any heading b, c near +-pi, x in [-10, 10] m, y on the road surface
1.5 + 0.17 z, z in [10, 130] m, areas from the mask-area spread, ids from the 34 Kaggle models.
Predictions: 85 % of the cars detected with translation noise growing with distance and a few
degrees of rotation noise, the right model 70 % of the time, plus two false positives per
image; confidences correlate with the error. The shape similarity matrix is a random symmetric
one (diagonal 1), as the real one is not needed for timing. :func:`time_metrics` times
A3DP-Abs and A3DP-Rel on it (``experiments/bench_metrics.py``).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from nmr6d.corpus import KAGGLE_TRAIN_IDS
from nmr6d.formats import CarPose
from nmr6d.metrics import evaluate_abs, evaluate_rel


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
        ids = rng.choice(KAGGLE_TRAIN_IDS, n_cars)
        g = [CarPose(int(ids[k]), [a[k], b[k], c[k], x[k], y[k], z[k]], 1.0, float(area[k]))
             for k in range(n_cars)]
        p = []
        for k in range(n_cars):
            if rng.random() > 0.85:
                continue
            err_t = rng.normal(0, 0.02 * z[k], 3)
            err_r = rng.normal(0, np.radians(4), 3)
            mid = int(ids[k]) if rng.random() < 0.7 else int(rng.choice(KAGGLE_TRAIN_IDS))
            pose = np.r_[np.array([a[k], b[k], c[k]]) + err_r, np.array([x[k], y[k], z[k]]) + err_t]
            quality = np.linalg.norm(err_t) / z[k] + np.linalg.norm(err_r)
            score = float(np.clip(1.0 - 3 * quality + rng.normal(0, 0.1), 0.01, 1.0))
            p.append(CarPose(mid, pose, score, float(area[k] * rng.uniform(0.8, 1.2))))
        for _ in range(2):
            zf = rng.uniform(10, 130)
            p.append(CarPose(int(rng.choice(KAGGLE_TRAIN_IDS)),
                             [0.2, rng.uniform(-np.pi, np.pi), np.pi, rng.uniform(-10, 10),
                              1.5 + 0.17 * zf, zf], float(rng.uniform(0.01, 0.6)),
                             float(1.2e7 / zf ** 2)))
        gt[image_id] = g
        pred[image_id] = p
    return gt, pred, sim


def time_metrics(gt: dict[str, list[CarPose]], pred: dict[str, list[CarPose]], sim: np.ndarray,
                 repeats: int) -> dict[str, Any]:
    """Seconds of ``repeats`` runs of A3DP-Abs and of A3DP-Rel (``abs_s``, ``rel_s``), one of
    A3DP-Abs with the official acos (``abs_official_acos_s``), the worst repeat of both
    (``both_worst_s``), and the results (``res_abs``, ``res_rel``, ``res_off``)."""
    times_abs, times_rel = [], []
    for _ in range(repeats):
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
    return {"abs_s": times_abs, "rel_s": times_rel, "abs_official_acos_s": t_off,
            "both_worst_s": worst, "res_abs": res_abs, "res_rel": res_rel, "res_off": res_off}
