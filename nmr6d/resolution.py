"""What resolution the detector sees, whatever the folder's: the checkpoint's ``input`` record
and the per-folder input scale that brings any image to it.

A detector learns cars at the pixel size its training images showed them. ``train
--input-scale`` is network pixels per *data-image* pixel, so the same checkpoint on frames of
another resolution would see every car larger or smaller than it learnt. A checkpoint therefore
records what the network saw per **full-resolution camera pixel** (pixels of the 3384 x 2710
Kaggle frame, docs/conventions.md): ``camera_scale = input_scale * frame_scale(K_train)``, with
``frame_scale(K) = K.fx / 2304.5479`` (focal length over the Kaggle camera's), i.e. the
network's focal length over the Kaggle camera's. ``predict`` then runs every folder at
``input_scale = camera_scale / frame_scale(K_folder)``: a full-resolution frame is shrunk 4x
for a detector trained at 1.0 on quarter-scale frames, a quarter-scale one is used as it is.
The crop is a fraction of the rows (``DetectorConfig.crop_top_frac``), the same at any scale.

The record (``checkpoint["input"]``, :func:`input_record`)::

    {"camera_scale": 0.25,          # network px per full-resolution camera px
     "crop_top_frac": 0.546...,     # rows cut at the top, fraction of the image height
     "data_frame_scale": 0.25,      # frame_scale of the training images (fx / Kaggle fx)
     "data_size": [846, 678]}       # their size, px

A checkpoint without it (written before the record existed) is read as its training folder
says (``train_config["data"]``, when that folder still holds images) and otherwise as trained
on quarter-scale frames, ``nmr6d synth``'s default and the shipped detector's data, with a
warning (:func:`checkpoint_resolution`).

Folders are checked before any work (:func:`image_intrinsics`): an image whose size is not the
camera frame at one scale, or intrinsics whose principal point falls outside the middle of the
image they are scaled to (values of another frame size in a camera file without a size), are
refused with one line naming the file.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nmr6d.data import CAMERA_FILE, KaggleDataset, frame_scale, load_kaggle
from nmr6d.errors import UsageError
from nmr6d.geometry import Intrinsics

INPUT_KEY = "input"
#: What a checkpoint without a record is taken to have been trained on (nmr6d synth's default).
ASSUMED_DATA_FRAME_SCALE = 0.25
#: The principal point must lie within this fraction of the image size of its centre.
CENTRE_TOLERANCE = 0.25


@dataclass(frozen=True)
class InputResolution:
    """What a detector saw: ``camera_scale`` network px per full-resolution camera px,
    ``crop_top_frac`` the fraction of rows cut at the top; ``source`` says where it came from
    ("recorded", "training folder", "assumed", "--input-scale")."""

    camera_scale: float
    crop_top_frac: float
    source: str = "recorded"

    def input_scale(self, K: Intrinsics) -> float:
        """Network px per data-image px for images of intrinsics ``K`` (their own frame)."""
        return self.camera_scale / frame_scale(K)


def input_record(cfg: Any, K_data: Intrinsics) -> dict[str, Any]:
    """The checkpoint's ``input`` record for a detector config ``cfg`` (its ``input_scale``,
    ``crop_top_frac``) trained on images of intrinsics ``K_data`` (px, their frame)."""
    s = frame_scale(K_data)
    return {"camera_scale": float(cfg.input_scale) * s, "crop_top_frac": float(cfg.crop_top_frac),
            "data_frame_scale": s, "data_size": [int(K_data.width), int(K_data.height)]}


def _training_folder_scale(ck: dict[str, Any]) -> float | None:
    data = (ck.get("train_config") or {}).get("data")
    if not data or not Path(data).is_dir():
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return frame_scale(load_kaggle(data, check_images=False).intrinsics())
    except (OSError, ValueError):
        return None


def checkpoint_resolution(ck: dict[str, Any], path: str | os.PathLike) -> InputResolution:
    """The :class:`InputResolution` of a loaded checkpoint ``ck`` (file ``path``).

    Recorded (``ck["input"]``) when present; else derived from the training folder named in
    ``train_config["data"]`` when it still holds images; else assumed quarter-scale, with a
    warning naming the checkpoint. Raises ValueError naming ``path`` for a malformed record.
    """
    cfg = ck["config"]
    rec = ck.get(INPUT_KEY)
    if rec is not None:
        try:
            cs, crop = float(rec["camera_scale"]), float(rec["crop_top_frac"])
        except (TypeError, KeyError, ValueError):
            raise ValueError(f"{path}: malformed 'input' record {rec!r} (needs camera_scale "
                             "and crop_top_frac)") from None
        if not (cs > 0 and 0 <= crop < 1):
            raise ValueError(f"{path}: 'input' record out of range: {rec!r}")
        return InputResolution(cs, crop, "recorded")
    scale = float(cfg.get("input_scale", 1.0))
    crop = float(cfg.get("crop_top_frac", 0.0))
    s = _training_folder_scale(ck)
    if s is not None:
        return InputResolution(scale * s, crop, "training folder")
    warnings.warn(f"{path}: the checkpoint records no input resolution and its training folder "
                  f"is gone; assuming it was trained on quarter-scale frames (nmr6d synth's "
                  f"default): it sees {scale * ASSUMED_DATA_FRAME_SCALE:g} network px per "
                  "full-resolution px (--input-scale overrides)", stacklevel=2)
    return InputResolution(scale * ASSUMED_DATA_FRAME_SCALE, crop, "assumed")


def image_intrinsics(ds: KaggleDataset, size: tuple[int, int], image: str | os.PathLike
                     ) -> Intrinsics:
    """Intrinsics of an image of ``size`` (width, height px) of ``ds``, checked.

    Raises:
        UsageError: naming ``image`` when its size is not the camera frame at one scale
            (aspect off by more than a pixel), or naming the camera file when the scaled
            principal point lies outside the middle half of the image.
    """
    frame = ds.camera_frame()
    w, h = int(size[0]), int(size[1])
    s = w / frame.width
    cam = ds.root / CAMERA_FILE
    src = (f"{cam}" if cam.is_file() else "the Kaggle frame (no camera file)")
    if abs(frame.height * s - h) > 1.0:
        raise UsageError(f"{image}: {w}x{h} px is not the camera frame {frame.width}x"
                         f"{frame.height} ({src}) at any one scale; resize it to keep the "
                         "frame's aspect, or give the camera file the width / height it has")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        K = ds.intrinsics((w, h))
    if (abs(K.cx / w - 0.5) > CENTRE_TOLERANCE or abs(K.cy / h - 0.5) > CENTRE_TOLERANCE):
        raise UsageError(f"{src}: principal point ({K.cx:.1f}, {K.cy:.1f}) px is far from the "
                         f"centre of the {w}x{h} images ({image}); are its values for another "
                         "frame size? add width / height lines naming that frame")
    return K


def folder_input_scale(res: InputResolution, K: Intrinsics,
                       override: float | None = None) -> float:
    """Network px per data-image px for images of ``K``: ``override`` when given (> 0), else
    what ``res`` says."""
    if override is not None:
        if not override > 0:
            raise UsageError(f"--input-scale must be > 0, got {override!r}")
        return float(override)
    return res.input_scale(K)


__all__ = [
    "ASSUMED_DATA_FRAME_SCALE", "INPUT_KEY", "InputResolution", "checkpoint_resolution",
    "folder_input_scale", "image_intrinsics", "input_record",
]
