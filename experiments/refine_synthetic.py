"""The Neural 6-DoF Mesh Refiner and GSI on a synthetic validation set (issue section 3).

Run: ``nice -n 19 python experiments/refine_synthetic.py`` (defaults: 20 images, about 6-8
minutes on 2 busy cores; ``--images N`` for more, ``--quick`` for a smoke run). Prints markdown
tables and the PASS/MISS lines of the targets and writes, atomically (temp file + os.replace),
``experiments/results/refine_synthetic.{md,json}``, ``refine_iou_curves.png`` and
``refine_overlays.png`` (``--out`` for another folder).

Data
----
A synthetic Kaggle-format set (:func:`nmr6d.synth.generate_dataset`, quarter scale 846 x 678,
data seed 1001 by default, which is not the seed of any training set in this project) is
generated into ``<tmp>/nmr6d_refine_synthetic_seed<S>_scale<s>`` when ``--data`` is not given
(the generator resumes, so later runs reuse it; a larger ``--images`` extends it). All its images
are the validation set. Every labelled car has a ground-truth instance mask (its *visible*
pixels: nearer cars occlude it) and a mask area at full resolution (``train_meta``).

Masks (two conditions, same start poses)
-----------------------------------------
* ``gt``: the ground-truth instance masks.
* ``degraded``: each mask degraded the way an instance-mask head degrades it (seeded per car):
  the signed distance to the mask's boundary (px, 0 between the boundary pixels) is shifted by
  a uniform offset in +-``--mask-offset`` x the box's long side (>= 0.75 px; > 0 dilates,
  < 0 erodes) plus smooth boundary noise (white noise on a grid of cells 0.15 x the long side,
  bicubic-upsampled, amplitude ``--mask-noise`` x the long side, >= 0.75 px) and thresholded;
  the result is resampled to the detector's 28 x 28 box-frame mask (``INTER_AREA``) and pasted
  back bilinearly (threshold 0.5), as :mod:`nmr6d.predict` pastes its masks. The refiner's and
  GSI's box is the degraded mask's box. An empty result falls back to the GT mask (counted).

Start poses (the way a regressor errs; seeded per image and car, shared by both conditions)
-----------------------------------------------------------------------------------------
* depth: z0 = z (1 + e), e = +-``--z-error`` x U(0.5, 1.5) (default 7 %: |e| in 3.5-10.5 %,
  mean 7 %, random sign);
* lateral: x0 = x + N(0, (``--lateral`` z)^2), y0 = y + N(0, (``--lateral`` z / 2)^2) metres
  (default 0.02: 0.76 m / 0.38 m standard deviation at 38 m);
* rotation: R0 = exp([omega]) R, omega about a random axis, |omega| = ``--rot-deg`` x
  U(0.5, 1.5) degrees (default 3: 1.5-4.5 degrees).

Pipelines (order as in the paper's ablation: regressed pose -> GSI -> NMR)
--------------------------------------------------------------------------
``perturbed`` (the start), ``gsi`` (GSI alone, paper rule: replace (x, y) by the box-centre ray
when the native mesh-mask IoU improves), then GSI followed by the refiner with
:class:`nmr6d.refine.RefineConfig` ``sgd`` (the paper: SGD lr 0.05, 20 iterations, stop at hard
IoU > 0.95, keep the best), ``sgd_R`` (the same with rotation, the paper's "NMR w. R"),
``rprop`` and ``adam`` (ours, image-aligned coordinates), ``rprop_occ`` (GSI and rprop with
``occlusion=True``: pixels that nearer cars' given masks cover are left out),
``rprop_occ_ds`` (the same after a depth search along each car's ray, +-12 %),
``rprop_occ_p`` / ``rprop_occ_ds_p`` (the two with the translation prior,
``RefineConfig.prior_weight`` = ``--prior-weight``, default
:data:`nmr6d.refine.RECOMMENDED_PRIOR_WEIGHT`; ``rprop_occ_ds_p`` is the recommended refiner,
whose numbers the translation target is read from), ``rprop_occ_s05`` (rprop_occ at a
fixed sigma, to show what annealing adds), ``rprop_occ_R`` (the same refining the rotation
too: our "NMR w. R") and ``rprop_nogsi`` (rprop straight from the perturbed pose, to show what
GSI adds), ``rprop_occ_ds_p20`` (the recommended one annealing over all 20 steps, the earlier
schedule). Our optimisers anneal sigma from 0.5 to 0.05 window px^2 over the first 10 steps
(``RefineConfig.sigma_final`` / ``sigma_steps``, see the refine module's "Soft edge and depth
bias"); the paper's
SGD keeps sigma 0.5. Rotation is refined only by ``sgd_R`` and ``rprop_occ_R``; every other
pipeline keeps the start rotation. Every refiner runs all cars of an image together
(:func:`nmr6d.refine.refine_image`), ROI windows capped at 128 px, one thread.

Metrics
-------
Per car: translation error |t - t*| (m) and relative |t - t*| / |t*|, relative depth error,
rotation error (deg), hard IoU against the given mask (native resolution; occlusion-weighted
for ``rprop_occ``, as the refiner sees it) and against the GT mask (unweighted, always).
Per pipeline: A3DP-Abs (:func:`nmr6d.metrics.evaluate_abs`, sim_mat of the built-in corpus
from :func:`nmr6d.similarity.similarity_matrix`, the GT model ids as predicted shapes, GT areas
from the instance masks, prediction areas from the rendered mesh, :func:`nmr6d.metrics.mesh_area`
at full resolution) and A3DP-Rel (:func:`nmr6d.metrics.evaluate_rel`); every prediction has
score 1. IoU-versus-iteration curves: each car's per-step hard IoU (``RefineResult.history``,
in its ROI window), held at its last value after the car stops, averaged over cars. "it->95%":
per car the first iteration whose IoU reaches 95 % of the best IoU of its history; "it->95%
gain": reaches 95 % of the best IoU gain over the start (median over cars that ran).

Timing (wall clock, one thread; the CPU time of this process beside it, since other jobs share
the 2 cores): per pipeline, time per image (GSI + refiner) and per car in the main loop; then
the benchmark targets: (1) 20 iterations of one car whose ROI window is 128 px on its long side
(``stop_iou`` > 1 so all 20 run; 3 repeats per car, median per car, median over cars);
(2) ``refine_image`` on 10 cars of a real synthetic image (images with >= 10 cars, the first
10; with the paper's stop rule, and with all 20 iterations forced); (3) with GT masks, the
median relative translation error of ``perturbed`` over that of ``rprop_occ_ds_p`` must be
>= 2.
The timed refiners are ``sgd`` (paper) and ``rprop`` / ``adam`` with sigma annealing.

Ablations (outputs named ``refine_synthetic_<tag>*``): ``--rot-deg 0 --tag rot0`` (exact start
rotations), ``--stop-iou 1.01 --tag nostop`` (no early stop), each e.g. with ``--conditions gt
--pipelines gsi,sgd,rprop,adam,rprop_occ --no-bench``. The prior's weight was chosen on the
default validation set (``--data-seed 1001``) from 0.02-0.2 with ``--prior-weight W
--pipelines perturbed,rprop_occ_p,rprop_occ_ds_p``, and checked on fresh sets
(``--data-seed 2002``, ``3003``; tags ``seed2002``, ``seed3003``); the annealing length
(``RefineConfig.sigma_steps`` = 10) likewise on the validation set from 5, 7, 10, 14 and 20
steps (temporary pipeline rows; ``rprop_occ_ds_p20`` keeps the 20-step one for comparison).

Robustness: a failing image, pipeline or car is caught and recorded (``errors`` in the JSON);
a pipeline that fails on an image is retried car by car; a car that still fails keeps its start
pose. Everything but the timings is deterministic for given seeds.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nmr6d.corpus import builtin_corpus  # noqa: E402
from nmr6d.data import KaggleDataset, load_kaggle  # noqa: E402
from nmr6d.formats import CarPose  # noqa: E402
from nmr6d.fsutil import atomic_write_bytes, atomic_write_image  # noqa: E402
from nmr6d.geometry import Intrinsics, pose_to_Rt, rotation_angle_deg, so3_exp  # noqa: E402
from nmr6d.metrics import evaluate_abs, evaluate_rel, mesh_area  # noqa: E402
from nmr6d.overlay import outline  # noqa: E402
from nmr6d.raster import MeshBatch, ViewSet, hard_rasterize  # noqa: E402
from nmr6d.refine import (  # noqa: E402
    RECOMMENDED_PRIOR_WEIGHT,
    CarInput,
    RefineConfig,
    RefineResult,
    make_window,
    mask_box,
    native_ious,
    ours_settings,
    projected_box,
    refine_car,
    refine_image,
)
from nmr6d.refine.gsi import GSIConfig, geometric_state_init  # noqa: E402
from nmr6d.similarity import similarity_matrix  # noqa: E402
from nmr6d.synth import canonical_euler, generate_dataset  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
_SALT_POSE, _SALT_MASK = 0x504F5345, 0x4D41534B  # "POSE", "MASK"
DETECTOR_MASK_PX = 28  # the detector's box-frame mask resolution (nmr6d.detector)
CONDITIONS = ("gt", "degraded")
CONDITION_LABEL = {"gt": "ground-truth masks", "degraded": "degraded (detector-like) masks"}


# --------------------------------------------------------------------------------------------
# Pipelines
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pipeline:
    """One row of the tables: optional GSI, then optionally the refiner with ``config``."""

    name: str
    label: str
    gsi: GSIConfig | None
    config: RefineConfig | None
    colour: tuple[int, int, int] = (0, 0, 0)  # BGR, for the plots


DEPTH_SEARCH = 0.12  # +-12 % along the ray: covers the regressor's 3.5-10.5 % depth errors
PRIOR_WEIGHT = RECOMMENDED_PRIOR_WEIGHT  # the *_p pipelines' translation prior (refine docs)
HEADLINE = "rprop_occ_ds_p"  # the recommended refiner (images hold occluding cars): target verdict


def pipelines(iterations: int, threads: int = 1, stop_iou: float = 0.95,
              prior_weight: float = PRIOR_WEIGHT) -> dict[str, Pipeline]:
    """The pipelines in table order (``iterations`` and ``stop_iou`` for every refiner;
    ``prior_weight`` for the ``*_p`` ones)."""
    g, go = GSIConfig(), GSIConfig(occlusion=True)

    def cfg(**kw: Any) -> RefineConfig:
        return RefineConfig(iterations=iterations, threads=threads, stop_iou=stop_iou, **kw)

    anneal = ours_settings("rprop")  # ours: sigma 0.5 -> 0.05 over 10 steps (refine docs)
    rows = [
        Pipeline("perturbed", "perturbed start (regressor-like)", None, None, (60, 60, 220)),
        Pipeline("gsi", "GSI", g, None, (200, 60, 200)),
        Pipeline("sgd", "GSI -> NMR (paper: SGD lr 0.05)", g, cfg(optimizer="sgd"),
                 (0, 170, 230)),
        Pipeline("sgd_R", "GSI -> NMR w. R (SGD)", g, cfg(optimizer="sgd", rotation=True),
                 (30, 100, 160)),
        Pipeline("rprop", "GSI -> rprop (ours), sigma annealed", g,
                 cfg(optimizer="rprop", **anneal), (40, 170, 40)),
        Pipeline("adam", "GSI -> adam, sigma annealed", g, cfg(optimizer="adam", **anneal),
                 (200, 120, 30)),
        Pipeline("rprop_occ", "GSI(occl.) -> rprop, occlusion=True, sigma annealed", go,
                 cfg(optimizer="rprop", occlusion=True, **anneal), (120, 120, 0)),
        Pipeline("rprop_occ_s05", "the same at a fixed sigma 0.5 (no annealing)", go,
                 cfg(optimizer="rprop", occlusion=True), (170, 170, 90)),
        Pipeline("rprop_occ_R", "rprop_occ that also refines the rotation (NMR w. R)", go,
                 cfg(optimizer="rprop", occlusion=True, rotation=True, **anneal),
                 (90, 60, 140)),
        Pipeline("rprop_occ_ds", "rprop_occ after a depth search along the ray (+-12 %)", go,
                 cfg(optimizer="rprop", occlusion=True, depth_search=DEPTH_SEARCH, **anneal),
                 (200, 40, 90)),
        Pipeline("rprop_occ_p", "rprop_occ with the translation prior", go,
                 cfg(optimizer="rprop", occlusion=True, prior_weight=prior_weight, **anneal),
                 (20, 120, 200)),
        Pipeline("rprop_occ_ds_p", "rprop_occ_ds with the translation prior", go,
                 cfg(optimizer="rprop", occlusion=True, depth_search=DEPTH_SEARCH,
                     prior_weight=prior_weight, **anneal), (120, 20, 200)),
        Pipeline("rprop_occ_ds_p20", "rprop_occ_ds_p with sigma annealed over all 20 steps",
                 go, cfg(optimizer="rprop", occlusion=True, depth_search=DEPTH_SEARCH,
                         prior_weight=prior_weight, **{**anneal, "sigma_steps": None}),
                 (60, 20, 120)),
        Pipeline("rprop_nogsi", "rprop without GSI, sigma annealed", None,
                 cfg(optimizer="rprop", **anneal), (150, 150, 150)),
    ]
    return {p.name: p for p in rows}


# --------------------------------------------------------------------------------------------
# Perturbations and mask degradation
# --------------------------------------------------------------------------------------------


def car_rng(seed: int, image_index: int, car_index: int, salt: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(image_index), int(car_index), int(salt)])


def perturb_pose(R: np.ndarray, t: np.ndarray, rng: np.random.Generator, z_error: float,
                 lateral: float, rot_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Regressor-like start pose (module docstring): R (3, 3), t (3,) metres -> (R0, t0)."""
    z = float(t[2])
    sign = 1.0 if rng.random() < 0.5 else -1.0
    e = sign * z_error * rng.uniform(0.5, 1.5)
    t0 = np.array([t[0] + rng.normal(0.0, lateral * z), t[1] + rng.normal(0.0, 0.5 * lateral * z),
                   z * (1.0 + e)])
    axis = rng.normal(size=3)
    axis /= max(np.linalg.norm(axis), 1e-12)
    ang = math.radians(rot_deg) * rng.uniform(0.5, 1.5)
    return so3_exp(axis * ang) @ R, t0


