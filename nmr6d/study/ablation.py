"""The paper's ablation (Tables 3 and 4) on detector output: the runs behind each row.

Section 1 (:func:`settings_section`): the refiner's settings (:data:`SETTINGS`) on the
validation set, on detector masks (DHBM + GSI) and on ground-truth masks, and the default
chosen by :func:`choose`. Section 2 (:func:`mesh_section`): which mesh (predicted, best of the
top-k, oracle). Section 3 (:func:`held_out`): the Table 4 / Table 3 rows on the held-out set
with the chosen settings, the confidence thresholds and the figures. Every row is a
:func:`summary` of a stage's detections (A3DP-Rel / -Abs, mesh-mask IoU, share moved, median
relative translation error, seconds per image). The protocol: ``docs/experiments.md``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from nmr6d import synth
from nmr6d.checkpoint import checkpoint_file
from nmr6d.data import load_kaggle
from nmr6d.detections import (
    ImageDetections,
    read_detections,
    read_detections_meta,
    write_stage_outputs,
)
from nmr6d.ensemble import ensemble
from nmr6d.gt_detections import gt_image_detections, match_ground_truth
from nmr6d.overlay import write_overlays
from nmr6d.pipeline import Scorer
from nmr6d.predict import predict
from nmr6d.refine import ours_settings
from nmr6d.refine.fusion import FusionCalibration
from nmr6d.refine.settings import DEFAULT_PRESET, PRESET_MESH, PRESETS, STOP_RULES, StageConfig
from nmr6d.refine.stage import load_models, refine
from nmr6d.study.fusion import calibrate, cross_fitted, fuse
from nmr6d.study.plots import cdf_plot

VAL_SEED, HELD_OUT_SEED = 18017, 18018
OURS = {**ours_settings("rprop"), **STOP_RULES}  # the rprop rows stop a converged car early

SETTINGS: dict[str, dict[str, Any]] = {
    "paper SGD": {},
    "NMR w. R (SGD)": {"rotation": True},
    "rprop + annealing": {"optimizer": "rprop", **OURS},
    "+ occlusion": {"optimizer": "rprop", **OURS, "occlusion": True},
    "+ prior": {"optimizer": "rprop", **OURS, "occlusion": True, "prior_weight": 0.04},
    "+ depth search": {"optimizer": "rprop", **OURS, "occlusion": True, "prior_weight": 0.04,
                       "depth_search": 0.12},
    "+ depth search, w. R": {"optimizer": "rprop", **OURS, "occlusion": True,
                             "prior_weight": 0.04, "depth_search": 0.12, "rotation": True},
}
#: Rows for reference only (on detector masks; never chosen): the last setting with every step
#: run, to show what the early stop costs.
REFERENCE_SETTINGS: dict[str, dict[str, Any]] = {
    "+ depth search, w. R, every step": {
        k: v for k, v in SETTINGS["+ depth search, w. R"].items() if k not in STOP_RULES},
}





def setting_tag(name: str) -> str:
    """The folder-name form of a :data:`SETTINGS` name."""
    return name.replace(" ", "_").replace("+", "p").replace(".", "").replace(",", "")


def errors(ds, res: dict[str, ImageDetections]) -> np.ndarray:
    """Relative translation errors |t - t*| / |t*| of the detections matched to a labelled car
    by mask (:func:`match_ground_truth`), in detection order over the images."""
    out = []
    for iid, im in res.items():
        cars = ds.labels[iid]
        for d, k in zip(im.detections, match_ground_truth(ds, iid, im), strict=True):
            if k is not None:
                t = cars[k].translation
                out.append(np.linalg.norm(d.t - t) / np.linalg.norm(t))
    return np.array(out)


def summary(scorer: Scorer, ds, res: dict[str, ImageDetections], seconds: float | None = None
            ) -> dict[str, Any]:
    s = scorer.score(res)
    e = errors(ds, res)
    dets = [d for im in res.values() for d in im.detections]
    moved = sum(d.refine.status in ("refined", "ensembled") for d in dets)
    return {"rel": s["rel"]["mAP"], "abs": s["abs"], "iou": s["iou"],
            "moved": moved / max(1, len(dets)),
            "median_rel_t_error": float(np.median(e)) if e.size else None,
            "errors": e.tolist(), "seconds": seconds}


def stage_seconds(out: Path) -> float:
    """A stage's seconds per image of per-image work, as its output records them (kept when a
    rerun resumes the stage, so cached stages report the time they took)."""
    per = read_detections_meta(out).get("seconds_per_image", 0.0)
    return float(per.get("total", 0.0) if isinstance(per, dict) else per)


def run_refine(data: Path, src: Path, out: Path, settings: dict[str, Any], gsi: str, nmr: bool,
               workers: int, top_k: int = 1, mesh_choice: str = "refined",
               mesh_size: str = "model") -> tuple[dict[str, ImageDetections], float]:
    res = refine(data, src, out, StageConfig(gsi=gsi, nmr=nmr, refine=settings, top_k=top_k,
                                             mesh_choice=mesh_choice, mesh_size=mesh_size),
                 workers=workers, progress=False)
    return res, stage_seconds(out)


def true_sizes(ds, res: dict[str, ImageDetections], models) -> dict[str, ImageDetections]:
    """The detections with each matched car's size (``dims``) replaced by its ground-truth
    model's mesh extents (the predicted model kept): the ceiling of a dimensions head."""
    out = {}
    for iid, im in res.items():
        cars = ds.labels[iid]
        dets = [d if k is None else dataclasses.replace(
                    d, dims=models[int(cars[k].model_id)].dimensions())
                for d, k in zip(im.detections, match_ground_truth(ds, iid, im), strict=True)]
        out[iid] = im.replace_detections(dets)
    return out


