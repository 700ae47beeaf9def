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

GWME's partners are the same recipe with another base seed, exported elsewhere (the shipped
asset is seed 0 and is never overwritten by another seed)::

    python experiments/make_demo_detector.py --seed 1 --export /tmp/nmr6d_det/detector_s1.pt

``--seed N`` trains the base with ``--seed N`` (the identity head keeps its own recipe, seed 0)
in folders tagged ``_sN`` under ``--work`` (``ckpt_demo_sN``, ``detector_base_sN.pt``,
``ckpt_identity_sN``); the logs and reports go beside the export, as the shipped asset's do
(``<stem>_log.csv``, ``_log.png``, ``_quality.md``, ``_identity.md``).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

from nmr6d.demo import DEMO_CHECKPOINT, DEMO_TRAIN_IMAGES, DEMO_TRAIN_SEED
from nmr6d.study.ablation import HELD_OUT_SEED
from nmr6d.synth import generate_dataset
from nmr6d.train import export_checkpoint

IMAGES = DEMO_TRAIN_IMAGES
TRAIN_ARGS = ["--images", str(IMAGES), "--data-seed", str(DEMO_TRAIN_SEED), "--epochs", "6",
              "--lr", "1.5e-3", "--seed", "0", "--threads", "2"]


def train_args(seed: int = 0) -> list[str]:
    """:data:`TRAIN_ARGS` with the base's training seed ``seed`` (0: the shipped detector)."""
    args = list(TRAIN_ARGS)
    args[args.index("--seed") + 1] = str(seed)
    return args


SIDE = {"log": "_log.csv", "plot": "_log.png", "quality": "_quality.md",
        "identity": "_identity.md"}


def side_files(export: Path) -> dict[str, Path]:
    """Where the logs and reports of a detector exported to ``export`` go: beside it, named
    ``<stem>`` + :data:`SIDE` (the shipped asset's ``detector_demo_log.csv`` and the rest)."""
    return {k: export.with_name(export.stem + suffix) for k, suffix in SIDE.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", default="/tmp/nmr6d_det", help="data and checkpoint folder")
    ap.add_argument("--skip-training", action="store_true",
                    help="use an existing --work/ckpt_demo checkpoint (no base training)")
    ap.add_argument("--base", default=None,
                    help="an existing fp16 base detector: no base training or export")
    ap.add_argument("--seed", type=int, default=0,
                    help="the base's training seed (0: the shipped detector; another seed is "
                         "a GWME partner and needs --export)")
    ap.add_argument("--export", default=None,
                    help=f"where the detector goes (default: the shipped {DEMO_CHECKPOINT.name})")
    args = ap.parse_args(argv)
    if args.seed < 0:
        ap.error(f"--seed must be >= 0, got {args.seed}")
    export = Path(args.export) if args.export else DEMO_CHECKPOINT
    if args.seed != 0 and export.resolve() == DEMO_CHECKPOINT.resolve():
        ap.error(f"--seed {args.seed} makes a partner, not the shipped detector (seed 0): give "
                 f"--export PATH (not {DEMO_CHECKPOINT})")
    work = Path(args.work)
    tag = f"_s{args.seed}" if args.seed else ""
    ckpt, report = work / f"ckpt_demo{tag}", work / f"quality_demo{tag}.md"
    base = Path(args.base) if args.base else work / f"detector_base{tag}.pt"
    if not args.skip_training and args.base is None:
        test = generate_dataset(work / f"test{HELD_OUT_SEED}", 300, HELD_OUT_SEED, 0.25,
                                progress=False)
        cmd = [sys.executable, str(Path(__file__).with_name("train_detector.py")),
               "--data", str(work / f"synth{IMAGES}"), "--out", str(ckpt), "--report",
               str(report), "--test-data", str(test), *train_args(args.seed)]
        subprocess.run(cmd, check=True)
    if args.base is None:
        export_checkpoint(ckpt, base, half=True)
    ident, ident_report = work / f"ckpt_identity{tag}", work / f"identity_demo{tag}.md"
    subprocess.run([sys.executable, str(Path(__file__).with_name("identity_head.py")),
                    "--base", str(base), "--work", str(work), "--out", str(ident),
                    "--report", str(ident_report)], check=True)
    export.parent.mkdir(parents=True, exist_ok=True)
    export_checkpoint(ident, export, half=True)
    side = side_files(export)
    for src, key in ((ckpt / "weights.csv", "log"), (ckpt / "weights.png", "plot"),
                     (report, "quality"), (ident_report, "identity")):
        if src.is_file():
            shutil.copyfile(src, side[key])
    print(f"{export} ({export.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
