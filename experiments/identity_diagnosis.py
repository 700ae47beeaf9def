"""Where the shipped detector loses the car's model identity (issue 29, item 1), and what the
mesh costs the default pipeline.

    python experiments/identity_diagnosis.py            # about 10-15 minutes on 2 busy cores

On the ablation's validation set (seed ``VAL_SEED``, 100 quarter-scale synthetic images; the
held-out seed is never touched) with the shipped detector (``nmr6d/assets/detector_demo.pt``):

1. The sub-class head (:mod:`nmr6d.study.identity`): top-1 / top-5 accuracy, the share whose
   predicted model is among the true one's 5 most similar shapes, the mean similarity of the
   predicted to the true shape, all against chance; by box height and length in px, by
   category, the histogram of predicted ids.
2. Undertrained or not: the same on images the detector was trained on (the first
   ``--train-images`` images of its training set, data seed 7, regenerated; its own held-out
   images among them reported apart).
3. The oracle gap split into size and shape, and the top-k expected translation
   (:mod:`nmr6d.study.identity_gap`): the default GSI + NMR on the first ``--images``
   validation images with the predicted mesh, the predicted mesh scaled to the true car's box,
   the true mesh scaled to the predicted box, the true mesh; the translation expected over the
   top-k refined candidates.

Writes ``experiments/results/identity_diagnosis.{md,json}``; stage outputs under ``--work``
(a fresh folder: the stages refuse a folder whose data they did not see).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from nmr6d import synth
from nmr6d.corpus import KAGGLE_TRAIN_IDS
from nmr6d.data import load_kaggle
from nmr6d.demo import DEMO_CHECKPOINT, DEMO_TRAIN_SEED
from nmr6d.detections import read_detections, write_stage_outputs
from nmr6d.predict import predict
from nmr6d.refine.settings import DEFAULT_PRESET, PRESETS
from nmr6d.refine.stage import load_models
from nmr6d.similarity import folder_similarity
from nmr6d.study.ablation import VAL_SEED, save, validation_start
from nmr6d.study.identity import car_ids, diagnose, split_of, training_log
from nmr6d.study.identity_gap import gap_section
from nmr6d.study.identity_report import identity_markdown

RESULTS = Path(__file__).resolve().parent / "results"
# the shipped detector's training set (nmr6d.demo.DEMO_TRAIN_SEED); its size is the
# checkpoint's own record (data_ids["n"]), which the split depends on
TRAIN_SET = {"data_seed": DEMO_TRAIN_SEED}
TRAIN_LOG = DEMO_CHECKPOINT.with_name("detector_demo_log.csv")


def classification(data: Path, res: dict, ckpt_models: list[int]) -> dict[str, Any]:
    ds = load_kaggle(data)
    sim = folder_similarity(data)
    M = load_models(str(data))
    dims = {m: M[m].dimensions() for m in M}
    return diagnose(car_ids(ds, res, sim, ckpt_models), sim, ckpt_models, dims)


def training_check(work: Path, n: int, W: int, ck: dict[str, Any]) -> dict[str, Any]:
    """Section 2: the head on the first ``n`` images of its own training set (``ck``: the
    shipped checkpoint, read once)."""
    tc, total = ck["train_config"], int(ck["data_ids"]["n"])
    data = synth.generate_dataset(work / "train7" / "data", n, TRAIN_SET["data_seed"], 0.25,
                                  progress=False)
    trained, held = split_of(total, TRAIN_SET["data_seed"], float(tc["val_fraction"]),
                             int(tc["seed"]))
    ids = load_kaggle(data).image_ids
    out: dict[str, Any] = {"images": n, "images_total": total,
                           "data_seed": TRAIN_SET["data_seed"],
                           "val_fraction": tc["val_fraction"], "split_seed": tc["seed"],
                           "training_log": training_log(TRAIN_LOG, len(KAGGLE_TRAIN_IDS))}
    if "identity_train" in ck:  # the sub-class is the identity head's: its own log, not the base's
        out["training_log"] = None
        out["identity_log"] = list(ck["identity_train"]["history"])
    pred = predict(data, DEMO_CHECKPOINT, work / "train7" / "predict", workers=W,
                   progress=False)
    for name, keep in (("trained on", trained), ("its own held-out", held)):
        sub = {i: pred[i] for i in ids if i in keep}
        out[name] = {"images": len(sub), **classification(data, sub, list(KAGGLE_TRAIN_IDS))}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--val-images", type=int, default=100, help="validation images (section 1)")
    ap.add_argument("--images", type=int, default=100,
                    help="validation images refined in section 3 (the first ones)")
    ap.add_argument("--train-images", type=int, default=120,
                    help="first images of the detector's training set regenerated (section 2)")
    ap.add_argument("--candidates", type=int, default=5, help="K of the top-K candidate runs")
    ap.add_argument("--work", default="/tmp/nmr6d_identity")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(RESULTS / "identity_diagnosis"))
    ap.add_argument("--sections", default="1,2,3")
    args = ap.parse_args(argv)
    work, W = Path(args.work), args.workers
    sections = {int(x) for x in args.sections.split(",")}
    out_json = Path(args.out).with_suffix(".json")
    report: dict[str, Any] = {"commands": [], "sections": {}}
    if out_json.is_file():  # sections run separately accumulate in one report
        old = json.loads(out_json.read_text())
        report = {"commands": old.get("commands", []), "sections": old.get("sections", {})}
    cmd = " ".join(["python", *sys.argv])
    report["commands"] = [c for c in report["commands"] if c != cmd] + [cmd]
    from nmr6d.checkpoint import load_checkpoint

    ck = load_checkpoint(DEMO_CHECKPOINT)
    cfg = ck["config"]  # which heads the shipped detector has
    report["detector"] = {k: bool(cfg.get(k, False)) for k in ("dims_head", "identity_head")}
    vdata, vds, vsc, _ = validation_start(work, args.val_images, DEMO_CHECKPOINT, W)
    if 1 in sections:
        pred = read_detections(work / "val" / "predict_dhbm")
        report["sections"]["1"] = {"images": len(pred), "seed": VAL_SEED,
                                   **classification(vdata, pred, list(KAGGLE_TRAIN_IDS))}
        save(report, out_json)
    if 2 in sections:
        report["sections"]["2"] = training_check(work, args.train_images, W, ck)
        save(report, out_json)
    if 3 in sections:
        gsi = read_detections(work / "val" / "gsi")
        ids = list(gsi)[:args.images]
        sub = work / "identity" / f"gsi_{len(ids)}"
        write_stage_outputs(sub, {i: gsi[i] for i in ids}, {"stage": "gsi"})
        report["sections"]["3"] = {"images": len(ids), "settings": PRESETS[DEFAULT_PRESET],
                                   **gap_section(vdata, vds, vsc, sub, work / "identity",
                                                 PRESETS[DEFAULT_PRESET], W,
                                                 args.candidates)}
        save(report, out_json)
    Path(args.out).with_suffix(".md").write_text(identity_markdown(report))
    print(Path(args.out).with_suffix(".md"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
