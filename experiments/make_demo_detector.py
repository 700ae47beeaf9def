"""Remake the small pretrained detector that ships in the package (``nmr6d/assets/``).

    python experiments/make_demo_detector.py            # about 20-30 minutes on 2 cores

Generates the 1,500-image quarter-scale synthetic training set (data seed 7; the demo's own
held-out set uses ``nmr6d.demo.DEMO_SEED``, which nothing else uses), trains the Dual Heads
Base Model (Bayesian weighting, 4 epochs, lr 1.5e-3, seed 0, 2 threads) through
``experiments/train_detector.py`` (which also scores the held-out 10 %), then exports the
weights in fp16 (:func:`nmr6d.train.export_checkpoint`) to ``nmr6d/assets/detector_demo.pt``
and copies the training log (``weights.csv`` / ``.png``) and the quality report beside it.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

from nmr6d.demo import ASSETS, DEMO_CHECKPOINT
from nmr6d.train import export_checkpoint

TRAIN_ARGS = ["--images", "1500", "--data-seed", "7", "--epochs", "4", "--lr", "1.5e-3",
              "--seed", "0", "--threads", "2"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", default="/tmp/nmr6d_det", help="data and checkpoint folder")
    ap.add_argument("--skip-training", action="store_true",
                    help="export an existing --work/ckpt_demo checkpoint only")
    args = ap.parse_args(argv)
    work = Path(args.work)
    ckpt, report = work / "ckpt_demo", work / "quality_demo.md"
    if not args.skip_training:
        cmd = [sys.executable, str(Path(__file__).with_name("train_detector.py")),
               "--data", str(work / "synth1500"), "--out", str(ckpt), "--report", str(report),
               *TRAIN_ARGS]
        subprocess.run(cmd, check=True)
    ASSETS.mkdir(parents=True, exist_ok=True)
    export_checkpoint(ckpt, DEMO_CHECKPOINT, half=True)
    for src, name in ((ckpt / "weights.csv", "detector_demo_log.csv"),
                      (ckpt / "weights.png", "detector_demo_log.png"),
                      (report, "detector_demo_quality.md")):
        if src.is_file():
            shutil.copyfile(src, ASSETS / name)
    print(f"{DEMO_CHECKPOINT} ({DEMO_CHECKPOINT.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
