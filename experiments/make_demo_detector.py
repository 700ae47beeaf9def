"""Remake the small pretrained detector that ships in the package (``nmr6d/assets/``).

    python experiments/make_demo_detector.py            # about 70 minutes on 2 quiet cores

Generates the 3,000-image quarter-scale synthetic training set (data seed 7; the demo's own
held-out set uses ``nmr6d.demo.DEMO_SEED``, which nothing else uses) and the ablation's
300-image held-out set (seed ``HELD_OUT_SEED``, never used to choose anything: the report's
independent test set), trains the Dual Heads Base Model with the dimensions head (Bayesian
weighting, 6 epochs, lr 1.5e-3, seed 0, 2 threads; the recipe's choices:
``docs/detector.md`` "Training recipe") through ``experiments/train_detector.py`` (which also
scores the held-out 10 % of the training set and the test set), exports the weights in
fp16 (:func:`nmr6d.train.export_checkpoint`) to ``--work/detector_base.pt``, then trains the
identity head on that frozen base (``experiments/identity_head.py``: its recipe, and the report
of base and head side by side) and exports the result to ``nmr6d/assets/detector_demo.pt``,
with the base's training log (``weights.csv`` / ``.png``), its quality report and the
identity head's report beside it. ``--base FILE`` starts from an existing fp16 base (the
shipped detector before the identity head: ``git show 40743cb:nmr6d/assets/detector_demo.pt``).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

from nmr6d.demo import ASSETS, DEMO_CHECKPOINT, DEMO_TRAIN_IMAGES, DEMO_TRAIN_SEED
from nmr6d.study.ablation import HELD_OUT_SEED
from nmr6d.synth import generate_dataset
from nmr6d.train import export_checkpoint

IMAGES = DEMO_TRAIN_IMAGES
TRAIN_ARGS = ["--images", str(IMAGES), "--data-seed", str(DEMO_TRAIN_SEED), "--epochs", "6",
              "--lr", "1.5e-3", "--seed", "0", "--threads", "2"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", default="/tmp/nmr6d_det", help="data and checkpoint folder")
    ap.add_argument("--skip-training", action="store_true",
                    help="use an existing --work/ckpt_demo checkpoint (no base training)")
    ap.add_argument("--base", default=None,
                    help="an existing fp16 base detector: no base training or export")
    args = ap.parse_args(argv)
    work = Path(args.work)
    ckpt, report = work / "ckpt_demo", work / "quality_demo.md"
    base = Path(args.base) if args.base else work / "detector_base.pt"
    if not args.skip_training and args.base is None:
        test = generate_dataset(work / f"test{HELD_OUT_SEED}", 300, HELD_OUT_SEED, 0.25,
                                progress=False)
        cmd = [sys.executable, str(Path(__file__).with_name("train_detector.py")),
               "--data", str(work / f"synth{IMAGES}"), "--out", str(ckpt), "--report",
               str(report), "--test-data", str(test), *TRAIN_ARGS]
        subprocess.run(cmd, check=True)
    if args.base is None:
        export_checkpoint(ckpt, base, half=True)
    ident, ident_report = work / "ckpt_identity", work / "identity_demo.md"
    subprocess.run([sys.executable, str(Path(__file__).with_name("identity_head.py")),
                    "--base", str(base), "--work", str(work), "--out", str(ident),
                    "--report", str(ident_report)], check=True)
    ASSETS.mkdir(parents=True, exist_ok=True)
    export_checkpoint(ident, DEMO_CHECKPOINT, half=True)
    for src, name in ((ckpt / "weights.csv", "detector_demo_log.csv"),
                      (ckpt / "weights.png", "detector_demo_log.png"),
                      (report, "detector_demo_quality.md"),
                      (ident_report, "detector_demo_identity.md")):
        if src.is_file():
            shutil.copyfile(src, ASSETS / name)
    print(f"{DEMO_CHECKPOINT} ({DEMO_CHECKPOINT.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