def oracle_models(ds, res: dict[str, ImageDetections]) -> dict[str, ImageDetections]:
    """The detections with each matched car's model replaced by its ground-truth model."""
    out = {}
    for iid, im in res.items():
        cars = ds.labels[iid]
        dets = [d if k is None else dataclasses.replace(d, model_id=int(cars[k].model_id))
                for d, k in zip(im.detections, match_ground_truth(ds, iid, im), strict=True)]
        out[iid] = im.replace_detections(dets)
    return out


def save(report: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1) + "\n")


def shrink(start: dict[str, Any], row: dict[str, Any]) -> float | None:
    """How many times smaller the median relative translation error got."""
    a, b = start.get("median_rel_t_error"), row.get("median_rel_t_error")
    return None if not a or not b else a / b


def choose(sec1: dict[str, Any]) -> dict[str, Any]:
    """The default: the best A3DP-Rel on detector masks among the settings whose error shrink
    on exact masks is at least 90 % of rprop + annealing's; fusion joins it only when its
    cross-fitted row beats the plain one on both metrics (a calibration file is then needed
    for every detector and data set, so a tie keeps it out)."""
    gt, det = sec1["ground-truth masks"], sec1["detector masks"]
    ref = shrink(gt["start"], gt["rprop + annealing"]) or 0.0
    ok = [n for n in SETTINGS if (shrink(gt["start"], gt[n]) or 0.0) >= 0.9 * ref]
    pool = ok or list(SETTINGS)
    best = max(pool, key=lambda n: det[n]["rel"])
    fused = sec1.get("fused", {}).get(best)
    use = bool(fused and fused["rel"] > det[best]["rel"]
               and fused["abs"]["AP"] > det[best]["abs"]["AP"])
    return {"name": best, "settings": SETTINGS[best], "eligible": ok, "fusion": use,
            "rule": "best A3DP-Rel on detector masks among the settings whose error shrink on "
                    "exact masks is >= 90 % of rprop + annealing's; with fusion only if that "
                    "wins both metrics"}


def below_start(rows: dict[str, Any], start: dict[str, Any]) -> list[str]:
    """The rows that end below ``start`` on A3DP-Rel or A3DP-Abs."""
    return [n for n, r in rows.items()
            if r["rel"] < start["rel"] or r["abs"]["AP"] < start["abs"]["AP"]]


def _tag(name: str) -> str:
    return {"DHBM": "dhbm", "DHBM w/o BWL": "fixed", "DHBM seed 1": "s1",
            "DHBM seed 2": "s2"}[name]


