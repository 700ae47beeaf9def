"""Run the trained detector: ``nmr6d predict --data DIR --ckpt CKPT --out DIR``.

Outputs (in ``--out``)
----------------------
* ``submission.csv``: Kaggle submission (``ImageId,PredictionString`` with ``a b c x y z
  confidence`` per car, :func:`nmr6d.formats.write_submission_csv`): every detection with
  score >= the threshold, best first. The model id is not part of that format.
* ``detections.json`` (:func:`write_detections` / :func:`read_detections`), for the refiner::

    {"format": "nmr6d-detections", "version": 1, "checkpoint": "...", "score_threshold": 0.3,
     "mask_threshold": 0.5,
     "images": {"<ImageId>": {"width": W, "height": H,
                              "intrinsics": {"fx": .., "fy": .., "cx": .., "cy": ..},
                              "detections": [DET, ...]}}}

  with one DET per car, best score first::

    {"box": [u0, v0, u1, v1],   # px, corner-origin, data-image frame (the images of --data)
     "score": s,                # heatmap peak, [0, 1]
     "model_id": m, "class_prob": p,   # sub-class 0..78 and its softmax probability
     "quat": [w, x, y, z],      # unit, w >= 0, of R = Rz(c) Ry(b) Rx(a), camera frame
     "pose": [a, b, c, x, y, z],# radians (|a| <= pi/2 branch) and metres, camera frame
     "mask": {"origin": [u, v], "size": [h, w], "counts": [n0, n1, ...]}}

  The mask is the detector's 28 x 28 box-frame mask pasted into the image at the data-image
  resolution (bilinear at pixel centres, thresholded at 0.5), stored for the window of whole
  pixels covering the box only: ``origin`` = (u, v) of its top-left pixel, ``size`` = (h, w),
  ``counts`` = run lengths of the window flattened ROW-major (unlike COCO's column-major),
  alternating 0s and 1s and starting with 0s (the first run may be 0).

Zero-copy hand-over to Warp: :class:`DetectionBatch` holds a batch of detections as contiguous
torch tensors and :func:`detections_to_warp` returns Warp arrays that are DLPack views of that
memory (:func:`nmr6d.bridge.to_warp`); nothing is copied.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from nmr6d import formats, fsutil
from nmr6d.data import KaggleDataset, load_kaggle
from nmr6d.detector import DualHeadsDetector, net_intrinsics, paste_mask, prepare_image
from nmr6d.formats import CarPose
from nmr6d.geometry import Intrinsics, quat_to_euler
from nmr6d.train import load_detector

DETECTIONS_FORMAT = "nmr6d-detections"
DETECTIONS_VERSION = 1
DETECTIONS_NAME = "detections.json"
SUBMISSION_NAME = "submission.csv"
MASK_THRESHOLD = 0.5

# --------------------------------------------------------------------------------------------
# Records and the RLE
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
    if np.any(c < 0) or int(c.sum()) != h * w:
        raise ValueError(f"RLE runs sum to {int(c.sum())}, expected {h} x {w} = {h * w}")
    vals = (np.arange(len(c)) % 2).astype(bool)
    return np.repeat(vals, c).reshape(h, w)


def _wrap(x: float) -> float:
    return float(math.atan2(math.sin(x), math.cos(x)))


def quat_to_label_euler(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> (a, b, c) radians with |a| <= pi/2 (the labels' branch:
    a small tilt, b the heading in (-pi, pi], c near +-pi)."""
    a, b, c = quat_to_euler(np.asarray(q, dtype=np.float64))
    if abs(a) > math.pi / 2:  # the other Euler triple of the same rotation
        a, b, c = a + math.pi, math.pi - b, c + math.pi
    return np.array([_wrap(a), _wrap(b), _wrap(c)])


@dataclass
class DetectionRecord:
    """One detected car in the data-image frame (see the module docs for units and frames)."""

    box: tuple[float, float, float, float]
    score: float
    model_id: int
    class_prob: float
    quat: np.ndarray
    pose: np.ndarray
    mask_window: np.ndarray = field(repr=False)
    mask_origin: tuple[int, int] = (0, 0)

    def full_mask(self, width: int, height: int) -> np.ndarray:
        """The mask in the whole ``width x height`` image, bool (H, W)."""
        out = np.zeros((int(height), int(width)), dtype=bool)
        u, v = self.mask_origin
        h, w = self.mask_window.shape
        out[v:v + h, u:u + w] = self.mask_window[:max(0, min(h, height - v)),
                                                 :max(0, min(w, width - u))]
        return out

    def car_pose(self) -> CarPose:
        """As a :class:`CarPose` (model id, a b c x y z, score). ``area`` stays None:
        CarPose areas are full-resolution pixels, the mask is at the data-image resolution
        (scale its pixel count by the frame's scale^-2 for A3DP-Abs)."""
        return CarPose(int(self.model_id), np.asarray(self.pose, dtype=np.float64),
                       float(self.score))

    def to_json(self) -> dict[str, Any]:
        h, w = self.mask_window.shape
        return {"box": [float(x) for x in self.box], "score": float(self.score),
                "model_id": int(self.model_id), "class_prob": float(self.class_prob),
                "quat": [float(x) for x in self.quat], "pose": [float(x) for x in self.pose],
                "mask": {"origin": [int(self.mask_origin[0]), int(self.mask_origin[1])],
                         "size": [int(h), int(w)], "counts": rle_encode(self.mask_window)}}


