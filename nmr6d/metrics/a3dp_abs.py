"""A3DP-Abs (ApolloScape 3D car instance): greedy matching per image and criterion, COCO
accumulation over the data set, and its result record (see the package docstring for the
rules, docs/metrics.md for the user's view).

Poses are ``a b c x y z`` (radians, metres, OpenCV camera frame); areas are full-resolution
mask pixels.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nmr6d.formats import CarPose
from nmr6d.metrics.common import (
    ABS_ROT_THRS,
    ABS_SHAPE_THRS,
    ABS_TRANS_THRS,
    AREA_RANGES,
    MAX_DETS,
    N_CRITERIA,
    REC_THRS,
    counts_text,
    fmt_value,
    image_order_key,
    mean_defined,
    size_groups,
)
from nmr6d.metrics.distances import abs_quats, abs_rot_from_quats
from nmr6d.metrics.simmat import check_sim_mat


def _abs_match_batch(S: np.ndarray, Tr: np.ndarray, Rot: np.ndarray, gt_ig: np.ndarray,
                     n_pred: np.ndarray, n_gt: np.ndarray,
                     crit: tuple[np.ndarray, np.ndarray, np.ndarray],
                     carryover: bool = False) -> np.ndarray:
    """Greedy A3DP-Abs matching of a padded batch of images.

    Args:
        S, Tr, Rot: (n, D, G) shape similarity, translation and rotation distance; predictions
            already in (stable) score order, ground truths in their original order; padding
            beyond ``n_pred`` / ``n_gt`` is ignored.
        gt_ig: (n, A, G) bool, GT ignored in area range a.
        n_pred, n_gt: (n,) valid counts.
        crit: (T,) shape, translation, rotation thresholds.
        carryover: keep the best-so-far distances from one prediction to the next (the
            dataset-api revision that resets them per criterion only); default: reset to the
            criterion for every prediction (docs/metrics.md).

    Returns:
        (n, A, T, D) int: index (original GT order) of the GT matched by each prediction, or -1.
    """
    n, D, G = S.shape
    A = gt_ig.shape[1]
    cs, ct, cr = (np.asarray(c, dtype=np.float64) for c in crit)
    T = cs.shape[0]
    match = np.full((n, A, T, D), -1, dtype=np.int64)
    if n == 0 or D == 0 or G == 0:
        return match
    pad = np.arange(G)[None, :] >= n_gt[:, None]  # (n, G)
    key = np.where(pad[:, None, :], 2, gt_ig.astype(np.int8))  # unignored, ignored, padding
    order = np.argsort(key, axis=-1, kind="stable")  # (n, A, G) walk order -> original index
    ig_w = np.take_along_axis(gt_ig, order, axis=-1)
    taken = np.broadcast_to(np.take_along_axis(np.broadcast_to(pad[:, None, :], (n, A, G)),
                                               order, axis=-1)[:, :, None, :], (n, A, T, G)).copy()
    sw = np.take_along_axis(np.broadcast_to(S[:, None], (n, A, D, G)), order[:, :, None, :], -1)
    tw = np.take_along_axis(np.broadcast_to(Tr[:, None], (n, A, D, G)), order[:, :, None, :], -1)
    rw = np.take_along_axis(np.broadcast_to(Rot[:, None], (n, A, D, G)), order[:, :, None, :], -1)
    shp = (n, A, T)
    cs_b, ct_b, cr_b = (np.broadcast_to(c, shp) for c in (cs, ct, cr))
    bs, bt, br = np.empty(shp), np.empty(shp), np.empty(shp)
    m = np.empty(shp, dtype=np.int64)
    m_ig = np.empty(shp, dtype=bool)
    ok = np.empty(shp, dtype=bool)
    tmp = np.empty(shp, dtype=bool)
    ii, aa, tt = np.indices(shp)
    bs[...], bt[...], br[...] = cs_b, ct_b, cr_b
    for d in range(int(n_pred.max())):
        if not carryover:
            bs[...], bt[...], br[...] = cs_b, ct_b, cr_b
        m.fill(-1)
        m_ig.fill(False)
        for j in range(G):
            s = sw[:, :, d, j, None]
            np.logical_not(taken[..., j], out=ok)
            ok &= s >= bs
            ok &= tw[:, :, d, j, None] <= bt
            ok &= rw[:, :, d, j, None] <= br
            # once matched to an unignored GT, the walk stops at the first ignored one
            np.greater_equal(m, 0, out=tmp)
            tmp &= ~m_ig
            tmp &= ig_w[:, :, j, None]
            ok &= ~tmp
            if not ok.any():
                continue
            np.copyto(bs, s, where=ok)
            np.copyto(bt, tw[:, :, d, j, None], where=ok)
            np.copyto(br, rw[:, :, d, j, None], where=ok)
            np.copyto(m, j, where=ok)
            np.copyto(m_ig, ig_w[:, :, j, None], where=ok)
        got = (m >= 0) & (d < n_pred)[:, None, None]
        if got.any():
            gi, ga, gt_ = ii[got], aa[got], tt[got]
            mj = m[got]
            taken[gi, ga, gt_, mj] = True
            match[gi, ga, gt_, d] = order[gi, ga, mj]
    return match


def abs_match_image(shape: np.ndarray, trans: np.ndarray, rot: np.ndarray,
                    gt_ignore: np.ndarray | None = None, scores: np.ndarray | None = None,
                    max_dets: int = MAX_DETS[-1], official_carryover: bool = False
                    ) -> np.ndarray:
    """A3DP-Abs matching of one image for the 10 criteria, from its distance matrices.

    Args:
        shape, trans, rot: (P, G) shape similarity, translation (m), rotation (deg).
        gt_ignore: (G,) bool, GTs outside the area range (walked last); default none.
        scores: (P,) prediction scores; default: the rows are already in score order.
        max_dets: keep the first ``max_dets`` predictions in score order (official: 100).
        official_carryover: see :func:`evaluate_abs`.

    Returns:
        (10, P) int: per criterion, the GT index matched by each prediction (input row order),
        -1 for unmatched predictions and for those beyond the top ``max_dets``.
    """
    S = np.asarray(shape, dtype=np.float64)
    P, G = S.shape
    order = (np.arange(P) if scores is None
             else np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable"))[:max_dets]
    ig = np.zeros(G, bool) if gt_ignore is None else np.asarray(gt_ignore, bool).reshape(G)
    mt = _abs_match_batch(S[order][None], np.asarray(trans, np.float64)[order][None],
                          np.asarray(rot, np.float64)[order][None], ig[None, None],
                          np.array([len(order)]), np.array([G]),
                          (ABS_SHAPE_THRS, ABS_TRANS_THRS, ABS_ROT_THRS),
                          official_carryover)[0, 0]
    out = np.full((N_CRITERIA, P), -1, dtype=np.int64)
    out[:, order] = mt
    return out


@dataclass
class AbsResult:
    """A3DP-Abs summary (fractions in [0, 1]; -1 where undefined, None where not computed).

    ``ap``: mean over the 10 criteria and 101 recall points (area all, 100 detections);
    ``ap_per_criterion[i]``: AP at c_i; ``ap_small/medium/large``; ``ar_1/10/100``: recall at
    1 / 10 / 100 detections per image averaged over the criteria; ``ar_small/medium/large``.
    ``precision`` (10, 101, 4, 3) and ``recall`` (10, 4, 3) hold the full official arrays
    (criterion, recall point, area range all/small/medium/large, maxDets 1/10/100).
    """

    ap: float
    ap_per_criterion: tuple[float, ...]
    ap_small: float | None
    ap_medium: float | None
    ap_large: float | None
    ar_1: float
    ar_10: float
    ar_100: float
    ar_small: float | None
    ar_medium: float | None
    ar_large: float | None
    ar_per_criterion: tuple[float, ...]
    n_images: int
    n_gt: int
    n_pred: int
    official_acos: bool = False
    official_float32: bool = False
    official_carryover: bool = False
    precision: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    recall: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)

    @property
    def ap_c0(self) -> float:
        return self.ap_per_criterion[0]

    @property
    def ap_c5(self) -> float:
        return self.ap_per_criterion[5]

    def ap_at(self, i: int) -> float:
        """AP at criterion c_i (i = 0 loosest .. 9 strictest)."""
        return self.ap_per_criterion[i]

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON summary (without the full precision / recall arrays)."""
        return {
            "metric": "A3DP-Abs", "AP": self.ap, "AP_c0": self.ap_c0, "AP_c5": self.ap_c5,
            "AP_small": self.ap_small, "AP_medium": self.ap_medium, "AP_large": self.ap_large,
            "AR_1": self.ar_1, "AR_10": self.ar_10, "AR_100": self.ar_100,
            "AR_small": self.ar_small, "AR_medium": self.ar_medium, "AR_large": self.ar_large,
            "AP_per_criterion": list(self.ap_per_criterion),
            "AR_per_criterion": list(self.ar_per_criterion),
            "criteria": [{"shape": float(s), "trans_m": float(t), "rot_deg": float(r)}
                         for s, t, r in zip(ABS_SHAPE_THRS, ABS_TRANS_THRS, ABS_ROT_THRS,
                                            strict=True)],
            "n_images": self.n_images, "n_gt": self.n_gt, "n_pred": self.n_pred,
            "official_acos": self.official_acos, "official_float32": self.official_float32,
            "official_carryover": self.official_carryover,
        }

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    def table(self) -> str:
        """Markdown table laid out like the paper's Table 3 (plus AP per criterion)."""
        cols = ["mAP", "c0", "c5", "AP^S", "AP^M", "AP^L", "AR^1", "AR^10", "AR^100", "AR^S",
                "AR^M", "AR^L"]
        vals = [self.ap, self.ap_c0, self.ap_c5, self.ap_small, self.ap_medium, self.ap_large,
                self.ar_1, self.ar_10, self.ar_100, self.ar_small, self.ar_medium, self.ar_large]
        lines = [f"A3DP-Abs ({counts_text(self.n_images, self.n_gt, self.n_pred)}"
                 + (", official acos" if self.official_acos else "")
                 + (", float32 poses" if self.official_float32 else "")
                 + (", official carry-over" if self.official_carryover else "") + ")",
                 "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols),
                 "| " + " | ".join(fmt_value(v) for v in vals) + " |", "",
                 "| " + " | ".join(f"c{i}" for i in range(N_CRITERIA)) + " |",
                 "|" + "---|" * N_CRITERIA,
                 "| " + " | ".join(fmt_value(v) for v in self.ap_per_criterion) + " |"]
        return "\n".join(lines)