def degrade_mask(mask: np.ndarray, rng: np.random.Generator, offset_frac: float = 0.04,
                 noise_frac: float = 0.04) -> np.ndarray:
    """Detector-like degradation of a bool (H, W) mask (module docstring); bool (H, W)."""
    box = mask_box(mask)
    if box is None:
        return mask.copy()
    H, W = mask.shape
    size = max(box[2] - box[0], box[3] - box[1])
    pad = int(math.ceil(4 + 0.25 * size))
    u0, v0 = max(box[0] - pad, 0), max(box[1] - pad, 0)
    u1, v1 = min(box[2] + pad, W), min(box[3] + pad, H)
    crop = mask[v0:v1, u0:u1].astype(np.uint8)
    inside = cv2.distanceTransform(crop, cv2.DIST_L2, 5)
    outside = cv2.distanceTransform(1 - crop, cv2.DIST_L2, 5)
    sdf = np.where(crop > 0, inside - 0.5, -(outside - 0.5)).astype(np.float32)
    off = rng.uniform(-1.0, 1.0) * max(0.75, offset_frac * size)
    amp = max(0.75, noise_frac * size)
    cell = max(3.0, 0.15 * size)
    gh, gw = int(math.ceil(crop.shape[0] / cell)) + 2, int(math.ceil(crop.shape[1] / cell)) + 2
    noise = cv2.resize(rng.normal(size=(gh, gw)).astype(np.float32),
                       (crop.shape[1], crop.shape[0]), interpolation=cv2.INTER_CUBIC)
    noise *= amp / max(float(noise.std()), 1e-6)
    deg = (sdf + off + noise) > 0
    out = np.zeros_like(mask, dtype=bool)
    b2 = mask_box(deg)
    if b2 is None:
        return out
    # the detector's 28 x 28 box-frame mask, pasted back bilinearly (threshold 0.5)
    a0, c0, a1, c1 = b2
    sub = deg[c0:c1, a0:a1].astype(np.float32)
    small = cv2.resize(sub, (DETECTOR_MASK_PX, DETECTOR_MASK_PX), interpolation=cv2.INTER_AREA)
    back = cv2.resize(small, (a1 - a0, c1 - c0), interpolation=cv2.INTER_LINEAR) > 0.5
    out[v0 + c0:v0 + c1, u0 + a0:u0 + a1] = back
    return out


