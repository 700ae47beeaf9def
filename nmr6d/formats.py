"""Kaggle PKU/Baidu and ApolloScape pose-row formats: parsing, reading and atomic writing.

Formats (see docs/formats.md)
-----------------------------
* Kaggle ``train.csv``: header ``ImageId,PredictionString``; the string holds 7 numbers per car,
  ``model_id a b c x y z``, space separated; an empty string means no car.
* Kaggle submission CSV: same header, 7 numbers per car ``a b c x y z confidence`` (no model id).
* ApolloScape per-image JSON: a folder of ``<ImageId>.json``, each a list of objects
  ``{"car_id": int, "pose": [a, b, c, x, y, z], "area": px, "visible_rate": f, "score": f}``
  (ground-truth files carry no ``score``; results files carry no ``visible_rate``).

Units and frames: a, b, c are radians (R = Rz(c) @ Ry(b) @ Rx(a), see :mod:`nmr6d.geometry`);
x, y, z are metres in the OpenCV camera frame (x right, y down, z forward); ``area`` is the number
of pixels of the car's mask in the full-resolution (3384 x 2710) image.

Readers return a :class:`PoseTable` (a ``dict`` ImageId -> list[:class:`CarPose`]) that also
records how many bad rows were skipped when ``strict=False``. Writers are atomic: they write a
temporary file in the destination folder and ``os.replace`` it, so a reader never sees half a file.
Floats are written with ``repr`` (shortest round-trip form), so what is written reads back equal.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .fsutil import atomic_write_text

N_CAR_MODELS = 79  # model ids 0..78
CSV_HEADER = ("ImageId", "PredictionString")
TRAIN_FIELDS = ("model_id", "a", "b", "c", "x", "y", "z")
SUBMISSION_FIELDS = ("a", "b", "c", "x", "y", "z", "confidence")
NUMBERS_PER_CAR = 7

PathLike = str | os.PathLike


@dataclass(eq=False)
class CarPose:
    """One car: model, 6-DoF pose, confidence and mask area.

    Attributes:
        model_id: car model id 0..78, or ``None`` when unknown (Kaggle submission rows).
        pose: (6,) float64 ``a b c x y z``: Euler angles in radians (R = Rz(c) Ry(b) Rx(a)) and
            the translation in metres, OpenCV camera frame (x right, y down, z forward).
        score: detection confidence (1.0 for ground truth).
        area: pixels of the car's mask at full resolution, or ``None`` when unknown.
        visible_rate: ApolloScape's visible fraction of the car (ground truth only), or ``None``.
    """

    model_id: int | None
    pose: np.ndarray
    score: float = 1.0
    area: float | None = None
    visible_rate: float | None = None

    def __post_init__(self) -> None:
        self.pose = np.array(self.pose, dtype=np.float64)
        if self.pose.shape != (6,) or not np.all(np.isfinite(self.pose)):
            raise ValueError(f"pose must be 6 finite numbers (a b c x y z), got {self.pose!r}")
        if self.model_id is not None:
            if isinstance(self.model_id, bool) or int(self.model_id) != self.model_id:
                raise ValueError(f"model_id must be an integer, got {self.model_id!r}")
            self.model_id = int(self.model_id)
            if not 0 <= self.model_id < N_CAR_MODELS:
                raise ValueError(f"model_id must be in 0..{N_CAR_MODELS - 1}, got {self.model_id}")
        self.score = float(self.score)
        if not math.isfinite(self.score):
            raise ValueError(f"score must be finite, got {self.score!r}")
        if self.area is not None:
            self.area = float(self.area)
            if not (math.isfinite(self.area) and self.area >= 0):
                raise ValueError(f"area must be a finite number >= 0, got {self.area!r}")
        if self.visible_rate is not None:
            self.visible_rate = float(self.visible_rate)
            if not math.isfinite(self.visible_rate):
                raise ValueError(f"visible_rate must be finite, got {self.visible_rate!r}")

    @property
    def angles(self) -> np.ndarray:
        """(3,) Euler angles a, b, c in radians."""
        return self.pose[:3]

    @property
    def translation(self) -> np.ndarray:
        """(3,) translation x, y, z in metres, camera frame."""
        return self.pose[3:]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CarPose):
            return NotImplemented
        return (self.model_id == other.model_id and np.array_equal(self.pose, other.pose)
                and self.score == other.score and self.area == other.area
                and self.visible_rate == other.visible_rate)

    __hash__ = None  # type: ignore[assignment]  # mutable, compared by value


class PoseTable(dict):
    """``dict`` ImageId -> list[CarPose], in file order, plus what a lenient read skipped.

    Attributes:
        skipped: number of bad rows (CSV) or files (ApolloScape folder) skipped with a warning.
        errors: the messages of those skipped rows, each naming the file, line/car and field.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.skipped: int = 0
        self.errors: list[str] = []

    def _skip(self, message: str) -> None:
        self.skipped += 1
        self.errors.append(message)
        warnings.warn(f"skipped: {message}", stacklevel=3)