def _cars_arrays(cars: Sequence[CarPose], what: str, image_id: str, need_ids: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n = len(cars)
    poses = np.empty((n, 6))
    ids = np.zeros(n, dtype=np.int64)
    scores = np.empty(n)
    areas = np.empty(n)
    for k, c in enumerate(cars):
        poses[k] = c.pose
        scores[k] = c.score
        areas[k] = np.nan if c.area is None else c.area
        if need_ids:
            if c.model_id is None:
                raise ValueError(f"A3DP-Abs needs the car model of every {what}: image "
                                 f"{image_id!r}, car {k + 1} has none (Kaggle submission rows "
                                 "carry no model id; use ApolloScape-format predictions)")
            ids[k] = c.model_id
    return poses, ids, scores, areas


def evaluate_abs(gt: Mapping[str, Sequence[CarPose]], pred: Mapping[str, Sequence[CarPose]],
                 sim_mat: np.ndarray, *, official_acos: bool = False,
                 official_float32: bool = False, official_carryover: bool = False,
                 require_area: bool = True) -> AbsResult:
    """A3DP-Abs over a data set (official ApolloScape ``eval_car_instances.py`` semantics).

    Args:
        gt, pred: ImageId -> cars. Both need ``model_id``; ``pred`` scores rank detections.
        sim_mat: (79, 79) shape similarity ``sim_mat[pred_id, gt_id]``.
        official_acos: rotation distance exactly as the official code (no clip; NaN never
            matches); see the module docstring.
        official_float32: cast poses to float32 before the distances, as the official code.
        official_carryover: reproduce ApolloScape dataset-api ``eval_car_instances.py`` as
            released (revision 1b422030), which resets the best-so-far distances per criterion
            and not per prediction, so a later prediction of the same image must be at least as
            close as the previous match to match at all. Default: the reset per prediction of
            docs/metrics.md (also COCO's rule and the paper authors' copy of the evaluator).
        require_area: every car needs ``area`` (px, full resolution) for the small / medium /
            large ranges (:func:`mesh_area` computes one from a mesh). With ``False``, missing
            areas are allowed: the 'all' range counts every car and the S / M / L values are
            ``None``.

    Raises:
        ValueError: a car without model id, a car without area (when required), bad sim_mat.
    """
    sim_mat = check_sim_mat(sim_mat)
    ids = sorted(set(gt) | set(pred), key=image_order_key)
    data = []
    any_missing_area = False
    n_gt_total = n_pred_total = 0
    for image_id in ids:
        g = _cars_arrays(gt.get(image_id, ()), "ground truth", image_id, True)
        p = _cars_arrays(pred.get(image_id, ()), "prediction", image_id, True)
        n_gt_total += len(g[0])
        n_pred_total += len(p[0])
        if len(g[0]) == 0 and len(p[0]) == 0:
            continue  # skipped by the official code
        order = np.argsort(-p[2], kind="stable")[:MAX_DETS[-1]]
        p = tuple(x[order] for x in p)
        if np.isnan(g[3]).any() or np.isnan(p[3]).any():
            if require_area:
                raise ValueError(
                    f"A3DP-Abs needs the mask area (px) of every car for the area ranges: image "
                    f"{image_id!r} has cars without one (compute it with nmr6d.metrics.mesh_area"
                    ", or pass require_area=False to skip AP/AR small/medium/large)")
            any_missing_area = True
        data.append((g, p))
    areas = AREA_RANGES[:1] if any_missing_area else AREA_RANGES
    A, T, M = len(areas), N_CRITERIA, len(MAX_DETS)
    lo = np.array([r[0] for _, r in areas])
    hi = np.array([r[1] for _, r in areas])

    n_img = len(data)
    n_p = np.array([len(p[0]) for _, p in data], dtype=np.int64)
    n_g = np.array([len(g[0]) for g, _ in data], dtype=np.int64)
    offs = np.concatenate([[0], np.cumsum(n_p)])
    N = int(offs[-1])
    flat_score = np.concatenate([p[2] for _, p in data]) if n_img else np.empty(0)
    flat_rank = (np.concatenate([np.arange(k) for k in n_p]) if n_img else np.empty(0, np.int64))
    flat_area = np.concatenate([p[3] for _, p in data]) if n_img else np.empty(0)
    matched = np.zeros((A, T, N), dtype=bool)
    dt_ig = np.zeros((A, T, N), dtype=bool)
    npig = np.zeros(A, dtype=np.int64)

    # group images of similar size, pad, match each group at once
    dtype = np.float32 if official_float32 else np.float64
    for sel in size_groups(n_p, n_g, A):
        Dm, Gm = int(n_p[sel].max()), int(n_g[sel].max())
        n = len(sel)
        pp = np.zeros((n, Dm, 6), dtype=dtype)
        gp = np.zeros((n, Gm, 6), dtype=dtype)
        pid = np.zeros((n, Dm), dtype=np.int64)
        gid = np.zeros((n, Gm), dtype=np.int64)
        ga = np.zeros((n, Gm))
        for r, i in enumerate(sel):
            (gpose, gids, _, garea), (ppose, pids, _, _) = data[i]
            pp[r, :len(ppose)] = ppose
            gp[r, :len(gpose)] = gpose
            pid[r, :len(pids)] = pids
            gid[r, :len(gids)] = gids
            ga[r, :len(garea)] = garea
        gvalid = np.arange(Gm)[None, :] < n_g[sel][:, None]
        g_ig = (ga[:, None, :] < lo[None, :, None]) | (ga[:, None, :] > hi[None, :, None])
        npig += np.sum(~g_ig & gvalid[:, None, :], axis=(0, 2))
        if Dm == 0 or Gm == 0:
            continue
        S = sim_mat[pid[:, :, None], gid[:, None, :]]
        Tr = np.linalg.norm(pp[:, :, None, 3:] - gp[:, None, :, 3:], axis=-1)
        qp = abs_quats(pp[..., :3], official_acos, official_float32)
        qg = abs_quats(gp[..., :3], official_acos, official_float32)
        Rot = abs_rot_from_quats(qp, qg, official_acos)
        mt = _abs_match_batch(S, Tr, Rot, g_ig, n_p[sel], n_g[sel],
                              (ABS_SHAPE_THRS, ABS_TRANS_THRS, ABS_ROT_THRS),
                              official_carryover)
        for r, i in enumerate(sel):
            k = int(n_p[i])
            if k == 0:
                continue
            mm = mt[r, :, :, :k]  # (A, T, k)
            got = mm >= 0
            matched[:, :, offs[i]:offs[i] + k] = got
            gig = np.take_along_axis(np.broadcast_to(g_ig[r][:, None, :], (A, T, Gm)),
                                     np.maximum(mm, 0), axis=-1)
            dt_ig[:, :, offs[i]:offs[i] + k] = got & gig

    # unmatched predictions whose own area lies outside the range are ignored
    p_out = (flat_area[None, :] < lo[:, None]) | (flat_area[None, :] > hi[:, None])  # (A, N)
    dt_ig |= ~matched & p_out[:, None, :]

    precision = -np.ones((T, len(REC_THRS), len(AREA_RANGES), M))
    recall = -np.ones((T, len(AREA_RANGES), M))
    if n_img:
        for mi, md in enumerate(MAX_DETS):
            keep = np.nonzero(flat_rank < md)[0]
            order = keep[np.argsort(-flat_score[keep], kind="mergesort")]
            nd = len(order)
            for a in range(A):
                if npig[a] == 0:
                    continue
                mt_a = matched[a][:, order]
                ig_a = dt_ig[a][:, order]
                tp_sum = np.cumsum(mt_a & ~ig_a, axis=1).astype(np.float64)
                fp_sum = np.cumsum(~mt_a & ~ig_a, axis=1).astype(np.float64)
                if nd == 0:
                    recall[:, a, mi] = 0.0
                    precision[:, :, a, mi] = 0.0
                    continue
                rc = tp_sum / npig[a]
                pr = tp_sum / (fp_sum + tp_sum + np.spacing(1))
                recall[:, a, mi] = rc[:, -1]
                pr = np.maximum.accumulate(pr[:, ::-1], axis=1)[:, ::-1]
                for t in range(T):
                    inds = np.searchsorted(rc[t], REC_THRS, side="left")
                    q = np.zeros(len(REC_THRS))
                    inside = inds < nd
                    q[inside] = pr[t, inds[inside]]
                    precision[t, :, a, mi] = q

    def ap(t: slice | int, a: int) -> float | None:
        return None if a >= A else mean_defined(precision[t, :, a, 2])

    def ar(a: int, mi: int = 2) -> float | None:
        return None if a >= A else mean_defined(recall[:, a, mi])

    return AbsResult(
        ap=mean_defined(precision[:, :, 0, 2]),
        ap_per_criterion=tuple(mean_defined(precision[t, :, 0, 2]) for t in range(T)),
        ap_small=ap(slice(None), 1), ap_medium=ap(slice(None), 2), ap_large=ap(slice(None), 3),
        ar_1=mean_defined(recall[:, 0, 0]), ar_10=mean_defined(recall[:, 0, 1]),
        ar_100=mean_defined(recall[:, 0, 2]),
        ar_small=ar(1), ar_medium=ar(2), ar_large=ar(3),
        ar_per_criterion=tuple(mean_defined(recall[t, 0, 2]) for t in range(T)),
        n_images=n_img, n_gt=n_gt_total, n_pred=n_pred_total,
        official_acos=official_acos, official_float32=official_float32,
        official_carryover=official_carryover, precision=precision, recall=recall,
    )