# --------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------


def _err(e: BaseException) -> str:
    tb = traceback.extract_tb(e.__traceback__)
    where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
    return f"{type(e).__name__}: {e}{where}"


def _f(x: float | None, nd: int = 3) -> str:
    if x is None or not np.isfinite(x):
        return "n/a"
    return f"{x:.{nd}f}"


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}x" if np.isfinite(a) and np.isfinite(b) and b > 0 else "n/a"


def _med(x: list[float] | np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("nan")


def _mean(x: list[float] | np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if x.size else float("nan")


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, np.integer | np.bool_):
        return o.item()
    if isinstance(o, float | np.floating):
        v = float(o)
        return round(v, 6) if math.isfinite(v) else None
    return o


def render_alone(v: np.ndarray, f: np.ndarray, R: np.ndarray, t: np.ndarray,
                 K: Intrinsics) -> np.ndarray:
    """Hard silhouette (K.height, K.width) bool of one car at (R, t), t metres."""
    hr = hard_rasterize(MeshBatch.pack([(v, f)]), [R], [t], ViewSet([K]))
    return hr.instance[0] >= 0


def iters_to_fraction(h: np.ndarray, frac: float = 0.95) -> tuple[int, int]:
    """(first step whose IoU >= frac x best IoU, first step reaching frac of the best gain)."""
    best = float(h.max())
    k_iou = int(np.argmax(h >= frac * best))
    gain = best - float(h[0])
    k_gain = 0 if gain <= 0 else int(np.argmax(h - h[0] >= frac * gain))
    return k_iou, k_gain


# --------------------------------------------------------------------------------------------
# Per-image processing
# --------------------------------------------------------------------------------------------


@dataclass
class CarRecord:
    image_id: str
    image_index: int
    car_index: int
    model_id: int
    t_gt: np.ndarray
    R_gt: np.ndarray
    mask_px: int
    visible_fraction: float | None
    t_start: np.ndarray
    R_start: np.ndarray
    area: float = 0.0  # visible pixels at full resolution (train_meta), for A3DP-Abs ranges
    degraded_px: int = 0
    degraded_iou: float = float("nan")  # IoU of the degraded mask with the GT mask
    degraded_fallback: bool = False
    # condition -> pipeline -> {"t", "R", "iou_given", "iou_gt", "iterations", "reason", ...}
    out: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)


def _run_refiner(inputs: list[CarInput], K: Intrinsics, cfg: RefineConfig,
                 errors: list[str], where: str) -> tuple[list[RefineResult | None], float, float]:
    """refine_image; on failure car by car (a failing car -> None). Returns (results, wall s,
    cpu s)."""
    w0, c0 = time.perf_counter(), time.process_time()
    try:
        res: list[RefineResult | None] = list(refine_image(inputs, K, cfg))
    except Exception as e:  # noqa: BLE001 - recorded, retried per car
        errors.append(f"{where}: refine_image failed ({_err(e)}); retrying car by car")
        res = []
        for i, c in enumerate(inputs):
            try:
                res.append(refine_car(c, K, cfg))
            except Exception as e2:  # noqa: BLE001
                errors.append(f"{where} car {i}: refine_car failed ({_err(e2)}); start kept")
                res.append(None)
    return res, time.perf_counter() - w0, time.process_time() - c0


def _run_gsi(inputs: list[CarInput], K: Intrinsics, cfg: GSIConfig, errors: list[str],
             where: str) -> tuple[np.ndarray, list[bool], float, float]:
    """GSI on all cars; (t (B, 3) to use, replaced flags, wall s, cpu s). A failure keeps t."""
    w0, c0 = time.perf_counter(), time.process_time()
    t = np.stack([c.t for c in inputs])
    rep = [False] * len(inputs)
    try:
        gr = geometric_state_init(inputs, K, cfg)
        t = np.stack([g.t for g in gr])
        rep = [bool(g.replaced) for g in gr]
    except Exception as e:  # noqa: BLE001
        errors.append(f"{where}: GSI failed ({_err(e)}); start kept")
    return t, rep, time.perf_counter() - w0, time.process_time() - c0


def process_image(ds: KaggleDataset, iid: str, index: int, K: Intrinsics, corpus: dict,
                  pipes: dict[str, Pipeline], conditions: tuple[str, ...], args: Any,
                  errors: list[str], timing: dict) -> list[CarRecord]:
    """Run every pipeline under every mask condition on one image; per-car records."""
    inst = ds.instance_mask(iid)
    if inst is None:
        raise ValueError(f"{iid}: no instance mask (train_instances/{iid}.png)")
    cars = ds.cars(iid)
    if not cars:
        return []
    records: list[CarRecord] = []
    gt_masks, deg_masks = [], []
    for k, c in enumerate(cars):
        R, t = pose_to_Rt(c.pose)
        R0, t0 = perturb_pose(R, t, car_rng(args.seed, index, k, _SALT_POSE), args.z_error,
                              args.lateral, args.rot_deg)
        m = inst == (k + 1)
        rec = CarRecord(iid, index, k, int(c.model_id), t, R, int(m.sum()), c.visible_rate,
                        t0, R0, float(c.area) if c.area is not None
                        else float(m.sum()) / args.scale ** 2)
        gt_masks.append(m)
        if "degraded" in conditions:
            d = degrade_mask(m, car_rng(args.seed, index, k, _SALT_MASK), args.mask_offset,
                             args.mask_noise)
            if not d.any():
                d, rec.degraded_fallback = m, True
            rec.degraded_px = int(d.sum())
            rec.degraded_iou = float((d & m).sum() / max((d | m).sum(), 1))
            deg_masks.append(d)
        records.append(rec)
    meshes = [(corpus[r.model_id].pose_vertices(), corpus[r.model_id].faces) for r in records]
    gt_inputs = [CarInput(v, f, r.R_start, r.t_start, m, model_id=r.model_id)
                 for (v, f), r, m in zip(meshes, records, gt_masks, strict=True)]
    mesh_batch = MeshBatch.pack(meshes)
    R_start = np.stack([r.R_start for r in records])
    t_start = np.stack([r.t_start for r in records])
    for cond in conditions:
        masks = gt_masks if cond == "gt" else deg_masks
        inputs = [CarInput(v, f, r.R_start, r.t_start, m, model_id=r.model_id)
                  for (v, f), r, m in zip(meshes, records, masks, strict=True)]
        gsi_cache: dict[bool, tuple[np.ndarray, list[bool], float, float]] = {}
        for name, p in pipes.items():
            where = f"image {iid} ({index}) {cond}/{name}"
            try:
                t_in, rep, gw, gc = t_start, [False] * len(records), 0.0, 0.0
                if p.gsi is not None:
                    key = p.gsi.occlusion
                    if key not in gsi_cache:
                        gsi_cache[key] = _run_gsi(inputs, K, p.gsi, errors, where)
                    t_in, rep, gw, gc = gsi_cache[key]
                res: list[RefineResult | None] = [None] * len(records)
                rw = rc = 0.0
                if p.config is not None:
                    run_in = [CarInput(c.vertices, c.faces, c.R, t_in[i], c.mask,
                                       model_id=c.model_id) for i, c in enumerate(inputs)]
                    res, rw, rc = _run_refiner(run_in, K, p.config, errors, where)
                R_out = np.stack([r.R if r is not None else R_start[i]
                                  for i, r in enumerate(res)])
                t_out = np.stack([r.t if r is not None else t_in[i] for i, r in enumerate(res)])
                occl = bool(p.config is not None and p.config.occlusion)
                iou_given = native_ious(inputs, K, R_out, t_out, mesh_batch, occlusion=occl,
                                        z_order=t_start[:, 2])
                iou_gt = native_ious(gt_inputs, K, R_out, t_out, mesh_batch)
                if p.gsi is not None or p.config is not None:
                    tm = timing.setdefault(cond, {}).setdefault(
                        name, {"wall": [], "cpu": [], "cars": []})
                    tm["wall"].append(gw + rw)
                    tm["cpu"].append(gc + rc)
                    tm["cars"].append(len(records))
                for i, rec in enumerate(records):
                    r = res[i]
                    o: dict[str, Any] = {"t": t_out[i], "R": R_out[i],
                                         "iou_given": float(iou_given[i]),
                                         "iou_gt": float(iou_gt[i]), "gsi_replaced": rep[i]}
                    if r is not None:
                        o.update(iterations=r.iterations, status=r.status, reason=r.reason,
                                 history=list(r.history), best_iteration=r.best_iteration)
                    elif p.config is not None:
                        o.update(iterations=0, status="failed", reason="exception", history=[])
                    rec.out.setdefault(cond, {})[name] = o
            except Exception as e:  # noqa: BLE001 - one bad pipeline must not kill the run
                errors.append(f"{where}: {_err(e)}")
    return records


