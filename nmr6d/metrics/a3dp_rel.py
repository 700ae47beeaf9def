"""A3DP-Rel (the Kaggle PKU/Baidu community metric): greedy nearest-translation matching per
image and threshold pair, sklearn-style average precision, and its result record.

Poses are ``a b c x y z`` (radians, metres, OpenCV camera frame); shape is not used.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nmr6d.formats import CarPose
from nmr6d.geometry import euler_to_quat
from nmr6d.metrics.common import (
    REL_MAX_VAL,
    REL_ROT_THRS,
    REL_TRANS_THRS,
    counts_text,
    fmt_value,
    size_groups,
)
from nmr6d.metrics.distances import rel_rot, rel_trans


@dataclass
class RelResult:
    """A3DP-Rel summary: ``map`` = mean of ``ap_per_pair`` (pair i: translation < 0.10 - 0.01 i
    relative, rotation < 50 - 5 i degrees); ``n_tp[i]`` true positives of pair i."""

    map: float
    ap_per_pair: tuple[float, ...]
    n_tp: tuple[int, ...]
    n_gt: int
    n_pred: int
    n_images: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "metric": "A3DP-Rel", "mAP": self.map, "AP_per_pair": list(self.ap_per_pair),
            "n_tp": list(self.n_tp), "n_gt": self.n_gt, "n_pred": self.n_pred,
            "n_images": self.n_images,
            "pairs": [{"trans_rel": t, "rot_deg": r}
                      for t, r in zip(REL_TRANS_THRS, REL_ROT_THRS, strict=True)],
        }

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    def table(self) -> str:
        """Markdown table: mAP and the 10 per-pair APs (header: translation / rotation)."""
        cols = ["mAP"] + [f"{t:g}/{r:g}" for t, r in zip(REL_TRANS_THRS, REL_ROT_THRS,
                                                          strict=True)]
        vals = [self.map, *self.ap_per_pair]
        return "\n".join([
            f"A3DP-Rel ({counts_text(self.n_images, self.n_gt, self.n_pred)})",
            "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols),
            "| " + " | ".join(fmt_value(v) for v in vals) + " |"])


def average_precision(flags: np.ndarray, scores: np.ndarray) -> float:
    """Non-interpolated AP, ``sklearn.metrics.average_precision_score`` semantics.

    ``sum_k (R_k - R_(k-1)) P_k`` over the distinct score thresholds in descending order (equal
    scores form one threshold), with ``P_k`` / ``R_k`` the precision / recall of the predictions
    scoring ``>= threshold_k`` and recall taken over the positives in ``flags``. Returns 0.0 when
    ``flags`` holds no positive (sklearn warns there; A3DP-Rel scores such a pair 0 anyway).
    """
    y = np.asarray(flags, dtype=bool).reshape(-1)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if y.shape != s.shape:
        raise ValueError(f"flags and scores differ in length: {y.shape} vs {s.shape}")
    n_pos = int(y.sum())
    if n_pos == 0:
        return 0.0
    order = np.argsort(s, kind="mergesort")[::-1]
    s, y = s[order], y[order]
    last = np.r_[np.nonzero(np.diff(s))[0], s.size - 1]  # last index of each distinct score
    tps = np.cumsum(y)[last].astype(np.float64)
    prec = tps / (last + 1)
    rec = tps / n_pos
    return float(np.sum(np.diff(np.r_[0.0, rec]) * prec))


def _rel_match_batch(Tr: np.ndarray, Rot: np.ndarray, n_pred: np.ndarray, n_gt: np.ndarray,
                     thr_t: np.ndarray, thr_r: np.ndarray) -> np.ndarray:
    """Greedy A3DP-Rel matching of a padded batch: (n, D, G) distances (predictions in
    confidence order) -> (n, T, D) bool TP flags."""
    n, D, G = Tr.shape
    T = len(thr_t)
    flags = np.zeros((n, T, D), dtype=bool)
    if n == 0 or D == 0 or G == 0:
        return flags
    removed = np.broadcast_to((np.arange(G)[None, :] >= n_gt[:, None])[:, None, :],
                              (n, T, G)).copy()
    tt = np.asarray(thr_t, dtype=np.float64)[None, :]
    tr_ = np.asarray(thr_r, dtype=np.float64)[None, :]
    ii, kk = np.indices((n, T))
    for d in range(int(n_pred.max())):
        dist = np.where(removed, np.inf, Tr[:, None, d, :])  # (n, T, G)
        j = np.argmin(dist, axis=-1)  # first minimum: ties go to the earlier GT
        dmin = np.take_along_axis(dist, j[..., None], axis=-1)[..., 0]
        rot = Rot[ii, d, j]
        tp = (dmin < REL_MAX_VAL) & (dmin < tt) & (rot < tr_) & (d < n_pred)[:, None]
        removed[ii[tp], kk[tp], j[tp]] = True
        flags[:, :, d] = tp
    return flags


def rel_match_image(trans_rel: np.ndarray, rot: np.ndarray,
                    scores: np.ndarray | None = None) -> np.ndarray:
    """A3DP-Rel matching of one image for the 10 threshold pairs, from its distance matrices.

    Args:
        trans_rel, rot: (P, G) relative translation and rotation distance (deg).
        scores: (P,) confidences; default: the rows are already in confidence order.

    Returns:
        (10, P) bool TP flags in input row order.
    """
    Tr = np.asarray(trans_rel, dtype=np.float64)
    P, G = Tr.shape
    order = (np.arange(P) if scores is None
             else np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable"))
    fl = _rel_match_batch(np.where(np.isnan(Tr), np.inf, Tr)[order][None],
                          np.asarray(rot, np.float64)[order][None], np.array([P]), np.array([G]),
                          np.array(REL_TRANS_THRS), np.array(REL_ROT_THRS))[0]
    out = np.zeros((len(REL_TRANS_THRS), P), dtype=bool)
    out[:, order] = fl
    return out


def evaluate_rel(gt: Mapping[str, Sequence[CarPose]],
                 pred: Mapping[str, Sequence[CarPose]]) -> RelResult:
    """A3DP-Rel over a data set (Kaggle PKU/Baidu community metric; shape is not used).

    ``n_GT`` counts every ground-truth car (images without predictions count as missed);
    predictions of images without ground truth are false positives. ``score`` is the confidence.
    """
    ids = sorted(set(gt) | set(pred))
    n_gt_total = sum(len(gt.get(i, ())) for i in ids)
    data = []
    for image_id in ids:
        pc, gc = pred.get(image_id, ()), gt.get(image_id, ())
        if not pc:
            continue
        pp = np.array([c.pose for c in pc], dtype=np.float64).reshape(-1, 6)
        ps = np.array([c.score for c in pc], dtype=np.float64)
        order = np.argsort(-ps, kind="stable")
        gp = np.array([c.pose for c in gc], dtype=np.float64).reshape(-1, 6)
        data.append((pp[order], ps[order], gp))
    T = len(REL_TRANS_THRS)
    n_p = np.array([len(d[0]) for d in data], dtype=np.int64)
    n_g = np.array([len(d[2]) for d in data], dtype=np.int64)
    all_flags = [np.zeros((T, 0), dtype=bool)]
    all_scores = [np.zeros(0)]
    for sel in size_groups(n_p, n_g, 2):
        n, Dm, Gm = len(sel), int(n_p[sel].max()), int(n_g[sel].max())
        pp = np.zeros((n, Dm, 6))
        gp = np.zeros((n, Gm, 6))
        for r, i in enumerate(sel):
            pp[r, :n_p[i]] = data[i][0]
            gp[r, :n_g[i]] = data[i][2]
        Tr = rel_trans(pp[:, :, None, 3:], gp[:, None, :, 3:])
        Rot = rel_rot(euler_to_quat(pp[..., :3])[:, :, None, :],
                       euler_to_quat(gp[..., :3])[:, None, :, :]) if Gm else np.zeros((n, Dm, 0))
        fl = _rel_match_batch(Tr, Rot, n_p[sel], n_g[sel], np.array(REL_TRANS_THRS),
                              np.array(REL_ROT_THRS))
        for r, i in enumerate(sel):
            all_flags.append(fl[r, :, :n_p[i]])
            all_scores.append(data[i][1])
    flags = np.concatenate(all_flags, axis=1)
    scores = np.concatenate(all_scores)
    aps, ntps = [], []
    for t in range(T):
        n_tp = int(flags[t].sum())
        ntps.append(n_tp)
        aps.append(average_precision(flags[t], scores) * n_tp / n_gt_total if n_tp else 0.0)
    return RelResult(map=float(np.mean(aps)), ap_per_pair=tuple(float(a) for a in aps),
                     n_tp=tuple(ntps), n_gt=n_gt_total, n_pred=int(scores.size),
                     n_images=len(ids))
