"""Detector checkpoints: atomic saves, validated loads, and the fp16 inference-only export.

One module for what both training (writes, resumes) and prediction (loads) need, so neither
imports the other.
"""

from __future__ import annotations

import hashlib
import io
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

from nmr6d import fsutil
from nmr6d.detector import DetectorConfig, DualHeadsDetector

CHECKPOINT_NAME = "last.pt"
CHECKPOINT_FORMAT = "nmr6d-detector"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file that exists but cannot be used (corrupt, wrong format or model)."""


def image_ids_record(image_ids: Iterable[str]) -> dict[str, Any]:
    """What a checkpoint records of the folder it was trained on (``data_ids``): the number of
    images and the SHA-256 of their sorted ids, one a line -- all that its train / val split
    depends on (:meth:`nmr6d.data.KaggleDataset.split`), whatever the folder's path."""
    ids = sorted(str(i) for i in image_ids)
    return {"n": len(ids), "sha256": hashlib.sha256("\n".join(ids).encode()).hexdigest()}


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` atomically (serialised in memory, then :func:`fsutil.atomic_write_bytes`:
    temporary file in the destination folder + ``os.replace``)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    fsutil.atomic_write_bytes(path, buf.getvalue())


def checkpoint_file(path: str | os.PathLike) -> Path:
    """The checkpoint file that ``path`` names: the file itself, or a folder's ``last.pt``."""
    p = Path(path)
    return p / CHECKPOINT_NAME if p.is_dir() else p


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a detector checkpoint (``torch.load(weights_only=True)``).

    Raises:
        FileNotFoundError: naming the file when it does not exist (a folder means its last.pt).
        CheckpointError: naming the file when it cannot be read or is not a detector checkpoint.
    """
    p = checkpoint_file(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: checkpoint not found")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001  (pickle / zip errors of every kind)
        raise CheckpointError(f"{p}: corrupt or unreadable checkpoint "
                              f"({type(e).__name__}: {str(e)[:200]})") from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{p}: not an nmr6d detector checkpoint")
    if ck.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{p}: checkpoint version {ck.get('version')!r} is not supported "
                              f"(expected {CHECKPOINT_VERSION})")
    for key in ("config", "model", "step"):
        if key not in ck:
            raise CheckpointError(f"{p}: checkpoint lacks {key!r}")
    return ck


def load_detector(path: str | os.PathLike) -> DualHeadsDetector:
    """The trained detector of a checkpoint file (or folder), in eval mode."""
    ck = load_checkpoint(path)
    try:
        model = DualHeadsDetector(DetectorConfig.from_dict(ck["config"]))
        model.load_state_dict(ck["model"])
    except (ValueError, TypeError, RuntimeError, KeyError) as e:
        raise CheckpointError(f"{path}: the checkpoint's model does not load "
                              f"({type(e).__name__}: {str(e)[:200]})") from None
    return model.eval()


def export_checkpoint(src: str | os.PathLike, dst: str | os.PathLike,
                      half: bool = True) -> Path:
    """A checkpoint for inference only: the model's weights (fp16 with ``half``; loaded back
    into fp32 by :func:`load_detector`), its config, input resolution record
    (:mod:`nmr6d.resolution`), step and training settings (and an identity head's settings
    and log), without the
    optimiser or the loss weights' state (what ships in ``nmr6d/assets``). Written atomically."""
    ck = load_checkpoint(src)
    model = {k: (v.half() if half and v.is_floating_point() else v)
             for k, v in ck["model"].items()}
    keep = {k: ck[k] for k in ("format", "version", "config", "train_config", "data_ids",
                               "input", "step", "epoch", "iteration") if k in ck}
    if "identity_train" in ck:  # the identity head's settings and log, not its optimiser
        keep["identity_train"] = {k: v for k, v in ck["identity_train"].items()
                                  if k != "optimizer"}
    atomic_torch_save({**keep, "model": model, "exported": {"half": bool(half)}}, dst)
    return Path(dst)



__all__ = [
    "CHECKPOINT_FORMAT", "CHECKPOINT_NAME", "CHECKPOINT_VERSION", "CheckpointError",
    "atomic_torch_save", "checkpoint_file", "export_checkpoint", "image_ids_record",
    "load_checkpoint", "load_detector",
]
