"""The studies' figures (cv2, BGR uint8 images): IoU curves, overlays, error distributions.

:func:`plot_curves`: mean hard IoU per iteration, one panel per mask condition, one line per
refiner (each car's history held at its last value after it stops). :func:`plot_overlays`:
for a few cars spread over the range of start IoUs, the given mask (tinted) and the outlines
of the start / GSI / paper SGD / rprop / rprop-with-occlusion poses, one row per condition.
:func:`cdf_plot` (the ablation): cumulative distributions of relative translation errors.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from nmr6d.data import KaggleDataset
from nmr6d.geometry import Intrinsics
from nmr6d.overlay import outline
from nmr6d.study.config import StudyConfig
from nmr6d.study.perturb import given_mask
from nmr6d.study.pipelines import CONDITION_LABEL, Pipeline
from nmr6d.study.records import CarRecord
from nmr6d.synth import render_alone


def _text(img, s, org, scale=0.45, colour=(20, 20, 20), thick=1) -> None:
    cv2.putText(img, s, (int(org[0]), int(org[1])), cv2.FONT_HERSHEY_SIMPLEX, scale, colour,
                thick, cv2.LINE_AA)


def plot_curves(summary: dict, pipes: dict[str, Pipeline], conditions: tuple[str, ...],
                iterations: int) -> np.ndarray:
    """Mean hard IoU per iteration, one panel per mask condition, one line per refiner."""
    pw, ph, ml, mr, mt, mb = 560, 420, 60, 20, 40, 50
    names = [n for n, p in pipes.items() if p.config is not None]
    img = np.full((ph + 130, pw * len(conditions), 3), 255, np.uint8)
    curves = {c: {n: summary[c][n]["convergence"]["mean_iou_per_iteration"]
                  for n in names if summary.get(c, {}).get(n, {}).get("convergence", {})
                  .get("mean_iou_per_iteration")} for c in conditions}
    vals = [v for c in curves.values() for ys in c.values() for v in ys]
    lo = math.floor(min(vals, default=0.0) * 20) / 20
    hi = min(1.0, math.ceil(max(vals, default=1.0) * 20) / 20)
    if hi - lo < 0.1:
        lo = max(0.0, hi - 0.1)
    for ci, cond in enumerate(conditions):
        x0 = ci * pw
        X0, X1, Y0, Y1 = x0 + ml, x0 + pw - mr, mt, ph - mb

        def px(it: float, y: float, X0: int = X0, X1: int = X1, Y0: int = Y0,
               Y1: int = Y1) -> tuple[int, int]:
            fx = it / max(iterations, 1)
            fy = (y - lo) / (hi - lo)
            return int(round(X0 + fx * (X1 - X0))), int(round(Y1 - fy * (Y1 - Y0)))

        nt = int(round((hi - lo) / 0.05))
        for k in range(nt + 1):
            y = lo + 0.05 * k
            _, yy = px(0, y)
            cv2.line(img, (X0, yy), (X1, yy), (225, 225, 225), 1)
            _text(img, f"{y:.2f}", (x0 + 14, yy + 4), 0.4)
        step = max(1, int(math.ceil(iterations / 10)))
        for it in range(0, iterations + 1, step):
            xx, _ = px(it, lo)
            cv2.line(img, (xx, Y0), (xx, Y1), (235, 235, 235), 1)
            _text(img, str(it), (xx - 6, Y1 + 18), 0.4)
        cv2.rectangle(img, (X0, Y0), (X1, Y1), (80, 80, 80), 1)
        _text(img, f"mean hard IoU vs iteration: {CONDITION_LABEL[cond]}", (X0, 25), 0.5)
        _text(img, "iteration", ((X0 + X1) // 2 - 30, Y1 + 38), 0.45)
        for n, ys in curves[cond].items():
            pts = np.array([px(i, y) for i, y in enumerate(ys)], np.int32)
            cv2.polylines(img, [pts], False, pipes[n].colour, 2, cv2.LINE_AA)
            for q in pts:
                cv2.circle(img, tuple(int(a) for a in q), 2, pipes[n].colour, -1, cv2.LINE_AA)
    # legend
    ly = ph + 10
    for k, n in enumerate(names):
        xx = 20 + (k % 3) * 370
        yy = ly + 22 * (k // 3) + 12
        cv2.line(img, (xx, yy - 4), (xx + 30, yy - 4), pipes[n].colour, 3, cv2.LINE_AA)
        _text(img, f"{n}: {pipes[n].label}", (xx + 38, yy), 0.42)
    _text(img, "Each car's per-step hard IoU in its ROI window, held at its last value after it "
               "stops (IoU > 0.95); rprop_occ: occlusion-weighted IoU.",
          (20, ly + 22 * ((len(names) + 2) // 3) + 20), 0.4, (90, 90, 90))
    return img


OVERLAY_SHOW = [("perturbed", (60, 60, 255)), ("gsi", (255, 80, 255)),
                ("sgd", (0, 220, 255)), ("rprop", (60, 230, 60)), ("rprop_occ", (255, 200, 0))]


TILE_H, TILE_W = 220, 300  # px of one car's overlay tile


def _silhouette(v: np.ndarray, f: np.ndarray, R: np.ndarray, t: np.ndarray,
                K: Intrinsics) -> np.ndarray:
    """Hard silhouette (K.height, K.width) bool of one car at (R, t), t metres."""
    return render_alone([(v, f)], (R[None], t[None]), K, crop=False)[0][0]


def _overlay_tile(ds: KaggleDataset, K: Intrinsics, corpus: dict, rec: CarRecord, cond: str,
                  show: list[tuple[str, tuple[int, int, int]]], study: StudyConfig) -> np.ndarray:
    """One car's tile: the image around it, the given mask tinted (and the GT mask's outline
    for degraded masks), one outline per pipeline in ``show``, and its IoUs with the GT mask."""
    rgb = ds.load_image(rec.image_id)
    inst = ds.instance_mask(rec.image_id)
    gtm = inst == rec.car_index + 1
    given = gtm if cond == "gt" else given_mask(gtm, study.seed, rec.image_index,
                                                rec.car_index, study.mask_offset,
                                                study.mask_noise)[0]
    m = corpus[rec.model_id]
    sil = {n: _silhouette(m.pose_vertices(), m.faces, rec.out[cond][n]["R"],
                          rec.out[cond][n]["t"], K) for n, _ in show}
    union = gtm | given
    for s in sil.values():
        union |= s
    ys, xs = np.nonzero(union)
    size = max(xs.max() - xs.min(), ys.max() - ys.min())
    mg = int(4 + 0.1 * size)
    y0, y1 = max(ys.min() - mg, 0), min(ys.max() + mg + 1, K.height)
    x0, x1 = max(xs.min() - mg, 0), min(xs.max() + mg + 1, K.width)
    sc = min((TILE_H - 40) / (y1 - y0), TILE_W / (x1 - x0))
    W_, H_ = max(1, int((x1 - x0) * sc)), max(1, int((y1 - y0) * sc))

    def up(a: np.ndarray) -> np.ndarray:
        return cv2.resize(a[y0:y1, x0:x1].astype(np.uint8), (W_, H_),
                          interpolation=cv2.INTER_NEAREST) > 0

    bgr = cv2.cvtColor(rgb[y0:y1, x0:x1], cv2.COLOR_RGB2BGR)
    bgr = cv2.resize(bgr, (W_, H_), interpolation=cv2.INTER_LINEAR)
    bgr = (bgr * 0.45).astype(np.uint8)
    gm = up(given)
    bgr[gm] = (0.5 * bgr[gm] + 0.5 * np.array([200, 160, 120])).astype(np.uint8)
    if cond != "gt":
        bgr[outline(up(gtm), 1)] = (255, 255, 255)
    for n, col in show:
        bgr[outline(up(sil[n]), 2)] = col
    tile = np.full((TILE_H, TILE_W, 3), 255, np.uint8)
    tile[:H_, :W_] = bgr
    o = rec.out[cond]
    _text(tile, f"{rec.image_id} car {rec.car_index}  z={rec.t_gt[2]:.0f} m",
          (2, TILE_H - 26), 0.38)
    _text(tile, "IoU(GT) " + " ".join(f"{o[n]['iou_gt']:.2f}" for n, _ in show),
          (2, TILE_H - 10), 0.38)
    return tile


def _overlay_legend(width: int, show: list[tuple[str, tuple[int, int, int]]]) -> np.ndarray:
    legend = np.full((30, width, 3), 255, np.uint8)
    _text(legend, "tinted: mask given to the refiner;", (4, 20), 0.45)
    xx = 270
    for n, col in show:
        cv2.line(legend, (xx, 15), (xx + 25, 15), col, 3)
        _text(legend, n, (xx + 30, 20), 0.45)
        xx += 45 + 8 * len(n)
    _text(legend, "(IoU numbers in this order)", (xx + 10, 20), 0.4, (90, 90, 90))
    return legend


def plot_overlays(ds: KaggleDataset, K: Intrinsics, corpus: dict, records: list[CarRecord],
                  conditions: tuple[str, ...], study: StudyConfig,
                  n_cars: int) -> np.ndarray | None:
    """Given mask (tinted) and outlines of the start / GSI / paper SGD / rprop / rprop with
    occlusion poses for a few cars (spread over the range of start IoUs), one row per mask
    condition. ``study``: the seeds and mask degradation. None when no car can be shown."""
    show = [(n, col) for n, col in OVERLAY_SHOW
            if all(n in r.out.get(c, {}) for r in records for c in conditions)]
    cand = [r for r in records if r.mask_px >= 150] if show else []
    if not cand:
        return None
    cand.sort(key=lambda r: (r.out[conditions[0]]["perturbed"]["iou_gt"], r.image_id,
                             r.car_index))
    idx = np.unique(np.linspace(0, len(cand) - 1, min(n_cars, len(cand))).round().astype(int))
    chosen = [cand[i] for i in idx]
    rows = []
    for cond in conditions:
        row = np.concatenate([_overlay_tile(ds, K, corpus, rec, cond, show, study)
                              for rec in chosen], 1)
        head = np.full((24, row.shape[1], 3), 255, np.uint8)
        _text(head, CONDITION_LABEL[cond] + (" (white: GT mask outline)" if cond != "gt" else ""),
              (4, 17), 0.5)
        rows.append(np.concatenate([head, row], 0))
    return np.concatenate([_overlay_legend(rows[0].shape[1], show), *rows], 0)


def cdf_plot(series: dict[str, np.ndarray], title: str, xmax: float = 0.2) -> np.ndarray:
    """Cumulative distributions of relative translation errors, one line per series."""
    W, H, ml, mb, mt = 760, 460, 60, 60, 40
    img = np.full((H + 22 * ((len(series) + 1) // 2) + 10, W, 3), 255, np.uint8)
    X0, X1, Y0, Y1 = ml, W - 20, mt, H - mb
    cv2.rectangle(img, (X0, Y0), (X1, Y1), (80, 80, 80), 1)
    for k in range(5):
        x = X0 + (X1 - X0) * k / 4
        cv2.putText(img, f"{xmax * k / 4:.2f}", (int(x) - 14, Y1 + 18), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (60, 60, 60), 1, cv2.LINE_AA)
        y = Y1 - (Y1 - Y0) * k / 4
        cv2.putText(img, f"{k / 4:.2f}", (14, int(y) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, title, (X0, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "relative translation error |t - t*| / |t*|", (X0 + 180, Y1 + 40),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    rng = np.random.default_rng(0)
    for n, (name, e) in enumerate(series.items()):
        colour = tuple(int(c) for c in rng.integers(30, 220, 3))
        e = np.sort(e)
        if e.size:
            xs = X0 + (X1 - X0) * np.clip(e / xmax, 0, 1)
            ys = Y1 - (Y1 - Y0) * np.arange(1, e.size + 1) / e.size
            cv2.polylines(img, [np.stack([xs, ys], 1).astype(np.int32)], False, colour, 2,
                          cv2.LINE_AA)
        lx, ly = 20 + (n % 2) * 370, H + 10 + 22 * (n // 2)
        cv2.line(img, (lx, ly), (lx + 30, ly), colour, 3)
        cv2.putText(img, name, (lx + 38, ly + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return img
