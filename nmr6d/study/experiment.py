"""The refiner study on synthetic data, end to end: settings in, result and figures out.

:func:`run_study` generates (or reuses) a synthetic Kaggle-format validation set, perturbs each
labelled car's pose and mask like a detector (:mod:`nmr6d.study.perturb`), runs every
pipeline (:mod:`nmr6d.study.pipelines`) under each mask condition (:mod:`nmr6d.study.run`),
summarises (:mod:`nmr6d.study.summary`), times the benchmarks (:mod:`nmr6d.study.bench`),
draws the figures (:mod:`nmr6d.study.plots`) and reads the targets
(:mod:`nmr6d.study.report`). A failing image, pipeline, car, benchmark or figure is recorded
in the result's ``errors``, not raised. Everything but the timings is deterministic for given
seeds. ``experiments/refine_synthetic.py`` is its command line; the protocol is in
``docs/experiments.md``.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from nmr6d.corpus import builtin_corpus
from nmr6d.data import KaggleDataset, load_kaggle
from nmr6d.geometry import Intrinsics, pose_to_Rt
from nmr6d.refine import CarInput, RefineConfig, refine_car
from nmr6d.refine.gsi import geometric_state_init
from nmr6d.similarity import similarity_matrix
from nmr6d.study.bench import bench_image, bench_single_car
from nmr6d.study.config import StudyConfig, default_data_dir
from nmr6d.study.pipelines import pipelines, select_conditions, select_pipelines
from nmr6d.study.plots import plot_curves, plot_overlays
from nmr6d.study.records import CarRecord, error_text
from nmr6d.study.report import targets
from nmr6d.study.run import process_image
from nmr6d.study.summary import car_rows, data_summary, summarise
from nmr6d.synth import generate_dataset


def warm_up(ds: KaggleDataset, ids: list[str], K: Intrinsics, corpus: dict,
            errors: list[str]) -> None:
    """Untimed first calls of the refiner and GSI (kernel load, first-call costs)."""
    try:
        for iid in ids:
            cars = ds.cars(iid)
            if cars:
                inst = ds.instance_mask(iid)
                R, t = pose_to_Rt(cars[0].pose)
                m = corpus[cars[0].model_id]
                c = CarInput(m.pose_vertices(), m.faces, R, t * np.array([1, 1, 1.05]),
                             inst == 1)
                refine_car(c, K, RefineConfig(iterations=2, optimizer="rprop", rotation=True))
                geometric_state_init([c], K)
                break
    except Exception as e:  # noqa: BLE001
        errors.append(f"warm-up: {error_text(e)}")


def _benchmarks(study: StudyConfig, ds: KaggleDataset, K: Intrinsics, corpus: dict,
                records: list[CarRecord], result: dict[str, Any]) -> None:
    """``bench_single_car`` and ``bench_image`` of the result (a failure is recorded)."""
    try:
        result["bench_single_car"] = bench_single_car(
            ds, K, corpus, records, study.bench_cars, study.bench_iterations, study.bench_reps)
    except Exception as e:  # noqa: BLE001
        result["errors"].append(f"bench_single_car: {error_text(e)}")
    try:
        result["bench_image"] = bench_image(ds, K, corpus, records, study.bench_images,
                                            study.bench_iterations)
    except Exception as e:  # noqa: BLE001
        result["errors"].append(f"bench_image: {error_text(e)}")


def _figures(study: StudyConfig, ds: KaggleDataset, K: Intrinsics, corpus: dict,
             records: list[CarRecord], summary: dict, pipes: dict, conditions: tuple[str, ...],
             errors: list[str]) -> dict[str, np.ndarray]:
    """``{"curves": image, "overlays": image}`` (BGR uint8); a failing or empty figure is
    left out and recorded."""
    figures: dict[str, np.ndarray] = {}
    try:
        figures["curves"] = plot_curves(summary, pipes, conditions, study.iterations)
    except Exception as e:  # noqa: BLE001
        errors.append(f"plot_curves: {error_text(e)}")
    try:
        ov = plot_overlays(ds, K, corpus, records, conditions, study, study.overlay_cars)
        if ov is not None:
            figures["overlays"] = ov
        else:
            errors.append("plot_overlays: no car to show")
    except Exception as e:  # noqa: BLE001
        errors.append(f"plot_overlays: {error_text(e)}")
    return figures


def _config_json(study: StudyConfig, conditions: tuple[str, ...], data_dir: Path) -> dict:
    """The ``config`` part of the result."""
    return {"images": study.images, "seed": study.seed, "data_seed": study.data_seed,
            "scale": study.scale, "z_error": study.z_error, "lateral": study.lateral,
            "rot_deg": study.rot_deg, "iterations": study.iterations,
            "stop_iou": study.stop_iou, "prior_weight": study.prior_weight,
            "mask_offset": study.mask_offset, "mask_noise": study.mask_noise,
            "threads": study.threads, "conditions": list(conditions), "tag": study.tag,
            "data": str(data_dir)}


def run_study(study: StudyConfig) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Run the study; returns (result, figures). ``result`` holds ``config``, ``pipelines``,
    ``data``, ``summary``, ``errors``, the benchmarks, ``machine``, ``targets_text``,
    ``wall_s`` (s) and ``cars``; ``figures`` the images by name (``curves``, ``overlays``)."""
    t_start = time.perf_counter()
    load0 = [round(x, 2) for x in os.getloadavg()]
    data_dir = Path(study.data) if study.data else default_data_dir(study.data_seed, study.scale)
    if not study.data or not (data_dir / "train.csv").is_file():
        generate_dataset(data_dir, study.images, seed=study.data_seed, scale=study.scale,
                         progress=not study.no_progress)
    ds = load_kaggle(data_dir)
    ids = ds.image_ids[:study.images]
    K = ds.intrinsics()
    corpus = builtin_corpus()
    sim = similarity_matrix(corpus)
    pipes = select_pipelines(pipelines(study.iterations, study.threads, study.stop_iou,
                                       study.prior_weight), study.pipelines)
    conditions = select_conditions(study.conditions)
    errors: list[str] = []
    timing: dict = {}
    records: list[CarRecord] = []
    warm_up(ds, ids, K, corpus, errors)
    for index, iid in enumerate(tqdm(ids, desc="refine", unit="img",
                                     disable=study.no_progress)):
        try:
            records.extend(process_image(ds, iid, index, K, corpus, pipes, conditions, study,
                                         errors, timing))
        except Exception as e:  # noqa: BLE001 - one bad image must not kill the run
            errors.append(f"image {iid} ({index}): {error_text(e)}")
    summary = summarise(records, pipes, conditions, timing, sim, corpus, study.iterations,
                        errors)
    result: dict[str, Any] = {
        "config": _config_json(study, conditions, data_dir),
        "pipelines": {n: p.label for n, p in pipes.items()},
        "data": data_summary(len(ids), records), "summary": summary, "errors": errors,
    }
    if not study.no_bench:
        _benchmarks(study, ds, K, corpus, records, result)
    figures = _figures(study, ds, K, corpus, records, summary, pipes, conditions, errors)
    result["machine"] = {"cpu_count": os.cpu_count(), "python": platform.python_version(),
                         "numpy": np.__version__, "load_start": load0,
                         "load_end": [round(x, 2) for x in os.getloadavg()],
                         "platform": platform.platform()}
    result["targets_text"] = targets(result)
    result["wall_s"] = time.perf_counter() - t_start
    result["cars"] = car_rows(records)
    return result, figures
