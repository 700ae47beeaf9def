"""The paper's ablation (Tables 3 and 4) on detector output: the runs behind each row.

Section 1 (:func:`settings_section`): the refiner's settings (:data:`SETTINGS`) on the
validation set, on detector masks (DHBM + GSI) and on ground-truth masks, and the default
chosen by :func:`choose`. Section 2 (:func:`mesh_section`): which mesh (predicted, best of the
top-k, oracle). Section 2b (:func:`gwme_section`): GWME's members (DHBM and the partners) and
its variants on the validation set, and the one chosen there
(:func:`nmr6d.study.gwme_choice.choose_gwme`). Section 3 (:func:`held_out`): the Table 4 /
Table 3 rows on the held-out set with the chosen settings, every member's single-model rows,
the chosen GWME variant, the confidence thresholds and the figures. Every row is a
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
from nmr6d.ensemble import ensemble, majority_votes
from nmr6d.gt_detections import gt_image_detections, match_ground_truth
from nmr6d.overlay import write_overlays
from nmr6d.pipeline import Scorer
from nmr6d.predict import predict
from nmr6d.refine import ours_settings
from nmr6d.refine.fusion import FusionCalibration
from nmr6d.refine.settings import DEFAULT_PRESET, PRESET_MESH, PRESETS, STOP_RULES, StageConfig
from nmr6d.refine.stage import load_models, refine
from nmr6d.study.fusion import calibrate, cross_fitted, fuse
from nmr6d.study.gwme_choice import (
    MAIN,
    choose_gwme,
    member_tag,
    merged_seconds,
    variant_name,
    variants,
)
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


_OWN_TAGS = {MAIN: "dhbm", "DHBM w/o BWL": "fixed"}  # the ablation's own detectors' folders


def _tag(name: str) -> str:
    """The folder tag of a detector: the ablation's own, else a partner's :func:`member_tag`."""
    return _OWN_TAGS.get(name) or member_tag(name)


def default_label(settings: dict[str, Any]) -> str:
    """The held-out row name of the default NMR (it refines the rotation when ``settings``
    say so)."""
    return "+ GSI + NMR (w. R)" if settings.get("rotation") else "+ GSI + NMR"


def run_member(data: Path, root: Path, tag: str, checkpoint: Path, settings: dict[str, Any],
               mesh: dict[str, Any], W: int, *, pred: Path | None = None,
               gsi: Path | None = None, nmr: Path | None = None) -> dict[str, Any]:
    """One ensemble member's stages on ``data``: predictions (``root/predict_<tag>``), GSI
    (``root/gsi_<tag>``) and the NMR of ``settings`` and ``mesh`` (``root/nmr_default_<tag>``),
    each resumed when already run; ``pred`` / ``gsi`` / ``nmr`` name other folders. -> the
    folders and each stage's seconds per image."""
    pred = pred or root / f"predict_{tag}"
    gsi = gsi or root / f"gsi_{tag}"
    nmr = nmr or root / f"nmr_default_{tag}"
    predict(data, checkpoint, pred, workers=W, progress=False)
    run_refine(data, pred, gsi, {}, "paper", False, W)
    run_refine(data, gsi, nmr, settings, "off", True, W, **mesh)
    return {"predict": pred, "gsi": gsi, "nmr": nmr,
            "seconds": {"predict": stage_seconds(pred), "gsi": stage_seconds(gsi),
                        "nmr": stage_seconds(nmr)}}


def _lean(row: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in row.items() if k != "errors"}  # (only the held-out rows plot them)


