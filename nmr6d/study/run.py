"""The study's per-image runner: every pipeline under every mask condition on one image.

:func:`process_image` builds each labelled car's record (start pose, GT and degraded masks,
:mod:`nmr6d.study.perturb`), then runs each pipeline (GSI once per occlusion setting and
condition, then the refiner on all cars of the image together) and records per car the pose,
the hard IoU with the given and with the GT mask, and the refiner's history. Failures are
recorded in ``errors``, not raised: a pipeline that fails on an image is retried car by car,
and a car that still fails keeps its start pose. ``timing`` collects wall and CPU seconds.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from nmr6d.data import KaggleDataset
from nmr6d.geometry import Intrinsics, pose_to_Rt
from nmr6d.refine import CarInput, RefineConfig, RefineResult, native_ious, refine_car, refine_image
from nmr6d.refine.gsi import GSIConfig, geometric_state_init
from nmr6d.render import MeshBatch
from nmr6d.study.config import StudyConfig
from nmr6d.study.perturb import SALT_POSE, car_rng, given_mask, perturb_pose
from nmr6d.study.pipelines import Pipeline
from nmr6d.study.records import CarRecord, error_text


def run_refiner(inputs: list[CarInput], K: Intrinsics, cfg: RefineConfig,
                 errors: list[str], where: str) -> tuple[list[RefineResult | None], float, float]:
    """refine_image; on failure car by car (a failing car -> None). Returns (results, wall s,
    cpu s)."""
    w0, c0 = time.perf_counter(), time.process_time()
    try:
        res: list[RefineResult | None] = list(refine_image(inputs, K, cfg))
    except Exception as e:  # noqa: BLE001 - recorded, retried per car
        errors.append(f"{where}: refine_image failed ({error_text(e)}); retrying car by car")
        res = []
        for i, c in enumerate(inputs):
            try:
                res.append(refine_car(c, K, cfg))
            except Exception as e2:  # noqa: BLE001
                errors.append(f"{where} car {i}: refine_car failed ({error_text(e2)}); start kept")
                res.append(None)
    return res, time.perf_counter() - w0, time.process_time() - c0


def run_gsi(inputs: list[CarInput], K: Intrinsics, cfg: GSIConfig, errors: list[str],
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
        errors.append(f"{where}: GSI failed ({error_text(e)}); start kept")
    return t, rep, time.perf_counter() - w0, time.process_time() - c0


def start_records(ds: KaggleDataset, iid: str, index: int, inst: np.ndarray, study: StudyConfig,
                  degraded: bool) -> tuple[list[CarRecord], list[np.ndarray], list[np.ndarray]]:
    """The records of image ``iid``'s labelled cars with their start poses, and their GT masks
    (from the instance image ``inst``, car k = k + 1) and, when ``degraded``, degraded masks,
    bool (H, W) each. ``study``: a :class:`nmr6d.study.config.StudyConfig` (seeds,
    perturbation, mask degradation)."""
    records: list[CarRecord] = []
    gt_masks, deg_masks = [], []
    for k, c in enumerate(ds.cars(iid)):
        R, t = pose_to_Rt(c.pose)
        R0, t0 = perturb_pose(R, t, car_rng(study.seed, index, k, SALT_POSE), study.z_error,
                              study.lateral, study.rot_deg)
        m = inst == (k + 1)
        rec = CarRecord(iid, index, k, int(c.model_id), t, R, int(m.sum()), c.visible_rate,
                        t0, R0, float(c.area) if c.area is not None
                        else float(m.sum()) / study.scale ** 2)
        gt_masks.append(m)
        if degraded:
            d, rec.degraded_fallback = given_mask(m, study.seed, index, k, study.mask_offset,
                                                  study.mask_noise)
            rec.degraded_px = int(d.sum())
            rec.degraded_iou = float((d & m).sum() / max((d | m).sum(), 1))
            deg_masks.append(d)
        records.append(rec)
    return records, gt_masks, deg_masks


def _car_output(p: Pipeline, t: np.ndarray, R: np.ndarray, iou_given: float, iou_gt: float,
                replaced: bool, r: RefineResult | None) -> dict[str, Any]:
    """One car's entry of ``CarRecord.out[condition][pipeline]``."""
    o: dict[str, Any] = {"t": t, "R": R, "iou_given": float(iou_given),
                         "iou_gt": float(iou_gt), "gsi_replaced": replaced}
    if r is not None:
        o.update(iterations=r.iterations, status=r.status, reason=r.reason,
                 history=list(r.history), best_iteration=r.best_iteration)
    elif p.config is not None:
        o.update(iterations=0, status="failed", reason="exception", history=[])
    return o


