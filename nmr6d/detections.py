"""The stage contract: ``detections.json``, read and written by this module only.

Every stage (predict, GSI, NMR refine, GWME ensemble) reads and writes this one versioned format
(``docs/formats.md``), so any stage can be rerun alone, resumed, or fed from elsewhere. Beside
it each stage writes a Kaggle ``submission.csv`` and an ApolloScape ``results/`` folder
(:func:`write_stage_outputs`), so ``nmr6d eval`` runs on any stage's output.

Frames and units: boxes and masks are in the data-image frame (the images of the data folder,
pixels, corner origin: pixel (i, j) has its centre at (i + 0.5, j + 0.5)); ``ImageDetections.frame``
says how that frame sits in the full-resolution camera frame (``scale`` data px per full-res px,
``crop`` its top-left corner in full-res px). Poses are ``a b c x y z``: radians with
R = Rz(c) Ry(b) Rx(a), metres, OpenCV camera frame. Areas are full-resolution pixels.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from nmr6d import formats, fsutil
from nmr6d.formats import CarPose
from nmr6d.geometry import Intrinsics, quat_to_euler

DETECTIONS_FORMAT = "nmr6d-detections"
DETECTIONS_VERSION = 2
READABLE_VERSIONS = (1, 2)
DETECTIONS_NAME = "detections.json"
SUBMISSION_NAME = "submission.csv"
APOLLO_NAME = "results"
MASK_THRESHOLD = 0.5
TOP_MODELS = 5  # sub-classes a detection records (top_models): the detector keeps its top 5
TOP_MODELS = 5

# Status of a detection after a stage.
S_DETECTED = "detected"  # straight from the detector
S_REFINED = "refined"  # the refiner (or GSI) moved it
S_UNCHANGED = "unchanged"  # looked at, kept as it was (the reason says why)
S_SKIPPED = "skipped"  # not refined: bad input (the reason says what)
S_ENSEMBLED = "ensembled"  # a GWME / mean cluster's merged detection
STATUSES = (S_DETECTED, S_REFINED, S_UNCHANGED, S_SKIPPED, S_ENSEMBLED)


# --------------------------------------------------------------------------------------------
# RLE and Euler angles
# --------------------------------------------------------------------------------------------


def rle_encode(mask: np.ndarray) -> list[int]:
    """Run lengths of a 2-D bool mask flattened row-major, starting with the 0s run."""
    flat = np.asarray(mask, dtype=bool).ravel()
    if flat.size == 0:
        return []
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    return ([0] + runs) if flat[0] else runs


def rle_decode(counts: Sequence[int], h: int, w: int) -> np.ndarray:
    """Inverse of :func:`rle_encode` -> bool (h, w). ValueError when the runs do not sum to h w."""
    c = np.asarray(counts, dtype=np.int64)
    if c.ndim != 1 or np.any(c < 0) or int(c.sum()) != h * w:
        raise ValueError(f"RLE runs sum to {int(c.sum())}, expected {h} x {w} = {h * w}")
    vals = (np.arange(len(c)) % 2).astype(bool)
    return np.repeat(vals, c).reshape(h, w)


def _wrap(x: float) -> float:
    return float(math.atan2(math.sin(x), math.cos(x)))


def quat_to_label_euler(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> Kaggle Euler (a, b, c) radians with |a| <= pi/2 (the
    labels' branch: a small tilt, b the heading in (-pi, pi], c near +-pi)."""
    a, b, c = quat_to_euler(np.asarray(q, dtype=np.float64))
    if abs(a) > math.pi / 2:  # the other Euler triple of the same rotation
        a, b, c = a + math.pi, math.pi - b, c + math.pi
    return np.array([_wrap(a), _wrap(b), _wrap(c)])


# --------------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------------


@dataclass
class RefineInfo:
    """What a refining stage did to one detection: hard mesh-mask IoU (data-image frame, the
    car rendered alone, occlusion-weighted when the stage says so) before and after, iterations
    taken, status (one of ``STATUSES``) and reason (a code of the stage)."""

    iou_before: float | None = None
    iou_after: float | None = None
    iterations: int = 0
    status: str = S_DETECTED
    reason: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"iou_before": _num(self.iou_before), "iou_after": _num(self.iou_after),
                "iterations": int(self.iterations), "status": self.status,
                "reason": self.reason}


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