# --------------------------------------------------------------------------- parsing


def _parse_number(tok: str, where: str, name: str) -> float:
    try:
        if "_" in tok:  # float() accepts "1_0"; a pose file never should
            raise ValueError
        v = float(tok)
    except ValueError:
        raise ValueError(f"{where}, field {name}: {tok!r} is not a number") from None
    if not math.isfinite(v):
        raise ValueError(f"{where}, field {name}: {tok!r} is not finite")
    return v


def _check_model_id(v: Any, where: str, shown: str | None = None) -> int:
    ok = (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
          and float(v).is_integer() and 0 <= v < N_CAR_MODELS)
    if not ok:
        raise ValueError(f"{where}: {shown if shown is not None else repr(v)} is not a car "
                         f"model id (an integer 0..{N_CAR_MODELS - 1})")
    return int(v)


def parse_prediction_string(s: str | None, *, kind: Literal["train", "submission"] = "train",
                            source: str = "file", line: int = 0) -> list[CarPose]:
    """Parse one ``PredictionString`` into cars.

    Args:
        s: the string; ``None``, empty or blank means no car.
        kind: ``"train"`` for ``model_id a b c x y z`` per car (score 1.0), ``"submission"`` for
            ``a b c x y z confidence`` per car (model_id ``None``).
        source: file name used in error messages.
        line: line number used in error messages.

    Raises:
        ValueError: naming ``source``, ``line``, the car (1-based) and the field, for a token that
            is not a number, a non-finite number, an unknown model id, or a count of numbers that
            is not a multiple of 7.
    """
    if kind not in ("train", "submission"):
        raise ValueError(f"kind must be 'train' or 'submission', got {kind!r}")
    fields = TRAIN_FIELDS if kind == "train" else SUBMISSION_FIELDS
    toks = (s or "").split()
    if len(toks) % NUMBERS_PER_CAR:
        raise ValueError(f"{source} line {line}, field PredictionString: {len(toks)} numbers "
                         f"is not a multiple of 7 ({' '.join(fields)} per car)")
    cars = []
    for k in range(len(toks) // NUMBERS_PER_CAR):
        where = f"{source} line {line}, car {k + 1}"
        chunk = toks[NUMBERS_PER_CAR * k: NUMBERS_PER_CAR * (k + 1)]
        vals = [_parse_number(t, where, n) for t, n in zip(chunk, fields, strict=True)]
        if kind == "train":
            mid = _check_model_id(vals[0], f"{where}, field model_id", repr(chunk[0]))
            cars.append(CarPose(mid, np.array(vals[1:]), 1.0))
        else:
            cars.append(CarPose(None, np.array(vals[:6]), vals[6]))
    return cars


def format_prediction_string(cars: Iterable[CarPose], *,
                             kind: Literal["train", "submission"] = "submission") -> str:
    """Inverse of :func:`parse_prediction_string` (floats in round-trip ``repr`` form)."""
    parts: list[str] = []
    for car in cars:
        nums = [repr(float(v)) for v in car.pose]
        if kind == "train":
            if car.model_id is None:
                raise ValueError("a train-format row needs the model_id of every car")
            parts.append(" ".join([str(car.model_id), *nums]))
        elif kind == "submission":
            parts.append(" ".join([*nums, repr(float(car.score))]))
        else:
            raise ValueError(f"kind must be 'train' or 'submission', got {kind!r}")
    return " ".join(parts)


# --------------------------------------------------------------------------- reading


def read_text(path: PathLike, encoding: str = "utf-8-sig") -> str:
    """A text file's contents (newlines kept as written); ValueError naming the file and the
    byte offset when it is not valid UTF-8."""
    src = os.fspath(path)
    with open(src, "rb") as f:
        raw = f.read()
    try:
        return raw.decode(encoding)
    except UnicodeDecodeError as e:
        raise ValueError(f"{src}: not UTF-8 text (invalid byte 0x{raw[e.start]:02x} at offset "
                         f"{e.start})") from None


def load_json(path: PathLike) -> Any:
    """Decode a JSON file; ValueError naming the file for invalid UTF-8, invalid JSON (with its
    line) or JSON nested too deeply to decode."""
    src = os.fspath(path)
    text = read_text(src, "utf-8")
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{src} line {e.lineno}: invalid JSON ({e.msg})") from None
    except RecursionError:
        raise ValueError(f"{src}: JSON nested too deeply to read") from None


def _read_csv(path: PathLike, kind: Literal["train", "submission"], strict: bool) -> PoseTable:
    src = os.fspath(path)
    text = read_text(src)
    reader = csv.reader(io.StringIO(text, newline=""))
    table = PoseTable()
    header = next(reader, None)
    if header is None or tuple(h.strip() for h in header) != CSV_HEADER:
        raise ValueError(f"{src} line 1: header must be 'ImageId,PredictionString', "
                         f"got {','.join(header) if header else 'an empty file'!r}")
    for row in reader:
        lineno = reader.line_num
        try:
            if not row or (len(row) == 1 and not row[0].strip()):
                continue  # blank line
            if len(row) != 2:
                raise ValueError(f"{src} line {lineno}, fields ImageId,PredictionString: "
                                 f"expected 2 columns, got {len(row)}")
            image_id = row[0].strip()
            if not image_id:
                raise ValueError(f"{src} line {lineno}, field ImageId: empty image id")
            if image_id in table:
                raise ValueError(f"{src} line {lineno}, field ImageId: duplicate image id "
                                 f"{image_id!r}")
            table[image_id] = parse_prediction_string(row[1], kind=kind, source=src, line=lineno)
        except ValueError as e:
            if strict:
                raise
            table._skip(str(e))
    return table


def read_train_csv(path: PathLike, strict: bool = True) -> PoseTable:
    """Read a Kaggle ``train.csv`` (``model_id a b c x y z`` per car) -> ImageId -> cars.

    Cars carry score 1.0 and no area. With ``strict=False`` a bad row is skipped with a warning
    and counted in ``.skipped``; otherwise the first bad row raises ``ValueError`` naming the
    file, line, car and field. A bad header always raises.
    """
    return _read_csv(path, "train", strict)


def read_submission_csv(path: PathLike, strict: bool = True) -> PoseTable:
    """Read a Kaggle submission CSV (``a b c x y z confidence`` per car) -> ImageId -> cars.

    Cars carry ``model_id=None`` and no area; errors as :func:`read_train_csv`.
    """
    return _read_csv(path, "submission", strict)


def _json_number(obj: dict, key: str, where: str, *, required: bool) -> float | None:
    if key not in obj or obj[key] is None:
        if required:
            raise ValueError(f"{where}, field {key}: missing")
        return None
    v = obj[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"{where}, field {key}: {v!r} is not a number")
    if not math.isfinite(v):
        raise ValueError(f"{where}, field {key}: {v!r} is not finite")
    return float(v)


def parse_apollo_cars(data: Any, source: str = "file") -> list[CarPose]:
    """Cars of one ApolloScape JSON document (already decoded); errors name source, car, field."""
    if not isinstance(data, list):
        raise ValueError(f"{source}: expected a JSON list of cars, got {type(data).__name__}")
    cars = []
    for k, obj in enumerate(data):
        where = f"{source}, car {k + 1}"
        if not isinstance(obj, dict):
            raise ValueError(f"{where}: expected a JSON object, got {type(obj).__name__}")
        if "car_id" not in obj:
            raise ValueError(f"{where}, field car_id: missing")
        mid = _check_model_id(obj["car_id"], f"{where}, field car_id")
        pose = obj.get("pose")
        if not isinstance(pose, list) or len(pose) != 6:
            raise ValueError(f"{where}, field pose: expected 6 numbers [a, b, c, x, y, z], "
                             f"got {pose!r}")
        for name, v in zip(("a", "b", "c", "x", "y", "z"), pose, strict=True):
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"{where}, field pose.{name}: {v!r} is not a number")
            if not math.isfinite(v):
                raise ValueError(f"{where}, field pose.{name}: {v!r} is not finite")
        score = _json_number(obj, "score", where, required=False)
        area = _json_number(obj, "area", where, required=False)
        if area is not None and area < 0:
            raise ValueError(f"{where}, field area: {area!r} is negative")
        vis = _json_number(obj, "visible_rate", where, required=False)
        cars.append(CarPose(mid, np.array(pose, dtype=np.float64),
                            1.0 if score is None else score, area, vis))
    return cars