def _single_model_rows(hdata: Path, hds: Any, hsc: Scorer, held: Path, have: dict[str, Path],
                       rot: dict, fixed: dict, mesh: dict, W: int) -> dict[str, Any]:
    """Rows DHBM w/o BWL (when trained), DHBM, + GSI, + GSI + NMR (paper's SGD, w. R, fixed
    rotation; the last two also with fusion by the validation set's weights) on the held-out
    set ``hdata`` (stage outputs under ``held``)."""
    rows: dict[str, Any] = {}
    pdir = held / "predict_dhbm"
    if "DHBM w/o BWL" in have:
        rows["DHBM w/o BWL"] = summary(hsc, hds, read_detections(
            held / f"predict_{_tag('DHBM w/o BWL')}"))
    rows["DHBM"] = summary(hsc, hds, read_detections(pdir))
    g, s = run_refine(hdata, pdir, held / "gsi_dhbm", {}, "paper", False, W)
    rows["+ GSI"] = summary(hsc, hds, g, s)
    r, s = run_refine(hdata, held / "gsi_dhbm", held / "nmr_paper_dhbm", {}, "off", True, W)
    rows["+ GSI + NMR (paper's SGD settings)"] = summary(hsc, hds, r, s)
    models = load_models(str(hdata))
    for label, st, tag in (("+ GSI + NMR (w. R)", rot, "nmr_r_dhbm"),
                           ("+ GSI + NMR", fixed, "nmr_dhbm")):
        r, s = run_refine(hdata, held / "gsi_dhbm", held / tag, st, "off", True, W, **mesh)
        rows[label] = summary(hsc, hds, r, s)
        # with the validation set's fusion weights for these settings (section 1)
        cal = FusionCalibration.load(fusion_file(held.parent, st))
        rows[f"{label} + fusion"] = summary(hsc, hds, fuse(g, r, cal, models), s)
    return rows


def _ensemble_rows(hdata: Path, hds: Any, hsc: Scorer, held: Path, have: dict[str, Path],
                   dflt: dict, dtag: str, mesh: dict, W: int) -> dict[str, Any]:
    """GWME and the mean ensemble over the default NMR's outputs of every DHBM seed (rows
    only when at least two detectors were trained)."""
    rows: dict[str, Any] = {}
    nmr_rows = {"DHBM": held / f"{dtag}_dhbm"}
    for name in ("DHBM seed 1", "DHBM seed 2"):
        if name in have:
            t = _tag(name)
            run_refine(hdata, held / f"predict_{t}", held / f"gsi_{t}", {}, "paper", False, W)
            run_refine(hdata, held / f"gsi_{t}", held / f"{dtag}_{t}", dflt, "off", True, W,
                       **mesh)
            nmr_rows[name] = held / f"{dtag}_{t}"
    if len(nmr_rows) >= 2:
        for label, mean in (("+ GSI + NMR + GWME", False), ("mean ensemble", True)):
            out = held / f"ens_{int(mean)}"
            res = ensemble(list(nmr_rows.values()), hdata, out, mean=mean, workers=W,
                           progress=False)
            rows[label] = summary(hsc, hds, res, stage_seconds(out))
    return rows


def score_thresholds(hsc: Scorer, src: Path) -> dict[str, Any]:
    """A3DP-Rel, A3DP-Abs and the detection count of the stage output ``src`` at the score
    thresholds 0.1, 0.3, 0.5, 0.9 (the paper's confidence-threshold observation)."""
    thr = {}
    for t in (0.1, 0.3, 0.5, 0.9):
        res = {i: im.replace_detections([d for d in im.detections if d.score >= t])
               for i, im in read_detections(src).items()}
        sc = hsc.score(res)
        thr[str(t)] = {"rel": sc["rel"]["mAP"], "abs": sc["abs"]["AP"],
                       "n": sum(len(r.detections) for r in res.values())}
    return thr


