"""``nmr6d prepare --data DIR``: make a real Kaggle or ApolloScape folder trainable.

Training needs per-car instance masks (``train_instances/<id>.png``) and visibility meta
(``train_meta/<id>.json``), which only ``nmr6d synth`` writes. ``prepare`` renders them from the
labels and the meshes with the hard z-buffer rasteriser, cars occluding each other, through the
same code as ``synth`` (:func:`nmr6d.synth.render_scene`), so on a synthetic folder it rebuilds
exactly what ``synth`` wrote.

Inputs
------
* A Kaggle PKU/Baidu folder (``train.csv``, ``train_images/``, ``train_masks/``,
  ``car_models_json/``, ``camera/``; see ``docs/formats.md``): the files are written into it.
* An ApolloScape car-instance folder (``images/``, ``car_poses/``, ``car_models_json/``,
  optional ``camera/``, ``ignore_mask/``, ``split/``; :func:`nmr6d.data.load_apollo_instance`):
  it is first converted into a Kaggle-format folder ``--out`` (default ``DIR/kaggle``): the pose
  JSONs become ``train.csv``, images and ignore masks are hard-linked (copied where links are
  not possible), the camera's intrinsics become ``camera/camera_intrinsic.txt``. One camera per
  folder (``--camera``, default Camera_5, the Kaggle camera); images of other cameras are
  reported and skipped.

Outputs (per image)
-------------------
``train_instances/<id>.png`` uint16 (0 background, k = k-th car of the image's train.csv row)
and ``train_meta/<id>.json``: ``format`` "nmr6d-prepare", ``image_id``, ``width``, ``height``,
``scale`` (:func:`nmr6d.data.frame_scale`: fx over the Kaggle fx), ``intrinsics``,
``has_mask``, and ``cars``, each with ``model_id``, ``pose`` [a, b, c, x, y, z] (radians,
metres, camera frame), ``visible_pixels``, ``alone_pixels``, ``visible_fraction``, ``area``
(full-resolution px) and ``bbox``, as ``synth`` writes them. Written atomically, the meta
last: a rerun skips images whose meta matches their current row.

Dirty data: rows naming missing images, images without rows, bad rows (car ids outside 0-78,
non-numbers), car ids without a mesh, unreadable images, masks of another size. Each is counted
and skipped, and the report gives the count and the first examples of every kind; ``--strict``
makes the first one fatal (exit 2).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from nmr6d import formats, outdir
from nmr6d.data import (
    CAMERA_FILE,
    ApolloInstanceDataset,
    frame_scale,
    intrinsics_for_size,
    is_apollo_instance_folder,
    load_apollo_instance,
    read_camera_file,
    write_camera_file,
)
from nmr6d.errors import DefaultsHelpFormatter, UsageError
from nmr6d.fsutil import atomic_write_bytes, atomic_write_text
from nmr6d.geometry import Intrinsics

META_FORMAT = "nmr6d-prepare"
META_VERSION = 1
EXAMPLES = 3  # examples shown per kind of problem

PathLike = str | os.PathLike

if TYPE_CHECKING:  # the meshes and the renderer load when there is work (--help stays light)
    from nmr6d.corpus import CarModel


@dataclass
class PrepareReport:
    """What a prepare run did: images written / already done, and the problems it skipped.

    problems: kind -> messages (each names the file, line or field), e.g. "missing image".
    """

    folder: Path
    written: int = 0
    done: int = 0
    problems: dict[str, list[str]] = field(default_factory=dict)
    strict: bool = False

    def problem(self, kind: str, message: str) -> None:
        """Record a skipped item; fatal (UsageError) when strict."""
        if self.strict:
            raise UsageError(f"{message} (--strict)")
        self.problems.setdefault(kind, []).append(message)

    @property
    def skipped(self) -> int:
        return sum(len(v) for v in self.problems.values())

    def lines(self) -> list[str]:
        """One line per kind of problem: count and the first examples."""
        out = []
        for kind, msgs in self.problems.items():
            shown = "; ".join(msgs[:EXAMPLES]) + ("; ..." if len(msgs) > EXAMPLES else "")
            out.append(f"skipped {len(msgs)} x {kind}: {shown}")
        return out

    def summary(self) -> str:
        return (f"{self.folder}: {self.written} image(s) prepared, {self.done} already done, "
                f"{self.skipped} problem(s) skipped")


# --------------------------------------------------------------------------------------------
# Kaggle folders
# --------------------------------------------------------------------------------------------


def _read_rows(root: Path, report: PrepareReport) -> formats.PoseTable:
    csv_path = root / "train.csv"
    if not csv_path.is_file():
        raise FileNotFoundError(f"{csv_path}: not found (prepare needs a Kaggle-format folder "
                                "with train.csv, or an ApolloScape folder with car_poses/)")
    with warnings.catch_warnings():  # the report lists them instead
        warnings.simplefilter("ignore")
        table = formats.read_train_csv(csv_path, strict=report.strict)
    for msg in table.errors:
        report.problem("bad row", msg)
    return table


def _meta_matches(path: Path, image_id: str, rows: list[formats.CarPose]) -> bool:
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if not isinstance(meta, dict) or meta.get("image_id") != image_id:
        return False
    cars = meta.get("cars")
    if not isinstance(cars, list) or len(cars) != len(rows):
        return False
    return all(c.get("model_id") == r.model_id and c.get("pose") == [float(v) for v in r.pose]
               for c, r in zip(cars, rows, strict=True))


def _prepare_image(root: Path, image_id: str, cars: list[formats.CarPose],
                   models: dict[int, CarModel], frame: Intrinsics, report: PrepareReport,
                   threads: int) -> bool:
    """Render and write one image's instance PNG and meta; False when it was skipped.
    ``frame``: the camera file's intrinsics (px of its own frame)."""
    img_path = root / "train_images" / f"{image_id}.jpg"
    gray = cv2.imread(str(img_path), cv2.IMREAD_GRAYSCALE)
    if gray is None:
        report.problem("unreadable image", f"{img_path}: cannot decode the image")
        return False
    H, W = gray.shape
    mask_path = root / "train_masks" / f"{image_id}.jpg"
    has_mask = mask_path.is_file()
    if has_mask:
        m = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        if m is None or m.shape != (H, W):
            got = "unreadable" if m is None else f"{m.shape[1]}x{m.shape[0]}"
            report.problem("mask size", f"{mask_path}: ignore mask is {got}, the image {W}x{H}")
            return False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # an odd aspect ratio is the camera file's business
        K = intrinsics_for_size(frame, W, H)
    scale = frame_scale(K)
    poses = np.array([c.pose for c in cars], dtype=np.float64).reshape(-1, 6)
    if cars:
        from nmr6d.synth import render_scene

        scene = render_scene([(models[c.model_id].pose_vertices(), models[c.model_id].faces)
                              for c in cars], poses, K, threads)
        inst = scene.instance_png(list(range(len(cars))))
        vis = [scene.visibility(k, scale) for k in range(len(cars))]
    else:
        inst, vis = np.zeros((H, W), np.uint16), []
    ok, buf = cv2.imencode(".png", inst, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("cv2 could not encode a PNG")
    atomic_write_bytes(root / "train_instances" / f"{image_id}.png", buf.tobytes(), fsync=False)
    meta = {"format": META_FORMAT, "version": META_VERSION, "image_id": image_id,
            "width": W, "height": H, "scale": scale,
            "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
            "has_mask": has_mask,
            "cars": [{"model_id": c.model_id, "pose": [float(v) for v in c.pose], **v}
                     for c, v in zip(cars, vis, strict=True)]}
    atomic_write_text(root / "train_meta" / f"{image_id}.json", json.dumps(meta, indent=1) + "\n",
                      fsync=False)
    return True


def prepare_kaggle(root: PathLike, *, workers: int = 1, strict: bool = False,
                   progress: bool = True, threads: int = 1,
                   on_image: Callable[[str], None] | None = None) -> PrepareReport:
    """Write ``train_instances/`` and ``train_meta/`` of a Kaggle-format folder (see the module
    docs). ``workers`` images are rendered at once (threads), each with ``threads`` rasteriser
    row bands. Returns the report; UsageError on the first problem when ``strict``."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder")
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    outdir.check_writable(root, "--data")  # written in place: a read-only folder fails here
    report = PrepareReport(root, strict=strict)
    table = _read_rows(root, report)
    from nmr6d.corpus import load_corpus

    models = load_corpus(root / "car_models_json")
    img_dir = root / "train_images"
    if not img_dir.is_dir():
        raise FileNotFoundError(f"{img_dir}: no such folder")
    on_disk = {p.stem for p in img_dir.iterdir() if p.suffix.lower() == ".jpg"}
    todo: list[str] = []
    for iid, cars in table.items():
        if iid not in on_disk:
            report.problem("missing image", f"{root / 'train.csv'}: row {iid}: image "
                           f"{img_dir / (iid + '.jpg')} does not exist")
            continue
        unknown = sorted({c.model_id for c in cars if c.model_id not in models})
        if unknown:
            report.problem("unknown model", f"{root / 'train.csv'}: row {iid}, field model_id: "
                           f"no mesh for car id(s) {unknown} in {root / 'car_models_json'}")
            continue
        if _meta_matches(root / "train_meta" / f"{iid}.json", iid, cars) and \
                (root / "train_instances" / f"{iid}.png").is_file():
            report.done += 1
            continue
        todo.append(iid)
    for iid in sorted(on_disk - set(table)):
        report.problem("image without row",
                       f"{img_dir / (iid + '.jpg')}: no row in {root / 'train.csv'}")
    if todo:
        import kernels

        kernels.load("cpu")  # before launching from several threads (see kernels.load)
    from nmr6d.progress import progress_bar

    bar = progress_bar(len(todo), "prepare", enabled=progress)

    cam = root / CAMERA_FILE
    frame = read_camera_file(cam)[0] if cam.is_file() else Intrinsics.kaggle()

    def one(iid: str) -> bool:
        return _prepare_image(root, iid, list(table[iid]), models, frame, report, threads)

    with ThreadPoolExecutor(max_workers=workers) as pool:
        for iid, ok in zip(todo, pool.map(one, todo), strict=True):
            report.written += int(ok)
            bar.update(1)
            if on_image is not None and ok:
                on_image(iid)
    bar.close()
    return report


# --------------------------------------------------------------------------------------------
# ApolloScape folders
# --------------------------------------------------------------------------------------------


def _link_or_copy(src: Path, dst: Path) -> None:
    if dst.is_file() and dst.stat().st_size == src.stat().st_size:
        return
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:  # another file system, or links not allowed
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def apollo_to_kaggle(ds: ApolloInstanceDataset, out: PathLike, report: PrepareReport) -> Path:
    """Write the Kaggle-format view of an ApolloScape folder into ``out`` (see module docs)."""
    out = Path(out)
    rows: dict[str, list[formats.CarPose]] = {}
    for msg in ds.errors:
        report.problem("bad pose file", msg)
    for iid in ds.other_cameras:
        report.problem("other camera", f"{ds.image_path(iid)}: not {ds.camera} (run prepare "
                       "with --camera for it, into another --out)")
    for iid in ds.image_ids:
        src = ds.image_path(iid)
        if not src.is_file():
            report.problem("missing image", f"{ds.pose_path(iid)}: image {src} does not exist")
            continue
        _link_or_copy(src, out / "train_images" / f"{iid}.jpg")
        mask = ds.ignore_path(iid)
        if mask.is_file():
            _link_or_copy(mask, out / "train_masks" / f"{iid}.jpg")
        rows[iid] = ds.labels[iid]
    for p in ds.images_without_poses():
        report.problem("image without row", f"{p}: no pose file in {ds.root / 'car_poses'}")
    models_src = ds.root / "car_models_json"
    models_dst = out / "car_models_json"
    for p in sorted(models_src.glob("*.json")):
        _link_or_copy(p, models_dst / p.name)
    write_camera_file(out / CAMERA_FILE, ds.intrinsics)
    formats.write_train_csv(out / "train.csv", rows)
    return out


def _prepared_before(folder: Path, names: list[str]) -> bool:
    """Whether ``folder`` is a Kaggle-format view written by prepare before markers existed
    (its meta files say "nmr6d-prepare")."""
    meta = next(iter(sorted((folder / "train_meta").glob("*.json"))), None)
    if meta is None:
        return False
    try:
        return json.loads(meta.read_text(encoding="utf-8")).get("format") == "nmr6d-prepare"
    except (OSError, ValueError, AttributeError):
        return False


def prepare(data: PathLike, out: PathLike | None = None, *, workers: int = 1,
            strict: bool = False, progress: bool = True, threads: int = 1,
            camera: str = "Camera_5") -> PrepareReport:
    """Prepare a Kaggle folder in place, or an ApolloScape folder into ``out`` (default
    ``data/kaggle``); see the module docs."""
    data = Path(data)
    if is_apollo_instance_folder(data):
        ds = load_apollo_instance(data, camera=camera, strict=strict)
        target = Path(out) if out is not None else data / "kaggle"
        # a folder of ours (prepare's own earlier output), never one with foreign content;
        # the default lies inside the ApolloScape folder by design, so no input check
        outdir.claim(target, None, command="prepare", adopt=_prepared_before)
        pre = PrepareReport(target, strict=strict)
        apollo_to_kaggle(ds, target, pre)
        report = prepare_kaggle(target, workers=workers, strict=strict, progress=progress,
                                threads=threads)
        report.problems = {**pre.problems, **{k: pre.problems.get(k, []) + v
                                              for k, v in report.problems.items()}}
        return report
    if out is not None and Path(out).resolve() != data.resolve():
        raise UsageError(f"--out {out}: a Kaggle-format folder is prepared in place (leave "
                         "--out out)")
    return prepare_kaggle(data, workers=workers, strict=strict, progress=progress,
                          threads=threads)


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def _run(args: argparse.Namespace) -> int:
    report = prepare(args.data, args.out, workers=args.workers, strict=args.strict,
                     progress=args.progress, threads=args.threads, camera=args.camera)
    for line in report.lines():
        print(f"nmr6d prepare: {line}", file=sys.stderr)
    print(report.summary())
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``prepare`` sub-command (sets ``func``)."""
    from nmr6d.cliargs import add_progress, positive_int

    p = subparsers.add_parser(
        "prepare", help="render instance masks of a real Kaggle / ApolloScape set",
        description="Render train_instances/ and train_meta/ (what training needs) from the "
                    "labels and the meshes of a Kaggle PKU/Baidu folder, in place, or of an "
                    "ApolloScape car-instance folder, converted into --out first. Resumable; "
                    "bad rows and files are reported and skipped.",
        formatter_class=DefaultsHelpFormatter)
    p.add_argument("--data", required=True, help="Kaggle-format or ApolloScape folder")
    p.add_argument("--out", default=None,
                   help="ApolloScape only: the Kaggle-format folder to write (default DATA/kaggle)")
    p.add_argument("--camera", default="Camera_5",
                   help="ApolloScape only: which camera's images to take")
    p.add_argument("--workers", type=positive_int, default=1, help="images rendered at once")
    p.add_argument("--threads", type=positive_int, default=1,
                   help="rasteriser threads per image")
    p.add_argument("--strict", action="store_true", help="stop at the first bad row or file")
    add_progress(p)
    p.set_defaults(func=_run)
    return p


__all__ = ["PrepareReport", "apollo_to_kaggle", "prepare", "prepare_kaggle", "register"]