def run_pipeline(p: Pipeline, inputs: list[CarInput], gt_inputs: list[CarInput],
                 records: list[CarRecord], K: Intrinsics, mesh_batch: MeshBatch,
                 gsi_cache: dict, errors: list[str],
                 where: str) -> tuple[float, float, list[dict[str, Any]]]:
    """Pipeline ``p`` on one image's cars under one mask condition (``inputs`` hold the given
    masks at the start poses). Returns (wall s, CPU s of GSI + refiner, per car its entry of
    ``CarRecord.out``). ``gsi_cache`` shares the GSI result between the condition's pipelines."""
    n = len(records)
    R_start = np.stack([r.R_start for r in records])
    t_start = np.stack([r.t_start for r in records])
    t_in, rep, gw, gc = t_start, [False] * n, 0.0, 0.0
    if p.gsi is not None:
        key = p.gsi.occlusion
        if key not in gsi_cache:
            gsi_cache[key] = run_gsi(inputs, K, p.gsi, errors, where)
        t_in, rep, gw, gc = gsi_cache[key]
    res: list[RefineResult | None] = [None] * n
    rw = rc = 0.0
    if p.config is not None:
        run_in = [CarInput(c.vertices, c.faces, c.R, t_in[i], c.mask,
                           model_id=c.model_id) for i, c in enumerate(inputs)]
        res, rw, rc = run_refiner(run_in, K, p.config, errors, where)
    R_out = np.stack([r.R if r is not None else R_start[i] for i, r in enumerate(res)])
    t_out = np.stack([r.t if r is not None else t_in[i] for i, r in enumerate(res)])
    occl = bool(p.config is not None and p.config.occlusion)
    iou_given = native_ious(inputs, K, R_out, t_out, mesh_batch, occlusion=occl,
                            z_order=t_start[:, 2])
    iou_gt = native_ious(gt_inputs, K, R_out, t_out, mesh_batch)
    outs = [_car_output(p, t_out[i], R_out[i], iou_given[i], iou_gt[i], rep[i], res[i])
            for i in range(n)]
    return gw + rw, gc + rc, outs


def process_image(ds: KaggleDataset, iid: str, index: int, K: Intrinsics, corpus: dict,
                  pipes: dict[str, Pipeline], conditions: tuple[str, ...], study: StudyConfig,
                  errors: list[str], timing: dict) -> list[CarRecord]:
    """Run every pipeline under every mask condition on one image; per-car records.
    ``timing[condition][pipeline]`` gathers per image wall and CPU seconds and car counts."""
    inst = ds.instance_mask(iid)
    if inst is None:
        raise ValueError(f"{iid}: no instance mask (train_instances/{iid}.png)")
    if not ds.cars(iid):
        return []
    records, gt_masks, deg_masks = start_records(ds, iid, index, inst, study,
                                                 "degraded" in conditions)
    meshes = [(corpus[r.model_id].pose_vertices(), corpus[r.model_id].faces) for r in records]
    gt_inputs = [CarInput(v, f, r.R_start, r.t_start, m, model_id=r.model_id)
                 for (v, f), r, m in zip(meshes, records, gt_masks, strict=True)]
    mesh_batch = MeshBatch.pack(meshes)
    for cond in conditions:
        masks = gt_masks if cond == "gt" else deg_masks
        inputs = [CarInput(v, f, r.R_start, r.t_start, m, model_id=r.model_id)
                  for (v, f), r, m in zip(meshes, records, masks, strict=True)]
        gsi_cache: dict[bool, tuple[np.ndarray, list[bool], float, float]] = {}
        for name, p in pipes.items():
            where = f"image {iid} ({index}) {cond}/{name}"
            try:
                wall, cpu, outs = run_pipeline(p, inputs, gt_inputs, records, K, mesh_batch,
                                               gsi_cache, errors, where)
                if p.gsi is not None or p.config is not None:
                    tm = timing.setdefault(cond, {}).setdefault(
                        name, {"wall": [], "cpu": [], "cars": []})
                    tm["wall"].append(wall)
                    tm["cpu"].append(cpu)
                    tm["cars"].append(len(records))
                for rec, o in zip(records, outs, strict=True):
                    rec.out.setdefault(cond, {})[name] = o
            except Exception as e:  # noqa: BLE001 - one bad pipeline must not kill the run
                errors.append(f"{where}: {error_text(e)}")
    return records
