"""A3DP-Abs / A3DP-Rel: hand-computed cases for every rule, loop references, the eval CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from nmr6d import evaluate
from nmr6d.formats import CarPose, write_apollo_dir, write_submission_csv, write_train_csv
from nmr6d.geometry import Intrinsics
from nmr6d.metrics import (
    ABS_ROT_THRS,
    ABS_SHAPE_THRS,
    ABS_TRANS_THRS,
    REC_THRS,
    REL_ROT_THRS,
    REL_TRANS_THRS,
    abs_match_image,
    abs_pair_distances,
    abs_rotation_distance,
    average_precision,
    evaluate_abs,
    evaluate_rel,
    mesh_area,
    rel_match_image,
    rel_pair_distances,
)

SIM = np.full((79, 79), 0.6)
np.fill_diagonal(SIM, 1.0)
BASE = np.array([0.2, 0.1, -3.1, 1.0, 5.0, 20.0])
AREA_S, AREA_M, AREA_L = 1000.0, 10000.0, 50000.0


def car(mid: int | None = 2, dx: float = 0.0, score: float = 1.0, area: float | None = AREA_M,
        pose: np.ndarray | None = None) -> CarPose:
    p = BASE.copy() if pose is None else np.asarray(pose, dtype=np.float64).copy()
    p[3] += dx
    return CarPose(mid, p, score, area)


ONE = pytest.approx(1.0, abs=1e-12)  # precision is TP / (TP + FP + eps), as the official code


# ----------------------------------------------------------------------------- loop references


def reference_abs(gt, pred, sim_mat, official_acos=False, official_float32=False,
                  carryover=False):
    """Straight loop transcription of docs/metrics.md "A3DP-Abs" (per image, per area, per
    criterion), used to cross-check the vectorised implementation on random data."""
    areas = [(0.0, 1e10), (0.0, 64.0 ** 2), (64.0 ** 2, 192.0 ** 2), (192.0 ** 2, 1e10)]
    T = 10
    ids = sorted(set(gt) | set(pred), key=lambda s: s + ".json")
    evals = {}  # (area index, image) -> record
    for image in ids:
        g = list(gt.get(image, []))
        d = list(pred.get(image, []))
        if not g and not d:
            continue
        d_order = sorted(range(len(d)), key=lambda k: -d[k].score)[:100]
        d = [d[k] for k in d_order]
        if g and d:
            S, Tr, Ro = abs_pair_distances([c.model_id for c in d], [c.pose for c in d],
                                           [c.model_id for c in g], [c.pose for c in g],
                                           sim_mat, official_acos=official_acos,
                                           official_float32=official_float32)
        for ai, (lo, hi) in enumerate(areas):
            gig = [c.area < lo or c.area > hi for c in g]
            walk = sorted(range(len(g)), key=lambda k: gig[k])
            dtm = np.zeros((T, len(d)), bool)
            dtig = np.zeros((T, len(d)), bool)
            for t in range(T):
                used = set()
                best = (ABS_SHAPE_THRS[t], ABS_TRANS_THRS[t], ABS_ROT_THRS[t])
                for di in range(len(d)):
                    if not carryover:
                        best = (ABS_SHAPE_THRS[t], ABS_TRANS_THRS[t], ABS_ROT_THRS[t])
                    m = -1
                    for gi in walk:
                        if gi in used:
                            continue
                        if m > -1 and not gig[m] and gig[gi]:
                            break
                        s, tr, ro = S[di, gi], Tr[di, gi], Ro[di, gi]
                        if s >= best[0] and tr <= best[1] and ro <= best[2]:
                            best = (s, tr, ro)
                            m = gi
                    if m == -1:
                        continue
                    used.add(m)
                    dtm[t, di] = True
                    dtig[t, di] = gig[m]
            for t in range(T):
                for di in range(len(d)):
                    if not dtm[t, di] and (d[di].area < lo or d[di].area > hi):
                        dtig[t, di] = True
            evals[ai, image] = ([c.score for c in d], dtm, dtig, gig)
    prec = -np.ones((T, 101, 4, 3))
    rec = -np.ones((T, 4, 3))
    for ai in range(4):
        for mi, md in enumerate((1, 10, 100)):
            E = [evals[ai, i] for i in ids if (ai, i) in evals]
            if not E:
                continue
            scores = np.concatenate([np.array(e[0][:md], float) for e in E])
            order = np.argsort(-scores, kind="mergesort")
            dtm = np.concatenate([e[1][:, :md] for e in E], axis=1)[:, order]
            dtig = np.concatenate([e[2][:, :md] for e in E], axis=1)[:, order]
            npig = sum(sum(1 for x in e[3] if not x) for e in E)
            if npig == 0:
                continue
            for t in range(T):
                tp = np.cumsum(dtm[t] & ~dtig[t]).astype(float)
                fp = np.cumsum(~dtm[t] & ~dtig[t]).astype(float)
                nd = len(tp)
                rc = tp / npig
                pr = list(tp / (fp + tp + np.spacing(1)))
                rec[t, ai, mi] = rc[-1] if nd else 0
                for i in range(nd - 1, 0, -1):
                    if pr[i] > pr[i - 1]:
                        pr[i - 1] = pr[i]
                q = np.zeros(101)
                for ri, r in enumerate(REC_THRS):
                    k = int(np.searchsorted(rc, r, side="left"))
                    if k >= nd:
                        break
                    q[ri] = pr[k]
                prec[t, :, ai, mi] = q
    return prec, rec


def reference_rel(gt, pred):
    """Loop transcription of docs/metrics.md "A3DP-Rel"."""
    n_gt = sum(len(v) for v in gt.values())
    aps = []
    for t in range(10):
        flags, scores = [], []
        for image in pred:
            remaining = list(gt.get(image, []))
            for p in sorted(pred[image], key=lambda c: -c.score):
                best, bi = 1e10, -1
                for k, g in enumerate(remaining):
                    dt = math.sqrt(sum((p.pose[3 + i] - g.pose[3 + i]) ** 2 for i in range(3)))
                    dist = dt / math.sqrt(sum(g.pose[3 + i] ** 2 for i in range(3)))
                    if dist < best:
                        best, bi = dist, k
                ok = False
                if bi >= 0:
                    _, rot = rel_pair_distances(p.pose[None], remaining[bi].pose[None])
                    ok = best < REL_TRANS_THRS[t] and rot[0, 0] < REL_ROT_THRS[t]
                if ok:
                    remaining.pop(bi)
                flags.append(ok)
                scores.append(p.score)
        n_tp = sum(flags)
        aps.append(brute_force_ap(flags, scores) * n_tp / n_gt if n_tp else 0.0)
    return aps


def brute_force_ap(flags, scores) -> float:
    """AP by definition: loop over the distinct thresholds, highest first."""
    flags = np.asarray(flags, bool)
    scores = np.asarray(scores, float)
    total = flags.sum()
    ap, r_prev = 0.0, 0.0
    for thr in sorted(set(scores.tolist()), reverse=True):
        sel = scores >= thr
        tp = flags[sel].sum()
        p, r = tp / sel.sum(), tp / total
        ap += (r - r_prev) * p
        r_prev = r
    return ap


# ----------------------------------------------------------------------------- constants


def test_thresholds_are_the_official_values():
    assert ABS_SHAPE_THRS[0] == 0.5 and ABS_SHAPE_THRS[-1] == 0.95 and len(ABS_SHAPE_THRS) == 10
    assert ABS_TRANS_THRS[0] == 2.8 and ABS_TRANS_THRS[-1] == pytest.approx(0.1)
    assert np.allclose(np.diff(ABS_TRANS_THRS), -0.3)
    assert list(ABS_ROT_THRS) == [50, 45, 40, 35, 30, 25, 20, 15, 10, 5]
    assert REL_TRANS_THRS == (0.1, 0.09, 0.08, 0.07, 0.06, 0.05, 0.04, 0.03, 0.02, 0.01)
    assert REL_ROT_THRS == (50, 45, 40, 35, 30, 25, 20, 15, 10, 5)
    assert len(REC_THRS) == 101 and REC_THRS[1] == 0.01


# ----------------------------------------------------------------------------- Abs: distances


def test_abs_distances_hand_values():
    g = BASE.copy()
    p = BASE.copy()
    p[3:] += [0.3, 0.4, 0.0]  # 0.5 m
    p[1] += math.radians(20)  # 20 deg about y
    S, Tr, Ro = abs_pair_distances([3], [p], [7], [g], SIM)
    assert S[0, 0] == 0.6 and Tr[0, 0] == pytest.approx(0.5)
    assert Ro[0, 0] == pytest.approx(20.0, abs=1e-9)
    sim = SIM.copy()
    sim[3, 7], sim[7, 3] = 0.9, 0.1  # sim_mat[pred_id, gt_id]
    assert abs_pair_distances([3], [p], [7], [g], sim)[0][0, 0] == 0.9


def test_abs_inclusive_thresholds_exactly_at_the_limit():
    # shape exactly 0.5, translation exactly 2.8 m, rotation exactly 50 deg: c0 (inclusive)
    m = abs_match_image([[0.5]], [[2.8]], [[50.0]])
    assert m[0, 0] == 0 and np.all(m[1:, 0] == -1)
    assert abs_match_image([[0.4999]], [[2.8]], [[50.0]])[0, 0] == -1
    assert abs_match_image([[0.5]], [[2.8000001]], [[50.0]])[0, 0] == -1
    assert abs_match_image([[0.5]], [[2.8]], [[50.000001]])[0, 0] == -1
    # through real poses: a translation distance of exactly 2.8 m
    p = car(dx=2.8)
    assert abs_pair_distances([2], [p.pose - [0, 0, 0, BASE[3], 0, 0]], [2],
                              [BASE - [0, 0, 0, BASE[3], 0, 0]], SIM)[1][0, 0] == 2.8
    gt = {"a": [CarPose(2, [0.2, 0.1, -3.1, 0.0, 5, 20], 1, AREA_M)]}
    pr = {"a": [CarPose(2, [0.2, 0.1, -3.1, 2.8, 5, 20], 0.5, AREA_M)]}
    r = evaluate_abs(gt, pr, SIM)
    assert r.ap_per_criterion[0] == ONE and r.ap_per_criterion[1] == 0.0
    assert r.ap == pytest.approx(0.1)


def test_abs_walk_replaces_only_when_all_three_are_at_least_as_good():
    # GT0 (0.5 m, 10 deg) then GT1 (0.1 m, 20 deg): GT1 is not better in all three -> GT0
    shape = [[1.0, 1.0]]
    assert abs_match_image(shape, [[0.5, 0.1]], [[10.0, 20.0]])[0, 0] == 0
    # reversed order: GT1 first, GT0 not better in all three -> stays GT1 (index 0 now)
    assert abs_match_image(shape, [[0.1, 0.5]], [[20.0, 10.0]])[0, 0] == 0
    # a GT better in all three replaces the first one
    assert abs_match_image(shape, [[0.5, 0.1]], [[20.0, 10.0]])[0, 0] == 1
    # shape counts too: equal translation/rotation but lower shape similarity does not replace
    assert abs_match_image([[0.9, 0.8]], [[0.1, 0.1]], [[5.0, 5.0]])[0, 0] == 0


def test_abs_ties_in_distance_the_last_winner_is_matched():
    # two identical GTs: the second replaces the first ("at least as good"); the next prediction
    # then takes the first
    m = abs_match_image([[1.0, 1.0], [1.0, 1.0]], [[0.05, 0.05], [0.05, 0.05]],
                        [[3.0, 3.0], [3.0, 3.0]])
    assert list(m[:, 0]) == [1] * 10 and list(m[:, 1]) == [0] * 10


def test_abs_ties_in_score_keep_input_order_and_top_cut():
    # equal scores: stable order, so the first listed prediction takes the single GT
    m = abs_match_image([[1.0], [1.0]], [[0.5], [0.1]], [[1.0], [1.0]], scores=[0.7, 0.7])
    assert m[0, 0] == 0 and m[0, 1] == -1
    m = abs_match_image([[1.0], [1.0]], [[0.5], [0.1]], [[1.0], [1.0]], scores=[0.6, 0.7])
    assert m[0, 1] == 0 and m[0, 0] == -1
    m = abs_match_image([[1.0], [1.0]], [[0.5], [0.1]], [[1.0], [1.0]], scores=[0.6, 0.7],
                        max_dets=1)
    assert m[0, 1] == 0 and m[0, 0] == -1  # second prediction is cut, not unmatched-as-FP


def test_abs_ignored_gts_are_walked_last_and_stop_the_walk():
    shape = [[1.0, 1.0]]
    # GT0 ignored and better, GT1 unignored: GT1 walked first, the walk stops at GT0
    m = abs_match_image(shape, [[0.1, 0.5]], [[1.0, 5.0]], gt_ignore=[True, False])
    assert m[0, 0] == 1
    # without the ignore flag GT0 comes first and GT1 (worse) does not replace it
    assert abs_match_image(shape, [[0.1, 0.5]], [[1.0, 5.0]])[0, 0] == 0
    # an ignored GT is still matched when no unignored one satisfies the criterion
    m = abs_match_image(shape, [[0.1, 9.0]], [[1.0, 5.0]], gt_ignore=[True, False])
    assert m[0, 0] == 0
    # unignored GT worse than the criterion never blocks: ignored one better in all -> ignored
    m = abs_match_image([[1.0, 0.4]], [[0.1, 0.1]], [[1.0, 1.0]], gt_ignore=[True, False])
    assert m[0, 0] == 0


def test_abs_official_carryover_of_the_best_distances():
    # P0 matches GT0 at 1.0 m; P1 is 1.5 m from GT1: a match after a reset to the criterion,
    # none when the official release carries P0's distances over
    shape, trans, rot = [[1.0, 1.0], [1.0, 1.0]], [[1.0, 9.0], [9.0, 1.5]], [[4.0, 4.0]] * 2
    assert list(abs_match_image(shape, trans, rot)[0]) == [0, 1]
    assert list(abs_match_image(shape, trans, rot, official_carryover=True)[0]) == [0, -1]
    # at least as close as the previous match: matched
    trans2 = [[1.0, 9.0], [9.0, 1.0]]
    assert list(abs_match_image(shape, trans2, rot, official_carryover=True)[0]) == [0, 1]
    gt = {"a": [car(2), car(2, dx=10.0)]}
    pr = {"a": [car(2, dx=1.0, score=0.9), car(2, dx=11.5, score=0.8)]}
    assert evaluate_abs(gt, pr, SIM).ar_per_criterion[0] == 1.0
    r = evaluate_abs(gt, pr, SIM, official_carryover=True)
    assert r.ar_per_criterion[0] == 0.5 and r.official_carryover


def test_abs_nan_distance_never_matches():
    m = abs_match_image([[1.0, 1.0]], [[0.1, 0.2]], [[np.nan, 3.0]])
    assert m[0, 0] == 1
    assert np.all(abs_match_image([[1.0]], [[0.1]], [[np.nan]]) == -1)


# ----------------------------------------------------------------------------- Abs: data sets


def test_abs_perfect_is_one_and_empty_is_zero():
    gt = {f"im{i}": [car(2, dx=3.0 * k, area=a) for k, a in enumerate((AREA_S, AREA_M, AREA_L))]
          for i in range(4)}
    perfect = {i: [CarPose(c.model_id, c.pose, 0.9, c.area) for c in cs] for i, cs in gt.items()}
    r = evaluate_abs(gt, perfect, SIM)
    assert r.ap == ONE and r.ap_c0 == ONE and r.ap_c5 == ONE
    assert r.ap_small == ONE and r.ap_medium == ONE and r.ap_large == ONE
    assert r.ar_100 == 1.0 and r.ar_10 == 1.0 and r.ar_1 == pytest.approx(1 / 3)
    e = evaluate_abs(gt, {}, SIM)
    assert e.ap == 0.0 and e.ar_100 == 0.0 and e.ap_large == 0.0
    assert evaluate_abs({}, {}, SIM).ap == -1.0  # nothing to evaluate: official -1


def test_abs_duplicates_and_false_positives():
    gt = {"a": [car(2)]}
    # the duplicate has a lower score: TP then FP; precision at every recall point is 1
    r = evaluate_abs(gt, {"a": [car(2, score=0.9), car(2, score=0.8)]}, SIM)
    assert r.ap == ONE
    # a false positive scored higher than the TP: precision 1/2 at every recall point
    r = evaluate_abs(gt, {"a": [car(2, dx=10, score=0.9), car(2, score=0.8)]}, SIM)
    assert r.ap == pytest.approx(0.5, abs=1e-12)
    # predictions in an image without ground truth are false positives too
    r = evaluate_abs(gt, {"a": [car(2, score=0.8)], "b": [car(2, score=0.9)]}, SIM)
    assert r.ap == pytest.approx(0.5, abs=1e-12) and r.n_images == 2
    # an image with ground truth but no prediction: all missed (recall 1/2)
    r = evaluate_abs({"a": [car(2)], "b": [car(2)]}, {"a": [car(2, score=0.8)]}, SIM)
    assert r.ap == pytest.approx(51 / 101) and r.ar_100 == 0.5
    # an image with neither is skipped
    r2 = evaluate_abs({"a": [car(2)], "b": [car(2)], "c": []}, {"a": [car(2, score=0.8)],
                                                               "c": []}, SIM)
    assert r2.ap == r.ap and r2.n_images == 2


def test_abs_top_100_cut():
    gt = {"a": [car(2)]}
    fps = [car(2, dx=10.0 + k, score=0.9) for k in range(100)]
    r = evaluate_abs(gt, {"a": fps + [car(2, score=0.1)]}, SIM)
    assert r.ap == 0.0 and r.ar_100 == 0.0 and r.n_pred == 101
    r = evaluate_abs(gt, {"a": fps[:99] + [car(2, score=0.1)]}, SIM)
    assert r.ar_100 == 1.0 and r.ar_10 == 0.0
    assert r.ap == pytest.approx(0.01)  # precision 1/100 at every recall point


def test_abs_area_ranges_hand_computed():
    gt = {"a": [car(2, dx=0.0, area=AREA_L), car(2, dx=10.0, area=AREA_S)]}
    pr = {"a": [
        car(2, dx=0.0, score=0.9, area=AREA_L),    # P1 -> large GT
        car(2, dx=30.0, score=0.85, area=AREA_S),  # P2 FP, small
        car(2, dx=10.0, score=0.8, area=AREA_S),   # P3 -> small GT
        car(2, dx=50.0, score=0.7, area=AREA_L),   # P4 FP, large
    ]}
    r = evaluate_abs(gt, pr, SIM)
    # all: TP FP TP FP -> recall [.5 .5 1 1], precision (monotone) [1 2/3 2/3 .5]
    assert r.ap == pytest.approx((51 * 1 + 50 * (2 / 3)) / 101)
    # small: P1 matched to an ignored GT (ignored), P2 FP, P3 TP, P4 unmatched large (ignored)
    # -> sequence ig FP TP ig: recall [0 0 1 1], precision [0 0 .5 .5] -> .5 everywhere
    assert r.ap_small == pytest.approx(0.5, abs=1e-12) and r.ar_small == 1.0
    # large: P1 TP, P2 ignored (small, unmatched), P3 matched to ignored, P4 FP -> 1.0
    assert r.ap_large == ONE and r.ar_large == 1.0
    # medium: both GTs ignored -> no unignored GT: -1 as the official code
    assert r.ap_medium == -1.0 and r.ar_medium == -1.0
    # area bounds are inclusive on both sides: 64^2 is both small and medium
    g = {"a": [car(2, area=64.0 ** 2)]}
    r = evaluate_abs(g, {"a": [car(2, score=0.5, area=64.0 ** 2)]}, SIM)
    assert r.ap_small == ONE and r.ap_medium == ONE and r.ap_large == -1.0


def test_abs_missing_areas():
    gt = {"a": [car(2, area=None)]}
    pr = {"a": [car(2, score=0.5, area=None)]}
    with pytest.raises(ValueError, match="area"):
        evaluate_abs(gt, pr, SIM)
    r = evaluate_abs(gt, pr, SIM, require_area=False)
    assert r.ap == ONE and r.ap_small is None and r.ar_large is None
    assert "n/a" in r.table()
    with pytest.raises(ValueError, match="model"):
        evaluate_abs(gt, {"a": [car(None, score=0.5)]}, SIM)


def _pi_pose_with_official_nan() -> np.ndarray:
    """A pose whose +pi / -pi twin gives NaN in the official (float64, unclipped) formula."""
    for a in np.linspace(0.10, 0.30, 41):
        for b in np.linspace(-1.0, 1.0, 41):
            p = np.array([[a, b, np.pi]])
            q = np.array([[a, b, -np.pi]])
            if np.isnan(abs_rotation_distance(p, q, official_acos=True)[0, 0]):
                return np.array([a, b, np.pi, 2.0, 6.0, 30.0])
    raise AssertionError("no pose gives NaN")


def test_abs_plus_minus_pi_clipped_matches_official_acos_does_not():
    pose = _pi_pose_with_official_nan()
    twin = pose.copy()
    twin[2] = -np.pi
    d = abs_rotation_distance(pose[None, :3], twin[None, :3])[0, 0]
    assert d == pytest.approx(0.0, abs=1e-5)
    assert np.isnan(abs_rotation_distance(pose[None, :3], twin[None, :3], official_acos=True))
    gt = {"a": [CarPose(2, pose, 1.0, AREA_M)]}
    pr = {"a": [CarPose(2, twin, 0.5, AREA_M)]}
    assert evaluate_abs(gt, pr, SIM).ap == ONE
    r = evaluate_abs(gt, pr, SIM, official_acos=True)
    assert r.ap == 0.0 and r.ar_100 == 0.0 and r.official_acos
    # the heading b = +pi vs -pi as well
    gb = np.array([0.2, np.pi, -3.0, 2.0, 6.0, 30.0])
    pb = gb.copy()
    pb[1] = -np.pi
    assert abs_rotation_distance(gb[None, :3], pb[None, :3])[0, 0] == pytest.approx(0, abs=1e-5)
    # with the official float32 cast the two come out ~1e-5 deg apart, not NaN
    d32 = abs_rotation_distance(pose[None, :3], twin[None, :3], official_acos=True,
                                official_float32=True)[0, 0]
    assert np.isfinite(d32) and d32 < 1e-3
    assert evaluate_abs(gt, pr, SIM, official_acos=True, official_float32=True).ap == ONE


def test_abs_invariant_to_image_order_with_score_ties_across_images():
    gt = {"b": [car(2)], "a": [car(2)]}
    pr = {"b": [car(2, dx=10, score=0.5)], "a": [car(2, score=0.5)]}
    r1 = evaluate_abs(gt, pr, SIM)
    r2 = evaluate_abs(dict(reversed(list(gt.items()))), dict(reversed(list(pr.items()))), SIM)
    assert r1.ap == r2.ap and np.array_equal(r1.precision, r2.precision)
    # official order: images by file name, so "a" (TP) before "b" (FP) at the same score
    assert r1.ap == pytest.approx(51 / 101)
    # renaming so that the FP image sorts first changes the official value
    r3 = evaluate_abs({"b": [car(2)], "c": [car(2)]},
                      {"b": [car(2, dx=10, score=0.5)], "c": [car(2, score=0.5)]}, SIM)
    assert r3.ap == pytest.approx(0.5 * 51 / 101)
    # the order is that of the file names <ImageId>.json: "a-b.json" sorts before "a.json"
    r4 = evaluate_abs({"a": [car(2)], "a-b": [car(2)]},
                      {"a": [car(2, score=0.5)], "a-b": [car(2, dx=10, score=0.5)]}, SIM)
    assert r4.ap == pytest.approx(0.5 * 51 / 101)


def _random_sets(rng: np.random.Generator, n_img: int, with_area: bool = True):
    """Random data on a coarse grid so that distance and score ties are common."""
    gt, pr = {}, {}
    ids_pool = [2, 5, 7]
    angles = [-3.0, -1.5, 0.0, 0.4, 1.5, np.pi, -np.pi]
    areas = [500.0, 64.0 ** 2, 9000.0, 192.0 ** 2, 60000.0]

    def rand_car(score):
        p = np.array([rng.choice([0.1, 0.3]), rng.choice(angles), rng.choice(angles),
                      rng.integers(-3, 4) * 0.9, 5.0, 20 + rng.integers(0, 3) * 0.7])
        return CarPose(int(rng.choice(ids_pool)), p, score,
                       float(rng.choice(areas)) if with_area else None)

    for i in range(n_img):
        ng = int(rng.integers(0, 6))
        g = [rand_car(1.0) for _ in range(ng)]
        npred = int(rng.integers(0, 8)) if rng.random() > 0.05 else 103
        p = []
        for _ in range(npred):
            s = float(rng.choice([0.2, 0.5, 0.5, 0.9, rng.random()]))
            if g and rng.random() < 0.6:
                base = g[int(rng.integers(len(g)))]
                pose = base.pose.copy()
                pose[3:] += rng.integers(-2, 3, 3) * 0.4
                if rng.random() < 0.3:
                    pose[1] += rng.choice([0.0, 0.3, 0.9])
                p.append(CarPose(int(rng.choice(ids_pool)), pose, s,
                                 float(rng.choice(areas)) if with_area else None))
            else:
                p.append(rand_car(s))
        if rng.random() > 0.1:
            gt[f"img{i:03d}"] = g
        if rng.random() > 0.1:
            pr[f"img{i:03d}"] = p
    return gt, pr


@pytest.mark.parametrize("seed", range(8))
def test_abs_matches_loop_reference_on_random_data(seed):
    rng = np.random.default_rng(seed)
    sim = np.round(rng.uniform(0.4, 1.0, (79, 79)), 1)
    sim = np.maximum(sim, sim.T)
    np.fill_diagonal(sim, 1.0)
    gt, pr = _random_sets(rng, 25)
    official = seed % 2 == 1
    f32 = seed % 4 == 3
    carry = seed in (2, 3)
    r = evaluate_abs(gt, pr, sim, official_acos=official, official_float32=f32,
                     official_carryover=carry)
    prec, rec = reference_abs(gt, pr, sim, official_acos=official, official_float32=f32,
                              carryover=carry)
    np.testing.assert_array_equal(r.precision, prec)
    np.testing.assert_array_equal(r.recall, rec)
    assert r.ap == pytest.approx(np.mean(prec[:, :, 0, 2][prec[:, :, 0, 2] > -1]))
    # shuffling the image order changes nothing
    keys = list(set(gt) | set(pr))
    rng.shuffle(keys)
    r2 = evaluate_abs({k: gt[k] for k in keys if k in gt}, {k: pr[k] for k in keys if k in pr},
                      sim, official_acos=official, official_float32=f32,
                      official_carryover=carry)
    np.testing.assert_array_equal(r.precision, r2.precision)
    assert 0.01 < r.ap < 0.95 and 0.1 < r.ar_100 < 0.9  # a non-trivial case


def test_abs_result_table_and_json():
    gt = {"a": [car(2, area=AREA_L)]}
    r = evaluate_abs(gt, {"a": [car(2, score=0.5, area=AREA_L)]}, SIM)
    t = r.table()
    assert "mAP" in t and "AR^100" in t and "c9" in t and "1.000" in t
    d = json.loads(r.to_json())
    assert d["AP"] == ONE and d["AP_medium"] == -1.0 and len(d["AP_per_criterion"]) == 10
    assert r.ap_at(3) == d["AP_per_criterion"][3]


# ----------------------------------------------------------------------------- Rel


def test_rel_distances_hand_values():
    g = np.array([0.2, 0.1, -3.1, 0.0, 0.0, 10.0])
    p = g.copy()
    p[5] = 11.0
    p[1] += math.radians(30)
    tr, ro = rel_pair_distances(p[None], g[None])
    assert tr[0, 0] == 0.1  # exactly the literal 0.1
    assert ro[0, 0] == pytest.approx(30.0, abs=1e-9)
    # angles above 180 fold: a 200 deg turn is 160 deg
    p2 = g.copy()
    p2[1] += math.radians(200)
    assert rel_pair_distances(p2[None], g[None])[1][0, 0] == pytest.approx(160.0, abs=1e-9)


def test_rel_strict_thresholds():
    f = rel_match_image([[0.1]], [[0.0]])
    assert not f.any()  # 0.1 is not < 0.1, and the other pairs are stricter
    f = rel_match_image([[0.05]], [[0.0]])
    assert list(f[:, 0]) == [True] * 5 + [False] * 5  # < 0.10 .. 0.06 only
    f = rel_match_image([[0.0]], [[45.0]])
    assert list(f[:, 0]) == [True] + [False] * 9  # 45 < 50 but not < 45
    g = {"a": [CarPose(None, [0.2, 0.1, -3.1, 0.0, 0.0, 10.0], 1.0)]}
    p = {"a": [CarPose(None, [0.2, 0.1, -3.1, 0.0, 0.0, 11.0], 0.5)]}
    assert evaluate_rel(g, p).map == 0.0


def test_rel_nearest_by_translation_alone_and_ties():
    # GT0 nearer but wrongly turned, GT1 a bit farther and right: the prediction takes GT0
    tr = [[0.001, 0.002]]
    ro = [[90.0, 1.0]]
    assert not rel_match_image(tr, ro).any()
    # the GT stays after an FP: a second prediction can still take it
    f = rel_match_image([[0.001, 0.002], [0.015, 0.5]], [[90.0, 1.0], [1.0, 1.0]])
    assert not f[:, 0].any() and list(f[:, 1]) == [True] * 9 + [False]
    # equidistant GTs: the first one in GT order is taken
    assert not rel_match_image([[0.001, 0.001]], [[90.0, 1.0]]).any()
    assert rel_match_image([[0.001, 0.001]], [[1.0, 90.0]]).all()
    # no remaining GT -> FP (the higher confidence goes first)
    f = rel_match_image([[0.001], [0.001]], [[1.0], [1.0]], scores=[0.5, 0.9])
    assert f[:, 1].all() and not f[:, 0].any()


def test_rel_average_precision_groups_equal_confidences():
    g = {"a": [CarPose(None, BASE, 1.0)]}
    # duplicate at the same confidence: one threshold, P = 1/2, R = 1 -> 0.5
    r = evaluate_rel(g, {"a": [CarPose(None, BASE, 0.7), CarPose(None, BASE, 0.7)]})
    assert r.map == pytest.approx(0.5) and r.n_tp == (1,) * 10
    # distinct confidences, TP first: 1.0
    r = evaluate_rel(g, {"a": [CarPose(None, BASE, 0.9), CarPose(None, BASE, 0.7)]})
    assert r.map == pytest.approx(1.0)
    # FP first: thresholds 0.9 (P 0, R 0) and 0.7 (P 1/2, R 1) -> 0.5
    far = BASE.copy()
    far[5] += 30
    r = evaluate_rel(g, {"a": [CarPose(None, far, 0.9), CarPose(None, BASE, 0.7)]})
    assert r.map == pytest.approx(0.5)


def test_rel_perfect_empty_and_missing_images():
    gt = {f"im{i}": [car(None, dx=3.0 * k) for k in range(3)] for i in range(4)}
    perfect = {i: [CarPose(None, c.pose, 0.9) for c in cs] for i, cs in gt.items()}
    assert evaluate_rel(gt, perfect).map == 1.0
    assert evaluate_rel(gt, {}).map == 0.0
    # an image without predictions: its GTs count as missed (recall factor 3/4)
    half = {k: v for k, v in perfect.items() if k != "im0"}
    assert evaluate_rel(gt, half).map == pytest.approx(0.75)
    # predictions in an image without GT are FPs (lower confidence: AP stays 1, recall 1)
    extra = dict(perfect, other=[CarPose(None, BASE, 0.1)])
    r = evaluate_rel(gt, extra)
    assert r.map == pytest.approx(1.0) and r.n_pred == 13
    extra = dict(perfect, other=[CarPose(None, BASE, 0.95)])
    assert evaluate_rel(gt, extra).map == pytest.approx(12 / 13)
    assert "mAP" in r.table() and json.loads(r.to_json())["mAP"] == r.map


@pytest.mark.parametrize("seed", range(6))
def test_rel_matches_loop_reference_on_random_data(seed):
    rng = np.random.default_rng(100 + seed)
    gt, pr = _random_sets(rng, 30, with_area=False)
    # finer translation noise so that several pairs differ
    for cars in pr.values():
        for c in cars:
            c.pose[3:] += rng.choice([0.0, 0.2, 0.5, 1.5], 3)
    r = evaluate_rel(gt, pr)
    ref = reference_rel(gt, pr)
    assert r.ap_per_pair == pytest.approx(ref, abs=1e-12)
    keys = list(pr)
    rng.shuffle(keys)
    assert evaluate_rel(gt, {k: pr[k] for k in keys}).map == pytest.approx(r.map, abs=1e-15)


@pytest.mark.parametrize("seed", range(20))
def test_average_precision_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 60))
    flags = rng.random(n) < rng.uniform(0.1, 0.9)
    scores = np.round(rng.random(n), int(rng.integers(1, 3)))  # many ties
    if not flags.any():
        assert average_precision(flags, scores) == 0.0
        return
    assert average_precision(flags, scores) == pytest.approx(brute_force_ap(flags, scores),
                                                             abs=1e-12)


def test_average_precision_hand_values():
    assert average_precision([1, 0, 1], [0.9, 0.8, 0.7]) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert average_precision([1, 0], [0.5, 0.5]) == pytest.approx(0.5)
    assert average_precision([0, 0], [0.5, 0.4]) == 0.0


# ----------------------------------------------------------------------------- mesh area


def _square(u0: float, v0: float, side: float, z: float = 10.0, f: float = 100.0):
    X0, Y0, S = u0 * z / f, v0 * z / f, side * z / f
    v = np.array([[X0, Y0, z], [X0 + S, Y0, z], [X0 + S, Y0 + S, z], [X0, Y0 + S, z]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def test_mesh_area_silhouette_rules():
    K = Intrinsics(100.0, 100.0, 0.0, 0.0, 200, 150)
    v, f = _square(20.25, 30.25, 40.0)
    a = mesh_area(v, f, np.eye(3), np.zeros(3), K)
    assert a == 41 * 41  # cv2.fillPoly fills the boundary pixels too (documented)
    # overlaps count once, winding does not matter (no culling)
    v2 = np.vstack([v, v])
    f2 = np.vstack([f, f[:, ::-1] + 4])
    assert mesh_area(v2, f2, np.eye(3), np.zeros(3), K) == a
    # translation moves it; the image border clips it
    assert mesh_area(v, f, np.eye(3), np.array([-0.4, 0.0, 0.0]), K) == a  # u shifts by -4 px
    vc, fc = _square(180.25, 30.25, 40.0)
    clipped = mesh_area(vc, fc, np.eye(3), np.zeros(3), K)
    assert clipped == (200 - 180) * 41
    # a triangle with a vertex at z <= 0.1 m is dropped; all behind -> 0
    vb = v.copy()
    vb[0, 2] = 0.05
    assert mesh_area(vb, f, np.eye(3), np.zeros(3), K) < a
    assert mesh_area(v, f, np.eye(3), np.array([0, 0, -20.0]), K) == 0


def test_mesh_area_equals_full_canvas_fill():
    import cv2

    rng = np.random.default_rng(3)
    K = Intrinsics(300.0, 300.0, 160.0, 120.0, 320, 240)
    v = rng.normal(size=(60, 3)) * [2.0, 1.0, 2.0] + [0.5, 0.3, 12.0]
    f = rng.integers(0, 60, (80, 3))
    a = mesh_area(v, f, np.eye(3), np.zeros(3), K)
    canvas = np.zeros((240, 320), np.uint8)
    uv = np.stack([300 * v[:, 0] / v[:, 2] + 160, 300 * v[:, 1] / v[:, 2] + 120], 1)
    pts = np.round((uv - 0.5) * 16).astype(np.int32)
    for tri in f:
        cv2.fillPoly(canvas, [pts[tri]], 1, shift=4)
    assert a == int(canvas.sum()) and a > 1000


# ----------------------------------------------------------------------------- CLI


@pytest.fixture()
def files(tmp_path):
    gt = {"img1": [car(2, area=AREA_L), car(5, dx=4.0, area=AREA_S)], "img2": [car(7)]}
    pred = {"img1": [CarPose(2, gt["img1"][0].pose, 0.9, AREA_L)],
            "img2": [CarPose(7, gt["img2"][0].pose, 0.8, AREA_M)]}
    write_train_csv(tmp_path / "train.csv", gt)
    write_apollo_dir(tmp_path / "gt_dir", gt)
    write_apollo_dir(tmp_path / "res", pred)
    write_submission_csv(tmp_path / "sub.csv", pred)
    np.save(tmp_path / "sim.npy", SIM)
    np.savetxt(tmp_path / "sim.txt", SIM)
    return tmp_path


def test_cli_rel_and_abs(files, capsys):
    out = files / "out.json"
    rc = evaluate.main(["--gt", str(files / "train.csv"), "--pred", str(files / "sub.csv"),
                        "--metric", "rel", "--json", str(out)])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["rel"]["mAP"] == pytest.approx(2 / 3) and "abs" not in d  # 2 of 3 GTs found
    assert "A3DP-Rel" in capsys.readouterr().out
    rc = evaluate.main(["--gt", str(files / "gt_dir"), "--pred", str(files / "res"),
                        "--metric", "both", "--sim-mat", str(files / "sim.txt"),
                        "--json", str(out)])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["abs"]["AR_100"] == pytest.approx(2 / 3) and d["abs"]["AP_large"] == ONE
    assert d["rel"]["mAP"] == pytest.approx(2 / 3)
    # train.csv ground truth has no areas: S/M/L not computed, the rest is
    rc = evaluate.main(["--gt", str(files / "train.csv"), "--pred", str(files / "res"),
                        "--metric", "abs", "--sim-mat", str(files / "sim.npy"),
                        "--official-acos"])
    assert rc == 0
    cap = capsys.readouterr()
    assert "n/a" in cap.out and "area" in cap.err


def test_cli_register_adds_the_eval_subcommand(files):
    import argparse

    parser = argparse.ArgumentParser(prog="nmr6d")
    sub = parser.add_subparsers(dest="command")
    evaluate.register(sub)
    args = parser.parse_args(["eval", "--gt", str(files / "train.csv"), "--pred",
                              str(files / "sub.csv"), "--metric", "rel"])
    assert args.func(args) == 0


def test_cli_errors(files, capsys):
    base = ["--gt", str(files / "train.csv"), "--pred", str(files / "sub.csv")]
    # abs without a similarity matrix
    assert evaluate.main(base + ["--metric", "abs"]) == 2
    assert "similarity" in capsys.readouterr().err
    # abs from a submission CSV (no model ids)
    assert evaluate.main(base + ["--metric", "abs", "--sim-mat", str(files / "sim.npy")]) == 2
    assert "car_id" in capsys.readouterr().err
    # missing files
    assert evaluate.main(["--gt", str(files / "nope.csv"), "--pred", str(files / "sub.csv"),
                          "--metric", "rel"]) == 2
    assert "nope.csv" in capsys.readouterr().err
    assert evaluate.main(base + ["--metric", "abs", "--sim-mat", str(files / "x.npy")]) == 2
    assert "x.npy" in capsys.readouterr().err
    # a bad similarity matrix
    np.save(files / "bad.npy", np.eye(3))
    assert evaluate.main(["--gt", str(files / "gt_dir"), "--pred", str(files / "res"),
                          "--metric", "abs", "--sim-mat", str(files / "bad.npy")]) == 2
    assert "79x79" in capsys.readouterr().err
    # a prediction image not in the ground truth
    extra = files / "extra.csv"
    extra.write_text("ImageId,PredictionString\nimg9,0.1 0.2 0.3 1 2 30 0.5\n")
    assert evaluate.main(["--gt", str(files / "train.csv"), "--pred", str(extra),
                          "--metric", "rel"]) == 2
    assert "img9" in capsys.readouterr().err
    # a malformed row names the file, line and field
    bad = files / "bad.csv"
    bad.write_text("ImageId,PredictionString\nimg1,0.1 0.2 0.3 1 2 abc 0.5\n")
    assert evaluate.main(["--gt", str(files / "train.csv"), "--pred", str(bad),
                          "--metric", "rel"]) == 2
    err = capsys.readouterr().err
    assert "bad.csv line 2, car 1, field z" in err
    # a GT image without predictions is fine (all missed)
    part = files / "part.csv"
    part.write_text("ImageId,PredictionString\nimg1,\n")
    assert evaluate.main(["--gt", str(files / "train.csv"), "--pred", str(part),
                          "--metric", "rel"]) == 0


def test_small_batches_give_the_same_results(monkeypatch):
    import nmr6d.metrics as metrics

    rng = np.random.default_rng(11)
    gt, pr = _random_sets(rng, 30)
    r1, q1 = evaluate_abs(gt, pr, SIM), evaluate_rel(gt, pr)
    monkeypatch.setattr(metrics, "_BATCH_ELEMENTS", 50)  # one image per padded batch
    r2, q2 = evaluate_abs(gt, pr, SIM), evaluate_rel(gt, pr)
    np.testing.assert_array_equal(r1.precision, r2.precision)
    np.testing.assert_array_equal(r1.recall, r2.recall)
    assert q1.ap_per_pair == q2.ap_per_pair and r1.ar_100 > 0