@dataclass
class DetectionRecord:
    """One detected car (see the module docs for frames and units).

    box (u0, v0, u1, v1) px; score in [0, 1]; model_id 0..78 and class_prob its probability;
    top_models: the best sub-classes as (model id, probability), best first; quat (4,) unit
    (w, x, y, z) of R; pose (6,) a b c (radians, the labels' branch) x y z (metres);
    mask_window bool (h, w) at ``mask_origin`` (u, v) px; area: the mask's pixels at full
    resolution (None: unknown); refine: what the last refining stage did; source: for an
    ensembled detection, the index of the input model that supplied it; mask_probs: the mask
    head's (M, M) probabilities over the box (None: not recorded), see :meth:`soft_window`;
    dims (3,) the car's size as the detector's dimensions head reads it (width x, height y,
    length z of its bounding box in the car's own frame, metres; None: not predicted), which
    the refine stage scales the car's mesh to (``mesh_size="dims"``).
    """

    box: tuple[float, float, float, float]
    score: float
    model_id: int
    class_prob: float
    quat: np.ndarray
    pose: np.ndarray
    mask_window: np.ndarray = field(repr=False)
    mask_origin: tuple[int, int] = (0, 0)
    top_models: list[tuple[int, float]] = field(default_factory=list)
    area: float | None = None
    refine: RefineInfo = field(default_factory=RefineInfo)
    source: int | None = None
    mask_probs: np.ndarray | None = field(default=None, repr=False)
    dims: np.ndarray | None = None

    @property
    def t(self) -> np.ndarray:
        """(3,) translation, metres, camera frame."""
        return np.asarray(self.pose[3:], dtype=np.float64)

    def with_t(self, t: np.ndarray, **changes: Any) -> DetectionRecord:
        """A copy at translation ``t`` (3,) metres (rotation kept), other fields as given."""
        pose = np.concatenate([np.asarray(self.pose[:3], np.float64),
                               np.asarray(t, np.float64).reshape(3)])
        return replace(self, pose=pose, **changes)

    def kept(self, status: str, reason: str) -> DetectionRecord:
        """This detection as a stage that did not move it leaves it: pose and IoUs as they
        were, no iterations, the stage's ``status`` and ``reason``."""
        return replace(self, refine=RefineInfo(self.refine.iou_before, self.refine.iou_after, 0,
                                               status, reason))

    def candidate_models(self, k: int) -> list[int]:
        """The ``k`` best sub-classes, best first (the predicted model first; ``top_models``
        when known, else the predicted model alone)."""
        ids = [self.model_id] + [int(m) for m, _ in self.top_models if int(m) != self.model_id]
        return ids[:max(1, int(k))]

    def full_mask(self, width: int, height: int) -> np.ndarray:
        """The mask in the whole ``width x height`` image, bool (H, W)."""
        out = np.zeros((int(height), int(width)), dtype=bool)
        u, v = self.mask_origin
        h, w = self.mask_window.shape
        hh, ww = max(0, min(h, height - v)), max(0, min(w, width - u))
        out[v:v + hh, u:u + ww] = self.mask_window[:hh, :ww]
        return out

    def soft_window(self) -> np.ndarray:
        """The mask head's probabilities at the pixels of ``mask_window`` (float32 (h, w), same
        origin): ``mask_probs`` sampled bilinearly at each pixel centre (cell (i, j) of the
        M x M grid spans 1 / M of the box; border values beyond its outer cell centres), as
        the detector pastes its masks before the threshold. ValueError when there are none."""
        if self.mask_probs is None:
            raise ValueError("this detection has no mask probabilities (mask_probs): its "
                             "detections.json was written without them")
        return paste_probs(self.mask_probs, self.box, self.mask_origin, self.mask_window.shape)

    def car_pose(self) -> CarPose:
        """As a :class:`CarPose` (model id, a b c x y z, score, full-resolution area)."""
        return CarPose(int(self.model_id), np.asarray(self.pose, dtype=np.float64),
                       float(self.score), self.area)

    def to_json(self) -> dict[str, Any]:
        h, w = self.mask_window.shape
        d = {"box": [float(x) for x in self.box], "score": float(self.score),
             "model_id": int(self.model_id), "class_prob": float(self.class_prob),
             "top_models": [[int(m), float(p)] for m, p in self.top_models],
             "quat": [float(x) for x in self.quat], "pose": [float(x) for x in self.pose],
             "area": _num(self.area),
             "mask": {"origin": [int(self.mask_origin[0]), int(self.mask_origin[1])],
                      "size": [int(h), int(w)], "counts": rle_encode(self.mask_window)},
             "refine": self.refine.to_json()}
        if self.source is not None:
            d["source"] = int(self.source)
        if self.dims is not None:
            d["dims"] = [float(x) for x in self.dims]
        if self.mask_probs is not None:
            q = np.clip(np.rint(np.asarray(self.mask_probs, np.float64) * 255), 0, 255)
            d["mask_probs"] = {"size": int(q.shape[0]), "u8": q.astype(int).ravel().tolist()}
        return d