def gwme_section(vdata: Path, vds: Any, vsc: Scorer, work: Path, members: dict[str, Path],
                 W: int) -> dict[str, Any]:
    """Section 2b, on the validation set: every member's (``members``: name -> checkpoint,
    :data:`MAIN` first) predictions, + GSI and + the default NMR (``PRESETS[DEFAULT_PRESET]``,
    ``PRESET_MESH[DEFAULT_PRESET]``, as the DHBM row); then every variant of
    :func:`variants` (each member alone; over all members N_v = 1..N_m with GWME's weights and
    with the mean), each with the seconds per image of all the stages it needs
    (:func:`merged_seconds`), and the one :func:`choose_gwme` picks. Outputs under
    ``work/val`` (DHBM's predictions and GSI are sections 1 and 2's)."""
    root = work / "val"
    dflt, mesh = dict(PRESETS[DEFAULT_PRESET]), dict(PRESET_MESH[DEFAULT_PRESET])
    names = list(members)
    if not names or names[0] != MAIN:
        raise ValueError(f"the members must start with {MAIN!r}, got {names}")
    done, per_member = {}, {}
    for name, ck in members.items():
        tag = _tag(name)
        own = {"pred": root / "predict_dhbm", "gsi": root / "gsi"} if name == MAIN else {}
        m = run_member(vdata, root, tag, ck, dflt, mesh, W, nmr=root / "gwme" / f"nmr_{tag}",
                       **own)
        done[name] = m
        s = m["seconds"]
        per_member[name] = {
            "checkpoint": str(ck), "tag": tag, "seconds": s,
            "rows": {"predict": _lean(summary(vsc, vds, read_detections(m["predict"]),
                                              s["predict"])),
                     "+ GSI": _lean(summary(vsc, vds, read_detections(m["gsi"]), s["gsi"])),
                     "+ GSI + NMR": _lean(summary(vsc, vds, read_detections(m["nmr"]),
                                                  s["nmr"]))}}
    rows: dict[str, Any] = {}
    for v in variants(names):
        if v["kind"] == "single":
            res, own_s = read_detections(done[v["members"][0]]["nmr"]), None
        else:
            out = root / "gwme" / f"ens_{v['kind']}_v{v['votes']}"
            res = ensemble([done[n]["nmr"] for n in v["members"]], vdata, out,
                           votes=v["votes"], mean=v["kind"] == "mean", workers=W,
                           progress=False)
            own_s = stage_seconds(out)
        t = merged_seconds({n: done[n]["seconds"] for n in v["members"]}, own_s)
        rows[v["name"]] = {**v, **_lean(summary(vsc, vds, res, t["total"])), "time": t}
    n_m = len(names)
    return {"images": len(vds.image_ids), "seed": VAL_SEED,
            "settings": {"NMR": dflt, "mesh": mesh}, "members": per_member,
            "variants": rows, "chosen": choose_gwme(rows),
            "paper": variant_name("gwme", n_m, names) if n_m >= 2 else None,
            "stage default": (variant_name("gwme", majority_votes(n_m), names)
                              if n_m >= 2 else None)}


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


def _partner_rows(hdata: Path, hds: Any, hsc: Scorer, held: Path, partners: dict[str, Path],
                  dflt: dict, dtag: str, mesh: dict, W: int
                  ) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Each partner's single-model rows on the held-out set (its predictions, + GSI, + the
    default NMR), and every member's (DHBM's too: its stages are
    :func:`_single_model_rows`') stage folders and seconds."""
    rows: dict[str, Any] = {}
    label = default_label(dflt)
    done = {MAIN: {"predict": held / "predict_dhbm", "gsi": held / "gsi_dhbm",
                   "nmr": held / f"{dtag}_dhbm"}}
    done[MAIN]["seconds"] = {k: stage_seconds(done[MAIN][k]) for k in ("predict", "gsi", "nmr")}
    for name, ck in partners.items():
        t = _tag(name)
        m = run_member(hdata, held, t, ck, dflt, mesh, W, nmr=held / f"{dtag}_{t}")
        done[name] = m
        s = m["seconds"]
        rows[name] = summary(hsc, hds, read_detections(m["predict"]))
        rows[f"{name} + GSI"] = summary(hsc, hds, read_detections(m["gsi"]), s["gsi"])
        rows[f"{name} {label}"] = summary(hsc, hds, read_detections(m["nmr"]), s["nmr"])
    return rows, done


def _chosen_rows(hdata: Path, hds: Any, hsc: Scorer, held: Path, chosen: dict[str, Any],
                 done: dict[str, dict[str, Any]], dflt: dict, W: int
                 ) -> tuple[dict[str, Any], dict[str, Any]]:
    """The row of the variant section 2b chose (``chosen``; nothing is chosen here): GWME
    (``+ GSI + NMR + GWME``) or the mean ensemble (``mean ensemble``) over its members' default
    NMR outputs, its seconds per image the sum of every member's predict, GSI and NMR and the
    ensemble's own; a single member adds no row (its default NMR row is the final one).
    -> (rows, what the report says about it)."""
    mem = list(chosen["members"])
    info: dict[str, Any] = {"chosen": chosen}
    if chosen["kind"] == "single":
        (m,) = mem
        info["row"] = None
        info["final"] = default_label(dflt) if m == MAIN else f"{m} {default_label(dflt)}"
        info["final_dir"] = str(done[m]["nmr"])
        info["seconds"] = merged_seconds({m: done[m]["seconds"]}, None)
        return {}, info
    label = "+ GSI + NMR + GWME" if chosen["kind"] == "gwme" else "mean ensemble"
    out = held / f"ens_{chosen['kind']}_v{chosen['votes']}"
    res = ensemble([done[n]["nmr"] for n in mem], hdata, out, votes=chosen["votes"],
                   mean=chosen["kind"] == "mean", workers=W, progress=False)
    t = merged_seconds({n: done[n]["seconds"] for n in mem}, stage_seconds(out))
    info.update(row=label, final=label, final_dir=str(out), seconds=t)
    return {label: summary(hsc, hds, res, t["total"])}, info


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


