"""The oracle mesh's gap split into size and shape, and the top-k expected translation
(experiments/identity_diagnosis.py).

All rows run the refine stage (:func:`nmr6d.study.ablation.run_refine`; the default GSI + NMR
settings, NMR from the GSI output as the ablation's section 2 does) on the same detections;
only the mesh each matched car is refined with changes:

* ``predicted``: the detector's top-1 sub-class (the default pipeline);
* ``predicted shape, true size``: the predicted mesh scaled per axis so that its bounding box
  is the true mesh's (:func:`fit_box`: width x, height y, length z in the model's stored frame,
  box centre onto box centre);
* ``true shape, predicted size``: the true mesh scaled into the predicted mesh's box;
* ``predicted shape, size expected over the top-K``: the predicted mesh scaled to the box
  extents expected over the detector's K most probable sub-classes (weights their
  probabilities; an inference-only remedy, :func:`expected_size_pairs`);
* ``true``: the true mesh (the ablation's oracle).

The refined model id is the predicted one in every row, so A3DP-Abs's shape term is the same
for all of them and the rows differ by the poses the refiner found; the oracle is also scored
with the true id (as the ablation's oracle row is). A rescaled mesh is a per-car mesh: it is
refined under a per-image id (``SCALED_ID0 + detection index``) by :func:`scaled_refine_task`,
the stage's per-image function with those meshes added to the image's models.

Candidates: the stage refined once per candidate k = 1..K (every car's k-th most probable
sub-class mesh, all cars of an image together, as top-1), then per car the translation
expected over its K refined translations with weights p_k (the detector's probabilities,
renormalised over the K), IoU_k (the refined mesh-mask IoU against the binarised mask) or
p_k IoU_k (:func:`expected_translation`); the rotation and model id stay the top-1 run's.
``best IoU``: the candidate of the highest refined IoU, whole pose and id (what ``--top-k K``
does, here with each candidate refined in its own run).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nmr6d.corpus import CarModel
from nmr6d.detections import (
    ImageDetections,
    image_from_json,
    image_to_json,
    read_detections,
    write_stage_outputs,
)
from nmr6d.gt_detections import match_ground_truth
from nmr6d.runner import file_digest, map_images
from nmr6d.study.ablation import run_refine, stage_seconds, summary

#: Per-image ids of the rescaled meshes (beyond the 79 ids of the corpus).
SCALED_ID0 = 1000
WEIGHTINGS = ("p", "iou", "p*iou")


def fit_box(src: CarModel, box_of: CarModel, model_id: int) -> CarModel:
    """``src``'s mesh scaled per axis (stored frame: x width, y height, z length) and shifted so
    that its bounding box equals ``box_of``'s, as a model of id ``model_id`` (metres)."""
    lo, hi = src.vertices.min(0), src.vertices.max(0)
    tlo, thi = box_of.vertices.min(0), box_of.vertices.max(0)
    scale = (thi - tlo) / np.maximum(hi - lo, 1e-9)
    v = (tlo + thi) / 2 + (src.vertices - (lo + hi) / 2) * scale
    return CarModel(int(model_id), f"{src.name}~{box_of.name}", src.category, v, src.faces)


def fit_dims(src: CarModel, dims: np.ndarray, model_id: int) -> CarModel:
    """``src``'s mesh scaled per axis about its bounding box's centre to the extents ``dims``
    (width x, height y, length z; metres, stored frame), as a model of id ``model_id``."""
    return src.scaled_to(dims, model_id)


class _WithExtra(Mapping[int, CarModel]):
    """A data folder's models and a few more (the image's rescaled meshes)."""

    def __init__(self, base: Mapping[int, CarModel], extra: Mapping[int, CarModel]):
        self.base, self.extra = base, dict(extra)

    def __getitem__(self, k: int) -> CarModel:
        return self.extra[k] if k in self.extra else self.base[k]

    def __iter__(self):
        yield from self.base
        yield from self.extra

    def __len__(self) -> int:
        return len(self.base) + len(self.extra)

    def __contains__(self, k: object) -> bool:
        return k in self.extra or k in self.base