# --------------------------------------------------------------------------------------------
# Summaries
# --------------------------------------------------------------------------------------------


def car_errors(rec: CarRecord, o: dict[str, Any]) -> dict[str, float]:
    d = o["t"] - rec.t_gt
    return {"abs": float(np.linalg.norm(d)),
            "rel": float(np.linalg.norm(d) / max(np.linalg.norm(rec.t_gt), 1e-9)),
            "z_rel": float(abs(d[2]) / max(abs(rec.t_gt[2]), 1e-9)),
            "rot_deg": float(rotation_angle_deg(o["R"], rec.R_gt))}


def pred_cars(records: list[CarRecord], cond: str, name: str, K_full: Intrinsics,
              corpus: dict, area_cache: dict) -> dict[str, list[CarPose]]:
    """ImageId -> predicted cars (GT model id, score 1, area of the rendered mesh at full
    resolution)."""
    out: dict[str, list[CarPose]] = {}
    for rec in records:
        o = rec.out.get(cond, {}).get(name)
        if o is None:
            continue
        key = (rec.image_id, rec.car_index, o["t"].tobytes(), o["R"].tobytes())
        if key not in area_cache:
            m = corpus[rec.model_id]
            area_cache[key] = float(mesh_area(m.pose_vertices(), m.faces, o["R"], o["t"],
                                              K_full))
        pose = np.concatenate([canonical_euler(o["R"]), o["t"]])
        out.setdefault(rec.image_id, []).append(CarPose(rec.model_id, pose, 1.0,
                                                        area_cache[key]))
    return out


def curves_and_speed(records: list[CarRecord], cond: str, name: str,
                     iterations: int) -> dict[str, Any]:
    """Mean IoU per iteration (histories held at their last value) and it->95% medians."""
    hs, k_iou, k_gain, its = [], [], [], []
    for rec in records:
        o = rec.out.get(cond, {}).get(name)
        if o is None or not o.get("history"):
            continue
        h = np.asarray(o["history"], dtype=np.float64)
        its.append(o["iterations"])
        a, b = iters_to_fraction(h)
        k_iou.append(a)
        k_gain.append(b)
        if len(h) < iterations + 1:
            h = np.concatenate([h, np.full(iterations + 1 - len(h), h[-1])])
        hs.append(h[:iterations + 1])
    if not hs:
        return {"n_cars": 0}
    H = np.stack(hs)
    return {"n_cars": len(hs), "mean_iou_per_iteration": H.mean(0).tolist(),
            "it95_iou_median": _med(k_iou), "it95_gain_median": _med(k_gain),
            "iterations_mean": _mean(its), "iterations_median": _med(its),
            "stopped_early_fraction": float(np.mean(np.asarray(its) < iterations))}


#: Car groups of the breakdown table: visible fraction (and mask size, px at the data scale).
VIS_BUCKETS = {
    "vis>=0.9": lambda r: _vis(r) >= 0.9,
    "0.5<=vis<0.9": lambda r: 0.5 <= _vis(r) < 0.9,
    "vis<0.5": lambda r: _vis(r) < 0.5,
    "vis>=0.9 & <600 px": lambda r: _vis(r) >= 0.9 and r.mask_px < 600,
    "vis>=0.9 & >=2000 px": lambda r: _vis(r) >= 0.9 and r.mask_px >= 2000,
}


def _vis(r: CarRecord) -> float:
    """Visible fraction (visible / alone pixels inside the frame; 1 when unknown)."""
    return 1.0 if r.visible_fraction is None else float(r.visible_fraction)


def summarise(records: list[CarRecord], pipes: dict[str, Pipeline], conditions: tuple[str, ...],
              timing: dict, sim: np.ndarray, corpus: dict, iterations: int,
              errors: list[str]) -> dict[str, Any]:
    gt = {}
    for rec in records:
        gt.setdefault(rec.image_id, [])
    K_full = Intrinsics.kaggle()
    area_cache: dict = {}
    summary: dict[str, Any] = {}
    for cond in conditions:
        summary[cond] = {}
        for name, p in pipes.items():
            recs = [r for r in records if name in r.out.get(cond, {})]
            if not recs:
                summary[cond][name] = {"n_cars": 0}
                continue
            errs = [car_errors(r, r.out[cond][name]) for r in recs]
            row: dict[str, Any] = {
                "label": p.label, "n_cars": len(recs),
                "trans_abs_median_m": _med([e["abs"] for e in errs]),
                "trans_abs_mean_m": _mean([e["abs"] for e in errs]),
                "trans_rel_median": _med([e["rel"] for e in errs]),
                "trans_rel_mean": _mean([e["rel"] for e in errs]),
                "z_rel_median": _med([e["z_rel"] for e in errs]),
                "rot_median_deg": _med([e["rot_deg"] for e in errs]),
                "iou_given_mean": _mean([r.out[cond][name]["iou_given"] for r in recs]),
                "iou_gt_mean": _mean([r.out[cond][name]["iou_gt"] for r in recs]),
                "gsi_replaced_fraction": (float(np.mean([r.out[cond][name]["gsi_replaced"]
                                                         for r in recs]))
                                          if p.gsi is not None else None),
            }
            row["by_visibility"] = {}
            for b, pred in VIS_BUCKETS.items():
                sel = [e["rel"] for r, e in zip(recs, errs, strict=True) if pred(r)]
                row["by_visibility"][b] = {"n": len(sel), "trans_rel_median": _med(sel)}
            try:
                pred = pred_cars(recs, cond, name, K_full, corpus, area_cache)
                gt_c = {r.image_id: [] for r in recs}
                for r in recs:
                    gt_c[r.image_id].append(CarPose(r.model_id, np.concatenate(
                        [canonical_euler(r.R_gt), r.t_gt]), 1.0, r.area))
                row["a3dp_abs"] = evaluate_abs(gt_c, pred, sim).to_dict()
                row["a3dp_rel"] = evaluate_rel(gt_c, pred).to_dict()
            except Exception as e:  # noqa: BLE001
                errors.append(f"metrics {cond}/{name}: {_err(e)}")
            tm = timing.get(cond, {}).get(name)
            if tm and tm["wall"]:
                ncars = float(np.sum(tm["cars"]))
                row["time_per_image_mean_s"] = _mean(tm["wall"])
                row["time_per_image_median_s"] = _med(tm["wall"])
                row["time_per_car_ms"] = 1e3 * float(np.sum(tm["wall"])) / max(ncars, 1.0)
                row["cpu_per_car_ms"] = 1e3 * float(np.sum(tm["cpu"])) / max(ncars, 1.0)
            if p.config is not None:
                row["convergence"] = curves_and_speed(recs, cond, name, iterations)
            summary[cond][name] = row
    return summary


