"""Should a refined pose need more evidence than "its native IoU beats the start's"?

    python experiments/acceptance_rule.py      # after experiments/ablation.py; about 2 minutes

Reads the validation stages that ``experiments/ablation.py`` left in ``--work`` (its start,
``gsi/``, and one ``nmr_<setting>/`` folder per refiner setting) and scores, for each setting
and each weight w, the detections where a refined pose is kept only when

    IoU(refined) - IoU(start) > w / 2 * sum(((q - q0) / prior_sigma)^2),

q the image-aligned coordinates of the refined translation and q0 the start's (the refiner's
translation prior, :class:`nmr6d.refine.optim.TranslationPrior`), both IoUs the native hard
mesh-mask IoU as the refiner's final check measures it (occlusion-weighted when the setting
is). w = 0 is the rule the refiner uses. A rejected pose falls back to the start (after GSI).
Writes ``experiments/results/acceptance_rule.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from nmr6d.detections import ImageDetections, read_detections, read_detections_meta
from nmr6d.fsutil import atomic_write_text
from nmr6d.geometry import quat_to_matrix
from nmr6d.pipeline import Scorer
from nmr6d.refine import ImageCoords, native_ious
from nmr6d.refine.records import refinable_cars
from nmr6d.refine.stage import load_models
from nmr6d.refine.types import RefineConfig
from nmr6d.refine.windows import image_sizes

RESULTS = Path(__file__).resolve().parent / "results"
WEIGHTS = (0.0, 0.01, 0.02, 0.04, 0.08, 0.16, 0.32)


def evidence(start: dict[str, ImageDetections], refined: dict[str, ImageDetections],
             models, occlusion: bool) -> dict[tuple[str, int], tuple[float, float]]:
    """(IoU gain, squared prior distance) of every refinable detection."""
    sigma = np.asarray(RefineConfig().prior_sigma)
    out = {}
    for iid, im in refined.items():
        s_im = start[iid]
        idx, cars = refinable_cars(s_im, models)
        if not idx:
            continue
        R0, t0 = np.stack([c.R for c in cars]), np.stack([c.t for c in cars])
        R1 = np.stack([quat_to_matrix(im.detections[j].quat) for j in idx])
        t1 = np.stack([im.detections[j].t for j in idx])
        iou = native_ious(cars, s_im.intrinsics, np.stack([R0, R1]), np.stack([t0, t1]),
                          occlusion=occlusion, z_order=t0[:, 2])
        coords = ImageCoords(s_im.intrinsics, image_sizes(cars, s_im.intrinsics))
        d2 = (((coords.to_q(t1) - coords.to_q(t0)) / sigma) ** 2).sum(1)
        for k, j in enumerate(idx):
            out[(iid, j)] = (float(iou[1][k] - iou[0][k]), float(d2[k]))
    return out


def accepted(start, refined, ev, w: float) -> dict[str, ImageDetections]:
    """The refined detections with every pose the rule rejects put back to its start."""
    res = {}
    for iid, im in refined.items():
        dets = list(im.detections)
        for j in range(len(dets)):
            e = ev.get((iid, j))
            if e is not None and not e[0] > 0.5 * w * e[1]:
                dets[j] = start[iid].detections[j]
        res[iid] = im.replace_detections(dets)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", default="/tmp/nmr6d_ablation/val",
                    help="the ablation's validation folder (data/, gsi/, nmr_<setting>/)")
    ap.add_argument("--out", default=str(RESULTS), help="folder for the tables")
    args = ap.parse_args(argv)
    work = Path(args.work)
    data = str(work / "data")
    models, scorer = load_models(data), Scorer(data)
    start = read_detections(work / "gsi")
    s0 = scorer.score(start)
    base = (s0["rel"]["mAP"], s0["abs"]["AP"])
    table: dict[str, dict[str, list[float]]] = {}
    for folder in sorted(work.glob("nmr_*")):
        cfg = read_detections_meta(folder).get("config", {}).get("refine", {})
        refined = read_detections(folder)
        ev = evidence(start, refined, models, bool(cfg.get("occlusion", False)))
        row = table[folder.name[4:]] = {}
        for w in WEIGHTS:
            s = scorer.score(accepted(start, refined, ev, w))
            kept = np.mean([g > 0.5 * w * d2 for g, d2 in ev.values()]) if ev else 0.0
            row[str(w)] = [s["rel"]["mAP"], s["abs"]["AP"], float(kept)]
            print(f"{folder.name:28s} w={w:<5} A3DP-Rel {row[str(w)][0]:.4f} "
                  f"A3DP-Abs {row[str(w)][1]:.4f} kept {kept:.2f}", flush=True)
    lines = ["# Acceptance rule for refined poses (validation set)", "",
             f"Command: `python experiments/acceptance_rule.py --work {args.work}`", "",
             __doc__.split("\n\n")[2].replace("\n", " ").strip(), "",
             f"Start (DHBM + GSI): A3DP-Rel {base[0]:.4f}, A3DP-Abs {base[1]:.4f}. Each cell: "
             "A3DP-Rel / A3DP-Abs (the share of refined poses kept). A setting is named by its "
             "folder (the ablation's row: `rprop_p_annealing` is `rprop + annealing`, "
             "`p_occlusion` `+ occlusion`, ..., `p_depth_search_w_R` the default).", "",
             "| setting | " + " | ".join(f"w = {w:g}" for w in WEIGHTS) + " |",
             "|---|" + "---|" * len(WEIGHTS)]
    for name, row in table.items():
        lines.append(f"| {name} | " + " | ".join(
            f"{r:.4f} / {a:.4f} ({k:.2f})" for r, a, k in row.values()) + " |")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "acceptance_rule.md", "\n".join(lines) + "\n")
    atomic_write_text(out / "acceptance_rule.json", json.dumps(
        {"start": base, "weights": WEIGHTS, "rows": table}, indent=1))
    print(f"wrote {out / 'acceptance_rule.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