def held_out(images: int, figs: Path, work: Path, ckpts: dict[str, Path], W: int,
             partners: dict[str, Path], chosen_gwme: dict[str, Any]) -> dict[str, Any]:
    """Section 3: Table 4 / Table 3 rows on a held-out set of ``images`` images with the
    chosen settings: the ablation's own detectors (``ckpts``, those that exist), every
    ``partners`` member's single-model rows, and the GWME variant section 2b chose on the
    validation set (``chosen_gwme``, :func:`choose_gwme`'s; its members must be DHBM and the
    partners); writes the figures ``ablation_errors.png`` and ``ablation_overlays/`` into
    ``figs``."""
    want = [MAIN, *partners]
    mem = chosen_gwme["members"]
    if (mem != want) if chosen_gwme["kind"] != "single" else (mem[0] not in want):
        raise ValueError(f"section 2b chose over {chosen_gwme['members']}, this run's members "
                         f"are {want}")
    held = work / "held"
    hdata = synth.generate_dataset(held / "data", images, HELD_OUT_SEED, 0.25, progress=False)
    hds, hsc = load_kaggle(hdata), Scorer(hdata)
    chosen = PRESETS[DEFAULT_PRESET]  # section 1's choice, as the package's default holds it
    rot, fixed = held_out_settings()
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
    prow, done = _partner_rows(hdata, hds, hsc, held, partners, dflt, dtag, mesh, W)
    rows.update(prow)
    secs.update({f"predict {n}": done[n]["seconds"]["predict"] for n in partners})
    erow, gw = _chosen_rows(hdata, hds, hsc, held, chosen_gwme, done, dflt, W)
    rows.update(erow)
    final = gw.pop("final")
    thr = score_thresholds(hsc, Path(gw.pop("final_dir")))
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
    return {"images": images, "seed": HELD_OUT_SEED, "detectors": [*have, *partners],
            "settings": {"NMR": fixed, "NMR (w. R)": rot, "mesh": mesh}, "rows": rows,
            "gwme": {**gw, "final": final, "partners": {n: str(p) for n, p in partners.items()}},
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
        r, s = _validation_run(vdata, work, name, W)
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


def _setting_name(settings: dict[str, Any]) -> str:
    """The :data:`SETTINGS` name whose refiner configuration equals ``settings``."""
    from nmr6d.refine import RefineConfig

    want = RefineConfig(**settings)
    for name, st in SETTINGS.items():
        if RefineConfig(**st) == want:
            return name
    raise KeyError(f"no section 1 setting equals {settings}")


def fusion_file(work: Path, settings: dict[str, Any]) -> Path:
    """The validation set's fusion calibration (section 1) of the setting ``settings``."""
    return work / "val" / f"fusion_{setting_tag(_setting_name(settings))}.json"


def ensure_fusion(vdata: Path, vds: Any, vgsi: dict[str, ImageDetections], work: Path,
                  settings: dict[str, Any], W: int) -> Path:
    """:func:`fusion_file` of ``settings``, calibrated as section 1 calibrates it (on section
    1's validation run of that setting, resumed where it exists) when the work folder has no
    section 1 yet: ``--sections 2b,3`` on a fresh ``--work``, which section 3's fusion rows
    read."""
    path = fusion_file(work, settings)
    if not path.is_file():
        name = _setting_name(settings)
        r, _ = _validation_run(vdata, work, name, W)
        calibrate(vds, vgsi, r, SETTINGS[name]).save(path)
    return path


def _validation_run(vdata: Path, work: Path, name: str, W: int) -> tuple[Any, Any]:
    """Section 1's run of the setting ``name`` on the validation set's GSI output."""
    return run_refine(vdata, work / "val" / "gsi", work / "val" / f"nmr_{setting_tag(name)}",
                      SETTINGS[name], "off", True, W)


def held_out_settings() -> tuple[dict[str, Any], dict[str, Any]]:
    """Section 3's two NMR settings: section 1's choice (the package's default preset) with
    the rotation refined and with it fixed."""
    chosen = PRESETS[DEFAULT_PRESET]
    return dict(chosen, rotation=True), dict(chosen, rotation=False)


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