@dataclass
class ImageDetections:
    """Detections of one image: its size (px), intrinsics and the cars (best first)."""

    width: int
    height: int
    intrinsics: Intrinsics
    detections: list[DetectionRecord]


def write_detections(path: str | os.PathLike, results: Mapping[str, ImageDetections],
                     meta: Mapping[str, Any] | None = None) -> None:
    """Write a detections file (format in the module docs) atomically."""
    images = {}
    for iid, r in results.items():
        K = r.intrinsics
        images[iid] = {"width": int(r.width), "height": int(r.height),
                       "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
                       "detections": [d.to_json() for d in r.detections]}
    doc = {"format": DETECTIONS_FORMAT, "version": DETECTIONS_VERSION,
           "mask_threshold": MASK_THRESHOLD, **(dict(meta) if meta else {}), "images": images}
    fsutil.atomic_write_text(path, json.dumps(doc, separators=(",", ":")) + "\n")


def read_detections(path: str | os.PathLike) -> dict[str, ImageDetections]:
    """Load a detections file -> ImageId -> :class:`ImageDetections` (masks decoded).

    Raises FileNotFoundError naming the file when missing, ValueError naming the file (and the
    image / detection) when it is not a valid detections file.
    """
    p = Path(path)
    if p.is_dir():
        p = p / DETECTIONS_NAME
    if not p.is_file():
        raise FileNotFoundError(f"{p}: detections file not found")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{p} line {e.lineno}: invalid JSON ({e.msg})") from None
    if not isinstance(doc, dict) or doc.get("format") != DETECTIONS_FORMAT:
        raise ValueError(f"{p}: not an nmr6d detections file")
    if doc.get("version") != DETECTIONS_VERSION:
        raise ValueError(f"{p}: detections version {doc.get('version')!r} is not supported")
    out: dict[str, ImageDetections] = {}
    for iid, im in doc.get("images", {}).items():
        try:
            k = im["intrinsics"]
            W, H = int(im["width"]), int(im["height"])
            recs = []
            for j, d in enumerate(im["detections"]):
                where = f"{p}, image {iid}, detection {j + 1}"
                m = d["mask"]
                mh, mw = (int(x) for x in m["size"])
                try:
                    win = rle_decode(m["counts"], mh, mw)
                except ValueError as e:
                    raise ValueError(f"{where}, field mask: {e}") from None
                recs.append(DetectionRecord(
                    tuple(float(x) for x in d["box"]), float(d["score"]), int(d["model_id"]),
                    float(d.get("class_prob", 1.0)), np.array(d["quat"], dtype=np.float64),
                    np.array(d["pose"], dtype=np.float64), win,
                    (int(m["origin"][0]), int(m["origin"][1]))))
            out[iid] = ImageDetections(W, H, Intrinsics(float(k["fx"]), float(k["fy"]),
                                                        float(k["cx"]), float(k["cy"]), W, H),
                                       recs)
        except (KeyError, TypeError, IndexError) as e:
            raise ValueError(f"{p}, image {iid}: malformed entry ({type(e).__name__}: {e})"
                             ) from None
    return out


# --------------------------------------------------------------------------------------------
# Zero-copy hand-over to Warp
# --------------------------------------------------------------------------------------------


