"""What a pose file is: ground truth or predictions, told from its content.

A Kaggle ``train.csv`` and a Kaggle submission share their header and their 7 numbers per car
(``model_id a b c x y z`` vs ``a b c x y z confidence``), and an ApolloScape ground-truth folder
and a results folder share their ``<ImageId>.json`` lists of cars, so a swapped ``--gt`` /
``--pred`` reads without error and scores 0. :func:`sniff` looks at the content:

* CSV: ground truth when every car's first number is written as an integer 0..78 (a model id)
  and its last one is positive (z, metres in front of the camera), with at least one car whose
  first number is >= 4 (no angle in radians) or whose last one is > 1.5 (no confidence in
  [0, 1]); predictions when some car's first number is not a whole number (an angle, never a
  model id).
* ApolloScape folder: predictions when some car has a ``score`` other than 1.0 (the official
  results files carry ``score`` and ``visible_rate``); ground truth when no car has a
  ``score`` (the official ground truth) or every score is 1.0 and cars carry
  ``visible_rate`` (ground truth as nmr6d writes it). A folder holding ``detections.json``
  (an nmr6d stage's output) and an nmr6d ``detections.json`` file are predictions.
* Otherwise (no car, every score 1.0 without ``visible_rate``, unreadable): unknown, and the
  reader decides.

Only the first :data:`MAX_FILES` files of a folder are looked at: enough to tell, cheap on a
full data set.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

from nmr6d.formats import CSV_HEADER, N_CAR_MODELS, NUMBERS_PER_CAR, read_text

GT = "ground truth"
PRED = "predictions"
MAX_FILES = 200
DETECTIONS_FORMAT = "nmr6d-detections"  # the ``format`` field of nmr6d.detections' files
_INT = re.compile(r"\+?\d+")


@dataclass(frozen=True)
class Kind:
    """A pose file's role (:data:`GT`, :data:`PRED` or None: cannot tell), what it is, in
    words (e.g. "a Kaggle train.csv (model_id a b c x y z per car)"), and whether it could be
    read at all (when not, its reader's error comes first)."""

    role: str | None
    what: str
    readable: bool = True


def _csv_kind(path: Path) -> Kind:
    try:
        rows = list(csv.reader(io.StringIO(read_text(path), newline="")))
    except (OSError, ValueError):
        return Kind(None, "an unreadable CSV", readable=False)
    if not rows or tuple(h.strip() for h in rows[0]) != CSV_HEADER:
        return Kind(None, "a CSV without the Kaggle header")
    n_cars = 0
    all_train, strong = True, False
    for row in rows[1:]:
        if len(row) != 2:
            continue
        toks = row[1].split()
        if not toks or len(toks) % NUMBERS_PER_CAR:
            continue
        for k in range(0, len(toks), NUMBERS_PER_CAR):
            first, last = toks[k], toks[k + NUMBERS_PER_CAR - 1]
            try:
                f0, f6 = float(first), float(last)
            except ValueError:
                return Kind(None, "a CSV with a non-number", readable=False)
            if not (math.isfinite(f0) and math.isfinite(f6)):
                return Kind(None, "a CSV with a non-finite number", readable=False)
            n_cars += 1
            if not f0.is_integer():
                return Kind(PRED, "a Kaggle submission (a b c x y z confidence per car: its "
                                  f"first number {first} is an angle, not a model id)")
            if not (_INT.fullmatch(first) and 0 <= int(first) < N_CAR_MODELS and f6 > 0):
                all_train = False
            elif int(first) >= 4 or f6 > 1.5:
                strong = True
    if n_cars and all_train and strong:
        return Kind(GT, "a Kaggle train.csv (model_id a b c x y z per car: every first "
                        "number is a whole car model id)")
    return Kind(None, "a Kaggle-format CSV")


def _apollo_kind(folder: Path) -> Kind:
    if (folder / "detections.json").is_file():
        return Kind(PRED, "an nmr6d stage folder (detections.json, submission.csv, results/)")
    files = sorted(p for p in folder.glob("*.json") if p.is_file())[:MAX_FILES]
    n_cars = n_vis = n_score = n_score1 = 0
    for p in files:
        try:
            cars = json.loads(read_text(p, "utf-8"))
        except (OSError, ValueError, RecursionError):
            return Kind(None, f"a folder with an unreadable file ({p.name})", readable=False)
        if isinstance(cars, dict) and cars.get("format") == DETECTIONS_FORMAT:
            return Kind(PRED, f"a folder holding an nmr6d detections file ({p.name})")
        for c in cars if isinstance(cars, list) else ():
            if not isinstance(c, dict):
                continue
            n_cars += 1
            n_vis += "visible_rate" in c
            if "score" in c:
                n_score += 1
                n_score1 += c["score"] == 1.0
    if n_score > n_score1:
        return Kind(PRED, "an ApolloScape results folder (its cars carry detection scores)")
    if n_cars and not n_score:
        return Kind(GT, "an ApolloScape ground-truth folder (its cars carry no score)")
    if n_cars and n_vis:
        return Kind(GT, "an ApolloScape ground-truth folder (visible_rate and every score 1.0, "
                        "as nmr6d writes ground truth)")
    return Kind(None, "an ApolloScape folder")


def sniff(path: str | os.PathLike) -> Kind:
    """The :class:`Kind` of a pose file or folder (see the module docs); never raises."""
    p = Path(path)
    try:
        if p.is_dir():
            return _apollo_kind(p)
        if p.suffix.lower() == ".csv":
            return _csv_kind(p)
        if p.suffix.lower() == ".json" and p.is_file():
            with open(p, "rb") as f:
                head = f.read(200)
            if b'"format"' in head and DETECTIONS_FORMAT.encode() in head:
                return Kind(PRED, "an nmr6d detections file")
    except OSError:
        pass
    return Kind(None, "a file")


__all__ = ["GT", "MAX_FILES", "PRED", "Kind", "sniff"]
