"""Whether a detections file belongs to the data folder it is used with.

A detections file (:mod:`nmr6d.detections`) records, per image, the size of the data image its
boxes and masks are in; ``nmr6d predict`` also records the folder and part it ran on (the
``data`` field). Used with another folder, ``refine`` would fit masks against the meshes of
images that folder does not have, ``ensemble`` would merge cars of different images and
``eval`` would score them against the wrong labels -- all without an error. :func:`check`
refuses that: every image id must be an image of the folder (``<part>_images/<id>.jpg``, the
recorded part, else train or test) and its recorded width x height the size of that image
(read from the JPEG header, not decoded).

A folder without ``train_images/`` and ``test_images/`` (a mesh folder only) has no images to
compare with: it is not checked.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from nmr6d.errors import UsageError

PARTS = ("train", "test")
# JPEG start-of-frame markers (baseline, progressive, ...): their segment holds the size
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """(width, height) px from a JPEG's header (None when it is not a readable JPEG; the
    image is then decoded by :func:`image_size`)."""
    try:
        with open(path, "rb") as f:
            if f.read(2) != b"\xff\xd8":
                return None
            while True:
                b = f.read(1)
                while b and b != b"\xff":
                    b = f.read(1)
                while b == b"\xff":
                    b = f.read(1)
                if not b:
                    return None
                marker = b[0]
                if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                    continue
                seg = f.read(2)
                if len(seg) < 2:
                    return None
                n = struct.unpack(">H", seg)[0]
                if marker in _SOF:
                    d = f.read(5)
                    if len(d) < 5:
                        return None
                    h, w = struct.unpack(">HH", d[1:5])
                    return (w, h) if w and h else None
                f.seek(n - 2, os.SEEK_CUR)
    except OSError:
        return None


def image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) px of an image file: the JPEG header, else the decoded image (None
    when it cannot be read: the stage that loads it reports that)."""
    size = jpeg_size(path)
    if size is not None:
        return size
    import cv2

    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return None if im is None else (int(im.shape[1]), int(im.shape[0]))


def data_record(data: str | os.PathLike, part: str) -> dict[str, str]:
    """The ``data`` field a stage writes into its detections file: the folder (absolute) and
    the part (train / test) whose images the detections are of."""
    return {"root": os.path.abspath(os.fspath(data)), "part": str(part)}


def check(images: Mapping[str, Any], source: str | os.PathLike, data: str | os.PathLike,
          meta: Mapping[str, Any] | None = None) -> None:
    """Refuse detections that are not of ``data``'s images.

    ``images``: ImageId -> :class:`nmr6d.detections.ImageDetections` (anything with ``width``
    and ``height`` px); ``source``: the detections file (named in the error); ``meta``: the
    file's top-level fields (its ``data.part`` picks the image folder).

    Raises:
        UsageError: one line naming ``source`` and the first image that ``data`` does not have
            or has at another size.
    """
    root = Path(data)
    folders = [p for p in PARTS if (root / f"{p}_images").is_dir()]
    if not folders:
        return
    rec = (meta or {}).get("data")
    part = rec.get("part") if isinstance(rec, Mapping) else None
    parts = [part] if part in folders else folders
    for iid, im in images.items():
        path = next((root / f"{p}_images" / f"{iid}.jpg" for p in parts
                     if (root / f"{p}_images" / f"{iid}.jpg").is_file()), None)
        if path is None:
            where = " nor ".join(f"{p}_images/{iid}.jpg" for p in parts)
            raise UsageError(
                f"{source}: image {iid} is not in the data folder {root} (no {where}): these "
                "detections were made on another data folder; pass that folder as --data")
        size = image_size(path)
        if size is not None and size != (int(im.width), int(im.height)):
            raise UsageError(
                f"{source}: image {iid} is {im.width} x {im.height} px there but {size[0]} x "
                f"{size[1]} px in {path}: these detections were made on another data folder "
                "(or another resolution of it); pass that folder as --data")


__all__ = ["PARTS", "check", "data_record", "image_size", "jpeg_size"]
