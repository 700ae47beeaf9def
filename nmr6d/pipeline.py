"""``nmr6d run``: the paper's whole system on a data folder, from images to scores.

predict (one detector per checkpoint) -> GSI -> NMR -> GWME (when several checkpoints) ->
``submission.csv`` + ApolloScape ``results/`` per stage -> A3DP-Rel / A3DP-Abs when the folder
has labels, printed as one table (a row per stage, both metrics, seconds per image per stage)
and saved as ``metrics.md`` / ``metrics.json``.

Each stage's outputs (the :mod:`nmr6d.detections` contract) are kept under ``--out/<stage>/``
(``predict_<k>``, ``gsi_<k>``, ``refine_<k>`` for checkpoint k, ``ensemble``). A stage that
finished with the same inputs and settings is skipped on a rerun (its marker,
:mod:`nmr6d.outdir`, holds its identity); an interrupted one resumes image by image;
``--from STAGE`` reruns from a stage. A rerun into the same ``--out`` with other settings or
inputs is refused (one line naming what differs): give it another ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from nmr6d import fsutil, outdir
from nmr6d.cliargs import add_parallel_arguments
from nmr6d.detections import (
    DETECTIONS_NAME,
    ImageDetections,
    read_detections_doc,
    read_detections_meta,
)
from nmr6d.errors import DefaultsHelpFormatter, UsageError

STAGE_KINDS = ("predict", "gsi", "refine", "ensemble")
STAGE_FILE = "stage.json"


@dataclass
class StageRun:
    """One stage of a run: its name (its folder under ``--out``), kind, the seconds per image
    of its per-image work by part (e.g. gsi, nmr) and of the whole stage (wall, incl. writing),
    and whether this invocation skipped it as already done."""

    name: str
    kind: str
    folder: Path
    seconds: dict[str, float] = field(default_factory=dict)
    skipped: bool = False


def _stage_record(folder: Path) -> dict[str, Any] | None:
    """A finished stage's ``stage.json`` (name, kind, seconds), or None when the stage has
    not finished (no record, or no detections file beside it)."""
    p = folder / STAGE_FILE
    if not (p.is_file() and (folder / DETECTIONS_NAME).is_file()):
        return None
    try:
        rec = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def _run_stage(name: str, kind: str, out: Path, fn: Any, kw: Mapping[str, Any],
               n_images: int) -> StageRun:
    """Run the stage function ``fn(out=out / name, **kw)`` unless its folder holds its
    complete output for the same identity (:func:`nmr6d.outdir.finished`)."""
    folder = out / name
    rec = _stage_record(folder)
    if rec is not None and outdir.finished(folder, fn.identity(out=folder, **kw)):
        return StageRun(name, kind, folder, rec.get("seconds", {}), skipped=True)
    tic = time.perf_counter()
    fn(out=folder, **kw)
    wall = (time.perf_counter() - tic) / max(1, n_images)
    per = read_detections_meta(folder).get("seconds_per_image", {})
    seconds = dict(per) if isinstance(per, dict) else {"work": float(per)}
    seconds["wall"] = wall
    fsutil.atomic_write_text(folder / STAGE_FILE, json.dumps(
        {"name": name, "kind": kind, "seconds": seconds}, indent=1) + "\n")
    return StageRun(name, kind, folder, seconds)


def _downstream(name: str, kind: str, from_stage: str | None) -> bool:
    """Whether ``--from from_stage`` reruns the stage ``name`` (of ``kind``): a kind reruns
    every stage of it and of the kinds after it; a folder name (``refine_0``) reruns that
    stage, the later ones of its checkpoint, and the ensemble."""
    if from_stage is None:
        return False
    order = STAGE_KINDS.index
    if from_stage in STAGE_KINDS:
        return order(kind) >= order(from_stage)
    if kind == "ensemble":
        return True
    f_kind, _, f_index = from_stage.rpartition("_")
    return name.rpartition("_")[2] == f_index and order(kind) >= order(f_kind)


def _ckpt_file(path: Any) -> Path:
    p = Path(path)
    return p / "last.pt" if p.is_dir() else p  # nmr6d.checkpoint.checkpoint_file, torch-free


def _config_inputs(cfg: Any) -> dict[str, Any]:
    from nmr6d.refine.stage import _config_inputs as files

    return files(cfg)


@outdir.stage("run", inputs={"data": None, "ckpts": outdir.each("checkpoint", _ckpt_file),
                             "refine_config": _config_inputs},
              not_settings=(*outdir.NOT_SETTINGS, "from_stage"), settings_too=("refine_config",))
def run(data: str | os.PathLike, ckpts: Sequence[str | os.PathLike], out: str | os.PathLike,
        *, part: str = "train", refine_config: Any = None, workers: int = 1,
        ray: str | None = None, from_stage: str | None = None, score_threshold: float | None
        = None, votes: int | None = None, progress: bool = True,
        image_ids: Sequence[str] | None = None, input_scale: float | None = None
        ) -> tuple[list[StageRun], dict[str, Any] | None]:
    """The whole pipeline (see the module docs). ``refine_config``: a
    :class:`nmr6d.refine.settings.StageConfig` (its GSI and NMR run as two stages); ``from_stage``:
    a stage kind (or a stage folder name) to rerun from; ``input_scale``: the detector's
    network px per image px (default: the checkpoint's resolution, :mod:`nmr6d.resolution`).
    Returns the stages and the metrics
    (None when the folder has no labels)."""
    from nmr6d.predict import predict
    from nmr6d.refine.settings import default_config
    from nmr6d.refine.stage import refine

    if not ckpts:
        raise UsageError("--ckpt: give at least one checkpoint")
    if from_stage is not None and from_stage not in STAGE_KINDS and not any(
            from_stage == f"{k}_{i}" for k in STAGE_KINDS for i in range(len(ckpts))):
        raise UsageError(f"--from must be one of {', '.join(STAGE_KINDS)} (or a stage folder "
                         f"such as refine_0), got {from_stage!r}")
    cfg = refine_config or default_config()
    o = Path(out)  # claimed by outdir.stage (checked, marked) before this line runs
    data = os.fspath(data)

    # --from: every stage it reruns forgets its results first, all of them before any runs
    # (an interrupted rerun then resumes, whatever the new inputs' digests)
    kinds = [(f"{s}_{k}", s) for k in range(len(ckpts)) for s in ("predict", "gsi", "refine")]
    for name, kind in kinds + ([("ensemble", "ensemble")] if len(ckpts) > 1 else []):
        if _downstream(name, kind, from_stage):
            outdir.reopen(o / name)
            (o / name / STAGE_FILE).unlink(missing_ok=True)
    n = len(image_ids) if image_ids is not None else _count_images(data, part)
    par = {"workers": workers, "ray": ray, "progress": progress}
    stages: list[StageRun] = []
    finals = []
    # GSI alone on the predicted mesh, then NMR alone (which makes the top-k mesh choice)
    g_cfg = replace(cfg, nmr=False, top_k=1, mesh_choice="refined")
    r_cfg = replace(cfg, gsi="off")
    for k, ck in enumerate(ckpts):
        names = {s: f"{s}_{k}" for s in ("predict", "gsi", "refine")}
        s = _run_stage(names["predict"], "predict", o, predict, dict(
            data=data, ckpt=os.fspath(ck), part=part, image_ids=image_ids,
            score_threshold=score_threshold, input_scale=input_scale, **par), n)
        stages.append(s)
        s = _run_stage(names["gsi"], "gsi", o, refine, dict(
            data=data, detections=s.folder, config=g_cfg, image_ids=image_ids, **par),
            n)
        stages.append(s)
        s = _run_stage(names["refine"], "refine", o, refine, dict(
            data=data, detections=s.folder, config=r_cfg, image_ids=image_ids, **par),
            n)
        stages.append(s)
        finals.append(s.folder)
    if len(ckpts) > 1:
        from nmr6d.ensemble import ensemble, majority_votes

        # the resolved N_v, so the key follows a change of the default (now a majority)
        stages.append(_run_stage("ensemble", "ensemble", o, ensemble, dict(
            detection_files=[x / DETECTIONS_NAME for x in finals], data=data,
            votes=majority_votes(len(finals)) if votes is None else votes, **par), n))
    metrics = score_run(data, part, stages)
    if metrics is not None:
        fsutil.atomic_write_text(o / "metrics.json", json.dumps(metrics, indent=1) + "\n")
        fsutil.atomic_write_text(o / "metrics.md", metrics_table(metrics, stages) + "\n")
    return stages, metrics


def _count_images(data: str, part: str) -> int:
    from nmr6d.data import load_kaggle

    return len(load_kaggle(data, part=part).image_ids)


class Scorer:
    """A3DP-Rel and A3DP-Abs of detections against a data folder's labels: the folder's own
    similarity matrix (its ``sim_mat.txt``, else that of its ``car_models_json``) and
    ground-truth areas (full-resolution px, from
    its per-image meta or, where it has none, its instance masks), loaded once."""

    def __init__(self, data: str | os.PathLike, part: str = "train"):
        from nmr6d.data import gt_areas_from_instances, load_kaggle
        from nmr6d.formats import PoseTable
        from nmr6d.similarity import data_similarity

        self.ds = load_kaggle(data, part=part)
        self.labelled = part == "train" and any(self.ds.labels.values())
        # the folder's own sim_mat.txt (ApolloScape's) when it has one, else its meshes'
        self.sim, self.sim_source = data_similarity(data) if self.labelled else (None, None)
        self.gt = PoseTable({i: self.ds.cars(i) for i in self.ds.image_ids})
        gt_areas_from_instances(data, self.gt)

    def score(self, res: Mapping[str, ImageDetections]) -> dict[str, Any]:
        """``{"rel": A3DP-Rel dict, "abs": A3DP-Abs dict, "iou": mesh-mask IoU summary}`` of
        ``res`` (its images only) (``nmr6d.metrics`` ``to_dict`` layouts)."""
        from nmr6d.metrics import evaluate_abs, evaluate_rel

        gt = {i: self.gt[i] for i in res}
        pred = {i: [d.car_pose() for d in r.detections] for i, r in res.items()}
        has_area = all(c.area is not None for t in (gt, pred) for cars in t.values()
                       for c in cars)
        return {"rel": evaluate_rel(gt, pred).to_dict(),
                "abs": {**evaluate_abs(gt, pred, self.sim, require_area=has_area).to_dict(),
                        "sim_mat": self.sim_source},
                "iou": _iou_summary(res)}


def score_run(data: str, part: str, stages: Sequence[StageRun]) -> dict[str, Any] | None:
    """:class:`Scorer` of every stage's output (None when the folder has no labels, e.g. a
    test part)."""
    scorer = Scorer(data, part)
    if not scorer.labelled:
        return None
    out: dict[str, Any] = {}
    for s in stages:
        out[s.name] = {**scorer.score(read_detections_doc(s.folder / DETECTIONS_NAME)[0]),
                       "seconds": s.seconds}
    return out


def _iou_summary(res: Mapping[str, ImageDetections]) -> dict[str, float | None]:
    after = [d.refine.iou_after for r in res.values() for d in r.detections
             if d.refine.iou_after is not None]
    before = [d.refine.iou_before for r in res.values() for d in r.detections
              if d.refine.iou_before is not None and d.refine.iou_after is not None]
    return {"mean_after": float(np.mean(after)) if after else None,
            "mean_gain": (float(np.mean(after) - np.mean(before)) if before else None)}


_ROW = {"predict": "base (detector)", "gsi": "+ GSI", "refine": "+ GSI + NMR",
        "ensemble": "+ GSI + NMR + GWME"}


def metrics_table(metrics: Mapping[str, Any], stages: Sequence[StageRun]) -> str:
    """The run's table: a row per stage, A3DP-Rel mAP, A3DP-Abs mAP / c0 / c5, the mean
    mesh-mask IoU, and seconds per image of the stage's work."""
    lines = ["| stage | row | A3DP-Rel mAP | A3DP-Abs mAP | Abs c0 | Abs c5 | mean mesh-mask IoU "
             "| s / image |", "|---|---|---|---|---|---|---|---|"]
    for s in stages:
        m = metrics.get(s.name)
        if m is None:
            continue
        a, r = m["abs"], m["rel"]
        c = a["AP_per_criterion"]
        iou = m["iou"]["mean_after"]
        secs = s.seconds.get("total", s.seconds.get("work", s.seconds.get("wall", 0.0)))
        lines.append(f"| {s.name} | {_ROW[s.kind]} | {r['mAP']:.4f} | {a['AP']:.4f} | "
                     f"{c[0]:.4f} | {c[5]:.4f} | {'-' if iou is None else f'{iou:.3f}'} | "
                     f"{secs:.3f} |")
    return "\n".join(lines)