def scaled_refine_task(context: Mapping[str, Any], image_id: str) -> dict:
    """One image of the refine stage with per-car meshes (a :mod:`nmr6d.runner` task).
    context: ``data`` (the folder), ``detections`` (a file) and its ``digest``, ``config``
    (:meth:`StageConfig.to_json`), ``pairs``: image id -> [[detection index, shape id, box id],
    ...] (the mesh of ``shape id`` fitted to the box of ``box id``, :func:`fit_box`, or, when
    the third entry is a list, scaled to those extents, :func:`fit_dims`)."""
    from nmr6d.refine.settings import StageConfig
    from nmr6d.refine.stage import _cached_detections, load_models, refine_detections

    cfg = StageConfig.from_json(context["config"])
    im = _cached_detections(context["detections"], context["digest"])[image_id]
    base = load_models(context["data"])
    extra, dets = {}, list(im.detections)
    for j, shape, box in context["pairs"].get(image_id, []):
        mid = SCALED_ID0 + int(j)
        extra[mid] = (fit_dims(base[int(shape)], np.asarray(box), mid) if isinstance(box, list)
                      else fit_box(base[int(shape)], base[int(box)], mid))
        dets[j] = dataclasses.replace(dets[j], model_id=mid, top_models=[])
    res, timing = refine_detections(im.replace_detections(dets), _WithExtra(base, extra), cfg)
    # the refined detections carry the predicted model again (A3DP-Abs's shape term)
    out = [dataclasses.replace(r, model_id=d.model_id, top_models=d.top_models,
                               class_prob=d.class_prob)
           for r, d in zip(res.detections, im.detections, strict=True)]
    return {"image": image_to_json(res.replace_detections(out)), "seconds_gsi": timing["gsi"],
            "seconds_nmr": timing["nmr"]}


def refine_scaled(data: Path, src: Path, out: Path, settings: Mapping[str, Any],
                  pairs: Mapping[str, list[list[int]]], workers: int
                  ) -> tuple[dict[str, ImageDetections], float]:
    """The refine stage (NMR from ``src``, GSI off) with the rescaled meshes ``pairs`` (see
    :func:`scaled_refine_task`); writes ``out`` and returns the detections and the seconds per
    image."""
    from nmr6d.refine.settings import StageConfig

    src_file = src / "detections.json"
    inputs = read_detections(src)
    cfg = StageConfig(gsi="off", nmr=True, refine=dict(settings))
    context = {"data": os.fspath(data), "detections": os.fspath(src_file.resolve()),
               "digest": file_digest(src_file), "config": cfg.to_json(), "pairs": pairs}
    raw = map_images(scaled_refine_task, context, list(inputs), stage_dir=out,
                     workers=workers, desc="refine (rescaled meshes)", progress=False)
    res, secs = {}, []
    for iid, r in raw.items():
        if "error" in r:
            raise RuntimeError(f"refine with rescaled meshes, image {iid}: {r['error']}")
        res[iid] = image_from_json(r["image"], f"refine {iid}")
        secs.append(r["seconds"])
    write_stage_outputs(out, res, {"stage": "refine", "input": os.fspath(src_file),
                                   "config": cfg.to_json(), "rescaled": True,
                                   "seconds_per_image": {"total": float(np.mean(secs))}})
    return res, float(np.mean(secs)) if secs else 0.0