def held_out(images: int, figs: Path, work: Path, ckpts: dict[str, Path],
             W: int) -> dict[str, Any]:
    """Section 3: Table 4 / Table 3 rows on a held-out set of ``images`` images with the
    chosen settings; writes the figures ``ablation_errors.png`` and ``ablation_overlays/``
    into ``figs``."""
    held = work / "held"
    hdata = synth.generate_dataset(held / "data", images, HELD_OUT_SEED, 0.25, progress=False)
    hds, hsc = load_kaggle(hdata), Scorer(hdata)
    chosen = PRESETS[DEFAULT_PRESET]  # section 1's choice, as the package's default holds it
    rot = dict(chosen, rotation=True)
    fixed = dict(chosen, rotation=False)
    have = {n: p for n, p in ckpts.items() if checkpoint_file(p).is_file()}
    secs: dict[str, float] = {}
    for name, ck in have.items():
        out = held / f"predict_{_tag(name)}"
        predict(hdata, ck, out, workers=W, progress=False)
        secs[f"predict {name}"] = stage_seconds(out)
    mesh = PRESET_MESH[DEFAULT_PRESET]  # chosen on the validation set (section 2)
    rows = _single_model_rows(hdata, hds, hsc, held, have, rot, fixed, mesh, W)
    # GWME merges the default NMR's outputs (the default refines the rotation too: section 1)
    dflt, dtag = (rot, "nmr_r") if chosen.get("rotation") else (fixed, "nmr")
    rows.update(_ensemble_rows(hdata, hds, hsc, held, have, dflt, dtag, mesh, W))
    final = "+ GSI + NMR + GWME" if "+ GSI + NMR + GWME" in rows else "+ GSI + NMR (w. R)"
    thr = score_thresholds(hsc, held / ("ens_0" if final.endswith("GWME") else f"{dtag}_dhbm"))
    # figures: error distributions, overlays of a few images
    fig = cdf_plot({n: np.array(r["errors"]) for n, r in rows.items()},
                   f"held-out set ({images} images): relative translation error CDF")
    figs.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(figs / "ablation_errors.png"), fig)
    ids = hds.image_ids[:4]
    write_overlays(figs / "ablation_overlays", {i: hds.load_image(i) for i in ids},
                   read_detections(held / "predict_dhbm"),
                   read_detections(held / f"{dtag}_dhbm"),
                   load_models(str(hdata)), {i: hds.cars(i) for i in ids})
    return {"images": images, "seed": HELD_OUT_SEED, "detectors": list(have),
            "settings": {"NMR": fixed, "NMR (w. R)": rot, "mesh": mesh}, "rows": rows,
            "score_thresholds": {"rows_of": final, "by_threshold": thr},
            "seconds_predict": secs}


def dataset(work: Path, name: str, n: int, seed: int) -> tuple[Path, Any, Scorer]:
    """The quarter-scale synthetic set ``work/name/data`` (generated or finished), its
    :class:`nmr6d.data.KaggleDataset` and its :class:`nmr6d.pipeline.Scorer`."""
    d = synth.generate_dataset(work / name / "data", n, seed, 0.25, progress=False)
    return d, load_kaggle(d), Scorer(d)


def split_start(work: Path, name: str, n: int, seed: int, checkpoint: Path, W: int
                ) -> tuple[Path, Any, Scorer, dict[str, ImageDetections]]:
    """The ``n``-image quarter-scale synthetic set of ``seed`` under ``work/name``, the
    detector ``checkpoint``'s predictions on it (``predict_dhbm``) and their GSI output
    (``gsi``): what the refiner's rows start from."""
    data, ds, sc = dataset(work, name, n, seed)
    pred = work / name / "predict_dhbm"
    predict(data, checkpoint, pred, workers=W, progress=False)
    gsi, _ = run_refine(data, pred, work / name / "gsi", {}, "paper", False, W)
    return data, ds, sc, gsi


def validation_start(work: Path, n: int, checkpoint: Path,
                     W: int) -> tuple[Path, Any, Scorer, dict[str, ImageDetections]]:
    """The validation set (seed :data:`VAL_SEED`, ``work/val``), the detector ``checkpoint``'s
    predictions on it and their GSI output (what sections 1 and 2 start from)."""
    return split_start(work, "val", n, VAL_SEED, checkpoint, W)