def read_apollo_dir(folder: PathLike, strict: bool = True) -> PoseTable:
    """Read an ApolloScape folder of ``<ImageId>.json`` files -> ImageId -> cars (sorted ids).

    Missing ``score`` reads as 1.0, missing ``area`` / ``visible_rate`` as ``None``. Files not
    ending in ``.json`` are ignored. With ``strict=False`` a bad file is skipped with a warning
    and counted in ``.skipped``.

    Raises:
        FileNotFoundError / NotADirectoryError: when ``folder`` is not a folder.
        ValueError: (strict) naming the file, the car (1-based) and the field, or the JSON line.
    """
    root = Path(folder)
    if not root.exists():
        raise FileNotFoundError(f"{root}: no such folder")
    if not root.is_dir():
        raise NotADirectoryError(f"{root}: not a folder")
    table = PoseTable()
    for p in sorted(root.iterdir()):
        if p.suffix != ".json" or not p.is_file():
            continue
        try:
            table[p.stem] = parse_apollo_cars(load_json(p), str(p))
        except ValueError as e:
            if strict:
                raise
            table._skip(str(e))
    return table


# --------------------------------------------------------------------------- writing


def _check_image_id(image_id: str, for_file: bool) -> None:
    bad = not isinstance(image_id, str) or not image_id or image_id != image_id.strip()
    bad = bad or any(c in image_id for c in ",\"\r\n")
    if for_file:
        bad = bad or "/" in image_id or "\\" in image_id or image_id in (".", "..")
    if bad:
        raise ValueError(f"image id {image_id!r} cannot be written "
                         f"({'a file name' if for_file else 'a CSV field'})")


