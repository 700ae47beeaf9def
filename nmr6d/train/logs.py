"""The training logs in the checkpoint folder: ``weights.csv`` / ``weights.json``, one row per
step (step, epoch, lr, the loss parts, and the Bayesian weights ``w_k = exp(-s_k) =
1 / sigma_k^2`` of shape / rot / trans: :data:`nmr6d.train.config.LOG_FIELDS`), and
``weights.png``, those weights against the step (the paper's Fig. 3).
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from nmr6d import fsutil

from .config import LOG_FIELDS


def write_logs(folder: str | os.PathLike, history: Sequence[dict[str, float]]) -> None:
    """Write ``weights.csv``, ``weights.json`` and ``weights.png`` (atomic) from the history."""
    folder = Path(folder)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(LOG_FIELDS)
    for row in history:
        w.writerow([repr(row[k]) if isinstance(row.get(k), float) else row.get(k, "")
                    for k in LOG_FIELDS])
    fsutil.atomic_write_text(folder / "weights.csv", buf.getvalue(), fsync=False)
    fsutil.atomic_write_text(folder / "weights.json", json.dumps(list(history)) + "\n",
                             fsync=False)
    fsutil.atomic_write_image(folder / "weights.png", plot_weights(history), fsync=False)


def plot_weights(history: Sequence[dict[str, float]], width: int = 720,
                 height: int = 420) -> np.ndarray:
    """BGR uint8 plot of the Bayesian weights 1 / sigma^2 (shape, rot, trans) against the step
    (the paper's Fig. 3), drawn with cv2 (axes, ticks, legend)."""
    import cv2  # here, not at import: the logs module loads with ``train --help``

    img = np.full((height, width, 3), 255, np.uint8)
    L, R, T, B = 60, 20, 30, 45
    cv2.rectangle(img, (L, T), (width - R, height - B), (0, 0, 0), 1)
    cv2.putText(img, "Bayesian loss weights 1/sigma^2", (L, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "step", (width // 2 - 15, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (0, 0, 0), 1, cv2.LINE_AA)
    if not history:
        return img
    steps = np.array([r["step"] for r in history], dtype=np.float64)
    series = [("shape", "w_shape", (200, 60, 30)), ("rot", "w_rot", (40, 40, 210)),
              ("trans", "w_trans", (30, 150, 30))]
    ys = np.array([[r[k] for r in history] for _, k, _ in series], dtype=np.float64)
    x0, x1 = float(steps.min()), float(max(steps.max(), steps.min() + 1))
    y0, y1 = 0.0, float(np.nanmax(ys)) * 1.1 + 1e-9

    def px(s: np.ndarray, v: np.ndarray) -> np.ndarray:
        u = L + (s - x0) / (x1 - x0) * (width - L - R)
        w = height - B - (v - y0) / (y1 - y0) * (height - T - B)
        return np.stack([u, w], -1).round().astype(np.int32)

    for k in range(6):  # ticks
        v = y0 + (y1 - y0) * k / 5
        p = px(np.array([x0]), np.array([v]))[0]
        cv2.line(img, (L - 4, int(p[1])), (L, int(p[1])), (0, 0, 0), 1)
        cv2.putText(img, f"{v:.3g}", (4, int(p[1]) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.38,
                    (0, 0, 0), 1, cv2.LINE_AA)
        s = x0 + (x1 - x0) * k / 5
        q = px(np.array([s]), np.array([y0]))[0]
        cv2.line(img, (int(q[0]), height - B), (int(q[0]), height - B + 4), (0, 0, 0), 1)
        cv2.putText(img, f"{s:.0f}", (int(q[0]) - 12, height - B + 16), cv2.FONT_HERSHEY_SIMPLEX,
                    0.38, (0, 0, 0), 1, cv2.LINE_AA)
    for j, (name, _, col) in enumerate(series):
        pts = px(steps, ys[j])
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, col, 2, cv2.LINE_AA)
        ly = T + 18 + 18 * j
        cv2.line(img, (width - R - 150, ly), (width - R - 120, ly), col, 2)
        cv2.putText(img, f"{name} ({ys[j, -1]:.3g})", (width - R - 115, ly + 4),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return img
