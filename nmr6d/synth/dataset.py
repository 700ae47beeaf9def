"""The synthetic data set on disk: atomic per-image files, resuming, the rebuilt train.csv and the
folder's settings (:func:`generate_dataset`); the ``nmr6d synth`` command is :mod:`.cli`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from nmr6d import formats, outdir
from nmr6d.corpus import KAGGLE_TRAIN_IDS, CarModel, builtin_corpus, write_corpus
from nmr6d.data import CAMERA_FILE, write_camera_file
from nmr6d.formats import CarPose
from nmr6d.fsutil import atomic_write_bytes
from nmr6d.geometry import Intrinsics
from nmr6d.progress import progress_iter
from nmr6d.similarity import corpus_hash

from .common import FORMAT, VERSION, model_data
from .image import SynthImage, build_image, image_id_for

JPEG_QUALITY = 90
TEST_OFFSET = 1_000_000  # image index of the first test-part image


def _write(path: Path, data: bytes) -> None:
    """Atomic, without fsync: safe against an interrupted process, which is what resuming
    needs."""
    atomic_write_bytes(path, data, fsync=False)


def _encode(ext: str, img: np.ndarray, params: Sequence[int] = ()) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    if not ok:
        raise RuntimeError(f"cv2 could not encode a {ext} image")
    return buf.tobytes()


def _write_image_files(out: Path, im: SynthImage) -> None:
    """Write one image's files; the meta JSON last (it marks the image as done)."""
    iid = im.meta["image_id"]
    mask_path = out / "train_masks" / f"{iid}.jpg"
    if im.ignore is not None:
        _write(mask_path, _encode(".jpg", im.ignore.astype(np.uint8) * 255,
                                               [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]))
    elif mask_path.exists():
        mask_path.unlink()
    bgr = cv2.cvtColor(im.rgb, cv2.COLOR_RGB2BGR)
    _write(out / "train_images" / f"{iid}.jpg",
                        _encode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]))
    _write(out / "train_instances" / f"{iid}.png",
                        _encode(".png", im.instance, [cv2.IMWRITE_PNG_COMPRESSION, 3]))
    _write(out / "train_meta" / f"{iid}.json",
                        (json.dumps(im.meta, indent=1) + "\n").encode("utf-8"))


def _done_meta(out: Path, iid: str, index: int, seed: int) -> dict[str, Any] | None:
    """The meta of a finished image, or None when it must be (re)generated."""
    p = out / "train_meta" / f"{iid}.json"
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    if not isinstance(meta, dict) or meta.get("image_id") != iid or meta.get("index") != index \
            or meta.get("seed") != seed or meta.get("version") != VERSION:
        return None
    need = [out / "train_images" / f"{iid}.jpg", out / "train_instances" / f"{iid}.png"]
    if meta.get("has_mask"):
        need.append(out / "train_masks" / f"{iid}.jpg")
    if not all(q.is_file() for q in need):
        return None
    return meta


def _clean_temps(out: Path) -> None:
    for sub in ("train_images", "train_masks", "train_instances", "train_meta", "camera",
                "car_models_json", "test_images", "test_masks", "."):
        d = out / sub
        if d.is_dir():
            for q in d.iterdir():
                if q.name.startswith(".") and q.name.endswith(".tmp") and q.is_file():
                    q.unlink()


