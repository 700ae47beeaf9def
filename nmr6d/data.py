"""Data-set loaders: Kaggle PKU/Baidu folders (real or synthetic) and ApolloScape pose folders.

Kaggle folder layout (see docs/formats.md and :mod:`nmr6d.synth`)
-----------------------------------------------------------------
::

    train.csv                    ImageId,PredictionString (model_id a b c x y z per car)
    train_images/<id>.jpg        RGB images
    train_masks/<id>.jpg         ignore masks (white = ignored region); not every image has one
    test_images/<id>.jpg         (real Kaggle only; ``load_kaggle(root, part="test")``)
    car_models_json/<name>.json  car meshes (:func:`nmr6d.corpus.load_corpus`)
    camera/camera_intrinsic.txt  intrinsics, see :func:`read_camera_file`
    train_instances/<id>.png     synthetic extra: uint16 instance ids (0 background, k = k-th car
                                 of the image's train.csv row)
    train_meta/<id>.json         synthetic extra: per-car visible pixels / fraction, see synth

Labels are :class:`nmr6d.formats.CarPose` (model id, pose ``a b c x y z``: radians with
R = Rz(c) @ Ry(b) @ Rx(a), metres in the OpenCV camera frame, x right, y down, z forward).
Images load as RGB uint8 (H, W, 3) through cv2. Pixels use the corner-origin convention of
:mod:`nmr6d.geometry`.

Intrinsics
----------
``camera/camera_intrinsic.txt`` holds Kaggle-style lines ``fx = 2304.5479;`` (keys fx, fy, cx, cy,
case-insensitive, optional ``;``, ``=`` or ``:``, ``#`` comments; nmr6d also writes optional
``width`` / ``height`` lines giving the frame those values refer to). The values refer to a frame
of ``width x height`` pixels, or 3384 x 2710 (the Kaggle frame) when the file has no size. They
are scaled by ``image width / frame width`` to the size of the images actually loaded. When the
file is absent or cannot be parsed (a warning says why), :meth:`Intrinsics.kaggle` is used,
scaled the same way.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nmr6d import formats
from nmr6d.formats import CarPose, PoseTable
from nmr6d.geometry import KAGGLE_FX, KAGGLE_HEIGHT, KAGGLE_WIDTH, Intrinsics

CAMERA_FILE = Path("camera") / "camera_intrinsic.txt"
PathLike = str | os.PathLike

# --------------------------------------------------------------------------------------------
# camera/camera_intrinsic.txt
# --------------------------------------------------------------------------------------------

_CAM_LINE = re.compile(r"^\s*([A-Za-z_]+)\s*[=:]\s*([^;#]+?)\s*;?\s*(#.*)?$")
_CAM_KEYS = ("fx", "fy", "cx", "cy")


def is_truncated_jpeg(raw: bytes) -> bool:
    """Whether ``raw`` is a JPEG cut short: no end-of-image marker (FF D9) after its last
    start-of-scan (FF DA). libjpeg decodes such a file with a warning only, the missing rows
    grey. (A marker pair cannot occur inside entropy-coded data; an EXIF thumbnail's markers
    lie before the main image's scans.) False for other formats."""
    if raw[:2] != b"\xff\xd8":
        return False
    return raw.rfind(b"\xff\xd9") < raw.rfind(b"\xff\xda")


def read_camera_file(path: PathLike) -> tuple[Intrinsics, bool]:
    """Parse a Kaggle ``camera_intrinsic.txt`` -> (intrinsics, size_given).

    Lines ``key = value;`` with keys fx, fy, cx, cy (pixels; case-insensitive: Kaggle writes
    ``Cx``) and optionally width, height (pixels, the frame the values refer to). Blank lines and
    ``#`` comments are ignored; unknown keys are ignored. Without width / height the intrinsics
    get the Kaggle frame size 3384 x 2710 and ``size_given`` is False.

    Raises:
        ValueError: naming the file and line for a line that is not ``key = number``, a value
            that is not a finite number, a repeated key, or a missing fx / fy / cx / cy.
    """
    src = os.fspath(path)
    vals: dict[str, float] = {}
    lines = formats.read_text(src).splitlines()
    for lineno, line in enumerate(lines, 1):
        if not line.strip() or line.strip().startswith("#"):
            continue
        m = _CAM_LINE.match(line)
        if not m:
            raise ValueError(f"{src} line {lineno}: expected 'key = number;', got {line!r}")
        key, tok = m.group(1).lower(), m.group(2).strip()
        try:
            v = float(tok)
        except ValueError:
            raise ValueError(f"{src} line {lineno}, field {key}: {tok!r} is not a number") from None
        if not math.isfinite(v):
            raise ValueError(f"{src} line {lineno}, field {key}: {tok!r} is not finite")
        if key in vals:
            raise ValueError(f"{src} line {lineno}, field {key}: given twice")
        vals[key] = v
    missing = [k for k in _CAM_KEYS if k not in vals]
    if missing:
        raise ValueError(f"{src}: missing field(s) {missing} (need fx, fy, cx, cy)")
    size_given = "width" in vals and "height" in vals
    w = vals.get("width", KAGGLE_WIDTH) if size_given else KAGGLE_WIDTH
    h = vals.get("height", KAGGLE_HEIGHT) if size_given else KAGGLE_HEIGHT
    if w != round(w) or h != round(h):
        raise ValueError(f"{src}: width / height must be whole pixels, got {w} x {h}")
    try:
        K = Intrinsics(vals["fx"], vals["fy"], vals["cx"], vals["cy"], int(w), int(h))
    except ValueError as e:
        raise ValueError(f"{src}: {e}") from None
    return K, size_given


def format_camera_file(K: Intrinsics) -> str:
    """Text of a ``camera_intrinsic.txt`` for ``K``: Kaggle's four lines plus width / height.

    Values in pixels (corner-origin convention), written in round-trip ``repr`` form.
    """
    return (f"fx = {K.fx!r};\nfy = {K.fy!r};\nCx = {K.cx!r};\nCy = {K.cy!r};\n"
            f"width = {int(K.width)};\nheight = {int(K.height)};\n")


def write_camera_file(path: PathLike, K: Intrinsics) -> None:
    """Write :func:`format_camera_file` atomically (folder created)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    formats.atomic_write_text(path, format_camera_file(K))


def intrinsics_for_size(frame: Intrinsics, width: int, height: int) -> Intrinsics:
    """``frame`` (intrinsics of a ``frame.width x frame.height`` frame) scaled to an image of
    ``width x height`` pixels: factor ``width / frame.width``. Warns when the aspect ratio does
    not match (more than one pixel off in height)."""
    s = width / frame.width
    if abs(frame.height * s - height) > 1.0:
        warnings.warn(f"image size {width}x{height} is not the camera frame "
                      f"{frame.width}x{frame.height} scaled uniformly; scaling by {s:.6g}",
                      stacklevel=2)
    if s == 1.0 and height == frame.height:
        return frame
    return Intrinsics(frame.fx * s, frame.fy * s, frame.cx * s, frame.cy * s, int(width),
                      int(height))


# --------------------------------------------------------------------------------------------
# Kaggle folders
# --------------------------------------------------------------------------------------------


def _csv_lines(path: Path) -> dict[str, int]:
    """ImageId -> line number of its row in a CSV (first occurrence), best effort."""
    out: dict[str, int] = {}
    reader = csv.reader(io.StringIO(formats.read_text(path), newline=""))
    next(reader, None)
    for row in reader:
        if row and row[0].strip() and row[0].strip() not in out:
            out[row[0].strip()] = reader.line_num
    return out


@dataclass
class KaggleDataset:
    """A Kaggle PKU/Baidu folder (real or synthetic): image ids, labels, images and extras.

    Attributes:
        root: the folder.
        part: "train" or "test" (which ``<part>_images`` / ``<part>_masks`` folders are used).
        image_ids: ids in file order (train.csv order; sorted file names for "test").
        labels: ImageId -> cars (:class:`CarPose`; pose a b c x y z in radians / metres, camera
            frame). Empty lists for "test".
        skipped: bad rows skipped by a lenient (``strict=False``) load; ``errors`` their messages.
    """

    root: Path
    part: str
    image_ids: list[str]
    labels: dict[str, list[CarPose]]
    skipped: int = 0
    errors: list[str] = field(default_factory=list)
    _frame: Intrinsics | None = field(default=None, repr=False)
    _size: tuple[int, int] | None = field(default=None, repr=False)

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def open(cls, root: PathLike, part: str = "train", strict: bool = True,
             check_images: bool = True) -> KaggleDataset:
        """Load ``root`` (see :func:`load_kaggle`)."""
        return load_kaggle(root, part=part, strict=strict, check_images=check_images)

    def subset(self, image_ids: Sequence[str]) -> KaggleDataset:
        """A dataset over ``image_ids`` (each must belong to this one), same folder."""
        unknown = [i for i in image_ids if i not in self.labels]
        if unknown:
            raise KeyError(f"image id(s) not in the data set: {unknown[:5]}")
        return KaggleDataset(self.root, self.part, list(image_ids),
                             {i: self.labels[i] for i in image_ids}, 0, [], self._frame,
                             self._size)

    def split(self, val_fraction: float = 0.1, seed: int = 0) -> tuple[KaggleDataset,
                                                                       KaggleDataset]:
        """Seeded train / validation split by image id -> (train, val).

        The ids are sorted, shuffled by ``numpy.random.default_rng(seed)`` and the first
        ``round(val_fraction * n)`` become the validation set (at least one when
        ``0 < val_fraction`` and n >= 2). Both keep this data set's order. Deterministic for a
        given (set of ids, val_fraction, seed), whatever the file order.
        """
        if not (0.0 <= val_fraction < 1.0):
            raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction!r}")
        ids = sorted(self.image_ids)
        n_val = int(round(val_fraction * len(ids)))
        if val_fraction > 0 and n_val == 0 and len(ids) >= 2:
            n_val = 1
        perm = np.random.default_rng(seed).permutation(len(ids))
        val = {ids[k] for k in perm[:n_val]}
        return (self.subset([i for i in self.image_ids if i not in val]),
                self.subset([i for i in self.image_ids if i in val]))

    # -- container -------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.image_ids)

    def __iter__(self) -> Iterator[str]:
        return iter(self.image_ids)

    def __contains__(self, image_id: object) -> bool:
        return image_id in self.labels

    # -- labels ----------------------------------------------------------------------------
    def cars(self, image_id: str) -> list[CarPose]:
        """Cars of one image; with the synthetic meta present, ``area`` (visible pixels at full
        Kaggle resolution) and ``visible_rate`` are filled in from it."""
        cars = self.labels[image_id]
        meta = self.meta(image_id)
        if meta is None or len(meta.get("cars", [])) != len(cars):
            return list(cars)
        out = []
        for c, m in zip(cars, meta["cars"], strict=True):
            out.append(CarPose(c.model_id, c.pose, c.score, m.get("area"),
                               m.get("visible_fraction")))
        return out

    def label_array(self, image_id: str) -> np.ndarray:
        """(n, 7) float64 rows ``model_id a b c x y z`` (radians, metres, camera frame)."""
        cars = self.labels[image_id]
        if not cars:
            return np.zeros((0, 7))
        return np.array([[c.model_id, *c.pose] for c in cars], dtype=np.float64)

    # -- files -----------------------------------------------------------------------------
    def image_path(self, image_id: str) -> Path:
        return self.root / f"{self.part}_images" / f"{image_id}.jpg"

    def mask_path(self, image_id: str) -> Path:
        return self.root / f"{self.part}_masks" / f"{image_id}.jpg"

    def instance_path(self, image_id: str) -> Path:
        return self.root / f"{self.part}_instances" / f"{image_id}.png"

    def meta_path(self, image_id: str) -> Path:
        return self.root / f"{self.part}_meta" / f"{image_id}.json"

    def load_image(self, image_id: str) -> np.ndarray:
        """RGB uint8 (H, W, 3). FileNotFoundError / ValueError naming the file."""
        p = self.image_path(image_id)
        if not p.is_file():
            raise FileNotFoundError(f"{p}: image not found")
        raw = p.read_bytes()
        if is_truncated_jpeg(raw):  # libjpeg would only warn, and fill the rest with grey
            raise ValueError(f"{p}: truncated JPEG (no end-of-image marker after its last "
                             "scan)")
        import cv2  # here, not at import: `nmr6d predict --help` stays light

        im = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR) if raw else None
        if im is None:
            raise ValueError(f"{p}: cannot decode the image")
        return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)

    def ignore_mask(self, image_id: str) -> np.ndarray | None:
        """Ignore mask, bool (H, W), True = ignored (grey level > 127), or None if absent."""
        p = self.mask_path(image_id)
        if not p.is_file():
            return None
        import cv2

        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise ValueError(f"{p}: cannot decode the mask")
        return m > 127

    def instance_mask(self, image_id: str) -> np.ndarray | None:
        """Synthetic instance ids, uint16 (H, W) (0 background, k = k-th car of the image's
        row), or None when the folder has none for this image."""
        p = self.instance_path(image_id)
        if not p.is_file():
            return None
        import cv2

        m = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if m is None or m.ndim != 2:
            raise ValueError(f"{p}: not a single-channel PNG")
        return m.astype(np.uint16)

    def meta(self, image_id: str) -> dict[str, Any] | None:
        """Synthetic per-image meta (see :mod:`nmr6d.synth`), or None when absent."""
        p = self.meta_path(image_id)
        if not p.is_file():
            return None
        return formats.load_json(p)

    # -- camera ----------------------------------------------------------------------------
    def camera_frame(self) -> Intrinsics:
        """The intrinsics as the camera file gives them (its own frame size), or the full
        Kaggle ones when the file is absent or unparseable (with a warning for the latter)."""
        if self._frame is None:
            p = self.root / CAMERA_FILE
            frame = Intrinsics.kaggle()
            if p.is_file():
                try:
                    frame = read_camera_file(p)[0]
                except (ValueError, OSError) as e:
                    warnings.warn(f"{e}; using the Kaggle intrinsics", stacklevel=2)
            self._frame = frame
        return self._frame

    def image_size(self) -> tuple[int, int]:
        """(width, height) px of the images, read from the first image (cached)."""
        if self._size is None:
            if not self.image_ids:
                raise ValueError(f"{self.root}: no images to take the size from")
            im = self.load_image(self.image_ids[0])
            self._size = (im.shape[1], im.shape[0])
        return self._size

    def intrinsics(self, size: tuple[int, int] | None = None) -> Intrinsics:
        """Intrinsics for images of ``size`` = (width, height) px (default: this set's image
        size): the camera file's values scaled by width / frame width (see module docs)."""
        w, h = self.image_size() if size is None else size
        return intrinsics_for_size(self.camera_frame(), int(w), int(h))

    # -- conversion ------------------------------------------------------------------------
    def poses(self) -> PoseTable:
        """All labels as a :class:`PoseTable` (with area / visible_rate from meta if present)."""
        t = PoseTable()
        for i in self.image_ids:
            t[i] = self.cars(i)
        return t

    def write_train_csv(self, path: PathLike) -> None:
        """Write the labels as a Kaggle train.csv (atomic; :func:`formats.write_train_csv`)."""
        formats.write_train_csv(path, {i: self.labels[i] for i in self.image_ids})

    def write_apollo(self, folder: PathLike) -> None:
        """Write ApolloScape per-image JSON (:func:`formats.write_apollo_dir`)."""
        formats.write_apollo_dir(folder, self.poses())


def load_kaggle(root: PathLike, part: str = "train", strict: bool = True,
                check_images: bool = True) -> KaggleDataset:
    """Load a Kaggle folder -> :class:`KaggleDataset`.

    ``part="train"`` reads ``train.csv`` through :func:`nmr6d.formats.read_train_csv` (bad rows
    raise ValueError naming file, line and field; with ``strict=False`` they are skipped with a
    warning and counted in ``skipped``). With ``check_images`` a row whose
    ``train_images/<id>.jpg`` is missing is a bad row too (error names train.csv, the line and
    field ImageId). ``part="test"`` lists ``test_images/*.jpg`` (no labels).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder")
    if part == "test":
        folder = root / "test_images"
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder}: no such folder")
        ids = sorted(p.stem for p in folder.iterdir() if p.suffix.lower() == ".jpg")
        return KaggleDataset(root, "test", ids, {i: [] for i in ids})
    if part != "train":
        raise ValueError(f"part must be 'train' or 'test', got {part!r}")
    csv_path = root / "train.csv"
    if not csv_path.is_file():
        raise FileNotFoundError(f"{csv_path}: not found")
    table = formats.read_train_csv(csv_path, strict=strict)
    skipped, errors = table.skipped, list(table.errors)
    ids = list(table.keys())
    if check_images:
        lines: dict[str, int] | None = None
        keep = []
        for i in ids:
            img = root / "train_images" / f"{i}.jpg"
            if img.is_file():
                keep.append(i)
                continue
            if lines is None:
                lines = _csv_lines(csv_path)
            msg = (f"{csv_path} line {lines.get(i, '?')}, field ImageId: image {img} "
                   "does not exist")
            if strict:
                raise ValueError(msg)
            warnings.warn(f"skipped: {msg}", stacklevel=2)
            skipped += 1
            errors.append(msg)
        ids = keep
    return KaggleDataset(root, "train", ids, {i: table[i] for i in ids}, skipped, errors)


def frame_scale(K: Intrinsics) -> float:
    """How much smaller than the full-resolution Kaggle frame the images of ``K`` are:
    ``K.fx / 2304.5479`` (the Kaggle camera's fx). Full-resolution pixel areas are areas at
    this resolution times ``frame_scale(K) ** -2``. Exact for Kaggle and synthetic sets; for
    ApolloScape's Camera_6 (fx 2300.39) 0.2 % off."""
    return float(K.fx) / KAGGLE_FX


# --------------------------------------------------------------------------------------------
# ApolloScape
# --------------------------------------------------------------------------------------------

#: Full-frame (3384 x 2710) intrinsics of ApolloScape's two cameras (its dataset-api ``data.py``
#: values); Camera_5 is the Kaggle camera.
APOLLO_CAMERAS: dict[str, tuple[float, float, float, float]] = {
    "Camera_5": (2304.54786556982, 2305.875668062, 1686.23787612802, 1354.98486439791),
    "Camera_6": (2300.39065314361, 2301.31478860597, 1713.21615190657, 1342.91100799715),
}


def is_apollo_instance_folder(root: PathLike) -> bool:
    """True for an ApolloScape car-instance folder (it has ``car_poses/`` and ``images/``)."""
    r = Path(root)
    return (r / "car_poses").is_dir() and (r / "images").is_dir()


def _apollo_camera(root: Path, camera: str) -> Intrinsics:
    """The camera's intrinsics: a file under ``camera/`` whose name holds the camera name
    (case-insensitive, e.g. ``intrinsic_Camera_5.txt``, ``fx = ...;`` lines as Kaggle's), else the
    built-in :data:`APOLLO_CAMERAS` values; the full 3384 x 2710 frame unless the file says."""
    folder = root / "camera"
    if folder.is_dir():
        for p in sorted(folder.iterdir()):
            if p.is_file() and camera.lower() in p.name.lower():
                return read_camera_file(p)[0]
    if camera not in APOLLO_CAMERAS:
        raise ValueError(f"{folder}: no intrinsics file for {camera} (known without one: "
                         f"{', '.join(APOLLO_CAMERAS)})")
    return Intrinsics(*APOLLO_CAMERAS[camera], KAGGLE_WIDTH, KAGGLE_HEIGHT)


@dataclass
class ApolloInstanceDataset:
    """An ApolloScape 3D car-instance folder, one camera's images.

    Layout: ``images/<name>.jpg``, ``car_poses/<name>.json`` (a list of ``{"car_id", "pose":
    [roll, pitch, yaw, x, y, z], "area", "visible_rate"}``; roll, pitch, yaw are nmr6d's a, b,
    c: radians, R = Rz(c) Ry(b) Rx(a); x, y, z metres, camera frame), optional
    ``ignore_mask/<name>.jpg``, ``split/train.txt`` / ``val.txt`` (image names, one a line, with
    or without ``.jpg``), ``camera/`` (see :func:`_apollo_camera`), ``car_models_json/`` (the
    Kaggle JSON meshes; ApolloScape's own ``car_models/*.pkl`` are not read). Image names hold
    the camera (``180116_053947113_Camera_5``).

    Attributes: root; camera; intrinsics (full frame); image_ids (sorted, this camera, with a
    pose file); labels; other_cameras (ids of pose files of other cameras); errors (bad pose
    files skipped by a lenient load); splits (split name -> ids, when ``split/`` exists).
    """

    root: Path
    camera: str
    intrinsics: Intrinsics
    image_ids: list[str]
    labels: dict[str, list[CarPose]]
    other_cameras: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    splits: dict[str, list[str]] = field(default_factory=dict)

    def image_path(self, image_id: str) -> Path:
        return self.root / "images" / f"{image_id}.jpg"

    def pose_path(self, image_id: str) -> Path:
        return self.root / "car_poses" / f"{image_id}.json"

    def ignore_path(self, image_id: str) -> Path:
        return self.root / "ignore_mask" / f"{image_id}.jpg"

    def images_without_poses(self) -> list[Path]:
        """This camera's images that have no pose file."""
        return [p for p in sorted((self.root / "images").glob("*.jpg"))
                if self.camera in p.stem and not self.pose_path(p.stem).is_file()]


def load_apollo_instance(root: PathLike, camera: str = "Camera_5",
                         strict: bool = True) -> ApolloInstanceDataset:
    """Load an ApolloScape car-instance folder (see :class:`ApolloInstanceDataset`).

    Pose files go through :func:`nmr6d.formats.read_apollo_dir` (errors name the file, car and
    field); ``strict=False`` skips bad files and lists them in ``errors``.
    """
    root = Path(root)
    if not is_apollo_instance_folder(root):
        raise FileNotFoundError(f"{root}: not an ApolloScape car-instance folder (needs images/ "
                                "and car_poses/)")
    K = _apollo_camera(root, camera)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the caller reports ``errors``
        table = formats.read_apollo_dir(root / "car_poses", strict=strict)
    ids = [i for i in table if camera in i]
    other = [i for i in table if camera not in i]
    splits = {}
    for p in sorted((root / "split").glob("*.txt")) if (root / "split").is_dir() else []:
        names = [Path(x.strip()).stem if x.strip().endswith(".jpg") else x.strip()
                 for x in formats.read_text(p).splitlines() if x.strip()]
        splits[p.stem] = [n for n in names if n in table]
    return ApolloInstanceDataset(root, camera, K, ids, {i: table[i] for i in ids}, other,
                                 list(table.errors), splits)



def load_apollo_poses(folder: PathLike, strict: bool = True) -> PoseTable:
    """ApolloScape per-image JSON folder -> ImageId -> cars (:func:`formats.read_apollo_dir`).

    Poses ``[a, b, c, x, y, z]`` = radians / metres, camera frame (same convention as Kaggle).
    Errors name the file, car and field; ``strict=False`` skips bad files with a warning and
    counts them in ``.skipped``.
    """
    return formats.read_apollo_dir(folder, strict=strict)


def gt_areas_from_instances(data: PathLike, gt: PoseTable) -> int:
    """Fill in ``area`` (full-resolution px) of ground-truth cars from ``data/train_instances``:
    pixels of instance k + 1 at the data resolution times ``frame_scale ** -2``. Cars that
    already have an area keep it; returns the number of images filled in."""
    data = Path(data)
    if not (data / "train_instances").is_dir():
        return 0
    ds = load_kaggle(data, check_images=False)
    done, scale = 0, None
    for iid, cars in gt.items():
        if not cars or iid not in ds.labels or not ds.instance_path(iid).is_file():
            continue
        inst = ds.instance_mask(iid)
        if scale is None:
            scale = frame_scale(ds.intrinsics((inst.shape[1], inst.shape[0])))
        counts = np.bincount(inst.ravel(), minlength=len(cars) + 1)
        for k, c in enumerate(cars, 1):
            if c.area is None:
                c.area = float(counts[k]) / scale ** 2
        done += 1
    return done


__all__ = [
    "APOLLO_CAMERAS", "CAMERA_FILE", "ApolloInstanceDataset", "KaggleDataset",
    "format_camera_file", "frame_scale", "gt_areas_from_instances", "intrinsics_for_size",
    "is_apollo_instance_folder", "is_truncated_jpeg",
    "load_apollo_instance", "load_apollo_poses", "load_kaggle", "read_camera_file",
    "write_camera_file",
]
