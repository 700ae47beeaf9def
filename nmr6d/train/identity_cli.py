"""The ``nmr6d train-identity`` command: its options and the :class:`IdentityConfig` they
make.

Importing this module loads neither torch nor OpenCV (``--help`` stays light).
"""

from __future__ import annotations

import argparse
import json

from nmr6d.errors import DefaultsHelpFormatter


def add_arguments(p: argparse.ArgumentParser) -> None:
    from nmr6d.cliargs import add_progress, nonneg_int, positive_float, positive_int

    p.add_argument("--detector", required=True,
                   help="the trained detector's checkpoint (file or folder); its weights stay "
                        "frozen")
    p.add_argument("--data", required=True,
                   help="Kaggle-format folder with train_instances/ (the detector's own "
                        "training folder keeps its held-out split held out)")
    p.add_argument("--out", required=True, help="the new checkpoint's folder (a rerun resumes)")
    p.add_argument("--epochs", type=positive_int, default=10, help="passes over the cached cars")
    p.add_argument("--seed", type=nonneg_int, default=0,
                   help="seed of the head's weights, the jitter, the order and the dropout")
    p.add_argument("--draws", type=positive_int, default=2,
                   help="jittered ground-truth boxes per car (each about 125 KB in memory)")
    p.add_argument("--batch-size", type=positive_int, default=64, help="cars per step")
    p.add_argument("--lr", type=positive_float, default=2e-3, help="peak learning rate (AdamW)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch threads (default: torch's)")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    add_progress(p)


def _run(args: argparse.Namespace) -> int:
    from .identity import IdentityConfig, train_identity

    res = train_identity(IdentityConfig(
        detector=args.detector, data=args.data, out=args.out, epochs=args.epochs,
        seed=args.seed, draws=args.draws, batch_size=args.batch_size, lr=args.lr,
        threads=args.threads, restart=args.restart, progress=args.progress))
    print(json.dumps(res))
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``train-identity`` sub-command (sets ``func``)."""
    p = subparsers.add_parser(
        "train-identity", help="train an identity (sub-class) head on a trained detector",
        description="Train the identity head (the car model id from a 28 x 28 RoI, the mask "
                    "logits and the 6-DoF features) on a trained detector whose own weights "
                    "stay frozen: every other output is the detector's, bit for bit.",
        formatter_class=DefaultsHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=_run)
    return p