def generate_dataset(out: str | os.PathLike, n_images: int, seed: int = 0,
                     scale: float = 0.25, *, models: Mapping[int, CarModel] | None = None,
                     model_ids: Sequence[int] | None = None, progress: bool = True,
                     threads: int = 1,
                     on_image: Callable[[int, str], None] | None = None,
                     n_test: int = 0) -> Path:
    """Write (or finish) a synthetic Kaggle-format folder ``out`` with ``n_images`` images.

    Args:
        out: the folder (created).
        n_images: images 0..n_images-1 (ids :func:`image_id_for`).
        seed: data-set seed; image k depends on (seed, k) only.
        scale: scale of the 3384 x 2710 Kaggle frame (intrinsics ``Intrinsics.kaggle(scale)``).
        models: the corpus (id -> CarModel); default the built-in one (``builtin_corpus()``). All
            of it is written to ``car_models_json/``.
        model_ids: ids cars are drawn from (uniformly); default ``KAGGLE_TRAIN_IDS``.
        progress: show a progress bar (nmr6d.progress).
        threads: rasteriser row bands.
        on_image: called (index, image id) after each image is written (tests use it).
        n_test: also write a test part of this many images: ``test_images/<id>.jpg`` (and
            ``test_masks/``), no labels, image k being index ``TEST_OFFSET + k`` of the same
            generator (ids never collide with the train part's).

    Returns the folder. Reruns resume (see the module docstring); UsageError when the folder
    holds a set generated with another seed, scale, model list or corpus, or files synth did
    not write (:func:`nmr6d.outdir.claim`).
    """
    n_images = int(n_images)
    if n_images < 0:
        raise ValueError(f"n_images must be >= 0, got {n_images}")
    if not (math.isfinite(scale) and 0 < scale <= 1.0):
        raise ValueError(f"scale must lie in (0, 1], got {scale!r}")
    corpus = dict(models) if models is not None else builtin_corpus()
    ids = [int(i) for i in (model_ids if model_ids is not None else KAGGLE_TRAIN_IDS)]
    if not ids:
        raise ValueError("model_ids: need at least one model id")
    missing = [i for i in ids if i not in corpus]
    if missing:
        raise ValueError(f"model_ids {missing} are not in the corpus")
    K = Intrinsics.kaggle(scale)
    out = Path(out)
    config = {"format": FORMAT, "version": VERSION, "seed": int(seed), "scale": float(scale),
              "width": K.width, "height": K.height, "model_ids": ids,
              "corpus_hash": corpus_hash(corpus)}
    cfg_path = out / "synth_config.json"
    # a folder of ours (or written by synth before markers), never one with foreign content
    # such as a Kaggle download; the number of images is not part of the identity (a rerun
    # extends the set)
    claimed = outdir.claim(out, outdir.Identity("synth", config, {}),
                 adopt=lambda folder, names: (folder / cfg_path.name).is_file())
    for sub in ("train_images", "train_masks", "train_instances", "train_meta"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    if cfg_path.is_file():
        try:
            old = json.loads(cfg_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            old = None
        if old != config:
            diff = sorted(k for k in config if not isinstance(old, dict) or old.get(k) != config[k])
            raise ValueError(f"{out} holds a synthetic set generated with other settings "
                             f"({', '.join(diff)} differ); use another folder or the same "
                             "settings to resume")
    else:
        formats.atomic_write_text(cfg_path, json.dumps(config, indent=1) + "\n")
    _clean_temps(out)
    cm = out / "car_models_json"
    if not all((cm / f"{m.name}.json").is_file() for m in corpus.values()):
        write_corpus(cm, corpus)
    write_camera_file(out / CAMERA_FILE, K)

    mds = [model_data(corpus[i]) for i in ids]
    rows: dict[str, list[CarPose]] = {}
    seen: dict[str, int] = {}
    for index in progress_iter(range(n_images), n_images, "synth", enabled=progress):
        iid = image_id_for(seed, index)
        if iid in seen:
            raise RuntimeError(f"image id collision: {iid} for images {seen[iid]} and {index}")
        seen[iid] = index
        meta = _done_meta(out, iid, index, int(seed))
        if meta is None:
            im = build_image(index, int(seed), float(scale), mds, ids, threads)
            _write_image_files(out, im)
            meta = im.meta
            if on_image is not None:
                on_image(index, iid)
        rows[iid] = [CarPose(c["model_id"], c["pose"]) for c in meta["cars"]]
    formats.write_train_csv(out / "train.csv", rows)
    for k in progress_iter(range(int(n_test)), int(n_test), "synth test", enabled=progress):
        index = TEST_OFFSET + k
        iid = image_id_for(seed, index)
        if (out / "test_images" / f"{iid}.jpg").is_file():
            continue
        im = build_image(index, int(seed), float(scale), mds, ids, threads)
        if im.ignore is not None:
            _write(out / "test_masks" / f"{iid}.jpg", _encode(
                ".jpg", im.ignore.astype(np.uint8) * 255, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]))
        _write(out / "test_images" / f"{iid}.jpg", _encode(  # last: marks the image done
            ".jpg", cv2.cvtColor(im.rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY,
                                                               JPEG_QUALITY]))
    claimed.finish(images=n_images, test_images=int(n_test))
    return out
