"""Geometric Weighted Model Ensemble (GWME, the paper's section "Geometric Weighted Model
Ensemble"): ``nmr6d ensemble --detections A B C --out DIR [--data DIR] [--votes N] [--mean]``.

Inputs: the detections of the same images by N_m models (each a stage output, e.g.
``out/refine_0/detections.json``). Per image (:func:`gwme`):

1. Pool all models' detections and order them by mesh-mask IoU (the hard IoU between the
   car's mesh rendered at its pose and its 2-D mask, ``refine.iou_after``), highest first;
   ties keep input order (model index, then detection index), so the result is deterministic.
2. Greedy box NMS: the top remaining detection and every remaining detection whose box IoU
   with it is ``>= box_iou`` (0.55, inclusive) form a cluster, which is removed from the pool.
3. Model voting: a cluster is kept only when it holds detections of at least N_v distinct
   models. This removes one model's false positives. The paper sets N_v = N_m (every model
   must have seen the car; :func:`gwme`'s default); the ``ensemble`` stage and ``nmr6d run``
   default to a majority, N_v = N_m // 2 + 1 (:func:`majority_votes`: 2 of 2, 2 of 3, 3 of 4),
   so that one model that misses a car -- or finds nothing at all, e.g. a checkpoint that
   does not suit the data -- does not remove every car the others agree on. An input without
   any detection, and a vote that leaves no detection, are warnings naming the input file.
4. Merge: the translation is the IoU-weighted mean ``t = sum_i(S_i t_i) / sum_i(S_i)`` over the
   models i of the cluster (S_i the mesh-mask IoU); everything else -- rotation (quaternion and
   Euler), model id, top sub-classes, score, class probability, box, mask, area and the refine
   IoUs -- is the cluster's highest-IoU member's.

``mean=True`` is the plain mean-average ensemble the paper compares against: the same NMS and
voting, ordered by detection score, the translation the unweighted mean, the rest from the
highest-score member.

Frames and units are those of :mod:`nmr6d.detections`: boxes px in the data-image frame, poses
``a b c x y z`` (radians, metres, OpenCV camera frame).
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from nmr6d import outdir, provenance
from nmr6d.cliargs import add_parallel_arguments
from nmr6d.detections import (
    DETECTIONS_NAME,
    S_ENSEMBLED,
    DetectionRecord,
    ImageDetections,
    image_from_json,
    image_to_json,
    outputs_line,
    read_detections_doc,
    read_detections_meta,
    with_failed,
    write_stage_outputs,
)
from nmr6d.errors import UsageError
from nmr6d.runner import file_digest, map_images, report_failures


def majority_votes(n_models: int) -> int:
    """The stage's default N_v: the fewest models that are a majority of ``n_models``."""
    return int(n_models) // 2 + 1


BOX_IOU = 0.55  # the paper's NMS threshold; a cluster takes box IoU >= this (inclusive)
REASON_GWME = "gwme"  # refine.reason of a merged detection
REASON_MEAN = "mean"
CORPUS_DIR = "car_models_json"


# --------------------------------------------------------------------------------------------
# One image
# --------------------------------------------------------------------------------------------