def paste_probs(probs: np.ndarray, box: Sequence[float], origin: tuple[int, int],
                shape: tuple[int, int]) -> np.ndarray:
    """(M, M) probabilities over ``box`` (u0, v0, u1, v1) px sampled bilinearly at the pixel
    centres of the (h, w) window at ``origin`` (u, v) px -> float32 (h, w) (the sampling of
    ``torch.nn.functional.grid_sample``, align_corners=False, border padding)."""
    p = np.asarray(probs, np.float64)
    M = p.shape[0]
    h, w = shape
    u0, v0, u1, v1 = (float(x) for x in box)
    bw, bh = max(u1 - u0, 1e-6), max(v1 - v0, 1e-6)
    # a pixel centre's position in grid cells (cell k's centre at k), clamped to the border
    x = np.clip((np.arange(w) + origin[0] + 0.5 - u0) / bw * M - 0.5, 0, M - 1)
    y = np.clip((np.arange(h) + origin[1] + 0.5 - v0) / bh * M - 0.5, 0, M - 1)
    x0, y0 = np.minimum(x.astype(int), M - 2), np.minimum(y.astype(int), M - 2)
    fx, fy = (x - x0)[None, :], (y - y0)[:, None]
    a, b = p[np.ix_(y0, x0)], p[np.ix_(y0, x0 + 1)]
    c, d = p[np.ix_(y0 + 1, x0)], p[np.ix_(y0 + 1, x0 + 1)]
    return ((a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy).astype(np.float32)


@dataclass(frozen=True)
class Frame:
    """How the data-image frame sits in the full-resolution camera frame: ``scale`` data px per
    full-resolution px, ``crop`` (u, v) the data image's top-left corner in full-res px."""

    scale: float = 1.0
    crop: tuple[float, float] = (0.0, 0.0)

    def area_factor(self) -> float:
        """Full-resolution pixels per data-image pixel (1 / scale^2)."""
        return 1.0 / (self.scale * self.scale)


@dataclass
class ImageDetections:
    """Detections of one image: its size (px), intrinsics (data-image frame), its place in the
    full-resolution frame, and the cars (best first)."""

    width: int
    height: int
    intrinsics: Intrinsics
    detections: list[DetectionRecord]
    frame: Frame = field(default_factory=Frame)

    def replace_detections(self, dets: list[DetectionRecord]) -> ImageDetections:
        return replace(self, detections=list(dets))


# --------------------------------------------------------------------------------------------
# JSON
# --------------------------------------------------------------------------------------------


def image_to_json(r: ImageDetections) -> dict[str, Any]:
    """One image's entry of a detections file (also the per-image files of a resumable run)."""
    K = r.intrinsics
    return {"width": int(r.width), "height": int(r.height),
            "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
            "frame": {"scale": float(r.frame.scale),
                      "crop": [float(r.frame.crop[0]), float(r.frame.crop[1])]},
            "detections": [d.to_json() for d in r.detections]}


def _field(d: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise ValueError(f"{where}: missing field {key!r}")
    return d[key]


def _floats(v: Any, n: int, where: str, key: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{where}, field {key}: expected {n} numbers, got {v!r}") from None
    if a.shape != (n,):
        raise ValueError(f"{where}, field {key}: expected {n} numbers, got {a.size}")
    return a


def _record_from_json(d: Any, where: str) -> DetectionRecord:
    if not isinstance(d, Mapping):
        raise ValueError(f"{where}: expected an object, got {type(d).__name__}")
    m = _field(d, "mask", where)
    try:
        mh, mw = (int(x) for x in m["size"])
        win = rle_decode(m["counts"], mh, mw)
        origin = (int(m["origin"][0]), int(m["origin"][1]))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{where}, field mask: {e}") from None
    box = _floats(_field(d, "box", where), 4, where, "box")
    pose = _floats(_field(d, "pose", where), 6, where, "pose")
    quat = _floats(_field(d, "quat", where), 4, where, "quat")
    try:
        model_id = int(_field(d, "model_id", where))
        score = float(_field(d, "score", where))
        top = [(int(a), float(b)) for a, b in d.get("top_models", [])]
        area = d.get("area")
        area = None if area is None else float(area)
        ri = d.get("refine") or {}
        info = RefineInfo(ri.get("iou_before"), ri.get("iou_after"),
                          int(ri.get("iterations", 0)), str(ri.get("status", S_DETECTED)),
                          str(ri.get("reason", "")))
        source = d.get("source")
        probs = _mask_probs(d.get("mask_probs"))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: malformed field ({e})") from None
    dims = None
    if d.get("dims") is not None:
        dims = _floats(d["dims"], 3, where, "dims")
        if not np.all(np.isfinite(dims)) or not np.all(dims > 0):
            raise ValueError(f"{where}, field dims: expected 3 positive sizes in metres (width, "
                             f"height, length), got {d['dims']!r}")
    if info.status not in STATUSES:
        raise ValueError(f"{where}, field refine.status: {info.status!r} is not one of "
                         f"{', '.join(STATUSES)}")
    return DetectionRecord(tuple(float(x) for x in box), score, model_id,
                           float(d.get("class_prob", 1.0)), quat, pose, win, origin, top,
                           area, info, None if source is None else int(source), probs, dims)


def _mask_probs(m: Any) -> np.ndarray | None:
    """The optional ``mask_probs`` field: {"size": M, "u8": M * M values 0..255} -> (M, M)."""
    if m is None:
        return None
    M = int(m["size"])
    q = np.asarray(m["u8"], dtype=np.float64)
    if M < 2 or q.shape != (M * M,) or q.min() < 0 or q.max() > 255:
        raise ValueError(f"mask_probs: need size >= 2 and size^2 values in 0..255, got size "
                         f"{M} and {q.size} values")
    return (q / 255.0).reshape(M, M).astype(np.float32)


def image_from_json(im: Any, where: str) -> ImageDetections:
    """Inverse of :func:`image_to_json`; ValueError naming ``where`` (file, image) and field."""
    if not isinstance(im, Mapping):
        raise ValueError(f"{where}: expected an object, got {type(im).__name__}")
    try:
        k = _field(im, "intrinsics", where)
        W, H = int(_field(im, "width", where)), int(_field(im, "height", where))
        K = Intrinsics(float(k["fx"]), float(k["fy"]), float(k["cx"]), float(k["cy"]), W, H)
        fr = im.get("frame") or {}
        frame = Frame(float(fr.get("scale", 1.0)),
                      tuple(float(x) for x in fr.get("crop", (0.0, 0.0))))
        dets = im["detections"]
    except (KeyError, TypeError) as e:
        raise ValueError(f"{where}: malformed entry ({type(e).__name__}: {e})") from None
    if not isinstance(dets, list):
        raise ValueError(f"{where}, field detections: expected a list")
    recs = [_record_from_json(d, f"{where}, detection {j + 1}") for j, d in enumerate(dets)]
    return ImageDetections(W, H, K, recs, frame)


def write_detections(path: str | os.PathLike, results: Mapping[str, ImageDetections],
                     meta: Mapping[str, Any] | None = None) -> Path:
    """Write a detections file atomically (``meta``: what made it, e.g. stage, settings,
    seconds per image)."""
    doc = {"format": DETECTIONS_FORMAT, "version": DETECTIONS_VERSION,
           "mask_threshold": MASK_THRESHOLD, **(dict(meta) if meta else {}),
           "images": {iid: image_to_json(r) for iid, r in results.items()}}
    return fsutil.atomic_write_text(path, json.dumps(doc, separators=(",", ":")) + "\n")


def _load_doc(path: str | os.PathLike) -> tuple[Path, dict[str, Any]]:
    """A detections file's JSON (``path`` or ``path/detections.json``), format and version
    checked, masks not decoded."""
    p = Path(path)
    if p.is_dir():
        p = p / DETECTIONS_NAME
    if not p.is_file():
        raise FileNotFoundError(2, "detections file not found", str(p))
    doc = formats.load_json(p)
    if not isinstance(doc, dict) or doc.get("format") != DETECTIONS_FORMAT:
        raise ValueError(f"{p}: not an nmr6d detections file (field format)")
    if doc.get("version") not in READABLE_VERSIONS:
        raise ValueError(f"{p}: detections version {doc.get('version')!r} is not supported "
                         f"(readable: {', '.join(map(str, READABLE_VERSIONS))})")
    return p, doc


def read_detections_meta(path: str | os.PathLike) -> dict[str, Any]:
    """A detections file's top-level fields other than ``images`` (what made it: stage,
    settings, seconds per image), without decoding its detections."""
    doc = _load_doc(path)[1]
    doc.pop("images", None)
    return doc


def read_detections_doc(path: str | os.PathLike) -> tuple[dict[str, ImageDetections],
                                                          dict[str, Any]]:
    """Load a detections file (or a folder holding ``detections.json``) -> (ImageId ->
    :class:`ImageDetections`, the file's other top-level fields). Reads versions 1 and 2.

    Raises FileNotFoundError naming the file when missing, ValueError naming the file (and the
    image, detection and field) when it is not a valid detections file.
    """
    p, doc = _load_doc(path)
    images = doc.pop("images", {})
    if not isinstance(images, dict):
        raise ValueError(f"{p}, field images: expected an object")
    out = {str(iid): image_from_json(im, f"{p}, image {iid}") for iid, im in images.items()}
    return out, doc


def read_detections(path: str | os.PathLike) -> dict[str, ImageDetections]:
    """ImageId -> :class:`ImageDetections` of a detections file (:func:`read_detections_doc`)."""
    return read_detections_doc(path)[0]


# --------------------------------------------------------------------------------------------
# A stage's outputs
# --------------------------------------------------------------------------------------------


def to_submission(results: Mapping[str, ImageDetections]) -> dict[str, list[CarPose]]:
    """ImageId -> cars (model id, pose, score, area), best first."""
    return {iid: [d.car_pose() for d in r.detections] for iid, r in results.items()}


def with_failed(results: Mapping[str, ImageDetections], order: Sequence[str],
                failed: Mapping[str, str], blank: Callable[[str], ImageDetections]
                ) -> dict[str, ImageDetections]:
    """``results`` in ``order``, a failed image (in ``failed``, id -> reason) as an empty
    prediction ``blank(id)``: a stage's outputs hold every image of its part, so a Kaggle
    submission has every row (the reasons are in the detections file's ``failed``)."""
    return {i: results[i] if i in results else blank(i) for i in order
            if i in results or i in failed}


def write_stage_outputs(out: str | os.PathLike, results: Mapping[str, ImageDetections],
                        meta: Mapping[str, Any] | None = None) -> Path:
    """Write a stage's outputs into the folder ``out``: ``detections.json``, the Kaggle
    ``submission.csv`` and the ApolloScape ``results/<ImageId>.json`` folder (car_id, pose,
    area, score). Returns the detections file's path."""
    o = Path(out)
    o.mkdir(parents=True, exist_ok=True)
    cars = to_submission(results)
    formats.write_submission_csv(o / SUBMISSION_NAME, cars)
    formats.write_apollo_dir(o / APOLLO_NAME, cars)
    return write_detections(o / DETECTIONS_NAME, results, meta)


def outputs_line(results: Mapping[str, ImageDetections], out: str | os.PathLike) -> str:
    """What a stage command prints when it is done: counts and where its outputs are."""
    n = sum(len(r.detections) for r in results.values())
    o = Path(out)
    return (f"{len(results)} images, {n} detections -> {o / DETECTIONS_NAME}, "
            f"{o / SUBMISSION_NAME}, {o / APOLLO_NAME}/")


__all__ = [
    "APOLLO_NAME", "DETECTIONS_NAME", "DETECTIONS_VERSION", "MASK_THRESHOLD", "STATUSES",
    "SUBMISSION_NAME", "TOP_MODELS", "DetectionRecord", "Frame", "ImageDetections",
    "RefineInfo", "image_from_json", "image_to_json", "outputs_line", "quat_to_label_euler",
    "paste_probs", "read_detections", "read_detections_doc", "read_detections_meta",
    "rle_decode",
    "rle_encode", "to_submission",
    "with_failed", "write_detections", "write_stage_outputs",
]
