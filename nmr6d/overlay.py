"""Per-image overlays in the manner of the paper's Fig. 5: the image, each detection's mask,
and its mesh outline before (thin, white) and after refinement (thick), the latter coloured by
the strictest A3DP-Rel criterion the refined car meets against its ground truth (red: none;
orange to green: criterion c0 .. c9, i.e. relative translation < 0.10 .. 0.01 and rotation
< 50 .. 5 degrees). Without ground truth the refined outline is cyan.

Poses a b c (radians, R = Rz(c) Ry(b) Rx(a)) x y z (metres, OpenCV camera frame); the image and
the masks share the data-image frame (px, corner origin).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from nmr6d.detections import ImageDetections
from nmr6d.formats import CarPose
from nmr6d.fsutil import atomic_write_image
from nmr6d.metrics import REL_ROT_THRS, REL_TRANS_THRS, rel_pair_distances

NO_CRITERION_BGR = (40, 40, 230)
NO_GT_BGR = (230, 220, 40)
BEFORE_BGR = (235, 235, 235)
MASK_BGR = (200, 120, 40)


def criterion_colour(i: int) -> tuple[int, int, int]:
    """BGR colour of criterion ``i`` (-1: none met, red; 0 .. 9: orange to green)."""
    if i < 0:
        return NO_CRITERION_BGR
    f = i / 9.0
    return (40, int(140 + 100 * f), int(240 * (1 - f) + 40 * f))


def strictest_criteria(pred: Sequence[CarPose], gt: Sequence[CarPose]) -> list[int]:
    """Per prediction, the strictest A3DP-Rel criterion (0 loosest .. 9) it meets against the
    ground-truth car nearest to it by relative translation (-1: none, or no ground truth)."""
    if not pred:
        return []
    if not gt:
        return [-1] * len(pred)
    tr, rot = rel_pair_distances(np.stack([p.pose for p in pred]),
                                 np.stack([g.pose for g in gt]))
    out = []
    for k in range(len(pred)):
        j = int(np.argmin(tr[k]))
        met = [i for i in range(10) if tr[k, j] < REL_TRANS_THRS[i] and rot[k, j] < REL_ROT_THRS[i]]
        out.append(max(met) if met else -1)
    return out


def _silhouettes(im: ImageDetections, models: Mapping[int, object],
                 sized: bool = False) -> list[np.ndarray | None]:
    """Each detection's hard mesh silhouette alone in the image, bool (H, W) (None: no mesh);
    ``sized``: each mesh scaled to the detection's predicted size (``dims``) where it has one,
    as a refine stage with ``mesh_size="dims"`` used it."""
    from nmr6d.geometry import quat_to_matrix
    from nmr6d.render import MeshBatch, ViewSet, hard_rasterize

    keep = [j for j, d in enumerate(im.detections) if d.model_id in models
            and np.all(np.isfinite(d.pose)) and d.pose[5] > 0.1]
    out: list[np.ndarray | None] = [None] * len(im.detections)
    if not keep:
        return out
    views = ViewSet([im.intrinsics] * len(keep))
    meshes = []
    for j in keep:
        d, m = im.detections[j], models[im.detections[j].model_id]
        m = m.scaled_to(d.dims) if sized and d.dims is not None else m
        meshes.append((m.pose_vertices(), m.faces))
    mesh = MeshBatch.pack(meshes)
    R = [quat_to_matrix(im.detections[j].quat) for j in keep]
    t = [im.detections[j].t for j in keep]
    hr = hard_rasterize(mesh, R, t, views, np.arange(len(keep)))
    for k, j in enumerate(keep):
        out[j] = hr.instance[k] == k
    return out


def outline(mask: np.ndarray, width: int = 1) -> np.ndarray:
    """The boundary of a bool mask, bool: its pixels next to the outside, grown outwards by
    ``width`` px (0: the inner one-pixel boundary)."""
    m = mask.astype(np.uint8)
    k = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
    return (cv2.dilate(m, k) > 0) & ~(cv2.erode(m, np.ones((3, 3), np.uint8)) > 0)


def legend_items(labelled: bool) -> list[tuple[tuple[int, int, int], str]]:
    """The legend's (BGR colour, label) rows: what :func:`draw_overlay` paints."""
    after = ([(NO_CRITERION_BGR, "after: no criterion met"),
              (criterion_colour(0), "after: c0 (loosest) met"),
              (criterion_colour(9), "after: c9 (strictest) met")] if labelled else
             [(NO_GT_BGR, "after refinement (no labels)")])
    return [(MASK_BGR, "detector's mask"), (BEFORE_BGR, "mesh before refinement"), *after]