# --------------------------------------------------------------------------------------------
# Benchmarks (targets 1 and 2)
# --------------------------------------------------------------------------------------------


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
        cfg = RefineConfig(optimizer=opt, iterations=iterations, stop_iou=1.01,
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
        out[opt] = {"wall_ms_median": 1e3 * _med(walls), "cpu_ms_median": 1e3 * _med(cpus),
                    "wall_ms_per_car": [1e3 * x for x in walls],
                    "steps_median": _med(steps)}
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
                               stop_iou=1.01 if forced else 0.95, **ours_settings(opt))
            refine_image(sets[0][:2], K, cfg)  # warm-up
            walls, cpus = [], []
            for cars in sets:
                w0, c0 = time.perf_counter(), time.process_time()
                refine_image(cars, K, cfg)
                walls.append(time.perf_counter() - w0)
                cpus.append(time.process_time() - c0)
            out[f"{opt}{'_forced' if forced else ''}"] = {
                "wall_s_median": _med(walls), "cpu_s_median": _med(cpus), "wall_s": walls}
    return out


# --------------------------------------------------------------------------------------------
# Plots (cv2)
# --------------------------------------------------------------------------------------------


def _text(img, s, org, scale=0.45, colour=(20, 20, 20), thick=1) -> None:
    cv2.putText(img, s, (int(org[0]), int(org[1])), cv2.FONT_HERSHEY_SIMPLEX, scale, colour,
                thick, cv2.LINE_AA)


