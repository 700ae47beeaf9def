"""Train the Dual Heads Base Model: ``nmr6d train --data DIR --out CKPT --epochs E --seed S``.

The data is a Kaggle-format folder with per-image instance masks (``train_instances/<id>.png``,
written by ``nmr6d synth`` or ``nmr6d prepare``); the result is a checkpoint folder ``CKPT/``:
``last.pt`` (:mod:`nmr6d.checkpoint`), the loss-weight logs ``weights.csv`` / ``.json`` /
``.png`` and, with ``--val-fraction``, ``val_ids.json`` and ``val_metrics.json``. A rerun
with the same ``--out`` resumes; the same seed gives the same weights (see :mod:`.loop`).

Modules, one job each, in the order they build on each other: :mod:`.config`
(:class:`TrainConfig`, the model presets, the names of the files written), :mod:`.samples`
(one image and its targets at network resolution), :mod:`.logs` (the per-step logs and the
weight plot), :mod:`.validation` (scoring the held-out images), :mod:`.loop` (the optimiser,
the training loop, checkpoints and resuming, DistributedDataParallel), :mod:`.identity` (the
identity head trained on a frozen detector), :mod:`.cli` / :mod:`.identity_cli` (the ``nmr6d
train`` and ``nmr6d train-identity`` commands). The names below load their module on first
use (``nmr6d train --help`` imports neither torch nor OpenCV); the checkpoint names
(``load_checkpoint``, ``load_detector``, ``export_checkpoint``, ...) are
:mod:`nmr6d.checkpoint`'s.
"""

from __future__ import annotations

from nmr6d.lazy import lazy_exports

_CHECKPOINT_NAMES = ("CHECKPOINT_NAME", "CheckpointError", "atomic_torch_save",
                     "export_checkpoint", "load_checkpoint", "load_detector")

# name -> the module that defines it (a leading dot: a submodule of this package)
_WHERE = {
    "LOG_FIELDS": ".config", "VAL_IDS_NAME": ".config", "VAL_METRICS_NAME": ".config",
    "TrainConfig": ".config", "detector_config_for": ".config",
    "Sample": ".samples", "collate": ".samples", "load_sample": ".samples",
    "plot_weights": ".logs", "write_logs": ".logs",
    "box_iou": ".validation", "instance_boxes": ".validation",
    "score_validation": ".validation",
    "rendezvous_file": ".loop", "rendezvous_url": ".loop", "train": ".loop",
    "warmup_cosine": ".loop",
    "IdentityConfig": ".identity", "train_identity": ".identity",
    "add_arguments": ".cli", "config_from_args": ".cli", "register": ".cli",
    **{name: "nmr6d.checkpoint" for name in _CHECKPOINT_NAMES},
}
_SUBMODULES = ("cli", "config", "identity", "identity_cli", "logs", "loop", "samples",
               "validation")


__getattr__, __dir__ = lazy_exports(__name__, _WHERE, _SUBMODULES)

__all__ = sorted(_WHERE)
