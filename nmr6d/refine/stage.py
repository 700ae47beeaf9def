"""``nmr6d refine``: Geometric State Initialisation (GSI) then the Neural 6-DoF Mesh Refiner
(NMR) on a detections file, image by image.

Reads a stage's ``detections.json`` (:mod:`nmr6d.detections`), and for every image: checks
each detection (a bad one -- empty mask, mask outside the frame, unknown model id, non-finite
pose, score under ``min_score`` -- is kept unrefined with its reason), runs GSI on all of the
image's cars together (:func:`nmr6d.refine.gsi.geometric_state_init`), then NMR on all of them
together (:func:`nmr6d.refine.core.refine_image`: one batched render per step, occlusion aware when
set, keep best, stop at IoU 0.95), and records per detection the hard mesh-mask IoU before and
after, the iterations and a status / reason. With ``top_k > 1`` each car is refined with each
of its k most probable sub-class meshes, all candidates of the image in one batch, and keeps
the one whose refined silhouette matches the mask best (the paper's geometric criterion,
applied to the model choice); with ``mesh_choice="expected"`` the car's translation is the mean of
its candidates' refined translations weighted by their sub-class probabilities
(:mod:`nmr6d.refine.expected`). NMR fits the mask head's probabilities where the detections
carry them (``mask_target="auto"``, the default), else the binarised mask. With ``fusion`` (a
:class:`nmr6d.refine.fusion.FusionCalibration` file) each moved translation is then fused with
its start by the weights measured on a validation split.

Poses: rotation R = Rz(c) Ry(b) Rx(a) held fixed unless ``rotation``; translation in metres,
OpenCV camera frame; masks and boxes in the data-image frame (px, corner origin).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nmr6d import outdir, provenance
from nmr6d.detections import (
    S_REFINED,
    S_SKIPPED,
    S_UNCHANGED,
    ImageDetections,
    RefineInfo,
    image_from_json,
    image_to_json,
    quat_to_label_euler,
    read_detections_doc,
    read_detections_meta,
    write_stage_outputs,
)
from nmr6d.refine.expected import CHOSEN, ExpectedRule, expected_translation
from nmr6d.refine.records import (
    K_BAD_MASK,
    K_LOW_SCORE,
    K_NO_PROBS,
    car_input,
    check_detection,
)
from nmr6d.refine.settings import (
    StageConfig,
    default_config,
    fusion_calibration,
    prior_calibration,
)
from nmr6d.runner import file_digest, map_images, report_failures

# --------------------------------------------------------------------------------------------
# One image
# --------------------------------------------------------------------------------------------


def _gsi_config(mode: str, occlusion: bool) -> Any:
    from nmr6d.refine.gsi import GSIConfig

    return GSIConfig(rule="release" if mode == "code" else "paper", occlusion=occlusion)


@dataclass
class _Outcome:
    t_start: np.ndarray
    t: np.ndarray
    R: np.ndarray
    iou_start: float
    iou_after: float
    iterations: int
    changed: bool
    reason: str


def _refine_cars(cars: list[Any], K: Any, cfg: StageConfig, rc: Any,
                 timing: dict[str, float], groups: np.ndarray,
                 soft: list[np.ndarray | None] | None = None,
                 renders: Any = None) -> list[_Outcome]:
    """GSI then NMR for the cars of one image, all candidate meshes side by side (``groups``:
    the car of each entry, as :func:`nmr6d.refine.core.refine_image` takes it); ``soft``: per
    entry the mask probabilities NMR fits instead of the binarised mask (None: the binarised
    mask); ``renders``: the image's :class:`nmr6d.refine.windows.CoverCache` (NMR's final
    check fills it)."""
    from nmr6d.refine.core import refine_image
    from nmr6d.refine.gsi import geometric_state_init
    from nmr6d.refine.windows import image_sizes, native_ious

    t0 = np.stack([c.t for c in cars])
    R0 = np.stack([c.R for c in cars])
    tic = time.perf_counter()
    if cfg.gsi != "off":
        # the paper's GSI: the plain mesh-mask IoU (the refiner's occlusion weights are ours)
        g = geometric_state_init(cars, K, _gsi_config(cfg.gsi, False))
        t_start = np.stack([r.t for r in g])
        iou_start = np.array([r.iou_new if r.replaced else r.iou_old for r in g])
        reasons = [f"gsi_{r.reason}" for r in g]
    else:  # NMR measures its start itself; GSI alone off: nothing moves, measure it here
        t_start = t0
        iou_start = (np.full(len(cars), np.nan) if cfg.nmr else
                     native_ious(cars, K, R0, t0, occlusion=rc.occlusion, groups=groups))
        reasons = ["" for _ in cars]
    timing["gsi"] += time.perf_counter() - tic
    tic = time.perf_counter()
    out = []
    if cfg.nmr:
        starts = [dataclasses.replace(c, t=t_start[i]) if soft is None or soft[i] is None else
                  dataclasses.replace(c, t=t_start[i], mask=soft[i]) for i, c in enumerate(cars)]
        sigma = None
        if cfg.prior_calibration is not None:
            sizes = image_sizes(starts, K, znear=rc.raster.znear)
            sigma = prior_calibration(cfg.prior_calibration).sigma_for(sizes)
        res = refine_image(starts, K, rc, groups, sigma, renders)
        for i, r in enumerate(res):
            start = r.iou_start if np.isnan(iou_start[i]) else float(iou_start[i])
            out.append(_Outcome(t_start[i], r.t, r.R, start, float(r.iou_best), r.iterations,
                                bool(np.any(r.t != t0[i]) or np.any(r.R != R0[i])),
                                r.reason or reasons[i]))
    else:
        for i in range(len(cars)):
            iou = float(iou_start[i])
            out.append(_Outcome(t_start[i], t_start[i], R0[i], iou, iou, 0,
                                bool(np.any(t_start[i] != t0[i])), reasons[i]))
    timing["nmr"] += time.perf_counter() - tic
    return out


def _binary_ious(chosen: list[Any], K: Any, renders: Any = None) -> None:
    """Set each (outcome, car) pair's ``iou_start`` / ``iou_after`` to the hard mesh-mask IoU
    against the car's binarised mask (``car.mask``) at the start and the refined pose, in
    place: what ``refine.iou_before`` / ``iou_after`` hold whatever NMR fitted. ``renders``:
    the image's :class:`nmr6d.refine.windows.CoverCache`: the coverages NMR's final check
    rendered of the same poses into the same windows are reused (the same IoUs)."""
    from nmr6d.refine.windows import native_ious

    if not chosen:
        return
    cars = [c for _, c in chosen]
    R = np.stack([np.stack([c.R for c in cars]), np.stack([o.R for o, _ in chosen])])
    t = np.stack([np.stack([o.t_start for o, _ in chosen]), np.stack([o.t for o, _ in chosen])])
    iou = native_ious(cars, K, R, t, renders=renders)
    for k, (o, _) in enumerate(chosen):
        o.iou_start, o.iou_after = float(iou[0, k]), float(iou[1, k])


def _screen(cars: list[list[Any]], K: Any, rc: Any, timing: dict[str, float]) -> list[Any]:
    """Per car, the candidate mesh of the highest hard mesh-mask IoU at its given pose (one
    hard render per candidate: the cheap alternative to refining every candidate)."""
    from nmr6d.refine.windows import native_ious

    tic = time.perf_counter()
    best = [c[0] for c in cars]
    score = np.full(len(cars), -1.0)
    for k in range(max(len(c) for c in cars)):
        batch = [c[min(k, len(c) - 1)] for c in cars]
        iou = native_ious(batch, K, np.stack([c.R for c in batch]),
                          np.stack([c.t for c in batch]), occlusion=rc.occlusion)
        for i in range(len(cars)):
            if iou[i] > score[i]:
                best[i], score[i] = batch[i], float(iou[i])
    timing["gsi"] += time.perf_counter() - tic
    return best


def _soft_target(d: Any, car: Any, k: int) -> np.ndarray:
    """The mask head's probabilities of detection ``d`` at the pixels of ``car``'s mask (the
    detection's mask in the image shrunk by ``k``), sampled at those pixels' centres as the
    detector pastes them (``k == 1``: ``d.soft_window()``)."""
    from nmr6d.detections import paste_probs

    if k == 1:
        return d.soft_window()
    return paste_probs(d.mask_probs, tuple(b / k for b in d.box), car.mask_origin,
                       car.mask.shape)


def _cand_prob(d: Any, model_id: int) -> float:
    """The detector's probability of sub-class ``model_id`` for detection ``d`` (0: none)."""
    return float(dict(d.top_models).get(int(model_id),
                                        d.class_prob if int(model_id) == d.model_id else 0.0))


def _pick_refined(cands: list[tuple[_Outcome, Any]]) -> int:
    """The candidate of the best refined IoU (the one NMR fitted; the first on a tie)."""
    best = 0
    for k, (o, _) in enumerate(cands):
        if o.iou_after > cands[best][0].iou_after:
            best = k
    return best


def _pick_expected(cands: list[tuple[_Outcome, Any]], d: Any, ious: np.ndarray,
                   rule: ExpectedRule) -> tuple[_Outcome, Any]:
    """``rule``'s outcome for one car from its refined candidates (``ious``: their hard IoUs
    against the binarised mask at the refined poses): the chosen candidate's with the expected
    translation (:mod:`nmr6d.refine.expected`); its IoUs are measured afterwards."""
    b = _pick_refined(cands) if rule.pose == "best" else 0
    o, car = cands[b]
    t = expected_translation(np.stack([c[0].t for c in cands]),
                             [_cand_prob(d, c[1].model_id) for c in cands], ious, rule, b)
    changed = bool(np.any(t != car.t) or np.any(o.R != car.R))
    return dataclasses.replace(o, t=t, changed=changed), car


def _assemble(choice: str | ExpectedRule, per_car: list[list[tuple[_Outcome, Any]]],
              cand_ious: list[tuple[Any, np.ndarray]] | None, fitted_probs: list[bool],
              K: Any, timing: dict[str, float],
              renders: Any = None) -> list[tuple[_Outcome, Any]]:
    """Per car its (outcome, car input) under ``choice``: "refined" (the candidate of the best
    refined IoU) or an :class:`ExpectedRule` (``cand_ious``: per car its detection and its
    candidates' hard IoUs at their refined poses); the IoUs recorded are against the binarised mask
    wherever NMR fitted probabilities (``fitted_probs``) and, for an expected translation,
    always (at the fused pose). Outcomes are copies: the candidates stay as refined."""
    if isinstance(choice, ExpectedRule):
        chosen = [_pick_expected(c, d, ious, choice)
                  for c, (d, ious) in zip(per_car, cand_ious, strict=True)]
        measure = list(range(len(chosen)))
    else:
        chosen = [c[_pick_refined(c)] for c in per_car]
        chosen = [(dataclasses.replace(o, t=o.t.copy()), car) for o, car in chosen]
        measure = [i for i, f in enumerate(fitted_probs) if f]
    tic = time.perf_counter()
    _binary_ious([chosen[i] for i in measure], K, renders)
    timing["nmr"] += time.perf_counter() - tic
    return chosen


def refine_detections(im: ImageDetections, models: Mapping[int, Any],
                      config: StageConfig | None = None) -> tuple[ImageDetections,
                                                                   dict[str, float]]:
    """GSI + NMR on one image's detections (see the module docs); ``models``: id ->
    :class:`nmr6d.corpus.CarModel`. Returns the refined detections (same order) and the
    seconds spent in GSI and NMR. Frames finer than quarter scale are refined in the image
    shrunk by a whole factor (:func:`nmr6d.refine.windows.working_factor`, 4 at full
    resolution): the same pixels, and the same cost per car, as at quarter scale. With
    ``mesh_choice="expected"`` the translation is :data:`nmr6d.refine.expected.CHOSEN`'s."""
    cfg = config or default_config()
    choice = CHOSEN if cfg.mesh_choice == "expected" else "refined"
    res, timing = refine_detections_choices(im, models, cfg, [choice])
    return res[0], timing


def refine_detections_choices(im: ImageDetections, models: Mapping[int, Any],
                              config: StageConfig, choices: Sequence[str | ExpectedRule]
                              ) -> tuple[list[ImageDetections], dict[str, float]]:
    """:func:`refine_detections` with the candidates refined once and each of ``choices``
    ("refined": the candidate of the best refined IoU, or an :class:`ExpectedRule`) made from
    them: one result per choice (how experiments/mesh_expected.py compares the rules on one
    refiner run). A screened configuration refines one candidate per car."""
    from nmr6d.geometry import matrix_to_quat
    from nmr6d.refine.windows import (
        CoverCache,
        native_ious,
        shrink_car,
        working_factor,
        working_intrinsics,
    )

    cfg = config
    rc = cfg.refine_config()
    timing = {"gsi": 0.0, "nmr": 0.0}
    dets = list(im.detections)
    soft = cfg.nmr and cfg.mask_target == "soft"
    sized = cfg.mesh_size == "dims"
    why = [check_detection(d, im, models, cfg.min_score)
           or (K_NO_PROBS if soft and d.mask_probs is None else "") for d in dets]
    cars, idx = [], []
    for j, d in enumerate(dets):
        if why[j]:
            continue
        try:
            cars.append([car_input(d, models[m], sized) for m in d.candidate_models(cfg.top_k)
                         if m in models])
            idx.append(j)
        except ValueError as e:  # e.g. a mask with values outside {0, 1}
            why[j] = f"{K_BAD_MASK}: {e}"
    kept = list(dets)
    for j, d in enumerate(dets):
        if why[j]:
            kept[j] = d.kept(S_UNCHANGED if why[j] == K_LOW_SCORE else S_SKIPPED, why[j])
    k = working_factor(im.intrinsics)
    K = working_intrinsics(im.intrinsics, k)
    cars = [[shrink_car(c, k) for c in cands] for cands in cars]
    if cars and cfg.mesh_choice == "screened" and max(len(c) for c in cars) > 1:
        cars = [[c] for c in _screen(cars, K, rc, timing)]
    per_car: list[list[tuple[_Outcome, Any]]] = [[] for _ in cars]
    renders = CoverCache()  # this image's hard coverages: the final check's, reused
    windows: list[np.ndarray | None] = [None] * len(cars)
    cand_ious: list[np.ndarray] | None = None
    if cars:
        # every candidate mesh of every car in one batch (one render per step for all)
        flat = [c for cands in cars for c in cands]
        groups = np.repeat(np.arange(len(cars)), [len(c) for c in cars])
        probs = None
        if cfg.nmr and cfg.mask_target != "binary":
            windows = [None if dets[j].mask_probs is None else _soft_target(dets[j], cars[i][0], k)
                       for i, j in enumerate(idx)]
            probs = [windows[i] for i in groups]
        outcomes = _refine_cars(flat, K, cfg, rc, timing, groups, probs, renders)
        for i, o, car in zip(groups, outcomes, flat, strict=True):
            per_car[i].append((o, car))
        if any(isinstance(c, ExpectedRule) for c in choices):
            # the candidates' hard IoUs against the binarised mask at their refined poses
            tic = time.perf_counter()
            iou = native_ious(flat, K, np.stack([o.R for o in outcomes]),
                              np.stack([o.t for o in outcomes]))
            cand_ious = [iou[groups == i] for i in range(len(cars))]
            timing["nmr"] += time.perf_counter() - tic
    results = []
    for choice in choices:
        out = list(kept)
        starts: list[np.ndarray | None] = [None] * len(dets)
        chosen = _assemble(choice, per_car,
                           None if cand_ious is None else
                           [(dets[j], cand_ious[i]) for i, j in enumerate(idx)],
                           [w is not None for w in windows], K, timing,
                           renders) if cars else []
        for i, j in enumerate(idx):
            o, car = chosen[i]
            d = dets[j]
            before = d.refine.iou_before
            before = o.iou_start if before is None else before
            model_changed = car.model_id != d.model_id
            status = S_REFINED if (o.changed or model_changed) else S_UNCHANGED
            info = RefineInfo(float(before), float(o.iou_after),
                              d.refine.iterations + o.iterations, status, o.reason)
            q = matrix_to_quat(o.R)
            pose = np.concatenate([quat_to_label_euler(q), o.t])
            prob = dict(d.top_models).get(int(car.model_id), d.class_prob)
            out[j] = dataclasses.replace(d, pose=pose, quat=q, model_id=int(car.model_id),
                                         class_prob=float(prob), refine=info)
            starts[j] = o.t_start
        res = im.replace_detections(out)
        if cfg.fusion is not None and cfg.nmr:
            from nmr6d.refine.fusion import fuse_detections

            tic = time.perf_counter()
            res = fuse_detections(res, starts, fusion_calibration(cfg.fusion), models, sized)
            timing["nmr"] += time.perf_counter() - tic
        results.append(res)
    return results, timing


# --------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=4)
def load_models(data: str) -> Mapping[int, Any]:
    """The car meshes of a data folder (``car_models_json/``), id -> CarModel, each loaded on
    first use (:class:`nmr6d.corpus.LazyCorpus`) and kept (per process)."""
    from nmr6d.corpus import LazyCorpus

    folder = Path(data) / "car_models_json"
    if not folder.is_dir():
        raise FileNotFoundError(2, "no car_models_json folder (the car meshes)", str(folder))
    return LazyCorpus(folder)


@functools.lru_cache(maxsize=4)
def _cached_detections(path: str, digest: str) -> dict[str, ImageDetections]:
    # keyed by the content digest too: a rewritten file is read again in a reused worker
    return read_detections_doc(path)[0]


def refine_task(context: Mapping[str, Any], image_id: str) -> dict:
    """One image of ``refine`` (a :mod:`nmr6d.runner` task): context keys ``data``,
    ``detections`` (a file), ``config`` (:meth:`StageConfig.to_json`)."""
    cfg = StageConfig.from_json(context["config"])
    im = _cached_detections(context["detections"], context["digest"])[image_id]
    res, timing = refine_detections(im, load_models(context["data"]), cfg)
    return {"image": image_to_json(res), "seconds_gsi": timing["gsi"],
            "seconds_nmr": timing["nmr"]}


def _gain(results: Mapping[str, dict]) -> dict[str, str]:
    gains = [d["refine"]["iou_after"] - d["refine"]["iou_before"]
             for r in results.values() if "image" in r for d in r["image"]["detections"]
             if d["refine"]["iou_after"] is not None and d["refine"]["iou_before"] is not None]
    return {"mean IoU gain": f"{np.mean(gains):+.4f}" if gains else "-"}


def _detections_input(path: Any) -> dict[str, Any]:
    p = Path(path)
    return {"detections": p / "detections.json" if p.is_dir() else p}


def _config_inputs(cfg: StageConfig | None) -> dict[str, Any]:
    """The files a refiner configuration reads (their digests are part of the stage's key)."""
    cfg = cfg or default_config()
    return {"fusion": cfg.fusion, "prior_calibration": cfg.prior_calibration}


@outdir.stage("refine", inputs={"data": None, "detections": _detections_input,
                                "config": _config_inputs}, settings_too=("config",))
def refine(data: str | os.PathLike, detections: str | os.PathLike, out: str | os.PathLike,
           config: StageConfig | None = None, *, workers: int = 1, ray: str | None = None,
           progress: bool = True, image_ids: Sequence[str] | None = None
           ) -> dict[str, ImageDetections]:
    """GSI + NMR over a detections file; writes the stage's outputs into ``out``
    (:func:`nmr6d.detections.write_stage_outputs`, per-image results resumable under
    ``out/images``) and returns the refined detections. ``data``: the data folder (its
    ``car_models_json`` meshes)."""
    cfg = config or default_config()
    load_models(os.fspath(data))  # a missing mesh folder is a usage error, raised here
    src = Path(detections)
    src = src / "detections.json" if src.is_dir() else src
    if not src.is_file():
        raise FileNotFoundError(2, "detections file not found", str(src))
    digest = file_digest(src)
    inputs = _cached_detections(os.fspath(src.resolve()), digest)
    src_meta = read_detections_meta(src)
    provenance.check(inputs, src, data, src_meta)  # detections of another folder: refused
    ids = list(inputs) if image_ids is None else list(image_ids)
    context = {"data": os.fspath(data), "detections": os.fspath(src.resolve()),
               "digest": digest, "config": cfg.to_json()}
    raw = map_images(refine_task, context, ids, stage_dir=out, workers=workers, ray=ray,
                     desc="refine", progress=progress, postfix=_gain)
    res, failed = {}, {}
    secs = {"gsi": [], "nmr": [], "total": []}
    for iid, r in raw.items():
        if "error" in r:  # kept as it came, with the reason on every car
            failed[iid] = r["error"]
            im = inputs[iid]
            res[iid] = im.replace_detections([d.kept(S_SKIPPED, f"error: {r['error']}")
                                              for d in im.detections])
            continue
        res[iid] = image_from_json(r["image"], f"refine {iid}")
        secs["gsi"].append(r["seconds_gsi"])
        secs["nmr"].append(r["seconds_nmr"])
        secs["total"].append(r["seconds"])
    report_failures("refine", failed, kept="each kept unrefined")
    write_stage_outputs(out, res, {
        "stage": "refine" if cfg.nmr else "gsi", "input": os.fspath(src),
        **({"data": src_meta["data"]} if "data" in src_meta else {}),
        "config": cfg.to_json(), "failed": failed,
        "seconds_per_image": {k: float(np.mean(v)) if v else 0.0 for k, v in secs.items()}})
    return res


__all__ = ["load_models", "refine", "refine_detections", "refine_detections_choices",
           "refine_task"]