def with_models(ds: Any, res: Mapping[str, ImageDetections], pick: str
                ) -> dict[str, ImageDetections]:
    """The detections with each matched car's model id replaced: ``pick`` "true" (its labelled
    car's model) or "k<n>" (its n-th most probable sub-class, n >= 1; the last one it has when
    fewer). Unmatched detections are kept ("true") or moved to their own n-th candidate too."""
    out = {}
    for iid, im in res.items():
        cars = ds.labels[iid]
        dets = []
        for d, k in zip(im.detections, match_ground_truth(ds, iid, im), strict=True):
            if pick == "true":
                m = d.model_id if k is None else int(cars[k].model_id)
            else:
                cands = d.candidate_models(int(pick[1:]))
                m = cands[-1]
            p = dict(d.top_models).get(m, d.class_prob if m == d.model_id else 0.0)
            dets.append(dataclasses.replace(d, model_id=int(m), class_prob=float(p)))
        out[iid] = im.replace_detections(dets)
    return out


def size_shape_pairs(ds: Any, res: Mapping[str, ImageDetections], which: str
                     ) -> dict[str, list[list[int]]]:
    """Per image the [detection index, shape id, box id] of every matched car whose predicted
    and true models differ: ``which`` "pred_shape" (predicted mesh in the true box) or
    "true_shape" (true mesh in the predicted box)."""
    out: dict[str, list[list[int]]] = {}
    for iid, im in res.items():
        cars = ds.labels[iid]
        for j, (d, k) in enumerate(zip(im.detections, match_ground_truth(ds, iid, im),
                                       strict=True)):
            if k is None or int(cars[k].model_id) == int(d.model_id):
                continue
            t, p = int(cars[k].model_id), int(d.model_id)
            out.setdefault(iid, []).append([j, p, t] if which == "pred_shape" else [j, t, p])
    return out


def expected_size_pairs(res: Mapping[str, ImageDetections], models: Mapping[int, CarModel],
                        K: int) -> dict[str, list[list[Any]]]:
    """Per image the [detection index, predicted id, extents] of every detection: its
    predicted mesh to be scaled to the box extents expected over its ``K`` most probable
    sub-classes, weighted by their probabilities (inference only: no label is used)."""
    out: dict[str, list[list[Any]]] = {}
    for iid, im in res.items():
        for j, d in enumerate(im.detections):
            probs = dict(d.top_models)
            ids = [m for m in d.candidate_models(K) if m in models]
            w = np.array([probs.get(m, d.class_prob if m == d.model_id else 0.0) for m in ids])
            if d.model_id not in models or not ids or w.sum() <= 0:
                continue
            e = np.average(np.stack([models[m].dimensions() for m in ids]), axis=0, weights=w)
            out.setdefault(iid, []).append([j, int(d.model_id), [float(x) for x in e]])
    return out


def expected_translation(runs: Sequence[Mapping[str, ImageDetections]], K: int, weighting: str
                         ) -> dict[str, ImageDetections]:
    """Per detection, the translation expected over the refined translations of its first
    ``K`` candidate runs (``runs[k]``: every car refined with its (k+1)-th candidate), weighted
    by ``weighting`` (:data:`WEIGHTINGS`); the rest of the detection is run 0's (top-1). A
    detection with fewer candidates than K, or a candidate the stage skipped, counts once per
    distinct candidate that ran."""
    out = {}
    for iid, im in runs[0].items():
        dets = []
        for j, d in enumerate(im.detections):
            ids = d.candidate_models(K)
            probs = dict(d.top_models)
            ts, ws = [], []
            for k in range(len(ids)):
                r = runs[k][iid].detections[j]
                iou = r.refine.iou_after
                if r.refine.status == "skipped" or iou is None:
                    continue
                p = float(probs.get(ids[k], d.class_prob if k == 0 else 0.0))
                w = {"p": p, "iou": iou, "p*iou": p * iou}[weighting]
                ts.append(r.t)
                ws.append(max(w, 0.0))
            if ts and sum(ws) > 0:
                t = np.average(np.stack(ts), axis=0, weights=np.array(ws))
                d = d.with_t(t)
            dets.append(d)
        out[iid] = im.replace_detections(dets)
    return out


