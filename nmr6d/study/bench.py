"""The study's timing benchmarks (wall clock and CPU time of this process, one thread).

:func:`bench_single_car`: ``iterations`` forced refiner steps of one car whose start window is
capped at 128 px on its long side (``stop_iou`` = 1, never exceeded; repeats per car, median
per car, median over cars). :func:`bench_image`: :func:`nmr6d.refine.refine_image` on 10 cars
of one image, with the paper's stop rule and with every step forced. Both start from the
study's records (start poses, GT masks).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from nmr6d.data import KaggleDataset
from nmr6d.geometry import Intrinsics
from nmr6d.refine import (
    CarInput,
    RefineConfig,
    make_window,
    mask_box,
    ours_settings,
    projected_box,
    refine_car,
    refine_image,
)
from nmr6d.study.records import CarRecord, median


def bench_single_car(ds: KaggleDataset, K: Intrinsics, corpus: dict, records: list[CarRecord],
                     n_cars: int, iterations: int, reps: int, roi: int = 128,
                     optimizers: tuple[str, ...] = ("sgd", "rprop", "adam")) -> dict[str, Any]:
    """Median time of ``iterations`` forced refiner steps for single cars whose start window is
    capped at ``roi`` px on its long side."""
    chosen = []
    masks: dict[str, np.ndarray] = {}
    for rec in records:
        if len(chosen) >= n_cars:
            break
        m = corpus[rec.model_id]
        if rec.image_id not in masks:
            masks = {rec.image_id: ds.instance_mask(rec.image_id)}
        mask = masks[rec.image_id] == rec.car_index + 1
        mb = mask_box(mask)
        pb = projected_box(m.pose_vertices(), rec.R_start, rec.t_start, K)
        w = make_window([mb, pb], K, roi)
        if max(w.out_w, w.out_h) == roi:
            chosen.append(CarInput(m.pose_vertices(), m.faces, rec.R_start, rec.t_start, mask,
                                   model_id=rec.model_id))
    out: dict[str, Any] = {"n_cars": len(chosen), "iterations": iterations, "roi_px": roi,
                           "repeats": reps}
    if not chosen:
        return out
    for opt in optimizers:
        cfg = RefineConfig(optimizer=opt, iterations=iterations, stop_iou=1.0,
                           **ours_settings(opt))
        refine_car(chosen[0], K, cfg)  # warm-up
        walls, cpus, steps = [], [], []
        for car in chosen:
            w_, c_ = [], []
            for _ in range(reps):
                w0, c0 = time.perf_counter(), time.process_time()
                r = refine_car(car, K, cfg)
                w_.append(time.perf_counter() - w0)
                c_.append(time.process_time() - c0)
            walls.append(float(np.median(w_)))
            cpus.append(float(np.median(c_)))
            steps.append(r.iterations)
        out[opt] = {"wall_ms_median": 1e3 * median(walls), "cpu_ms_median": 1e3 * median(cpus),
                    "wall_ms_per_car": [1e3 * x for x in walls],
                    "steps_median": median(steps)}
    return out


def bench_image(ds: KaggleDataset, K: Intrinsics, corpus: dict, records: list[CarRecord],
                n_images: int, iterations: int, n_cars: int = 10,
                optimizers: tuple[str, ...] = ("sgd", "rprop")) -> dict[str, Any]:
    """refine_image on the first ``n_cars`` cars of images holding at least that many (or, when
    none does, cars pooled over images); with the stop rule and with all steps forced."""
    by_img: dict[str, list[CarRecord]] = {}
    for r in records:
        by_img.setdefault(r.image_id, []).append(r)
    groups = [v[:n_cars] for v in by_img.values() if len(v) >= n_cars][:n_images]
    pooled = False
    if not groups and records:
        groups, pooled = [records[:n_cars]], True
    out: dict[str, Any] = {"n_images": len(groups), "cars_per_image": n_cars, "pooled": pooled,
                           "iterations": iterations}
    if not groups:
        return out
    sets = []
    for g in groups:
        cars = []
        for r in g:
            inst = ds.instance_mask(r.image_id)
            m = corpus[r.model_id]
            cars.append(CarInput(m.pose_vertices(), m.faces, r.R_start, r.t_start,
                                 inst == r.car_index + 1, model_id=r.model_id))
        sets.append(cars)
        out.setdefault("mask_px", []).append([int(c.mask.sum()) for c in cars])
    for opt in optimizers:
        for forced in (False, True):
            cfg = RefineConfig(optimizer=opt, iterations=iterations,
                               stop_iou=1.0 if forced else 0.95, **ours_settings(opt))
            refine_image(sets[0][:2], K, cfg)  # warm-up
            walls, cpus = [], []
            for cars in sets:
                w0, c0 = time.perf_counter(), time.process_time()
                refine_image(cars, K, cfg)
                walls.append(time.perf_counter() - w0)
                cpus.append(time.process_time() - c0)
            out[f"{opt}{'_forced' if forced else ''}"] = {
                "wall_s_median": median(walls), "cpu_s_median": median(cpus), "wall_s": walls}
    return out