def plot_curves(summary: dict, pipes: dict[str, Pipeline], conditions: tuple[str, ...],
                iterations: int) -> np.ndarray:
    """Mean hard IoU per iteration, one panel per mask condition, one line per refiner."""
    pw, ph, ml, mr, mt, mb = 560, 420, 60, 20, 40, 50
    names = [n for n, p in pipes.items() if p.config is not None]
    img = np.full((ph + 130, pw * len(conditions), 3), 255, np.uint8)
    curves = {c: {n: summary[c][n]["convergence"]["mean_iou_per_iteration"]
                  for n in names if summary.get(c, {}).get(n, {}).get("convergence", {})
                  .get("mean_iou_per_iteration")} for c in conditions}
    vals = [v for c in curves.values() for ys in c.values() for v in ys]
    lo = math.floor(min(vals, default=0.0) * 20) / 20
    hi = min(1.0, math.ceil(max(vals, default=1.0) * 20) / 20)
    if hi - lo < 0.1:
        lo = max(0.0, hi - 0.1)
    for ci, cond in enumerate(conditions):
        x0 = ci * pw
        X0, X1, Y0, Y1 = x0 + ml, x0 + pw - mr, mt, ph - mb

        def px(it: float, y: float, X0: int = X0, X1: int = X1, Y0: int = Y0,
               Y1: int = Y1) -> tuple[int, int]:
            fx = it / max(iterations, 1)
            fy = (y - lo) / (hi - lo)
            return int(round(X0 + fx * (X1 - X0))), int(round(Y1 - fy * (Y1 - Y0)))

        nt = int(round((hi - lo) / 0.05))
        for k in range(nt + 1):
            y = lo + 0.05 * k
            _, yy = px(0, y)
            cv2.line(img, (X0, yy), (X1, yy), (225, 225, 225), 1)
            _text(img, f"{y:.2f}", (x0 + 14, yy + 4), 0.4)
        step = max(1, int(math.ceil(iterations / 10)))
        for it in range(0, iterations + 1, step):
            xx, _ = px(it, lo)
            cv2.line(img, (xx, Y0), (xx, Y1), (235, 235, 235), 1)
            _text(img, str(it), (xx - 6, Y1 + 18), 0.4)
        cv2.rectangle(img, (X0, Y0), (X1, Y1), (80, 80, 80), 1)
        _text(img, f"mean hard IoU vs iteration: {CONDITION_LABEL[cond]}", (X0, 25), 0.5)
        _text(img, "iteration", ((X0 + X1) // 2 - 30, Y1 + 38), 0.45)
        for n, ys in curves[cond].items():
            pts = np.array([px(i, y) for i, y in enumerate(ys)], np.int32)
            cv2.polylines(img, [pts], False, pipes[n].colour, 2, cv2.LINE_AA)
            for q in pts:
                cv2.circle(img, tuple(int(a) for a in q), 2, pipes[n].colour, -1, cv2.LINE_AA)
    # legend
    ly = ph + 10
    for k, n in enumerate(names):
        xx = 20 + (k % 3) * 370
        yy = ly + 22 * (k // 3) + 12
        cv2.line(img, (xx, yy - 4), (xx + 30, yy - 4), pipes[n].colour, 3, cv2.LINE_AA)
        _text(img, f"{n}: {pipes[n].label}", (xx + 38, yy), 0.42)
    _text(img, "Each car's per-step hard IoU in its ROI window, held at its last value after it "
               "stops (IoU > 0.95); rprop_occ: occlusion-weighted IoU.",
          (20, ly + 22 * ((len(names) + 2) // 3) + 20), 0.4, (90, 90, 90))
    return img


OVERLAY_SHOW = [("perturbed", (60, 60, 255)), ("gsi", (255, 80, 255)),
                ("sgd", (0, 220, 255)), ("rprop", (60, 230, 60)), ("rprop_occ", (255, 200, 0))]


def plot_overlays(ds: KaggleDataset, K: Intrinsics, corpus: dict, records: list[CarRecord],
                  conditions: tuple[str, ...], args: Any, n_cars: int) -> np.ndarray | None:
    """Given mask (tinted) and outlines of the start / GSI / paper SGD / rprop / rprop with
    occlusion poses for a few cars (spread over the range of start IoUs), one row per mask
    condition."""
    show = [(n, col) for n, col in OVERLAY_SHOW
            if all(n in r.out.get(c, {}) for r in records for c in conditions)]
    cand = [r for r in records if r.mask_px >= 150] if show else []
    if not cand:
        return None
    cand.sort(key=lambda r: (r.out[conditions[0]]["perturbed"]["iou_gt"], r.image_id,
                             r.car_index))
    idx = np.unique(np.linspace(0, len(cand) - 1, min(n_cars, len(cand))).round().astype(int))
    chosen = [cand[i] for i in idx]
    tile_h, tile_w = 220, 300
    rows = []
    for cond in conditions:
        tiles = []
        for rec in chosen:
            rgb = ds.load_image(rec.image_id)
            inst = ds.instance_mask(rec.image_id)
            gtm = inst == rec.car_index + 1
            given = gtm if cond == "gt" else degrade_mask(
                gtm, car_rng(args.seed, rec.image_index, rec.car_index, _SALT_MASK),
                args.mask_offset, args.mask_noise)
            if cond != "gt" and not given.any():
                given = gtm
            m = corpus[rec.model_id]
            sil = {n: render_alone(m.pose_vertices(), m.faces, rec.out[cond][n]["R"],
                                   rec.out[cond][n]["t"], K) for n, _ in show}
            union = gtm | given
            for s in sil.values():
                union |= s
            ys, xs = np.nonzero(union)
            size = max(xs.max() - xs.min(), ys.max() - ys.min())
            mg = int(4 + 0.1 * size)
            y0, y1 = max(ys.min() - mg, 0), min(ys.max() + mg + 1, K.height)
            x0, x1 = max(xs.min() - mg, 0), min(xs.max() + mg + 1, K.width)
            sc = min((tile_h - 40) / (y1 - y0), tile_w / (x1 - x0))
            W_, H_ = max(1, int((x1 - x0) * sc)), max(1, int((y1 - y0) * sc))

            def up(a: np.ndarray, W_: int = W_, H_: int = H_, y0: int = y0, y1: int = y1,
                   x0: int = x0, x1: int = x1) -> np.ndarray:
                return cv2.resize(a[y0:y1, x0:x1].astype(np.uint8), (W_, H_),
                                  interpolation=cv2.INTER_NEAREST) > 0

            bgr = cv2.cvtColor(rgb[y0:y1, x0:x1], cv2.COLOR_RGB2BGR)
            bgr = cv2.resize(bgr, (W_, H_), interpolation=cv2.INTER_LINEAR)
            bgr = (bgr * 0.45).astype(np.uint8)
            gm = up(given)
            bgr[gm] = (0.5 * bgr[gm] + 0.5 * np.array([200, 160, 120])).astype(np.uint8)
            if cond != "gt":
                bgr[outline(up(gtm), 1)] = (255, 255, 255)
            for n, col in show:
                bgr[outline(up(sil[n]), 2)] = col
            tile = np.full((tile_h, tile_w, 3), 255, np.uint8)
            tile[:H_, :W_] = bgr
            o = rec.out[cond]
            _text(tile, f"{rec.image_id} car {rec.car_index}  z={rec.t_gt[2]:.0f} m",
                  (2, tile_h - 26), 0.38)
            _text(tile, "IoU(GT) " + " ".join(f"{o[n]['iou_gt']:.2f}" for n, _ in show),
                  (2, tile_h - 10), 0.38)
            tiles.append(tile)
        row = np.concatenate(tiles, 1)
        head = np.full((24, row.shape[1], 3), 255, np.uint8)
        _text(head, CONDITION_LABEL[cond] + (" (white: GT mask outline)" if cond != "gt" else ""),
              (4, 17), 0.5)
        rows.append(np.concatenate([head, row], 0))
    legend = np.full((30, rows[0].shape[1], 3), 255, np.uint8)
    _text(legend, "tinted: mask given to the refiner;", (4, 20), 0.45)
    xx = 270
    for n, col in show:
        cv2.line(legend, (xx, 15), (xx + 25, 15), col, 3)
        _text(legend, n, (xx + 30, 20), 0.45)
        xx += 45 + 8 * len(n)
    _text(legend, "(IoU numbers in this order)", (xx + 10, 20), 0.4, (90, 90, 90))
    return np.concatenate([legend, *rows], 0)


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------


def tables(result: dict[str, Any]) -> str:
    s = result["summary"]
    cfg = result["config"]
    lines = [f"# Refiner and GSI on synthetic data ({result['data']['n_images']} images, "
             f"{result['data']['n_cars']} cars)", ""]
    lines.append(
        f"Start poses: z error +-{100 * cfg['z_error']:.0f}% x U(0.5, 1.5), lateral sd "
        f"{cfg['lateral']:g} z (x) / {cfg['lateral'] / 2:g} z (y) m, rotation "
        f"{cfg['rot_deg']:g} deg x U(0.5, 1.5); seed {cfg['seed']}, data seed "
        f"{cfg['data_seed']}, scale {cfg['scale']:g}. Pipeline order: perturbed -> GSI -> "
        f"refiner ({cfg['iterations']} iterations, stop at IoU > {cfg['stop_iou']:g}, keep best, "
        "128 px ROI).")
    lines.append("")
    for cond in result["config"]["conditions"]:
        lines += [f"## {CONDITION_LABEL[cond]}", "",
                  "| pipeline | med abs t err (m) | mean abs (m) | med rel | mean rel | "
                  "med rel z | med rot (deg) | IoU given | IoU GT | GSI repl. | ms/car | "
                  "CPU ms/car | s/image | iters | it->95% IoU | it->95% gain |",
                  "|---|" + "---|" * 15]
        for name, row in s[cond].items():
            if not row.get("n_cars"):
                lines.append(f"| {name} | (no cars) |" + " |" * 14)
                continue
            cv = row.get("convergence", {})
            lines.append("| " + " | ".join([
                f"{name}", _f(row["trans_abs_median_m"]), _f(row["trans_abs_mean_m"]),
                _f(row["trans_rel_median"], 4), _f(row["trans_rel_mean"], 4),
                _f(row["z_rel_median"], 4), _f(row["rot_median_deg"], 2),
                _f(row["iou_given_mean"]), _f(row["iou_gt_mean"]),
                _f(row["gsi_replaced_fraction"], 2), _f(row.get("time_per_car_ms"), 1),
                _f(row.get("cpu_per_car_ms"), 1),
                _f(row.get("time_per_image_mean_s"), 3),
                _f(cv.get("iterations_mean"), 1), _f(cv.get("it95_iou_median"), 1),
                _f(cv.get("it95_gain_median"), 1)]) + " |")
        lines += ["", "Median relative translation error by visible fraction (visible / "
                  "unoccluded pixels) and mask size (px in the data's images); x: how "
                  "many times smaller than the perturbed start's:",
                  "", "| pipeline | all | " + " | ".join(
                      f"{b} (n={s[cond]['perturbed']['by_visibility'][b]['n']})"
                      for b in VIS_BUCKETS) + " |", "|---|" + "---|" * (1 + len(VIS_BUCKETS))]
        base = s[cond]["perturbed"]
        for name, row in s[cond].items():
            if not row.get("n_cars"):
                continue
            v, v0 = row["trans_rel_median"], base["trans_rel_median"]
            cells = [f"{_f(v, 4)} ({_ratio(v0, v)})"]
            for b in VIS_BUCKETS:
                v, v0 = row["by_visibility"][b]["trans_rel_median"], \
                    base["by_visibility"][b]["trans_rel_median"]
                cells.append(f"{_f(v, 4)} ({_ratio(v0, v)})")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines += ["", "| pipeline | Abs mAP | Abs c0 | Abs c5 | Abs c9 | AP^S | AP^M | AP^L | "
                  "Rel mAP | Rel 0.1/50 | Rel 0.05/25 | Rel 0.01/5 |", "|---|" + "---|" * 11]
        for name, row in s[cond].items():
            a, r = row.get("a3dp_abs"), row.get("a3dp_rel")
            if not a or not r:
                lines.append(f"| {name} | n/a |" + " |" * 10)
                continue
            pc, pr = a["AP_per_criterion"], r["AP_per_pair"]
            lines.append("| " + " | ".join([
                name, _f(a["AP"]), _f(pc[0]), _f(pc[5]), _f(pc[9]), _f(a["AP_small"]),
                _f(a["AP_medium"]), _f(a["AP_large"]), _f(r["mAP"]), _f(pr[0]), _f(pr[5]),
                _f(pr[9])]) + " |")
        lines.append("")
    lines.append("IoU given: hard IoU with the mask the refiner was given (for `rprop_occ` "
                 "occlusion-weighted, as that refiner sees it); IoU GT: with the GT instance "
                 "mask (visible pixels), unweighted. ms/car and s/image: GSI + refiner, wall "
                 "clock in the main loop.")
    lines.append("")
    lines.append("Pipelines: " + "; ".join(f"`{n}` = {p}" for n, p in
                                           result["pipelines"].items()) + ".")
    lines += ["", "## Benchmarks and targets", ""]
    b1 = result.get("bench_single_car", {})
    if b1.get("n_cars"):
        lines += [f"One car, {b1['iterations']} forced iterations, start window "
                  f"{b1['roi_px']} px long side ({b1['n_cars']} cars, median of "
                  f"{b1['repeats']} runs each):", "",
                  "| optimiser | wall ms (median) | CPU ms (median) |", "|---|---|---|"]
        for opt in ("sgd", "rprop", "adam"):
            if opt in b1:
                lines.append(f"| {opt} | {_f(b1[opt]['wall_ms_median'], 1)} | "
                             f"{_f(b1[opt]['cpu_ms_median'], 1)} |")
        lines.append("")
    b2 = result.get("bench_image", {})
    if b2.get("n_images"):
        lines += [f"refine_image, {b2['cars_per_image']} cars of one image "
                  f"({b2['n_images']} images{', cars pooled over images' if b2['pooled'] else ''}"
                  f", {b2['iterations']} iterations):", "",
                  "| optimiser | wall s (stop rule) | CPU s | wall s (all steps) | CPU s |",
                  "|---|---|---|---|---|"]
        for opt in ("sgd", "rprop"):
            if opt in b2:
                a, f_ = b2[opt], b2.get(f"{opt}_forced", {})
                lines.append(f"| {opt} | {_f(a['wall_s_median'])} | {_f(a['cpu_s_median'])} | "
                             f"{_f(f_.get('wall_s_median'))} | {_f(f_.get('cpu_s_median'))} |")
        lines.append("")
    lines += ["```"] + result["targets_text"] + ["```", ""]
    m = result["machine"]
    lines.append(f"Machine: {m['cpu_count']} cores, load average {m['load_start']} at start and "
                 f"{m['load_end']} at the end (other jobs share the cores: wall times include "
                 f"waiting; CPU times do not), Python {m['python']}, numpy {m['numpy']}. "
                 f"Total run {result['wall_s']:.0f} s.")
    if result["errors"]:
        lines += ["", f"Errors ({len(result['errors'])}, first 20):", ""]
        lines += [f"- {e}" for e in result["errors"][:20]]
    deg = result["data"].get("degraded_fallbacks", 0)
    names = output_names(cfg.get("tag", ""))
    lines += ["", f"Degraded masks: mean IoU with the GT mask "
                  f"{_f(result['data']['degraded_vs_gt_iou_mean'])}; {deg} came out empty and "
                  "fell back to the GT mask.",
              f"Plots: `{names['curves']}`, `{names['overlays']}`."]
    return "\n".join(lines) + "\n"


def _verdict(ok: bool, applies: bool) -> str:
    return ("PASS" if ok else "MISS") if applies else "N/A "


def targets(result: dict[str, Any]) -> list[str]:
    """PASS / MISS lines of the targets (N/A when run at other settings than the targets':
    20 iterations; a 7 % z error for the translation target)."""
    out = []
    b1 = result.get("bench_single_car", {})
    if b1.get("n_cars") and "rprop" in b1:
        v = b1["rprop"]["wall_ms_median"]
        vals = ", ".join(f"{o} {b1[o]['wall_ms_median']:.0f} ms (CPU "
                         f"{b1[o]['cpu_ms_median']:.0f})" for o in ("sgd", "rprop", "adam")
                         if o in b1)
        ap = b1["iterations"] == 20
        out.append(f"{_verdict(v <= 100, ap)}  one car, {b1['iterations']} iterations, "
                   f"{b1['roi_px']}^2 ROI: median {v:.1f} ms (target <= 100 ms) [{vals}]")
        out.append(f"{_verdict(v <= 60, ap)}  stretch: same <= 60 ms: {v:.1f} ms")
    elif "bench_single_car" not in result:
        out.append("N/A   one car at 128^2 ROI: benchmarks not run (--no-bench)")
    else:
        out.append("MISS  one car at 128^2 ROI: no car with a 128 px window in the data")
    b2 = result.get("bench_image", {})
    if b2.get("n_images") and "rprop" in b2:
        v = b2["rprop"]["wall_s_median"]
        vf = b2.get("rprop_forced", {}).get("wall_s_median", float("nan"))
        vs = b2.get("sgd", {}).get("wall_s_median", float("nan"))
        ap = b2["iterations"] == 20 and b2["cars_per_image"] == 10
        out.append(f"{_verdict(v <= 0.5, ap)}  image of {b2['cars_per_image']} cars "
                   f"(rprop, stop rule): median {v:.3f} s (target <= 0.5 s) [all "
                   f"{b2['iterations']} steps {vf:.3f} s; paper SGD {vs:.3f} s; "
                   f"CPU {b2['rprop']['cpu_s_median']:.3f} s]")
    elif "bench_image" not in result:
        out.append("N/A   image of 10 cars: benchmarks not run (--no-bench)")
    else:
        out.append("MISS  image of 10 cars: no image to time")
    g = result["summary"].get("gt", {})
    h = HEADLINE if g.get(HEADLINE, {}).get("n_cars") else "rprop"
    if g.get("perturbed", {}).get("n_cars") and g.get(h, {}).get("n_cars"):
        r0 = g["perturbed"]["trans_rel_median"]
        parts = [f"{n} {r0 / v['trans_rel_median']:.2f}x" for n, v in g.items()
                 if n != "perturbed" and v.get("n_cars")]
        ratio = r0 / g[h]["trans_rel_median"]
        ap = abs(result["config"]["z_error"] - 0.07) < 1e-9 and \
            result["config"]["iterations"] == 20
        out.append(f"{_verdict(ratio >= 2, ap)}  GT masks, "
                   f"{100 * result['config']['z_error']:.0f}% z perturbation: median relative "
                   f"translation error {r0:.4f} -> {g[h]['trans_rel_median']:.4f} ({h}), "
                   f"falls {ratio:.2f}x (target >= 2x; stop at IoU > "
                   f"{result['config']['stop_iou']:g}) [{', '.join(parts)}]")
        b = "vis>=0.9"
        r0v = g["perturbed"]["by_visibility"][b]["trans_rel_median"]
        parts = [f"{n} {_ratio(r0v, g[n]['by_visibility'][b]['trans_rel_median'])}"
                 for n in ("sgd", "rprop", "adam", "rprop_occ", "rprop_occ_s05", "rprop_occ_ds",
                           "rprop_occ_p", "rprop_occ_ds_p")
                 if g.get(n, {}).get("n_cars")]
        out.append(f"info  the same on the {g['perturbed']['by_visibility'][b]['n']} cars with "
                   f"visible fraction >= 0.9: {', '.join(parts)}")
    else:
        out.append("MISS  relative translation error: no GT-mask results")
    return out


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def output_names(tag: str) -> dict[str, str]:
    """File names of the outputs; a ``tag`` names them all ``refine_synthetic_<tag>*``."""
    if not tag:
        return {"md": "refine_synthetic.md", "json": "refine_synthetic.json",
                "curves": "refine_iou_curves.png", "overlays": "refine_overlays.png"}
    b = f"refine_synthetic_{tag}"
    return {"md": f"{b}.md", "json": f"{b}.json", "curves": f"{b}_iou_curves.png",
            "overlays": f"{b}_overlays.png"}


def default_data_dir(seed: int, scale: float) -> Path:
    return Path(tempfile.gettempdir()) / f"nmr6d_refine_synthetic_seed{seed}_scale{scale:g}"


def run_experiment(args: argparse.Namespace) -> dict[str, Any]:
    t_start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.tag and not all(ch.isalnum() or ch in "-_" for ch in args.tag):
        raise ValueError(f"--tag must be letters, digits, '-' or '_', got {args.tag!r}")
    names = output_names(args.tag)
    load0 = [round(x, 2) for x in os.getloadavg()]
    data_dir = Path(args.data) if args.data else default_data_dir(args.data_seed, args.scale)
    if not args.data or not (data_dir / "train.csv").is_file():
        generate_dataset(data_dir, args.images, seed=args.data_seed, scale=args.scale,
                         progress=not args.no_progress)
    ds = load_kaggle(data_dir)
    ids = ds.image_ids[:args.images]
    K = ds.intrinsics()
    corpus = builtin_corpus()
    sim = similarity_matrix(corpus)
    pipes = pipelines(args.iterations, args.threads, args.stop_iou, args.prior_weight)
    if args.pipelines:
        keep = [p.strip() for p in args.pipelines.split(",") if p.strip()]
        bad = [p for p in keep if p not in pipes]
        if bad:
            raise ValueError(f"unknown pipelines {bad}; known: {list(pipes)}")
        pipes = {k: v for k, v in pipes.items() if k in keep or k == "perturbed"}
    conditions = tuple(c for c in CONDITIONS if c in args.conditions.split(","))
    errors: list[str] = []
    timing: dict = {}
    records: list[CarRecord] = []

    # warm-up (kernel load / first-call costs), untimed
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
        errors.append(f"warm-up: {_err(e)}")

    for index, iid in enumerate(tqdm(ids, desc="refine", unit="img",
                                     disable=args.no_progress)):
        try:
            records.extend(process_image(ds, iid, index, K, corpus, pipes, conditions, args,
                                         errors, timing))
        except Exception as e:  # noqa: BLE001 - one bad image must not kill the run
            errors.append(f"image {iid} ({index}): {_err(e)}")

    summary = summarise(records, pipes, conditions, timing, sim, corpus, args.iterations, errors)
    result: dict[str, Any] = {
        "config": {"images": args.images, "seed": args.seed, "data_seed": args.data_seed,
                   "scale": args.scale, "z_error": args.z_error, "lateral": args.lateral,
                   "rot_deg": args.rot_deg, "iterations": args.iterations,
                   "stop_iou": args.stop_iou, "prior_weight": args.prior_weight,
                   "mask_offset": args.mask_offset, "mask_noise": args.mask_noise,
                   "threads": args.threads, "conditions": list(conditions), "tag": args.tag,
                   "data": str(data_dir)},
        "pipelines": {n: p.label for n, p in pipes.items()},
        "data": {"n_images": len(ids), "n_cars": len(records),
                 "cars_per_image_mean": len(records) / max(len(ids), 1),
                 "mask_px_median": _med([r.mask_px for r in records]),
                 "z_median_m": _med([r.t_gt[2] for r in records]),
                 "degraded_fallbacks": int(sum(r.degraded_fallback for r in records)),
                 "degraded_vs_gt_iou_mean": _mean([r.degraded_iou for r in records])},
        "summary": summary, "errors": errors,
    }
    if not args.no_bench:
        try:
            result["bench_single_car"] = bench_single_car(
                ds, K, corpus, records, args.bench_cars, args.bench_iterations, args.bench_reps)
        except Exception as e:  # noqa: BLE001
            errors.append(f"bench_single_car: {_err(e)}")
        try:
            result["bench_image"] = bench_image(ds, K, corpus, records, args.bench_images,
                                                args.bench_iterations)
        except Exception as e:  # noqa: BLE001
            errors.append(f"bench_image: {_err(e)}")
    try:
        img = plot_curves(summary, pipes, conditions, args.iterations)
        atomic_write_image(out / names["curves"], img)
    except Exception as e:  # noqa: BLE001
        errors.append(f"plot_curves: {_err(e)}")
    try:
        ov = plot_overlays(ds, K, corpus, records, conditions, args, args.overlay_cars)
        if ov is not None:
            atomic_write_image(out / names["overlays"], ov)
        else:
            errors.append("plot_overlays: no car to show")
    except Exception as e:  # noqa: BLE001
        errors.append(f"plot_overlays: {_err(e)}")
    result["machine"] = {"cpu_count": os.cpu_count(), "python": platform.python_version(),
                         "numpy": np.__version__, "load_start": load0,
                         "load_end": [round(x, 2) for x in os.getloadavg()],
                         "platform": platform.platform()}
    result["targets_text"] = targets(result)
    result["wall_s"] = time.perf_counter() - t_start
    result["cars"] = [
        {"image_id": r.image_id, "car": r.car_index, "model_id": r.model_id,
         "t_gt": r.t_gt, "t_start": r.t_start, "mask_px": r.mask_px,
         "degraded_px": r.degraded_px, "visible_fraction": r.visible_fraction,
         "out": {c: {n: {"t": o["t"], "trans_rel": car_errors(r, o)["rel"],
                         "rot_deg": car_errors(r, o)["rot_deg"], "iou_given": o["iou_given"],
                         "iou_gt": o["iou_gt"], "iterations": o.get("iterations"),
                         "reason": o.get("reason")}
                     for n, o in d.items()} for c, d in r.out.items()}}
        for r in records]
    md = tables(result)
    atomic_write_bytes(out / names["json"], result_json(result).encode("utf-8"))
    atomic_write_bytes(out / names["md"], md.encode("utf-8"))
    result["markdown"] = md
    return result


def result_json(result: dict[str, Any]) -> str:
    """The result as JSON: indented, but one line per car record (keeps the file small)."""
    head = _jsonable({k: v for k, v in result.items() if k not in ("cars", "markdown")})
    cars = [json.dumps(_jsonable(c), separators=(",", ":")) for c in result.get("cars", [])]
    text = json.dumps(head, indent=1)
    return text[:-2] + ',\n "cars": [\n  ' + ",\n  ".join(cars) + "\n ]\n}\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--images", type=int, default=20, help="validation images (default 20)")
    p.add_argument("--data", default=None,
                   help="a synthetic Kaggle-format folder with train_instances (default: "
                        "generated into a temp folder)")
    p.add_argument("--data-seed", type=int, default=1001, help="synthetic set seed (1001)")
    p.add_argument("--scale", type=float, default=0.25, help="image scale (0.25)")
    p.add_argument("--seed", type=int, default=0, help="perturbation / degradation seed (0)")
    p.add_argument("--z-error", type=float, default=0.07, help="relative depth error (0.07)")
    p.add_argument("--lateral", type=float, default=0.02,
                   help="lateral error sd as a fraction of z (0.02)")
    p.add_argument("--rot-deg", type=float, default=3.0, help="rotation error, degrees (3)")
    p.add_argument("--mask-offset", type=float, default=0.04,
                   help="degraded masks: erosion/dilation, fraction of the long side (0.04)")
    p.add_argument("--mask-noise", type=float, default=0.04,
                   help="degraded masks: boundary noise, fraction of the long side (0.04)")
    p.add_argument("--iterations", type=int, default=20, help="refiner iterations (20)")
    p.add_argument("--stop-iou", type=float, default=0.95,
                   help="refiners stop once the hard IoU exceeds this (0.95, the paper's; "
                        "> 1: never)")
    p.add_argument("--prior-weight", type=float, default=PRIOR_WEIGHT,
                   help=f"translation prior weight of the *_p pipelines ({PRIOR_WEIGHT})")
    p.add_argument("--pipelines", default="", help="comma list (default all)")
    p.add_argument("--conditions", default="gt,degraded", help="gt,degraded")
    p.add_argument("--threads", type=int, default=1, help="rasteriser threads (1)")
    p.add_argument("--out", default=str(RESULTS), help="results folder")
    p.add_argument("--tag", default="",
                   help="name the outputs refine_synthetic_<tag>{.md,.json,_iou_curves.png,"
                        "_overlays.png} (for ablations)")
    p.add_argument("--no-bench", action="store_true", help="skip the timing benchmarks")
    p.add_argument("--bench-cars", type=int, default=8, help="cars for the 128^2 benchmark")
    p.add_argument("--bench-images", type=int, default=5, help="images for the 10-car timing")
    p.add_argument("--bench-iterations", type=int, default=20, help="iterations timed (20)")
    p.add_argument("--bench-reps", type=int, default=3, help="repeats per benchmark car (3)")
    p.add_argument("--overlay-cars", type=int, default=5, help="cars in the overlay figure")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: 2 images, 5 iterations, small benchmarks")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    if args.quick:
        args.images, args.iterations = 2, 5
        args.bench_cars, args.bench_images, args.bench_iterations, args.bench_reps = 1, 1, 5, 1
    result = run_experiment(args)
    print(result["markdown"])
    print("\n".join(result["targets_text"]))
    return result


if __name__ == "__main__":
    main()
