"""Train the identity head on the shipped base detector and report it beside the base.

    python experiments/identity_head.py --base /tmp/nmr6d_det/detector_base.pt   # ~25 min

``--base``: the base detector, exported in fp16 (what ``make_demo_detector.py`` writes before
this stage; the asset before the identity head was this file). The head is trained by
:func:`nmr6d.train.identity.train_identity` (``IDENTITY_ARGS``) on the base's own training
folder (3,000 images, data seed 7: its held-out 10 % stays held out). Both detectors are then
scored, at score >= 0.3 on cars with > 200 visible pixels
(:func:`nmr6d.study.detector_quality.evaluate`), on three sets:

* the ablation's validation set (seed ``VAL_SEED``, 100 images): where the head's settings
  were chosen (epochs, draws, learning rate);
* the training folder's held-out 10 % (300 images);
* the ablation's held-out set (seed ``HELD_OUT_SEED``, 300 images), never used for a choice.

Writes ``experiments/results/identity_head.md`` (+ ``.json``): one row per metric, base and
identity head side by side, on each set; the boxes, masks, rotations, translations and sizes
must be the same (the head changes the sub-class only), and the table shows it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from nmr6d.checkpoint import load_detector
from nmr6d.data import load_kaggle
from nmr6d.demo import DEMO_TRAIN_IMAGES, DEMO_TRAIN_SEED
from nmr6d.predict import predict_dataset
from nmr6d.study.ablation import HELD_OUT_SEED, VAL_SEED
from nmr6d.study.detector_quality import evaluate
from nmr6d.study.pipeline_bench import cpu_model
from nmr6d.synth import generate_dataset
from nmr6d.train.identity import IdentityConfig, train_identity

RESULTS = Path(__file__).resolve().parent / "results"
#: the shipped recipe of the identity head (chosen on the validation set, see docs/detector.md)
IDENTITY_ARGS = {"epochs": 10, "seed": 0, "draws": 2, "batch_size": 64, "lr": 2e-3}
ROWS = (("box_recall_iou50", "box recall @ IoU 0.5", "pct"),
        ("median_mask_iou", "median mask IoU", "f3"),
        ("median_rot_err_deg", "median rotation error (deg)", "f2"),
        ("median_rel_trans_err", "median relative translation error", "f4"),
        ("subclass_accuracy", "sub-class top-1", "pct"),
        ("subclass_top5", "true model among the 5 most probable", "pct"),
        ("dims_err_head", "car size error w / h / l, the dimensions head", "dims"),
        ("dims_err_mesh", "car size error w / h / l, the predicted model's mesh", "dims"))


def _fmt(v: object, kind: str) -> str:
    if kind == "dims" and isinstance(v, list):
        return " / ".join(f"{100 * x:.1f}" for x in v) + " %"
    if not isinstance(v, (int, float)):
        return str(v)
    return f"{100 * v:.1f} %" if kind == "pct" else (f"{v:.3f}" if kind == "f3" else
                                                      f"{v:.2f}" if kind == "f2" else f"{v:.4f}")


def score(ckpt: Path, data: Path, ids: list[str] | None) -> dict:
    ds = load_kaggle(data)
    model = load_detector(ckpt)
    res = predict_dataset(model, ds, ids or ds.image_ids, score_threshold=0.3, progress=False)
    return evaluate(ds, res, 0.3, 200)


def markdown(info: dict) -> str:
    out = ["# The identity head beside the base detector", "",
           f"Produced by `experiments/identity_head.py` ({info['date']}). Base: "
           f"`{info['base']}`; identity head trained by `nmr6d.train.identity` with "
           f"{info['args']} on {info['train']['cars']} cached car x draw RoIs of the base's "
           f"training images, {info['train']['seconds'] / 60:.1f} min on "
           f"{info['threads']} thread(s) of {info['cpu']} (cache + epochs). Detections with "
           "score >= 0.3, cars with > 200 visible pixels; every other output is the base "
           "detector's (the head is the only trained part).", ""]
    for name, s in info["sets"].items():
        out += [f"## {name}", "", f"{s['note']}", "", "| metric | base | identity head |",
                "|---|---|---|"]
        for key, label, kind in ROWS:
            out.append(f"| {label} | {_fmt(s['base'].get(key), kind)} | "
                       f"{_fmt(s['identity'].get(key), kind)} |")
        out.append("")
    out += ["## Training log (per epoch)", "", "| epoch | loss | train top-1 | seconds |",
            "|---|---|---|---|"]
    out += [f"| {r['epoch']} | {r['loss']:.3f} | {100 * r['train_top1']:.1f} % | "
            f"{r['seconds']:.0f} |" for r in info["log"]]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", required=True, help="the fp16 base detector")
    ap.add_argument("--work", default="/tmp/nmr6d_det", help="data and checkpoint folder")
    ap.add_argument("--out", default=None, help="identity checkpoint folder "
                    "(default WORK/ckpt_identity)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--report", default=str(RESULTS / "identity_head.md"))
    ap.add_argument("--render-only", action="store_true",
                    help="write the report's markdown again from its .json (no work)")
    args = ap.parse_args(argv)
    report = Path(args.report)
    if args.render_only:
        report.write_text(markdown(json.loads(report.with_suffix(".json").read_text())))
        return 0
    torch.set_num_threads(args.threads)
    work = Path(args.work)
    train_data = generate_dataset(work / f"synth{DEMO_TRAIN_IMAGES}", DEMO_TRAIN_IMAGES,
                                  DEMO_TRAIN_SEED, 0.25, progress=False)
    val = generate_dataset(work / f"val{VAL_SEED}", 100, VAL_SEED, 0.25, progress=False)
    test = generate_dataset(work / f"test{HELD_OUT_SEED}", 300, HELD_OUT_SEED, 0.25,
                            progress=False)
    out = Path(args.out) if args.out else work / "ckpt_identity"
    summary = train_identity(IdentityConfig(detector=args.base, data=str(train_data),
                                            out=str(out), threads=args.threads,
                                            progress=False, **IDENTITY_ARGS))
    held = json.loads((out / "val_ids.json").read_text())
    sets = {}
    for name, data, ids, note in (
            ("Validation (seed 18017, 100 images)", val, None,
             "Where the head's settings were chosen."),
            ("The training folder's held-out 10 % (300 images)", train_data, held,
             "Not trained on by the base or the head."),
            ("Held-out set (seed 18018, 300 images)", test, None,
             "Never used for a choice.")):
        sets[name] = {"note": note, "base": score(Path(args.base), data, ids),
                      "identity": score(out, data, ids)}
    info = {"date": time.strftime("%Y-%m-%d"), "base": args.base, "args": IDENTITY_ARGS,
            "threads": args.threads, "cpu": cpu_model(),
            "train": {k: summary[k] for k in ("cars", "seconds", "epochs")},
            "log": json.loads((out / "identity_log.json").read_text()), "sets": sets}
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text(markdown(info))
    report.with_suffix(".json").write_text(json.dumps(info, indent=1) + "\n")
    print(markdown(info))
    return 0


if __name__ == "__main__":
    sys.exit(main())
