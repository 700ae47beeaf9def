"""A3DP-Abs (ApolloScape 3D car instance) and A3DP-Rel (Kaggle PKU/Baidu) metrics.

Both follow docs/metrics.md ("A3DP-Abs", "A3DP-Rel") rule for rule; the matching loops are
vectorised over images, area ranges and criteria, so 2,000 images of 12 cars evaluate in well
under a second per metric on one core (``experiments/bench_metrics.py``).

Poses are ``a b c x y z`` (radians, metres, OpenCV camera frame; R = Rz(c) Ry(b) Rx(a)).

A3DP-Abs
--------
* Pair distances: shape similarity ``sim_mat[pred_id, gt_id]``; translation ``|t_p - t_g|`` in
  metres; rotation ``2 acos(|q_p . q_g|)`` in degrees. The acos argument is clipped to [0, 1] by
  default. ``official_acos=True`` uses the official expression ``|1 - |q_p - q_g|^2 / 2|``
  (its quaternion formula, no clip): the argument can exceed 1 by rounding and give NaN, and a
  NaN distance never matches (every comparison with NaN is false, as in the official code). In
  float64 this happens for many pairs of identical rotations written with an angle of +pi vs -pi.
  ``official_float32=True`` also casts the poses to float32 first, as the official code does
  (``np.array(..., dtype=np.float32)``); with that cast the +pi / -pi pairs come out about
  1e-5 degrees apart instead of NaN, and distances within ~1e-6 of a threshold may flip.
* 10 joint criteria c_i: shape >= 0.50 + 0.05 i, translation <= 2.8 - 0.3 i m, rotation
  <= 50 - 5 i deg (inclusive; the values are the official ``np.linspace`` ones).
* Per image and criterion: predictions by score descending (stable), at most 100; for each, the
  best so far is the criterion; walk the unmatched GTs (ignored ones last, stable); a GT replaces
  the best when all three of its distances are at least as good; once the best is an unignored GT
  the walk stops at the first ignored one; the last winner is matched.
  (The released dataset-api code resets the best so far per criterion only, carrying it from one
  prediction to the next; ``official_carryover=True`` reproduces that.)
* COCO accumulation over images sorted by ``ImageId + ".json"`` (the official ``sorted(listdir)``
  order, which decides the order of equal scores across images), 101 recall points, area ranges
  all / small [0, 64^2] / medium [64^2, 192^2] / large [192^2, 1e10] px (bounds inclusive on both
  sides, as the official test ``area < lo or area > hi``), maxDets 1 / 10 / 100.
  Undefined values (no unignored GT in a range, or no image at all) are -1, as the official code.
  Precision is ``TP / (TP + FP + eps)`` as in the official code, so a perfect set of one or two
  cars scores 1 - 1e-16 rather than exactly 1.

A3DP-Rel
--------
* Relative translation ``|t_p - t_g| / |t_g|``; rotation: the angle of q_p^-1 q_g,
  ``2 acos(clip(w))`` degrees folded to ``360 - angle`` above 180.
* 10 pairs: translation < 0.10 - 0.01 i and rotation < 50 - 5 i (strict).
* Per pair and image: predictions by confidence descending (stable); each takes the nearest
  remaining GT by relative translation alone (ties: the first in GT order); TP when both distances
  are under the thresholds (the GT is removed), else FP (the GT stays); no remaining GT -> FP.
* AP_i = :func:`average_precision` (sklearn's ``average_precision_score``) * n_TP / n_GT, 0 when
  no TP; mAP = mean of the 10.

Images present only in the predictions count as images without ground truth (their predictions
are false positives); images only in the ground truth count as all missed.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nmr6d.formats import N_CAR_MODELS, CarPose
from nmr6d.geometry import Intrinsics, euler_to_quat, project

# ----------------------------------------------------------------------------- constants

ABS_SHAPE_THRS = np.linspace(0.5, 0.95, 10)
ABS_ROT_THRS = np.linspace(50.0, 5.0, 10)
ABS_TRANS_THRS = np.linspace(2.8, 0.1, 10)
N_CRITERIA = 10
REC_THRS = np.linspace(0.0, 1.0, 101)
MAX_DETS = (1, 10, 100)
AREA_RANGES: tuple[tuple[str, tuple[float, float]], ...] = (
    ("all", (0.0, 1e5 ** 2)),
    ("small", (0.0, 64.0 ** 2)),
    ("medium", (64.0 ** 2, 192.0 ** 2)),
    ("large", (192.0 ** 2, 1e5 ** 2)),
)
REL_TRANS_THRS = (0.1, 0.09, 0.08, 0.07, 0.06, 0.05, 0.04, 0.03, 0.02, 0.01)
REL_ROT_THRS = (50.0, 45.0, 40.0, 35.0, 30.0, 25.0, 20.0, 15.0, 10.0, 5.0)
_REL_MAX_VAL = 1e10  # the community code's "no GT found" distance (strict <)


def _image_order_key(image_id: str) -> str:
    return image_id + ".json"  # the official evaluator walks sorted(os.listdir(gt_dir))


# ----------------------------------------------------------------------------- distances


def _official_quats(abc: np.ndarray) -> np.ndarray:
    """The official ``euler_angles_to_quaternions`` (w, x, y, z), in abc's dtype, not unit."""
    roll, pitch, yaw = abc[..., 0], abc[..., 1], abc[..., 2]
    cy, sy = np.cos(yaw * 0.5), np.sin(yaw * 0.5)
    cr, sr = np.cos(roll * 0.5), np.sin(roll * 0.5)
    cp, sp = np.cos(pitch * 0.5), np.sin(pitch * 0.5)
    q = np.zeros(abc.shape[:-1] + (4,))  # float64, as np.zeros in the official code
    q[..., 0] = cy * cr * cp + sy * sr * sp
    q[..., 1] = cy * sr * cp - sy * cr * sp
    q[..., 2] = cy * cr * sp + sy * sr * cp
    q[..., 3] = sy * cr * cp - cy * sr * sp
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _abs_rot_from_quats(qp: np.ndarray, qg: np.ndarray, official_acos: bool) -> np.ndarray:
    """(..., P, 4), (..., G, 4) unit quaternions -> (..., P, G) degrees."""
    if official_acos:
        d = qp[..., :, None, :] - qg[..., None, :, :]
        arg = np.abs(1.0 - np.sum(np.square(d), axis=-1) / 2.0)
        with np.errstate(invalid="ignore"):
            return 2.0 * np.arccos(arg) * 180.0 / np.pi
    arg = np.abs(np.einsum("...pk,...gk->...pg", qp, qg))
    return np.degrees(2.0 * np.arccos(np.minimum(arg, 1.0)))