def draw_legend(img: np.ndarray, labelled: bool) -> np.ndarray:
    """Draw the legend in the image's top-left corner (BGR uint8, in place; the top rows of a
    road frame hold sky, no car): a swatch and a label per colour, sized with the image
    (a quarter-scale Kaggle frame, 846 px wide, at scale 1)."""
    H, W = img.shape[:2]
    s = max(W / 846.0, 0.4)
    font, fs, th = cv2.FONT_HERSHEY_SIMPLEX, 0.4 * s, max(1, round(s))
    row, pad, sw = max(int(15 * s), 8), max(int(5 * s), 2), max(int(12 * s), 5)
    items = legend_items(labelled)
    tw = max(cv2.getTextSize(t, font, fs, th)[0][0] for _, t in items)
    x1, y1 = min(W, 2 * pad + sw + pad + tw), min(H, pad + row * len(items) + pad)
    img[:y1, :x1] = (0.3 * img[:y1, :x1]).astype(np.uint8)
    for k, (colour, text) in enumerate(items):
        y = pad + k * row
        cv2.rectangle(img, (pad, y + 2), (pad + sw, y + row - 3), colour, -1)
        cv2.putText(img, text, (2 * pad + sw, y + row - 4), font, fs, (255, 255, 255), th,
                    cv2.LINE_AA)
    return img


def draw_overlay(image_rgb: np.ndarray, before: ImageDetections, after: ImageDetections,
                 models: Mapping[int, object], gt: Sequence[CarPose] | None = None,
                 with_legend: bool = True, sized: bool = False) -> np.ndarray:
    """The overlay (BGR uint8, the image's size) of one image: ``before`` / ``after`` are the
    same detections before and after refinement (same order), ``models`` id -> CarModel;
    ``with_legend``: the colours explained in the top-left corner (:func:`draw_legend`)."""
    img = (0.55 * np.asarray(image_rgb, np.float32)[:, :, ::-1]).astype(np.uint8)
    H, W = img.shape[:2]
    for d in after.detections:  # the detector's masks, translucent
        m = d.full_mask(W, H)
        img[m] = (0.6 * img[m] + 0.4 * np.array(MASK_BGR)).astype(np.uint8)
    crit = (strictest_criteria([d.car_pose() for d in after.detections], gt)
            if gt is not None else [None] * len(after.detections))
    for m in _silhouettes(before, models, sized):
        if m is not None:
            img[outline(m, 0)] = BEFORE_BGR
    for m, c in zip(_silhouettes(after, models, sized), crit, strict=True):
        if m is not None:
            img[outline(m, 1)] = NO_GT_BGR if c is None else criterion_colour(c)
    return draw_legend(img, gt is not None) if with_legend else img


def write_overlays(folder: str | os.PathLike, images: Mapping[str, np.ndarray],
                   before: Mapping[str, ImageDetections], after: Mapping[str, ImageDetections],
                   models: Mapping[int, object],
                   gt: Mapping[str, Sequence[CarPose]] | None = None,
                   sized: bool = False) -> list[Path]:
    """:func:`draw_overlay` for every image id of ``images``, written atomically as
    ``folder/<id>.png``; returns the paths."""
    out = []
    for iid, rgb in images.items():
        ov = draw_overlay(rgb, before[iid], after[iid], models,
                          None if gt is None else gt.get(iid, []), sized=sized)
        out.append(atomic_write_image(Path(folder) / f"{iid}.png", ov, fsync=False))
    return out


def write_stage_overlays(data: str | os.PathLike, before: str | os.PathLike,
                         after: str | os.PathLike, folder: str | os.PathLike,
                         part: str = "train") -> list[Path]:
    """The overlays of a run: the detections of stage folder (or file) ``before`` (e.g. the
    run's predict_0) and ``after`` (refine_0) on the images of ``data`` (its labels, when it has
    them, colour the refined outlines), one image at a time, into ``folder/<ImageId>.png`` with
    the colours drawn in each image's corner and explained in ``folder/legend.txt``; returns
    the image paths."""
    from nmr6d.data import load_kaggle
    from nmr6d.detections import read_detections, read_detections_meta
    from nmr6d.fsutil import atomic_write_text
    from nmr6d.refine.stage import load_models

    ds = load_kaggle(data, part=part)
    b, a = read_detections(before), read_detections(after)
    # the meshes at the size the refine stage used (its config in the file's header)
    sized = (read_detections_meta(after).get("config") or {}).get("mesh_size") == "dims"
    labelled = part == "train" and any(ds.labels.values())
    models = load_models(os.fspath(data))
    paths = []
    for iid in (i for i in ds.image_ids if i in a and i in b):
        gt = {iid: ds.cars(iid)} if labelled else None
        paths += write_overlays(folder, {iid: ds.load_image(iid)}, b, a, models, gt, sized)
    atomic_write_text(Path(folder) / "legend.txt", legend() + "\n")
    return paths


def legend() -> str:
    """One line saying what the colours mean."""
    return ("white: mesh before refinement; thick: after, red = no A3DP-Rel criterion met, "
            "orange -> green = criterion c0 -> c9 met; blue fill: the detector's mask")


__all__ = ["criterion_colour", "draw_legend", "draw_overlay", "legend", "legend_items",
           "outline", "strictest_criteria", "write_overlays", "write_stage_overlays"]