def write_submission_csv(path: PathLike, preds: Mapping[str, Sequence[CarPose]]) -> None:
    """Write a Kaggle submission CSV atomically: ``a b c x y z confidence`` per car.

    Model id and area are not part of the format and are dropped; images keep the mapping's
    order, cars their list order.
    """
    lines = [",".join(CSV_HEADER)]
    for image_id, cars in preds.items():
        _check_image_id(image_id, for_file=False)
        lines.append(f"{image_id},{format_prediction_string(cars, kind='submission')}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def write_train_csv(path: PathLike, cars_by_image: Mapping[str, Sequence[CarPose]]) -> None:
    """Write a Kaggle ``train.csv``-format file atomically: ``model_id a b c x y z`` per car."""
    lines = [",".join(CSV_HEADER)]
    for image_id, cars in cars_by_image.items():
        _check_image_id(image_id, for_file=False)
        lines.append(f"{image_id},{format_prediction_string(cars, kind='train')}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def car_to_apollo(car: CarPose) -> dict[str, Any]:
    """One car as an ApolloScape JSON object (car_id, pose, area if known, score, visible_rate
    if known)."""
    if car.model_id is None:
        raise ValueError("the ApolloScape format needs the car_id (model id) of every car")
    obj: dict[str, Any] = {"car_id": int(car.model_id), "pose": [float(v) for v in car.pose]}
    if car.area is not None:
        obj["area"] = float(car.area)
    obj["score"] = float(car.score)
    if car.visible_rate is not None:
        obj["visible_rate"] = float(car.visible_rate)
    return obj


def write_apollo_dir(folder: PathLike, preds: Mapping[str, Sequence[CarPose]]) -> None:
    """Write one ApolloScape ``<ImageId>.json`` per image (created folder, atomic per file).

    Files already in the folder for other images are left alone.
    """
    root = Path(folder)
    docs = {}
    for image_id, cars in preds.items():  # validate everything before writing anything
        _check_image_id(image_id, for_file=True)
        docs[image_id] = json.dumps([car_to_apollo(c) for c in cars], indent=1)
    root.mkdir(parents=True, exist_ok=True)
    for image_id, doc in docs.items():
        atomic_write_text(root / f"{image_id}.json", doc + "\n")


__all__ = [
    "CSV_HEADER", "N_CAR_MODELS", "SUBMISSION_FIELDS", "TRAIN_FIELDS", "CarPose", "PoseTable",
    "atomic_write_text", "car_to_apollo", "format_prediction_string", "load_json",
    "parse_apollo_cars", "read_text",
    "parse_prediction_string", "read_apollo_dir", "read_submission_csv", "read_train_csv",
    "write_apollo_dir", "write_submission_csv", "write_train_csv",
]