def box_ious(a: Sequence[float], boxes: np.ndarray) -> np.ndarray:
    """IoU of box ``a`` (u0, v0, u1, v1) px with each row of ``boxes`` (K, 4) px (continuous
    areas, corner origin; a pair with zero union has IoU 0)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    a = np.asarray(a, dtype=np.float64)
    iw = np.clip(np.minimum(a[2], b[:, 2]) - np.maximum(a[0], b[:, 0]), 0.0, None)
    ih = np.clip(np.minimum(a[3], b[:, 3]) - np.maximum(a[1], b[:, 1]), 0.0, None)
    inter = iw * ih
    area_a = max(0.0, a[2] - a[0]) * max(0.0, a[3] - a[1])
    area_b = np.clip(b[:, 2] - b[:, 0], 0.0, None) * np.clip(b[:, 3] - b[:, 1], 0.0, None)
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def _check_iou(x: Any, where: str) -> float:
    if x is None:
        raise ValueError(f"{where} has no mesh-mask IoU (refine.iou_after); compute it "
                         f"first (nmr6d ensemble --data DIR does)")
    v = float(x)
    if not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise ValueError(f"{where}: mesh-mask IoU {v} is not in [0, 1]")
    return v


def _same_image(inputs: Sequence[ImageDetections]) -> None:
    r0 = inputs[0]
    for m, r in enumerate(inputs[1:], start=1):
        if (r.width, r.height) != (r0.width, r0.height):
            raise ValueError(f"model {m}'s image is {r.width} x {r.height} px, model 0's "
                             f"{r0.width} x {r0.height}: not the same image")


def gwme(inputs: Sequence[ImageDetections], ious: Sequence[Sequence[float]] | None = None, *,
         votes: int | None = None, box_iou: float = BOX_IOU,
         mean: bool = False) -> ImageDetections:
    """Geometric Weighted Model Ensemble of ONE image (see the module docs for the rule).

    ``inputs[m]``: model m's detections of the image (all the same image: size, intrinsics and
    frame are taken from ``inputs[0]``). ``ious[m][j]``: the mesh-mask IoU in [0, 1] of
    ``inputs[m].detections[j]`` (default: each record's ``refine.iou_after``; ValueError when
    one is missing). ``votes``: N_v, the distinct models a cluster needs (default N_m =
    ``len(inputs)``, the paper's; the stage's default is :func:`majority_votes`; 1..N_m).
    ``box_iou``: a detection joins a cluster when its box
    IoU with the cluster's head is ``>=`` this. ``mean``: the plain mean-average ensemble.

    Each model contributes ONE translation to a cluster's mean, its best member's (highest IoU;
    with ``mean``, highest score), as the paper's sum runs over the models i = 1..N_m: a
    model's duplicate boxes of one car do not weigh twice. If all of those IoUs are 0 the
    weighted mean is undefined and the plain mean is used.

    Returns the merged detections, best score first (ties: cluster order). Each is the
    cluster's head (highest IoU, or score with ``mean``) with the merged translation,
    ``source`` its model index and ``refine.status`` ``"ensembled"``; ``refine.iou_before`` /
    ``iou_after`` stay the head's (the IoU of the head's own pose, not of the merged one).
    """
    n_models = len(inputs)
    if n_models < 1:
        raise ValueError("gwme needs the detections of at least one model")
    n_votes = n_models if votes is None else int(votes)
    if not 1 <= n_votes <= n_models:
        raise ValueError(f"votes must be in 1..{n_models} (the number of models), got {votes}")
    _same_image(inputs)
    if ious is not None and len(ious) != n_models:
        raise ValueError(f"ious has {len(ious)} rows for {n_models} models")

    # The pool, in input order: (model index, detection index, record, IoU).
    pool: list[tuple[int, int, DetectionRecord, float]] = []
    for m, r in enumerate(inputs):
        if ious is not None and len(ious[m]) != len(r.detections):
            raise ValueError(f"ious[{m}] has {len(ious[m])} values for "
                             f"{len(r.detections)} detections")
        for j, d in enumerate(r.detections):
            s = d.refine.iou_after if ious is None else ious[m][j]
            pool.append((m, j, d, _check_iou(s, f"model {m}, detection {j + 1}")))
    # Python's sort is stable: equal keys keep the pool's (model, detection) order.
    rank = (lambda p: -p[2].score) if mean else (lambda p: -p[3])
    pool.sort(key=rank)

    merged: list[DetectionRecord] = []
    boxes = np.array([p[2].box for p in pool], dtype=np.float64).reshape(-1, 4)
    left = np.ones(len(pool), dtype=bool)
    for h in range(len(pool)):
        if not left[h]:
            continue
        idx = np.flatnonzero(left)  # ascending, so in rank order, the head first
        members = idx[box_ious(boxes[h], boxes[idx]) >= box_iou]
        members = np.union1d(members, [h])  # a degenerate head box still forms its cluster
        left[members] = False
        best: dict[int, tuple[int, int, DetectionRecord, float]] = {}
        for k in members:  # rank order: the first member of a model is its best
            best.setdefault(pool[k][0], pool[k])
        if len(best) < n_votes:
            continue  # model voting: too few models saw this car
        merged.append(_merge(pool[h], list(best.values()), mean))
    merged.sort(key=lambda d: -d.score)  # stable: ties keep cluster order
    return inputs[0].replace_detections(merged)


def _merge(head: tuple[int, int, DetectionRecord, float],
           members: Sequence[tuple[int, int, DetectionRecord, float]],
           mean: bool) -> DetectionRecord:
    """The cluster's detection: the head's, at the mean translation of the members (one per
    model), IoU-weighted unless ``mean`` or all weights are 0."""
    ts = np.stack([p[2].t for p in members])
    w = np.array([p[3] for p in members], dtype=np.float64)
    if mean or not w.sum() > 0:  # all-zero IoUs: no geometric evidence, plain mean (no 0/0)
        t = ts.mean(axis=0)
    else:
        t = (w[:, None] * ts).sum(axis=0) / w.sum()
    m, _, d, _ = head
    info = replace(d.refine, status=S_ENSEMBLED, reason=REASON_MEAN if mean else REASON_GWME)
    return d.with_t(t, refine=info, source=m)


# --------------------------------------------------------------------------------------------
# Mesh-mask IoUs that the inputs lack
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=2)
def _cached_corpus(folder: str) -> Mapping[int, Any]:
    from nmr6d.corpus import LazyCorpus

    return LazyCorpus(folder)  # meshes load on first use


def mesh_mask_ious(r: ImageDetections, corpus: Mapping[int, Any]) -> list[float]:
    """Hard mesh-mask IoU of each detection of ``r`` (its model from ``corpus`` at its pose:
    R from ``quat``, t metres camera frame; each car rendered alone, no occlusion, at the
    mask's native resolution, :func:`nmr6d.refine.native_ious`). ValueError naming an unknown
    model id."""
    if not r.detections:
        return []
    from nmr6d.geometry import quat_to_matrix
    from nmr6d.refine import CarInput, native_ious  # Warp only when IoUs must be rendered

    cars = []
    for j, d in enumerate(r.detections):
        if d.model_id not in corpus:
            raise ValueError(f"detection {j + 1}: model id {d.model_id} is not in the corpus")
        cm = corpus[d.model_id]
        cars.append(CarInput(cm.pose_vertices(), cm.faces, quat_to_matrix(d.quat), d.t,
                             d.mask_window, d.box, d.model_id, d.mask_origin))
    R = np.stack([c.R for c in cars])
    t = np.stack([c.t for c in cars])
    return [float(x) for x in native_ious(cars, r.intrinsics, R, t)]


def fill_ious(r: ImageDetections, corpus: Mapping[int, Any] | None) -> tuple[ImageDetections,
                                                                              int]:
    """``r`` with ``refine.iou_after`` computed (:func:`mesh_mask_ious`) where it is None (and
    ``iou_before`` too where that is None: nothing moved the car); -> (image, how many were
    computed). ValueError when some are missing and there is no ``corpus``."""
    need = [j for j, d in enumerate(r.detections) if d.refine.iou_after is None]
    if not need:
        return r, 0
    if corpus is None:
        raise ValueError(f"{len(need)} detection(s) have no mesh-mask IoU and no corpus "
                         f"was given")
    sub = r.replace_detections([r.detections[j] for j in need])
    vals = dict(zip(need, mesh_mask_ious(sub, corpus), strict=True))
    dets = []
    for j, d in enumerate(r.detections):
        if j in vals:
            before = vals[j] if d.refine.iou_before is None else d.refine.iou_before
            d = replace(d, refine=replace(d.refine, iou_after=vals[j], iou_before=before))
        dets.append(d)
    return r.replace_detections(dets), len(need)


# --------------------------------------------------------------------------------------------
# The data-set stage
# --------------------------------------------------------------------------------------------


def _detections_file(path: str | os.PathLike) -> Path:
    p = Path(path)
    return p / DETECTIONS_NAME if p.is_dir() else p


@functools.lru_cache(maxsize=8)
def _cached_doc(path: str, digest: str) -> dict[str, ImageDetections]:
    # keyed by the content digest too: a changed file is read again (and the runner's
    # resume key, which holds the digests, recomputes its images)
    return read_detections_doc(path)[0]


def ensemble_task(context: Mapping[str, Any], image_id: str) -> dict:
    """One image of :func:`ensemble` (a :mod:`nmr6d.runner` task): context keys ``inputs``
    (detections files), ``digests``, ``data`` (or None), ``votes``, ``mean``, ``box_iou`` ->
    ``{"image": <detections.json image entry>, "computed_ious": n}``."""
    docs = [_cached_doc(p, h) for p, h in zip(context["inputs"], context["digests"],
                                              strict=True)]
    have = [doc[image_id] for doc in docs if image_id in doc]
    # a model that has no entry for the image detected nothing in it
    inputs = [doc.get(image_id) or have[0].replace_detections([]) for doc in docs]
    data = context["data"]
    corpus = None if data is None else _cached_corpus(os.fspath(Path(data) / CORPUS_DIR))
    filled, n = [], 0
    for m, r in enumerate(inputs):
        try:
            r, k = fill_ious(r, corpus)
        except ValueError as e:
            raise ValueError(f"{context['inputs'][m]}: {e}") from None
        filled.append(r)
        n += k
    out = gwme(filled, votes=context["votes"], box_iou=context["box_iou"],
               mean=context["mean"])
    return {"image": image_to_json(out), "computed_ious": n}


def _warn(msg: str) -> None:
    print(f"nmr6d ensemble: warning: {msg}", file=sys.stderr)


@outdir.stage("ensemble", inputs={
    "detection_files": outdir.each("detections", _detections_file),
    "data": None})
def ensemble(detection_files: Sequence[str | os.PathLike], data: str | os.PathLike | None,
             out: str | os.PathLike, *, votes: int | None = None, mean: bool = False,
             box_iou: float = BOX_IOU, workers: int = 1, ray: str | None = None,
             progress: bool = True) -> dict[str, ImageDetections]:
    """GWME (or with ``mean`` the mean-average ensemble) of the models whose detections files
    (or stage folders holding ``detections.json``) are ``detection_files``, one per model;
    ``votes``: N_v (default :func:`majority_votes`, not the paper's N_m: see the module docs);
    writes the stage's outputs into ``out`` (:func:`nmr6d.detections.write_stage_outputs`) and
    returns them.

    The images are the union of the files' (in first-seen order); an image missing from a
    file counts as no detections by that model (warned). Mesh-mask IoUs missing from the
    inputs (``refine.iou_after`` None, e.g. straight from ``predict``) are rendered from
    ``data``'s ``car_models_json`` (UsageError naming the file when ``data`` is None). Per
    image, resumable, in ``workers`` processes or on Ray (:func:`nmr6d.runner.map_images`);
    an image that fails (e.g. an unknown model id) is reported and gets an empty prediction
    (listed in the outputs' ``failed``). With ``data``,
    every input must be of that folder's images (:func:`nmr6d.provenance.check`). A model
    without any detection, and a vote that leaves none, are warnings on stderr naming the
    input file(s).
    """
    files = [_detections_file(f) for f in detection_files]
    if len(files) < 2:
        raise UsageError(f"--detections needs at least 2 files (one per model), got "
                         f"{len(files)}")
    n_votes = majority_votes(len(files)) if votes is None else int(votes)
    if not 1 <= n_votes <= len(files):
        raise UsageError(f"--votes must be in 1..{len(files)} (the number of --detections "
                         f"files), got {votes}")
    target = (Path(out) / DETECTIONS_NAME).resolve()
    for f in files:
        if f.resolve() == target:
            raise UsageError(f"--out {out} would overwrite the input {f}")
    digests = [file_digest(f) if f.is_file() else "" for f in files]
    docs = [_cached_doc(os.fspath(f), h) for f, h in zip(files, digests, strict=True)]
    if data is not None:
        for f, doc in zip(files, docs, strict=True):
            provenance.check(doc, f, data, read_detections_meta(f))

    ids: list[str] = list(dict.fromkeys(i for doc in docs for i in doc))
    for f, doc in zip(files, docs, strict=True):
        gone = [i for i in ids if i not in doc]
        if gone:
            _warn(f"{len(gone)} image(s) missing from {f}, counted as no detections by that "
                  f"model: {', '.join(gone[:3])}{' ...' if len(gone) > 3 else ''}")
    for f, doc in zip(files, docs, strict=True):
        n = sum(d.refine.iou_after is None for r in doc.values() for d in r.detections)
        if n and data is None:
            raise UsageError(f"{f}: {n} detection(s) have no mesh-mask IoU (refine.iou_after); "
                             f"pass --data DIR to render them from DIR/{CORPUS_DIR}")
    if data is not None and not (Path(data) / CORPUS_DIR).is_dir():
        raise FileNotFoundError(2, "car models folder not found", os.fspath(Path(data) /
                                                                             CORPUS_DIR))
    n_in = [sum(len(r.detections) for r in doc.values()) for doc in docs]
    for f, doc, n in zip(files, docs, n_in, strict=True):
        if n == 0:
            _warn(f"model {f} has no detections in any of its {len(doc)} image(s): it votes "
                  f"for no car (a car needs {n_votes} of {len(files)} models)")

    context = {"inputs": [os.fspath(f) for f in files], "digests": digests,
               "data": None if data is None else os.fspath(data), "votes": n_votes,
               "mean": bool(mean), "box_iou": float(box_iou)}
    raw = map_images(ensemble_task, context, ids, stage_dir=out, workers=workers, ray=ray,
                     desc="ensemble", progress=progress)
    res, failed, secs, computed = {}, {}, [], 0
    for iid, r in raw.items():
        if "error" in r:
            failed[iid] = r["error"]
            continue
        res[iid] = image_from_json(r["image"], f"ensemble {iid}")
        secs.append(r.get("seconds", 0.0))
        computed += int(r.get("computed_ious", 0))
    report_failures("ensemble", failed)
    n_out = sum(len(r.detections) for r in res.values())
    if n_out == 0 and sum(n_in) > 0:
        empty = [os.fspath(f) for f, n in zip(files, n_in, strict=True) if n == 0]
        _warn(f"the vote left no detection: none of the {sum(n_in)} input detections was "
              f"seen by {n_votes} of the {len(files)} models"
              + (f" (no detections at all: {', '.join(empty)})" if empty else "")
              + "; --votes 1 keeps every car")
    res = with_failed(res, ids, failed, lambda i: next(
        doc[i] for doc in docs if i in doc).replace_detections([]))
    write_stage_outputs(out, res, {
        "stage": "ensemble", "method": "mean" if mean else "gwme",
        "inputs": context["inputs"], "votes": n_votes, "mean": bool(mean),
        "box_iou": float(box_iou), "computed_ious": computed, "failed": failed,
        "seconds_per_image": float(np.mean(secs)) if secs else 0.0})
    return res


def _run(args: argparse.Namespace) -> int:
    res = ensemble(args.detections, args.data, args.out, votes=args.votes, mean=args.mean,
                   workers=args.workers, ray=args.ray, progress=args.progress)
    print(outputs_line(res, args.out))
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``ensemble`` sub-command (sets ``func``)."""
    from nmr6d.cliargs import add_progress, positive_int

    p = subparsers.add_parser(
        "ensemble", help="merge several models' detections (Geometric Weighted Model Ensemble)",
        description="Geometric Weighted Model Ensemble: pool the detections of several models, "
                    "box NMS (IoU >= 0.55) ordered by mesh-mask IoU, keep a cluster seen by at "
                    "least --votes models, translation the IoU-weighted mean, the rest from the "
                    "highest-IoU member.")
    p.add_argument("--detections", nargs="+", required=True, metavar="FILE",
                   help="one detections.json (or stage folder) per model, at least 2")
    p.add_argument("--data", default=None,
                   help="data folder whose car_models_json renders the mesh-mask IoUs the "
                        "inputs lack (needed only then)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--votes", type=positive_int, default=None, metavar="N",
                   help="keep a car seen by at least N distinct models (default: a majority, "
                        "N // 2 + 1 of N models; the paper used all N)")
    p.add_argument("--mean", action="store_true",
                   help="the plain mean-average ensemble instead (order by score, unweighted "
                        "mean translation), for comparison")
    add_parallel_arguments(p)
    add_progress(p)
    p.set_defaults(func=_run)
    return p


__all__ = ["BOX_IOU", "box_ious", "ensemble", "ensemble_task", "fill_ious", "gwme",
           "majority_votes", "mesh_mask_ious", "register"]
