"""``--mesh-choice expected`` chosen on the validation split, then reported on held-out
(experiments/mesh_expected.py).

Validation (:func:`validation_rows`): from the ablation's GSI output (the shipped detector,
seed :data:`nmr6d.study.ablation.VAL_SEED`), the default refiner settings, NMR alone (as the
ablation's section 2 runs it): top-1 (the refine stage), and for K = 3 and 5 one refiner run
with every candidate of every car refined (the stage's own
:func:`nmr6d.refine.stage.refine_detections_choices`) from which every choice is made: the
candidate of the best refined IoU (``--mesh-choice refined``) and each rule of
:data:`nmr6d.refine.expected.RULES`. :func:`choose`: the best A3DP-Rel among the expected rows
(the ablation's rule). Held-out (:func:`held_out_rows`, seed
:data:`nmr6d.study.ablation.HELD_OUT_SEED`, the first images): top-1 and the chosen row, each
run by the refine stage itself (``--top-k K --mesh-choice expected``), which refuses to run
unless the package's :data:`nmr6d.refine.expected.CHOSEN` is the validation split's choice.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nmr6d.detections import ImageDetections, image_from_json, image_to_json, read_detections
from nmr6d.refine.expected import CHOSEN, RULES, ExpectedRule
from nmr6d.runner import file_digest, map_images
from nmr6d.study.ablation import run_refine, summary

KS = (3, 5)


def choice_name(K: int, choice: str | ExpectedRule) -> str:
    """A row's name: ``top-K, every candidate refined`` or ``top-K, expected t (rule)``."""
    if isinstance(choice, ExpectedRule):
        return f"top-{K}, expected t ({choice.name})"
    return f"top-{K}, every candidate refined"


def choices_task(context: Mapping[str, Any], image_id: str) -> dict:
    """One image: its candidates refined once, every choice of :data:`RULES` and "refined"
    made from them (a :mod:`nmr6d.runner` task; context as the refine stage's)."""
    from nmr6d.refine.settings import StageConfig
    from nmr6d.refine.stage import _cached_detections, load_models, refine_detections_choices

    cfg = StageConfig.from_json(context["config"])
    im = _cached_detections(context["detections"], context["digest"])[image_id]
    res, timing = refine_detections_choices(im, load_models(context["data"]), cfg,
                                            ["refined", *RULES])
    return {"images": [image_to_json(r) for r in res], "seconds_gsi": timing["gsi"],
            "seconds_nmr": timing["nmr"]}


def refine_choices(data: Path, src: Path, out: Path, settings: Mapping[str, Any], K: int,
                   workers: int) -> tuple[dict[str, dict[str, ImageDetections]], float]:
    """Every choice over the top-``K`` candidates, NMR from the stage folder ``src`` (GSI
    off); per-image results kept (resumable) under ``out``. Returns {row name: detections}
    and the seconds per image of the one refiner run they share."""
    from nmr6d.refine.settings import StageConfig

    src_file = src / "detections.json"
    cfg = StageConfig(gsi="off", nmr=True, refine=dict(settings), top_k=K,
                      mesh_choice="expected")
    context = {"data": os.fspath(data), "detections": os.fspath(src_file.resolve()),
               "digest": file_digest(src_file), "config": cfg.to_json(),
               "choices": ["refined", *[r.name for r in RULES]]}
    ids = list(read_detections(src))
    raw = map_images(choices_task, context, ids, stage_dir=out, workers=workers,
                     desc=f"refine top-{K} choices", progress=False)
    names = [choice_name(K, c) for c in ("refined", *RULES)]
    rows: dict[str, dict[str, ImageDetections]] = {n: {} for n in names}
    secs = []
    for iid, r in raw.items():
        if "error" in r:
            raise RuntimeError(f"refine top-{K} choices, image {iid}: {r['error']}")
        for n, doc in zip(names, r["images"], strict=True):
            rows[n][iid] = image_from_json(doc, f"refine {iid}")
        secs.append(r["seconds"])
    return rows, float(np.mean(secs)) if secs else 0.0