def best_iou(runs: Sequence[Mapping[str, ImageDetections]], K: int
             ) -> dict[str, ImageDetections]:
    """Per detection the refined candidate (of the first ``K`` runs) of the highest refined
    IoU, pose and model id (the first on a tie)."""
    out = {}
    for iid, im in runs[0].items():
        dets = []
        for j, d in enumerate(im.detections):
            n = len(d.candidate_models(K))
            cands = [runs[k][iid].detections[j] for k in range(n)]
            score = [-1.0 if c.refine.iou_after is None else c.refine.iou_after for c in cands]
            dets.append(cands[int(np.argmax(score))])
        out[iid] = im.replace_detections(dets)
    return out


def gap_section(vdata: Path, vds: Any, vsc: Any, gsi: Path, work: Path,
                settings: Mapping[str, Any], W: int, K: int = 5) -> dict[str, Any]:
    """The rows of the module docs on the detections ``gsi`` (a GSI stage folder) of the
    validation set; stage outputs under ``work``. Returns {"size / shape": rows, "candidates":
    rows}, each row an :func:`nmr6d.study.ablation.summary` (without its per-car errors)."""
    src = read_detections(gsi)

    def row(res: Mapping[str, ImageDetections], s: float | None = None) -> dict[str, Any]:
        r = summary(vsc, vds, dict(res), s)
        r.pop("errors", None)
        return r

    def stage(name: str, res: Mapping[str, ImageDetections]) -> tuple[Path, Path]:
        sdir = work / f"in_{name}"
        write_stage_outputs(sdir, dict(res), {"stage": "gsi", "source": os.fspath(gsi)})
        return sdir, work / f"nmr_{name}"

    st = dict(settings)
    from nmr6d.refine.stage import load_models

    models = load_models(os.fspath(vdata))
    runs = []
    for k in range(1, K + 1):
        sin, sout = stage(f"k{k}", src if k == 1 else with_models(vds, src, f"k{k}"))
        runs.append(run_refine(vdata, sin, sout, st, "off", True, W))
    sec: dict[str, Any] = {"predicted": row(*runs[0])}
    for name, which in (("predicted shape, true size", "pred_shape"),
                        ("true shape, predicted size", "true_shape")):
        sdir = work / f"nmr_{which}"
        r, s = refine_scaled(vdata, gsi, sdir, st, size_shape_pairs(vds, src, which), W)
        sec[name] = row(r, s)
    sdir = work / f"nmr_expected_size_top{K}"
    r, s = refine_scaled(vdata, gsi, sdir, st, expected_size_pairs(src, models, K), W)
    sec[f"predicted shape, size expected over the top-{K}"] = row(r, s)
    sin, sout = stage("true", with_models(vds, src, "true"))
    r, s = run_refine(vdata, sin, sout, st, "off", True, W)
    pred_id = {i: im.replace_detections([dataclasses.replace(x, model_id=d.model_id)
                                         for x, d in zip(im.detections, src[i].detections,
                                                         strict=True)])
               for i, im in r.items()}
    sec["true"] = row(pred_id, s)
    sec["true (true id, the ablation's oracle)"] = row(r, s)
    res = [r for r, _ in runs]
    cand: dict[str, Any] = {"top-1": sec["predicted"]}
    secs = [s for _, s in runs]
    for k in sorted({min(3, K), K}):
        for w in WEIGHTINGS:
            cand[f"top-{k}, expected t (weights {w})"] = row(
                expected_translation(res, k, w), sum(secs[:k]))
        cand[f"top-{k}, best refined IoU"] = row(best_iou(res, k), sum(secs[:k]))
    return {"size / shape": sec, "candidates": cand, "K": K,
            "seconds": {"refine per candidate run": secs,
                        "rescaled": [sec[n]["seconds"] for n in
                                     ("predicted shape, true size",
                                      "true shape, predicted size")],
                        "stage_seconds_true": stage_seconds(sout)}}


__all__ = ["SCALED_ID0", "WEIGHTINGS", "best_iou", "expected_size_pairs",
           "expected_translation", "fit_box", "fit_dims",
           "gap_section", "refine_scaled", "scaled_refine_task", "size_shape_pairs",
           "with_models"]