def timing_table(stages: Sequence[StageRun]) -> str:
    """Seconds per image of every stage: its per-image parts and its wall time."""
    lines = ["| stage | per-image parts (s) | wall s / image |", "|---|---|---|"]
    for s in stages:
        parts = ", ".join(f"{k} {v:.3f}" for k, v in s.seconds.items() if k != "wall")
        lines.append(f"| {s.name}{' (done before)' if s.skipped else ''} | {parts or '-'} | "
                     f"{s.seconds.get('wall', 0.0):.3f} |")
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    from nmr6d.refine.cli import config_from_args

    stages, metrics = run(args.data, args.ckpt, args.out, part=args.part,
                          refine_config=config_from_args(args), workers=args.workers,
                          ray=args.ray, from_stage=args.from_stage,
                          score_threshold=args.score_threshold, votes=args.votes,
                          progress=args.progress, input_scale=args.input_scale)
    print(timing_table(stages))
    if metrics is not None:
        print()
        print(metrics_table(metrics, stages))
    print(f"\noutputs: {Path(args.out)}/<stage>/ (detections.json, submission.csv, results/)")
    if args.overlays:
        from nmr6d.overlay import legend, write_stage_overlays

        for s in stages:
            if s.kind == "refine":  # the detector's poses against the refined ones
                k = s.name.rpartition("_")[2]
                folder = Path(args.out) / "overlays" / s.name
                write_stage_overlays(args.data, Path(args.out) / f"predict_{k}", s.folder,
                                     folder, part=args.part)
                print(f"overlays: {folder}/<ImageId>.png")
        print(f"overlays: {legend()}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``run`` sub-command (sets ``func``)."""
    from nmr6d.cliargs import add_progress, positive_float, positive_int, probability
    from nmr6d.refine.cli import add_refine_arguments

    p = subparsers.add_parser(
        "run", help="the whole pipeline: predict, GSI, NMR, GWME, outputs and metrics",
        description=__doc__.split("\n\n")[1],
        formatter_class=DefaultsHelpFormatter)
    p.add_argument("--data", required=True, help="Kaggle-format data folder")
    p.add_argument("--ckpt", required=True, nargs="+",
                   help="detector checkpoint(s); several are merged by GWME")
    p.add_argument("--out", required=True, help="output folder (a rerun resumes it)")
    p.add_argument("--part", choices=("train", "test"), default="train",
                   help="train_images (scored when labelled) or test_images")
    p.add_argument("--from", dest="from_stage", default=None, metavar="STAGE",
                   help=f"rerun from this stage ({', '.join(STAGE_KINDS)})")
    p.add_argument("--score-threshold", type=probability, default=None,
                   help="minimum detection score, 0 to 1 (default: the checkpoint's)")
    p.add_argument("--input-scale", type=positive_float, default=None,
                   help="the detector's network px per image px (default: what brings the "
                        "folder's images to the resolution each checkpoint was trained at)")
    p.add_argument("--votes", type=positive_int, default=None,
                   help="GWME: distinct models a cluster needs (default: a majority, N // 2 + 1 "
                        "of N checkpoints; the paper used all N)")
    p.add_argument("--overlays", action="store_true",
                   help="also draw the paper's Fig. 5 overlays (mask, mesh outline before and "
                        "after refinement, coloured by the A3DP-Rel criterion met) into "
                        "OUT/overlays/refine_<k>/, with legend.txt")
    add_refine_arguments(p)
    add_parallel_arguments(p)
    add_progress(p)
    p.set_defaults(func=_run)
    return p


__all__ = ["STAGE_KINDS", "Scorer", "StageRun", "metrics_table", "register", "run", "score_run",
           "timing_table"]