def _row(sc: Any, ds: Any, res: Mapping[str, ImageDetections], s: float | None
         ) -> dict[str, Any]:
    r = summary(sc, ds, dict(res), s)
    r.pop("errors", None)
    return r


def validation_rows(data: Path, ds: Any, sc: Any, gsi: Path, work: Path,
                    settings: Mapping[str, Any], W: int, ks: Sequence[int] = KS
                    ) -> dict[str, Any]:
    """The validation rows (module docs) from the GSI stage folder ``gsi``; stage outputs
    under ``work``. Each row an :func:`nmr6d.study.ablation.summary` without its per-car
    errors; ``seconds``: per image of the refiner run behind the row."""
    r, s = run_refine(data, gsi, work / "mesh_top1", dict(settings), "off", True, W)
    rows = {"top-1": _row(sc, ds, r, s)}
    for K in ks:
        res, s = refine_choices(data, gsi, work / f"mesh_choices_top{K}", settings, K, W)
        rows.update({n: _row(sc, ds, v, s) for n, v in res.items()})
    return rows


def expected_rows(rows: Mapping[str, Any]) -> dict[str, tuple[int, ExpectedRule]]:
    """The expected rows of ``rows``: name -> (K, rule)."""
    out = {}
    for K in KS:
        for rule in RULES:
            if choice_name(K, rule) in rows:
                out[choice_name(K, rule)] = (K, rule)
    return out


def choose(rows: Mapping[str, Any]) -> dict[str, Any]:
    """The expected row of the best A3DP-Rel (the first listed on a tie), its K and rule."""
    cands = expected_rows(rows)
    if not cands:
        raise ValueError("choose: no expected rows")
    best = max(cands, key=lambda n: rows[n]["rel"])
    K, rule = cands[best]
    return {"row": best, "K": K, "rule": {"weights": rule.weights, "space": rule.space,
                                          "pose": rule.pose},
            "rule_name": rule.name,
            "how": "the best A3DP-Rel among the expected rows on the validation split (the "
                   "ablation's rule)"}


def held_out_rows(data: Path, ds: Any, sc: Any, gsi: Path, work: Path,
                  settings: Mapping[str, Any], chosen: Mapping[str, Any], W: int
                  ) -> dict[str, Any]:
    """Top-1 and the validation split's chosen row (``chosen``: :func:`choose`'s answer) on
    the held-out GSI stage folder ``gsi``, each by the refine stage itself."""
    rule = ExpectedRule(**chosen["rule"])
    if rule != CHOSEN:
        raise RuntimeError(f"the validation split chose {rule.name}, the package's "
                           f"nmr6d.refine.expected.CHOSEN is {CHOSEN.name}: set CHOSEN "
                           f"first (the held-out set is not used for choices)")
    r, s = run_refine(data, gsi, work / "mesh_top1", dict(settings), "off", True, W)
    rows = {"top-1": _row(sc, ds, r, s)}
    K = int(chosen["K"])
    r, s = run_refine(data, gsi, work / f"mesh_expected_top{K}", dict(settings), "off", True, W,
                      top_k=K, mesh_choice="expected")
    rows[chosen["row"]] = _row(sc, ds, r, s)
    return rows


def gains(rows: Mapping[str, Any], base: str = "top-1") -> dict[str, dict[str, float]]:
    """Per row its A3DP-Rel / A3DP-Abs minus ``base``'s (absolute and relative)."""
    b = rows[base]
    out = {}
    for n, r in rows.items():
        dr, da = r["rel"] - b["rel"], r["abs"]["AP"] - b["abs"]["AP"]
        out[n] = {"rel": dr, "abs": da, "rel_pct": 100 * dr / b["rel"] if b["rel"] else None,
                  "abs_pct": 100 * da / b["abs"]["AP"] if b["abs"]["AP"] else None}
    return out