@dataclass
class DetectionBatch:
    """A batch of detections (of images of one size) as contiguous CPU tensors.

    image_index (N,) int32; boxes (N, 4) float32 px (u0, v0, u1, v1), data-image frame;
    scores (N,) float32; model_ids (N,) int32; quats (N, 4) float32 (w, x, y, z) camera frame;
    t (N, 3) float32 metres, camera frame; masks (N, H, W) uint8 0 / 1 in the data-image frame.
    """

    image_index: torch.Tensor
    boxes: torch.Tensor
    scores: torch.Tensor
    model_ids: torch.Tensor
    quats: torch.Tensor
    t: torch.Tensor
    masks: torch.Tensor

    def __post_init__(self) -> None:
        want = {"image_index": torch.int32, "boxes": torch.float32, "scores": torch.float32,
                "model_ids": torch.int32, "quats": torch.float32, "t": torch.float32,
                "masks": torch.uint8}
        for name, dt in want.items():
            v = getattr(self, name)
            if v.dtype != dt or not v.is_contiguous() or v.device.type != "cpu":
                setattr(self, name, v.detach().to("cpu", dt).contiguous())

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @staticmethod
    def from_records(images: Sequence[ImageDetections]) -> DetectionBatch:
        """Stack the detections of images of one size (masks decoded to full frames)."""
        sizes = {(r.width, r.height) for r in images}
        if len(sizes) > 1:
            raise ValueError(f"a DetectionBatch needs images of one size, got {sorted(sizes)}")
        W, H = sizes.pop() if sizes else (1, 1)
        dets = [(i, d) for i, r in enumerate(images) for d in r.detections]
        n = len(dets)
        masks = torch.zeros((n, H, W), dtype=torch.uint8)
        for k, (_, d) in enumerate(dets):
            masks[k] = torch.from_numpy(d.full_mask(W, H).astype(np.uint8))
        return DetectionBatch(
            torch.tensor([i for i, _ in dets], dtype=torch.int32),
            torch.tensor(np.array([d.box for _, d in dets], np.float32).reshape(n, 4)),
            torch.tensor([d.score for _, d in dets], dtype=torch.float32),
            torch.tensor([d.model_id for _, d in dets], dtype=torch.int32),
            torch.tensor(np.array([d.quat for _, d in dets], np.float32).reshape(n, 4)),
            torch.tensor(np.array([d.pose[3:] for _, d in dets], np.float32).reshape(n, 3)),
            masks)


def detections_to_warp(batch: DetectionBatch) -> dict[str, Any]:
    """Warp views (no copy, :func:`nmr6d.bridge.to_warp`) of a :class:`DetectionBatch`.

    Keys and Warp types: image_index int32 (N,); boxes vec4 (N,) (u0, v0, u1, v1) px; scores
    float32 (N,); model_ids int32 (N,); quats vec4 (N,) in (w, x, y, z) order (NOT ``wp.quat``,
    which is (x, y, z, w)); t vec3 (N,) metres; masks uint8 (N, H, W). The arrays point into the
    batch's tensors: keep the batch alive while they are used.
    """
    import warp as wp

    from nmr6d.bridge import to_warp

    return {"image_index": to_warp(batch.image_index, wp.int32),
            "boxes": to_warp(batch.boxes, wp.vec4), "scores": to_warp(batch.scores, wp.float32),
            "model_ids": to_warp(batch.model_ids, wp.int32),
            "quats": to_warp(batch.quats, wp.vec4), "t": to_warp(batch.t, wp.vec3),
            "masks": to_warp(batch.masks, wp.uint8)}


# --------------------------------------------------------------------------------------------
# Prediction
# --------------------------------------------------------------------------------------------


def predict_image(model: DualHeadsDetector, image: np.ndarray, K: Intrinsics,
                  score_threshold: float | None = None) -> ImageDetections:
    """Detect the cars of one RGB uint8 (H, W, 3) image with intrinsics ``K`` (its own frame)."""
    cfg = model.cfg
    x, tf = prepare_image(image, cfg)
    Kn = net_intrinsics(K, tf)
    Kt = torch.tensor([[Kn.fx, Kn.fy, Kn.cx, Kn.cy]], dtype=torch.float32)
    det = model.detect(x[None], Kt, valid_size=[(tf.width, tf.height)],
                       score_threshold=score_threshold)[0]
    H, W = image.shape[:2]
    boxes = tf.boxes_to_image(det.boxes.double()).numpy()
    recs = []
    for i in range(len(det)):
        win, origin = paste_mask(det.masks[i], boxes[i], W, H, MASK_THRESHOLD)
        q = det.quats[i].double().numpy()
        t = det.t[i].double().numpy()
        recs.append(DetectionRecord(tuple(float(v) for v in boxes[i]), float(det.scores[i]),
                                    int(det.model_ids[i]), float(det.class_probs[i]), q,
                                    np.concatenate([quat_to_label_euler(q), t]),
                                    win.numpy(), origin))
    return ImageDetections(W, H, K.with_size(W, H), recs)


def predict_dataset(model: DualHeadsDetector, ds: KaggleDataset,
                    image_ids: Sequence[str] | None = None, score_threshold: float | None = None,
                    progress: bool = True) -> dict[str, ImageDetections]:
    """:func:`predict_image` over the images of ``ds`` (default all), in data-set order."""
    ids = list(ds.image_ids if image_ids is None else image_ids)
    out = {}
    model.eval()
    for iid in tqdm(ids, desc="predict", unit="img", disable=not progress):
        img = ds.load_image(iid)
        out[iid] = predict_image(model, img, ds.intrinsics((img.shape[1], img.shape[0])),
                                 score_threshold)
    return out