def _abs_quats(abc: np.ndarray, official_acos: bool, official_float32: bool) -> np.ndarray:
    abc = np.asarray(abc, dtype=np.float32 if official_float32 else np.float64)
    if official_acos or official_float32:
        return _official_quats(abc)
    return euler_to_quat(abc)


def abs_rotation_distance(abc_pred: np.ndarray, abc_gt: np.ndarray, *, official_acos: bool = False,
                          official_float32: bool = False) -> np.ndarray:
    """A3DP-Abs rotation distance ``2 acos(|q_p . q_g|)`` in degrees, (P, 3) x (G, 3) -> (P, G).

    Angles are ``a b c`` in radians. By default the acos argument is clipped to 1, so identical
    rotations give 0. ``official_acos=True``: the official formula ``|1 - |q_p - q_g|^2 / 2|``
    with no clip (NaN when rounding pushes it past 1). ``official_float32=True``: cast the angles
    to float32 first, as the official code does (implies the official quaternion formula).
    """
    qp = _abs_quats(np.reshape(abc_pred, (-1, 3)), official_acos, official_float32)
    qg = _abs_quats(np.reshape(abc_gt, (-1, 3)), official_acos, official_float32)
    return _abs_rot_from_quats(qp, qg, official_acos)


def abs_pair_distances(pred_ids: np.ndarray, pred_poses: np.ndarray, gt_ids: np.ndarray,
                       gt_poses: np.ndarray, sim_mat: np.ndarray, *, official_acos: bool = False,
                       official_float32: bool = False
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A3DP-Abs distances of every prediction to every ground truth of one image.

    Args:
        pred_ids, gt_ids: (P,), (G,) car model ids 0..78.
        pred_poses, gt_poses: (P, 6), (G, 6) poses ``a b c x y z`` (radians, metres).
        sim_mat: (79, 79) shape similarity, ``sim_mat[pred_id, gt_id]``.

    Returns:
        (shape similarity, translation distance in metres, rotation distance in degrees),
        each (P, G).
    """
    sim_mat = check_sim_mat(sim_mat)
    pid = np.asarray(pred_ids, dtype=np.int64).reshape(-1)
    gid = np.asarray(gt_ids, dtype=np.int64).reshape(-1)
    dtype = np.float32 if official_float32 else np.float64
    pp = np.asarray(pred_poses, dtype=dtype).reshape(-1, 6)
    gp = np.asarray(gt_poses, dtype=dtype).reshape(-1, 6)
    shape = sim_mat[pid[:, None], gid[None, :]]
    trans = np.linalg.norm(pp[:, None, 3:] - gp[None, :, 3:], axis=-1)
    rot = abs_rotation_distance(pp[:, :3], gp[:, :3], official_acos=official_acos,
                                official_float32=official_float32)
    return shape, trans, rot


def rel_pair_distances(pred_poses: np.ndarray, gt_poses: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """A3DP-Rel distances, (P, 6) x (G, 6) poses -> ((P, G) relative translation, (P, G) deg).

    Relative translation ``|t_p - t_g| / |t_g|`` (inf when ``|t_g| = 0``); rotation the angle of
    q_p^-1 q_g: ``2 acos(clip(w, -1, 1))`` in degrees, folded to ``360 - angle`` above 180.
    """
    pp = np.asarray(pred_poses, dtype=np.float64).reshape(-1, 6)
    gp = np.asarray(gt_poses, dtype=np.float64).reshape(-1, 6)
    return _rel_trans(pp[:, None, 3:], gp[None, :, 3:]), _rel_rot(
        euler_to_quat(pp[:, :3])[:, None, :], euler_to_quat(gp[:, :3])[None, :, :])


def _rel_trans(tp: np.ndarray, tg: np.ndarray) -> np.ndarray:
    d = tp - tg
    diff1 = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2)
    diff0 = np.sqrt(tg[..., 0] ** 2 + tg[..., 1] ** 2 + tg[..., 2] ** 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = diff1 / diff0
    return np.where(np.isnan(out), np.inf, out)


def _rel_rot(qp: np.ndarray, qg: np.ndarray) -> np.ndarray:
    # w of conj(q_p) * q_g is the 4-vector dot product of the unit quaternions
    w = np.clip(np.sum(qp * qg, axis=-1), -1.0, 1.0)
    ang = np.arccos(w) * 360.0 / np.pi
    return np.where(ang > 180.0, 360.0 - ang, ang)


def check_sim_mat(sim_mat: Any) -> np.ndarray:
    """Validate a shape similarity matrix: (79, 79) finite floats; returns it as float64."""
    m = np.asarray(sim_mat, dtype=np.float64)
    if m.shape != (N_CAR_MODELS, N_CAR_MODELS):
        raise ValueError(f"sim_mat must be {N_CAR_MODELS}x{N_CAR_MODELS}, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("sim_mat must hold only finite numbers")
    return m


# ----------------------------------------------------------------------------- Abs matching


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


# ----------------------------------------------------------------------------- results


def _counts(n_images: int, n_gt: int, n_pred: int) -> str:
    def plural(n: int, word: str) -> str:
        return f"{n} {word}{'' if n == 1 else 's'}"

    return f"{plural(n_images, 'image')}, {n_gt} GT, {plural(n_pred, 'prediction')}"


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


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
        lines = [f"A3DP-Abs ({_counts(self.n_images, self.n_gt, self.n_pred)}"
                 + (", official acos" if self.official_acos else "")
                 + (", float32 poses" if self.official_float32 else "")
                 + (", official carry-over" if self.official_carryover else "") + ")",
                 "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols),
                 "| " + " | ".join(_fmt(v) for v in vals) + " |", "",
                 "| " + " | ".join(f"c{i}" for i in range(N_CRITERIA)) + " |",
                 "|" + "---|" * N_CRITERIA,
                 "| " + " | ".join(_fmt(v) for v in self.ap_per_criterion) + " |"]
        return "\n".join(lines)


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
            f"A3DP-Rel ({_counts(self.n_images, self.n_gt, self.n_pred)})",
            "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols),
            "| " + " | ".join(_fmt(v) for v in vals) + " |"])


# ----------------------------------------------------------------------------- Abs evaluation


def _bucket(k: int) -> int:
    return 0 if k == 0 else 1 << (int(k) - 1).bit_length()


_BATCH_ELEMENTS = 1 << 22  # ~4M distance entries per padded batch (32 MB per float64 array)


def _size_groups(n_p: np.ndarray, n_g: np.ndarray, per_image: int) -> list[np.ndarray]:
    """Image indices grouped by padded (predictions, GTs) size, in chunks of bounded memory."""
    groups: dict[tuple[int, int], list[int]] = {}
    for i in range(len(n_p)):
        groups.setdefault((_bucket(n_p[i]), _bucket(n_g[i])), []).append(i)
    out = []
    for (bd, bg), members in groups.items():
        step = max(1, _BATCH_ELEMENTS // max(1, per_image * bd * bg))
        out.extend(np.array(members[k:k + step]) for k in range(0, len(members), step))
    return out


def _mean_defined(x: np.ndarray) -> float:
    x = np.asarray(x)
    ok = x[x > -1]
    return float(np.mean(ok)) if ok.size else -1.0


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
    ids = sorted(set(gt) | set(pred), key=_image_order_key)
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
    for sel in _size_groups(n_p, n_g, A):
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
        qp = _abs_quats(pp[..., :3], official_acos, official_float32)
        qg = _abs_quats(gp[..., :3], official_acos, official_float32)
        Rot = _abs_rot_from_quats(qp, qg, official_acos)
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
        return None if a >= A else _mean_defined(precision[t, :, a, 2])

    def ar(a: int, mi: int = 2) -> float | None:
        return None if a >= A else _mean_defined(recall[:, a, mi])

    return AbsResult(
        ap=_mean_defined(precision[:, :, 0, 2]),
        ap_per_criterion=tuple(_mean_defined(precision[t, :, 0, 2]) for t in range(T)),
        ap_small=ap(slice(None), 1), ap_medium=ap(slice(None), 2), ap_large=ap(slice(None), 3),
        ar_1=_mean_defined(recall[:, 0, 0]), ar_10=_mean_defined(recall[:, 0, 1]),
        ar_100=_mean_defined(recall[:, 0, 2]),
        ar_small=ar(1), ar_medium=ar(2), ar_large=ar(3),
        ar_per_criterion=tuple(_mean_defined(recall[t, 0, 2]) for t in range(T)),
        n_images=n_img, n_gt=n_gt_total, n_pred=n_pred_total,
        official_acos=official_acos, official_float32=official_float32,
        official_carryover=official_carryover, precision=precision, recall=recall,
    )


# ----------------------------------------------------------------------------- Rel evaluation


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
        tp = (dmin < _REL_MAX_VAL) & (dmin < tt) & (rot < tr_) & (d < n_pred)[:, None]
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
    for sel in _size_groups(n_p, n_g, 2):
        n, Dm, Gm = len(sel), int(n_p[sel].max()), int(n_g[sel].max())
        pp = np.zeros((n, Dm, 6))
        gp = np.zeros((n, Gm, 6))
        for r, i in enumerate(sel):
            pp[r, :n_p[i]] = data[i][0]
            gp[r, :n_g[i]] = data[i][2]
        Tr = _rel_trans(pp[:, :, None, 3:], gp[:, None, :, 3:])
        Rot = _rel_rot(euler_to_quat(pp[..., :3])[:, :, None, :],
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


# ----------------------------------------------------------------------------- mesh area


def mesh_area(vertices_pose_frame: np.ndarray, faces: np.ndarray, R: np.ndarray, t: np.ndarray,
              K: Intrinsics) -> int:
    """Pixel area of a posed mesh's silhouette, for predictions that carry no mask area.

    Every triangle is projected (``v_cam = R @ v + t``, ``u = fx X / Z + cx``, corner-origin
    pixels) and filled with its own ``cv2.fillPoly`` call (one call per triangle: a single call
    with many polygons would XOR their overlaps) on a canvas cropped to the projected bounding
    box clipped to the ``K.width x K.height`` image; the filled pixels are counted. Triangles
    with a vertex at ``Z <= 0.1`` m are dropped; back faces are not culled. Vertices use 4
    fractional bits (``shift=4``); a pixel counts when OpenCV's rasteriser covers its centre
    (it also marks the edge pixels of degenerate triangles).

    Args:
        vertices_pose_frame: (N, 3) metres, in the frame the pose labels assume
            (:func:`nmr6d.geometry.stored_to_pose_frame` of the Kaggle stored vertices).
        faces: (M, 3) zero-based vertex indices.
        R, t: (3, 3) rotation and (3,) translation (metres) mapping the mesh into the camera.
        K: intrinsics of the image whose pixels are counted (full resolution for A3DP-Abs).

    Returns:
        Number of silhouette pixels (0 when nothing is in front of the camera or in the image).
    """
    import cv2

    v = np.asarray(vertices_pose_frame, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces index vertices 0..{len(v) - 1}, got {f.min()}..{f.max()}")
    cam = v @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64).reshape(3)
    f = f[np.all(cam[f, 2] > 0.1, axis=1)]
    if f.size == 0:
        return 0
    used = np.unique(f)
    uv = np.zeros((len(v), 2))
    uv[used] = project(cam[used], K)[0]
    # integer pixel columns/rows touched: pixel i spans [i, i + 1) in corner-origin coordinates
    u0 = max(0, int(math.floor(uv[used, 0].min())))
    v0 = max(0, int(math.floor(uv[used, 1].min())))
    u1 = min(int(K.width), int(math.floor(uv[used, 0].max())) + 1)
    v1 = min(int(K.height), int(math.floor(uv[used, 1].max())) + 1)
    if u1 <= u0 or v1 <= v0:
        return 0
    canvas = np.zeros((v1 - v0, u1 - u0), dtype=np.uint8)
    shift = 4
    # cv2's integer pixel x is the pixel centre: x_cv = u - 0.5 - u0
    pts = np.round((uv - np.array([u0 + 0.5, v0 + 0.5])) * (1 << shift))
    lim = float(2 ** 30)
    pts = np.clip(pts, -lim, lim).astype(np.int32)
    tri = pts[f]  # (M, 3, 2)
    for k in range(len(tri)):
        cv2.fillPoly(canvas, [tri[k]], 1, lineType=cv2.LINE_8, shift=shift)
    return int(np.count_nonzero(canvas))


__all__ = [
    "ABS_ROT_THRS", "ABS_SHAPE_THRS", "ABS_TRANS_THRS", "AREA_RANGES", "MAX_DETS", "REC_THRS",
    "REL_ROT_THRS", "REL_TRANS_THRS", "AbsResult", "RelResult", "abs_match_image",
    "abs_pair_distances", "abs_rotation_distance", "average_precision", "check_sim_mat",
    "evaluate_abs", "evaluate_rel", "mesh_area", "rel_match_image", "rel_pair_distances",
]