def agrees(val: Mapping[str, float], held: Mapping[str, float]) -> bool:
    """Whether a held-out gain has the validation gain's sign on both metrics."""
    return bool(np.sign(val["rel"]) == np.sign(held["rel"])
                and np.sign(val["abs"]) == np.sign(held["abs"]))


def _table(rows: Mapping[str, Any], base: str = "top-1") -> list[str]:
    g = gains(rows, base)
    out = ["| mesh (the default settings) | A3DP-Rel | A3DP-Abs | vs top-1: Rel | Abs | "
           "median rel. t error | mean mesh-mask IoU | s / image |", "|---|" + "---|" * 7]
    for n, r in rows.items():
        s = "-" if r["seconds"] is None else f"{r['seconds']:.2f}"
        d = g[n]
        vs = ("-", "-") if n == base else (f"{d['rel']:+.4f} ({d['rel_pct']:+.1f} %)",
                                           f"{d['abs']:+.4f} ({d['abs_pct']:+.1f} %)")
        out.append(f"| {n} | {r['rel']:.4f} | {r['abs']['AP']:.4f} | {vs[0]} | {vs[1]} | "
                   f"{r['median_rel_t_error']:.4f} | {r['iou']['mean_after']:.3f} | {s} |")
    return out


def markdown(rep: Mapping[str, Any]) -> str:
    """The report (:data:`experiments/results/mesh_expected.md`) of ``rep`` (the JSON the
    script writes: commands, validation rows and choice, held-out rows)."""
    lines = ["# `--mesh-choice expected`: chosen on validation, reported on held-out", "",
             "Commands: " + "; ".join(f"`{c}`" for c in rep["commands"]), "",
             "The shipped detector (`nmr6d/assets/detector_demo.pt`), its GSI output, the "
             "default refiner settings, NMR alone (the ablation's section 2). `expected t`: "
             "the car's translation is the weighted mean of its K candidates' refined "
             "translations (weights p: the detector's sub-class probabilities, iou: each "
             "candidate's refined hard IoU against the binarised mask, p*iou; the mean in "
             "metres or in image-aligned (x/z, y/z, ln z)); its rotation, model id and class "
             "probability from the candidate of the best refined IoU (`pose of best`) or the "
             "first (`pose of top-1`); the IoU recorded is the fused pose's. `every candidate "
             "refined`: `--mesh-choice refined`. Seconds: per image of the refiner run "
             "behind the row (one run gives all rows of a K), measured while other jobs "
             "shared the two cores.", ""]
    v = rep.get("validation")
    if v:
        lines += [f"## Validation (seed {v['seed']}, {v['images']} images)", "",
                  *_table(v["rows"]), "",
                  f"Chosen ({v['chosen']['how']}): **{v['chosen']['row']}**.", ""]
    h = rep.get("held_out")
    if h and v:
        gv, gh = gains(v["rows"]), gains(h["rows"])
        row = v["chosen"]["row"]
        ok = agrees(gv[row], gh[row])
        lines += [f"## Held-out (seed {h['seed']}, the first {h['images']} images)", "",
                  *_table(h["rows"]), "",
                  f"Over top-1, the chosen row gains A3DP-Rel {gv[row]['rel']:+.4f} "
                  f"({gv[row]['rel_pct']:+.1f} %) / A3DP-Abs {gv[row]['abs']:+.4f} "
                  f"({gv[row]['abs_pct']:+.1f} %) on validation and {gh[row]['rel']:+.4f} "
                  f"({gh[row]['rel_pct']:+.1f} %) / {gh[row]['abs']:+.4f} "
                  f"({gh[row]['abs_pct']:+.1f} %) on held-out: the held-out set "
                  + ("agrees" if ok else "does not agree") + " (same sign on both metrics), "
                  f"at {h['rows'][row]['seconds'] / max(h['rows']['top-1']['seconds'], 1e-9):.1f}"
                  "x top-1's refiner time.", ""]
    return "\n".join(lines)


__all__ = ["KS", "agrees", "choices_task", "choice_name", "choose", "expected_rows", "gains",
           "held_out_rows", "markdown", "refine_choices", "validation_rows"]