def to_submission(results: Mapping[str, ImageDetections]) -> dict[str, list[CarPose]]:
    """ImageId -> cars (model id, pose, score), best first."""
    return {iid: [d.car_pose() for d in r.detections] for iid, r in results.items()}


def split_ids(ds: KaggleDataset, ckpt: str | os.PathLike, split: str) -> list[str]:
    """The images of ``ds`` in the training run's ``split`` ("val": held out, "train": trained
    on), recomputed from the checkpoint's val_fraction and seed (``KaggleDataset.split``)."""
    from nmr6d.errors import UsageError
    from nmr6d.train import load_checkpoint

    if split not in ("train", "val"):
        raise UsageError(f"--split must be 'train' or 'val', got {split!r}")
    tc = load_checkpoint(ckpt).get("train_config", {})
    vf = float(tc.get("val_fraction", 0.0) or 0.0)
    if vf <= 0:
        raise UsageError(f"--split {split}: {ckpt} was trained without --val-fraction, so it "
                         "has no held-out images")
    train_part, val_part = ds.split(vf, int(tc.get("seed", 0)))
    return list((val_part if split == "val" else train_part).image_ids)


def predict(data: str | os.PathLike, ckpt: str | os.PathLike, out: str | os.PathLike, *,
            part: str = "train", split: str | None = None,
            image_ids: Sequence[str] | None = None, score_threshold: float | None = None,
            progress: bool = True) -> dict[str, ImageDetections]:
    """Load ``ckpt``, detect on ``data`` and write ``out/submission.csv`` and
    ``out/detections.json``; returns the detections. The input scale and crop are the
    checkpoint's (what training used). ``split`` ("val" / "train", train part only): the
    training run's held-out / trained-on images (:func:`split_ids`)."""
    model = load_detector(ckpt)
    ds = load_kaggle(data, part=part)
    if split is not None:
        if part != "train":
            from nmr6d.errors import UsageError

            raise UsageError(f"--split {split} needs --part train (test images are never split)")
        image_ids = split_ids(ds, ckpt, split)
    thr = model.cfg.score_threshold if score_threshold is None else float(score_threshold)
    res = predict_dataset(model, ds, image_ids, thr, progress)
    o = Path(out)
    o.mkdir(parents=True, exist_ok=True)
    formats.write_submission_csv(o / SUBMISSION_NAME, to_submission(res))
    write_detections(o / DETECTIONS_NAME, res, {"checkpoint": os.fspath(ckpt),
                                                "score_threshold": thr})
    return res


def _run(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    res = predict(args.data, args.ckpt, args.out, part=args.part, split=args.split,
                  score_threshold=args.score_threshold, progress=not args.no_progress)
    n = sum(len(r.detections) for r in res.values())
    print(f"{len(res)} images, {n} detections -> {Path(args.out) / SUBMISSION_NAME}, "
          f"{Path(args.out) / DETECTIONS_NAME}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``predict`` sub-command (sets ``func``)."""
    from nmr6d.errors import DefaultsHelpFormatter

    p = subparsers.add_parser(
        "predict", help="detect cars with a trained detector",
        description="Run the dual-heads detector on a Kaggle-format folder; write a Kaggle "
                    "submission CSV and detections.json (boxes, scores, RLE masks, model ids, "
                    "poses) for the refiner. Input scale and crop come from the checkpoint.",
        formatter_class=DefaultsHelpFormatter)
    p.add_argument("--data", required=True, help="Kaggle-format folder")
    p.add_argument("--ckpt", required=True, help="checkpoint file or folder (its last.pt)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--part", choices=("train", "test"), default="train",
                   help="which images: train_images or test_images")
    p.add_argument("--split", choices=("train", "val"), default=None,
                   help="only the training run's held-out (val) or trained-on images "
                        "(default: all)")
    p.add_argument("--score-threshold", type=float, default=None,
                   help="minimum detection score (default: the checkpoint's, 0.3)")
    p.add_argument("--threads", type=int, default=None, help="torch threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
    return p


__all__ = [
    "DETECTIONS_NAME", "SUBMISSION_NAME", "DetectionBatch", "DetectionRecord", "ImageDetections",
    "detections_to_warp", "predict", "predict_dataset", "predict_image", "quat_to_label_euler",
    "read_detections", "register", "rle_decode", "rle_encode", "to_submission",
    "write_detections",
]