def settings_section(vdata: Path, vds: Any, vsc: Scorer, vgsi: dict[str, ImageDetections],
                     work: Path, W: int) -> dict[str, Any]:
    """Section 1: every setting of :data:`SETTINGS` on detector masks (from the GSI output)
    and on ground-truth masks (translation perturbed 7 % in depth, 0.1 m sideways), and the
    default :func:`choose` picks."""
    rng = np.random.default_rng(VAL_SEED)
    gt_res = {i: gt_image_detections(vds, i, rng, 0.07, 0.1, 30) for i in vds.image_ids}
    write_stage_outputs(work / "val" / "gt_masks", gt_res, {"stage": "gt"})
    sec1: dict[str, Any] = {"detector masks": {"start (DHBM + GSI)": summary(vsc, vds, vgsi)},
                            "ground-truth masks": {"start": summary(vsc, vds, gt_res)},
                            "fused": {}}
    models = load_models(str(vdata))
    for name, st in SETTINGS.items():
        tag = setting_tag(name)
        r, s = run_refine(vdata, work / "val" / "gsi", work / "val" / f"nmr_{tag}", st, "off",
                          True, W)
        sec1["detector masks"][name] = summary(vsc, vds, r, s)
        # fusion, 2-fold cross-fitted; the weights of all images for the held-out set
        sec1["fused"][name] = summary(vsc, vds, cross_fitted(vds, vgsi, r, st, models), s)
        calibrate(vds, vgsi, r, st).save(work / "val" / f"fusion_{tag}.json")
        r, s = run_refine(vdata, work / "val" / "gt_masks", work / "val" / f"gt_{tag}", st,
                          "off", True, W)
        sec1["ground-truth masks"][name] = summary(vsc, vds, r, s)
    for name, st in REFERENCE_SETTINGS.items():
        r, s = run_refine(vdata, work / "val" / "gsi", work / "val" / f"nmr_{setting_tag(name)}",
                          st, "off", True, W)
        sec1["reference"] = {**sec1.get("reference", {}), name: summary(vsc, vds, r, s)}
    sec1["chosen"] = choose(sec1)
    start = sec1["detector masks"]["start (DHBM + GSI)"]
    plain = {n: r for n, r in sec1["detector masks"].items() if n in SETTINGS}
    sec1["below start"] = {"plain": below_start(plain, start),
                           "fused": below_start(sec1["fused"], start)}
    return sec1


def fusion_file(work: Path, settings: dict[str, Any]) -> Path:
    """The validation set's fusion calibration (section 1) of the setting ``settings``."""
    from nmr6d.refine import RefineConfig

    want = RefineConfig(**settings)
    for name, st in SETTINGS.items():
        if RefineConfig(**st) == want:
            return work / "val" / f"fusion_{setting_tag(name)}.json"
    raise KeyError(f"no section 1 setting equals {settings}")


def mesh_section(vdata: Path, vds: Any, vsc: Scorer, work: Path, base: dict[str, Any],
                 W: int) -> dict[str, Any]:
    """Section 2: which mesh, with the refiner settings ``base``: the predicted model, the
    best of the top-k (every candidate refined, or screened at the start pose), the oracle."""
    sec2: dict[str, Any] = {}
    for k in (1, 3, 5):
        r, s = run_refine(vdata, work / "val" / "gsi", work / "val" / f"mesh_top{k}", base,
                          "off", True, W, top_k=k)
        sec2[f"top-{k}" if k == 1 else f"top-{k}, every candidate refined"] = summary(
            vsc, vds, r, s)
    for k in (3, 5):
        r, s = run_refine(vdata, work / "val" / "gsi", work / "val" / f"mesh_screen{k}",
                          base, "off", True, W, top_k=k, mesh_choice="screened")
        sec2[f"top-{k}, screened at the start pose"] = summary(vsc, vds, r, s)
    gsi = read_detections(work / "val" / "gsi")
    if any(d.dims is not None for im in gsi.values() for d in im.detections):
        # the dimensions head's size: the predicted mesh scaled to it, alone and screened
        for k, choice, name in ((1, "refined", "top-1, scaled to the predicted size"),
                                (3, "screened", "top-3, screened, scaled to the predicted size")):
            r, s = run_refine(vdata, work / "val" / "gsi", work / "val" / f"mesh_dims{k}", base,
                              "off", True, W, top_k=k, mesh_choice=choice, mesh_size="dims")
            sec2[name] = summary(vsc, vds, r, s)
    sizes = true_sizes(vds, gsi, load_models(str(vdata)))
    write_stage_outputs(work / "val" / "gsi_true_size", sizes, {"stage": "oracle size"})
    r, s = run_refine(vdata, work / "val" / "gsi_true_size", work / "val" / "mesh_true_size",
                      base, "off", True, W, mesh_size="dims")
    sec2["top-1 scaled to the true size (an oracle)"] = summary(vsc, vds, r, s)
    orc = oracle_models(vds, gsi)
    write_stage_outputs(work / "val" / "gsi_oracle", orc, {"stage": "oracle"})
    r, s = run_refine(vdata, work / "val" / "gsi_oracle", work / "val" / "mesh_oracle", base,
                      "off", True, W)
    sec2["oracle (ground-truth model)"] = summary(vsc, vds, r, s)
    return sec2
