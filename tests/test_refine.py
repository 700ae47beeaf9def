"""Tests of nmr6d.refine: the Neural 6-DoF Mesh Refiner (translation by soft-IoU descent).

The scene: corpus car 20 at a=0.15, b=0.4, c=pi, t* = (1.0, 1.6, 15) m, rendered with the hard
rasteriser in Intrinsics.kaggle(0.25) (846 x 678 px; the car is about 142 x 61 px) to make the
target mask. Each refinement takes 0.05-0.4 s.
"""

from __future__ import annotations

import numpy as np
import pytest
from scene import R_TRUE, T_TRUE, K, render_masks

from nmr6d.corpus import builtin_corpus
from nmr6d.geometry import euler_to_matrix, project, so3_exp
from nmr6d.refine import (
    R_BEHIND,
    R_CONVERGED,
    R_INVALID,
    R_NO_GAIN,
    R_SMALL_MASK,
    R_STOP_IOU,
    REFINED,
    SKIPPED,
    UNCHANGED,
    CarInput,
    RefineConfig,
    make_window,
    mask_box,
    native_ious,
    projected_box,
    refine_car,
    refine_image,
    resample_to_window,
)
from nmr6d.refine.windows import IouTarget, hard_ious, projected_boxes, targets
from nmr6d.render import RasterSettings

DELTA = np.array([0.2, 0.0, 1.05])  # x off by 0.2 m, z off by 7 %


def full_frame_iou(car, R, t, mask) -> float:
    """Independent check: hard IoU in the whole image frame."""
    h = render_masks([car], [R], [t])[0]
    return float((h & mask).sum() / (h | mask).sum())


# ------------------------------------------------------------------------------------------
# convergence
# ------------------------------------------------------------------------------------------


def test_rprop_converges_from_offset_start(car, mask) -> None:
    r = refine_car(CarInput(*car, R_TRUE, T_TRUE + DELTA, mask), K, RefineConfig(optimizer="rprop"))
    err = r.t - T_TRUE
    assert r.status == REFINED and r.reason == R_STOP_IOU
    assert r.iterations <= 10
    assert abs(err[0]) < 0.05 and abs(err[1]) < 0.05  # metres
    assert abs(err[2]) < 0.3  # 2 % of the depth
    assert r.iou_start < 0.85 and r.iou_best > 0.95
    assert r.iou_best == pytest.approx(full_frame_iou(car, r.R, r.t, mask), abs=1e-9)
    np.testing.assert_array_equal(r.R, R_TRUE)


def test_adam_converges_from_offset_start(car, mask) -> None:
    r = refine_car(CarInput(*car, R_TRUE, T_TRUE + DELTA, mask), K, RefineConfig(optimizer="adam"))
    err = r.t - T_TRUE
    assert r.iou_best > 0.95 and r.iterations <= 10
    assert np.all(np.abs(err[:2]) < 0.05) and abs(err[2]) < 0.3


def test_sigma_schedule() -> None:
    c = RefineConfig(iterations=5, raster=RasterSettings(sigma=0.5), sigma_final=0.05)
    got = [c.sigma_at(k) for k in range(5)]
    assert got[0] == pytest.approx(0.5) and got[-1] == pytest.approx(0.05)
    np.testing.assert_allclose(np.diff(np.log(got)), np.log(0.1) / 4)  # geometric
    assert RefineConfig(raster=RasterSettings(sigma=0.3)).sigma_at(7) == 0.3  # constant by default
    c10 = RefineConfig(iterations=20, raster=RasterSettings(sigma=0.5), sigma_final=0.05,
                       sigma_steps=10)
    got = [c10.sigma_at(k) for k in range(20)]
    assert got[0] == pytest.approx(0.5) and got[9] == pytest.approx(0.05)
    assert got[10:] == [pytest.approx(0.05)] * 10  # held after the annealing steps
    with pytest.raises(ValueError, match="sigma_steps"):
        RefineConfig(sigma_steps=0)
    with pytest.raises(ValueError, match="sigma_final"):
        RefineConfig(sigma_final=0.0)


def test_sigma_annealing_removes_depth_bias(car, mask) -> None:
    """At a fixed sigma 0.5 the soft silhouette's fat edge leaves the refined car too far away
    (the soft optimum); annealing to 0.05 brings the depth error down (refine module docs)."""
    start = CarInput(*car, R_TRUE, T_TRUE + DELTA, mask)
    base = dict(optimizer="rprop", iterations=20, stop_iou=1.0, roi_max_px=64)
    fixed = refine_car(start, K, RefineConfig(**base))
    anneal = refine_car(start, K, RefineConfig(**base, sigma_final=0.05))
    dz_fixed, dz_anneal = fixed.t[2] - T_TRUE[2], anneal.t[2] - T_TRUE[2]
    assert dz_fixed > 0.1  # metres: the bias is outward (farther)
    assert abs(dz_anneal) < 0.5 * dz_fixed
    assert anneal.iou_best >= fixed.iou_best


def test_depth_search_finds_the_depth_along_the_ray(car, mask) -> None:
    """Started 8 % too far along the viewing ray, the depth search picks the grid factor nearest
    1 / 1.08 (its IoU is the highest), and the steps start from there."""
    cfg = RefineConfig(optimizer="rprop", iterations=0, depth_search=0.12, depth_search_steps=13)
    r = refine_car(CarInput(*car, R_TRUE, T_TRUE * 1.08, mask), K, cfg)
    grid = np.exp(np.linspace(-0.12, 0.12, 13))
    assert r.depth_scale == pytest.approx(grid[np.argmin(np.abs(grid - 1 / 1.08))])
    assert r.status == REFINED and r.iou_best > r.iou_start + 0.1
    np.testing.assert_allclose(r.t, T_TRUE * 1.08 * r.depth_scale)
    off = refine_car(CarInput(*car, R_TRUE, T_TRUE * 1.08, mask), K,
                     RefineConfig(optimizer="rprop", iterations=0))
    assert off.depth_scale == 1.0 and off.status == UNCHANGED  # no steps, no search: the start
    with pytest.raises(ValueError, match="depth_search"):
        RefineConfig(depth_search=1.5)
    with pytest.raises(ValueError, match="depth_search_steps"):
        RefineConfig(depth_search_steps=1)


def test_translation_prior(car, mask) -> None:
    """The prior leaves a visible car free to converge, holds the start when it dominates
    (keep-best and the depth search use the penalised objective too), and is validated."""
    start = CarInput(*car, R_TRUE, T_TRUE + DELTA, mask)
    r = refine_car(start, K, RefineConfig(optimizer="rprop", prior_weight=0.04, sigma_final=0.05))
    assert r.status == REFINED and r.iou_best > 0.95
    assert np.all(np.abs(r.t - T_TRUE)[:2] < 0.05) and abs(r.t[2] - T_TRUE[2]) < 0.3
    held = refine_car(CarInput(*car, R_TRUE, T_TRUE * 1.08, mask), K,
                      RefineConfig(optimizer="rprop", prior_weight=100.0, depth_search=0.12))
    assert held.depth_scale == 1.0  # the search's best IoU does not pay for the penalty
    # the penalty outweighs the IoU: the car stays within 0.5 % of its start
    assert np.linalg.norm(held.t - T_TRUE * 1.08) < 0.005 * np.linalg.norm(T_TRUE)
    with pytest.raises(ValueError, match="prior_weight"):
        RefineConfig(prior_weight=0.1)  # the paper's sgd has no prior
    with pytest.raises(ValueError, match="prior_weight"):
        RefineConfig(optimizer="rprop", prior_weight=-1.0)
    with pytest.raises(ValueError, match="prior_sigma"):
        RefineConfig(optimizer="rprop", prior_sigma=(0.1, 0.0, 0.07))


def test_translation_prior_holds_a_mostly_hidden_car(car) -> None:
    """A rear car 29 % visible behind a nearer one, started 7 % too far: with the occlusion
    weights the steps (after the depth search) find poses of high IoU far from the truth; the
    prior keeps the car near its estimate, where the visible fragment fits."""
    t_front, t_rear = np.array([0.5, 1.6, 12.0]), np.array([0.9, 1.7, 20.0])
    masks = render_masks([car, car], [R_TRUE, R_TRUE], [t_front, t_rear])
    start = t_rear * [1.0, 1.0, 1.07] + [0.1, 0.0, 0.0]
    cars = [CarInput(*car, R_TRUE, t_front, masks[0]), CarInput(*car, R_TRUE, start, masks[1])]
    err = {}
    for w in (0.0, 0.04):
        cfg = RefineConfig(optimizer="rprop", occlusion=True, depth_search=0.12,
                           sigma_final=0.05, prior_weight=w)
        r = refine_image(cars, K, cfg)[1]
        assert r.status == REFINED and r.iou_best > r.iou_start
        err[w] = np.linalg.norm(r.t - t_rear) / np.linalg.norm(t_rear)
    assert err[0.04] < 0.03 and err[0.04] < 0.5 * err[0.0]


def test_native_ious_of_several_translations(car) -> None:
    """native_ious with (S, B, 3) translations (one window and target per car for all S, as
    the depth search uses it) equals S separate calls."""
    t_front, t_rear = np.array([0.5, 1.6, 12.0]), np.array([1.5, 1.6, 18.0])
    masks = render_masks([car, car], [R_TRUE, R_TRUE], [t_front, t_rear])
    cars = [CarInput(*car, R_TRUE, t_front, masks[0]), CarInput(*car, R_TRUE, t_rear, masks[1])]
    Rs = np.stack([R_TRUE, R_TRUE])
    T = np.stack([np.stack([t_front, t_rear]) * s for s in (0.93, 1.0, 1.06)])
    together = native_ious(cars, K, Rs, T, occlusion=True)
    apart = np.stack([native_ious(cars, K, Rs, ts, occlusion=True, z_order=T[0, :, 2])
                      for ts in T])
    assert together.shape == (3, 2)
    np.testing.assert_allclose(together, apart, rtol=0, atol=1e-12)
    assert together[1, 1] == pytest.approx(1.0) and together[0, 1] < 0.9


def test_paper_sgd_improves(car, mask) -> None:
    """The paper's SGD (lr 0.05, 20 steps) fixes the lateral offset but moves z only a few cm:
    dIoU/dz is about 0.1 per metre here, i.e. 5 mm per step."""
    r = refine_car(CarInput(*car, R_TRUE, T_TRUE + DELTA, mask), K)
    assert r.status == REFINED and r.iterations == 20
    assert r.iou_best > r.iou_start + 0.05
    assert abs(r.t[0] - T_TRUE[0]) < 0.15
    assert len(r.history) == 21 and len(r.t_history) == 21
    assert r.history[r.best_iteration] == max(r.history)
    np.testing.assert_array_equal(r.t, r.t_history[r.best_iteration])


def test_at_truth_stops_at_once(car, mask) -> None:
    r = refine_car(CarInput(*car, R_TRUE, T_TRUE, mask), K, RefineConfig(optimizer="rprop"))
    assert r.iterations == 0 and r.reason == R_STOP_IOU
    assert r.iou_start == pytest.approx(1.0)
    np.testing.assert_array_equal(r.t, T_TRUE)


def first_patience_stop(history: list[float], k: int, start: int = 0) -> int | None:
    """The first step at which the best IoU so far was reached k steps ago, counting from
    step ``start`` at the earliest (None: never)."""
    best, best_it = -np.inf, 0
    for i, h in enumerate(history):
        if h > best:
            best, best_it = h, i
        if i - max(best_it, start) >= k:
            return i
    return None


def test_stop_patience_stops_a_car_that_no_longer_improves(car, mask) -> None:
    """With stop_patience k a car stops k steps after its last keep-best gain, with the same
    steps up to there as without the rule (the reason: converged); with sigma annealing the
    count starts at the annealing's last step at the earliest."""
    start = CarInput(*car, R_TRUE, T_TRUE + DELTA, mask)
    k = 3
    for extra, first in (({}, 0), ({"sigma_final": 0.05, "sigma_steps": 8}, 7)):
        base = dict(optimizer="rprop", stop_iou=1.0, iterations=20, **extra)
        full = refine_car(start, K, RefineConfig(**base))
        stop = first_patience_stop(full.history, k, first)
        assert stop is not None and first + k <= stop < 20  # it plateaus within the budget
        r = refine_car(start, K, RefineConfig(**base, stop_patience=k))
        assert r.reason == R_CONVERGED and r.iterations == stop
        assert r.history == full.history[:stop + 1]
        np.testing.assert_array_equal(r.t, np.array(full.t_history)[np.argmax(r.history)])
    with pytest.raises(ValueError, match="stop_patience"):
        RefineConfig(stop_patience=0)


def test_stop_step_stops_when_rprop_steps_shrink(car, mask) -> None:
    """With stop_step a car stops once rprop's step sizes all fell below that share of the
    first step, before the budget; its result is the same as the full run's when the best pose
    came earlier."""
    start = CarInput(*car, R_TRUE, T_TRUE + DELTA, mask)
    base = dict(optimizer="rprop", stop_iou=1.0, iterations=20)
    full = refine_car(start, K, RefineConfig(**base))
    r = refine_car(start, K, RefineConfig(**base, stop_step=0.3))
    assert r.reason == R_CONVERGED and r.iterations < 20
    assert r.history == full.history[:r.iterations]  # the last step's pose is not looked at
    if full.best_iteration < r.iterations:
        np.testing.assert_array_equal(r.t, full.t)
    with pytest.raises(ValueError, match="stop_step"):
        RefineConfig(optimizer="rprop", stop_step=1.5)
    # sgd has no step sizes of its own: the rule does not apply
    sgd = dict(stop_iou=1.0, iterations=6)
    a = refine_car(start, K, RefineConfig(**sgd))
    b = refine_car(start, K, RefineConfig(**sgd, stop_step=0.9))
    assert a.history == b.history and b.reason != R_CONVERGED


# ------------------------------------------------------------------------------------------
# guarantees
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("opt,lr,why", [("sgd", 1e4, R_INVALID), ("rprop", 0.05, R_NO_GAIN)])
def test_keep_best_never_worse(car, mask, opt, lr, why) -> None:
    """Huge steps throw the car behind the camera (SGD, lr 1e4) or far off (rprop with 50 %
    steps): the start comes back, with the reason."""
    cfg = RefineConfig(optimizer=opt, lr=lr, adaptive_step=0.5, iterations=5)
    start = T_TRUE + DELTA
    r = refine_car(CarInput(*car, R_TRUE, start, mask), K, cfg)
    assert np.all(np.isfinite(r.t)) and np.all(np.isfinite(r.history))
    assert r.iou_best >= r.iou_start
    assert full_frame_iou(car, r.R, r.t, mask) >= full_frame_iou(car, R_TRUE, start, mask)
    assert r.status == UNCHANGED and r.reason == why
    np.testing.assert_array_equal(r.t, start)


def test_skipped_cases(car, mask) -> None:
    tiny = np.zeros_like(mask)
    tiny[300:303, 400:406] = True  # 18 px < 20
    empty = np.zeros_like(mask)
    behind = np.array([1.0, 1.6, -5.0])
    cars = [CarInput(*car, R_TRUE, T_TRUE + DELTA, tiny), CarInput(*car, R_TRUE, T_TRUE, empty),
            CarInput(*car, R_TRUE, behind, mask), CarInput(*car, R_TRUE, T_TRUE + DELTA, mask)]
    res = refine_image(cars, K, RefineConfig(optimizer="rprop"))
    for r, c, why in zip(res[:3], cars[:3], [R_SMALL_MASK, R_SMALL_MASK, R_BEHIND], strict=True):
        assert r.status == SKIPPED and r.reason == why
        assert r.iterations == 0 and r.history == []
        np.testing.assert_array_equal(r.t, c.t)
        assert np.isfinite(r.iou_start) and r.iou_best == r.iou_start
    assert res[2].iou_start == 0.0
    assert res[3].status == REFINED and res[3].iou_best > 0.95  # the valid car still refines
    assert refine_car(CarInput(*car, R_TRUE, T_TRUE, tiny), K,
                      RefineConfig(min_mask_pixels=10)).status != SKIPPED


# ------------------------------------------------------------------------------------------
# windows, targets and the gradient scale
# ------------------------------------------------------------------------------------------


def test_window_resolution_follows_car_size(car) -> None:
    box = (100.0, 200.0, 130.5, 214.0)  # a 30 px car: rendered 1:1, never upsampled
    w = make_window([box], K, 128)
    assert w.native and (w.u0, w.v0) == (96, 196) and (w.out_w, w.out_h) == (39, 22)
    big = make_window([(100.0, 300.0, 700.0, 500.0)], K, 128)
    assert max(big.out_w, big.out_h) == 128 and not big.native
    assert big.u0 >= 0 and big.u1 <= K.width  # clipped to the image
    assert big.K.fx / K.fx == pytest.approx(big.out_w / (big.u1 - big.u0))
    # the window follows the projected mesh
    pb = projected_box(car[0], R_TRUE, T_TRUE + [1.0, 0, 0], K)
    w2 = make_window([pb], K, 128)
    assert w2.u0 <= pb[0] and w2.u1 >= pb[2] and w2.v0 <= pb[1] and w2.v1 >= pb[3]


def test_projected_box_is_the_projection_s_box(car) -> None:
    """projected_box gives the bits of geometry.project's box over the vertices in front of
    znear (its own copy of the expressions must not drift), also with the car half behind the
    camera, and None with all of it behind."""
    v = car[0]
    rng = np.random.default_rng(3)
    poses = [(R_TRUE, T_TRUE), (R_TRUE, np.array([0.0, 0.0, 0.5]))] + [
        (euler_to_matrix(rng.uniform(-3, 3, 3)), rng.normal(0, 2, 3) + [0, 0, 12])
        for _ in range(40)]  # many poses: a changed rounding shows at some box edge
    for R, t in poses:
        pc = v @ R.T + t
        front = pc[pc[:, 2] > 0.1]
        assert 0 < len(front) and (len(front) < len(v) or t[2] > 5)
        uv, _ = project(front, K)
        want = (uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max())
        assert projected_box(v, R, t, K, 0.1) == tuple(float(b) for b in want)
    assert projected_box(v, R_TRUE, np.array([0.0, 0.0, -20.0]), K, 0.1) is None


def test_projected_boxes_are_projected_box_per_translation(car) -> None:
    """projected_boxes (one R @ v for the depth search's translations) gives each
    translation's projected_box bits, None where the car is behind znear."""
    v = car[0]
    rng = np.random.default_rng(4)
    for _ in range(10):
        R = euler_to_matrix(rng.uniform(-3, 3, 3))
        t0 = rng.normal(0, 2, 3) + [0, 0, 12]
        ts = np.exp(np.linspace(-0.12, 0.12, 13))[:, None] * t0
        ts = np.concatenate([ts, [[0.0, 0.0, -20.0], [0.0, 0.0, 0.5]]])
        got = projected_boxes(v, R, ts, K, 0.1)
        assert got == [projected_box(v, R, t, K, 0.1) for t in ts]
        assert got[-2] is None and got[-1] is not None


def _iou_formula(h, m, w, off):
    h, m, w = (np.asarray(a, np.float64) for a in (h, m, w))
    inter = np.add.reduceat(w * h * m, off)
    union = np.add.reduceat(w * (h + m - h * m), off)
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def test_iou_target_gives_the_formula_s_bits() -> None:
    """hard_ious and IouTarget.ious (the per-pixel terms made once for many silhouettes)
    give the bits of sum(w h m) / sum(w (h + m - h m)) per view, with soft, binary and tiny
    mask values, zero weights and an empty union (IoU 0)."""
    rng = np.random.default_rng(5)
    for _ in range(50):
        n = int(rng.integers(20, 2000))
        m = rng.random(n).astype(np.float32)
        m[rng.random(n) < 0.2] = 0.0
        m[rng.random(n) < 0.2] = 1.0
        m[rng.random(n) < 0.1] *= np.float32(1e-12)
        w = rng.random(n).astype(np.float32)
        w[rng.random(n) < 0.3] = 1.0
        w[rng.random(n) < 0.1] = 0.0
        off = np.unique(np.concatenate([[0], rng.integers(1, n, 3)]))
        target = IouTarget(m, w, off)
        for _ in range(3):
            h = (rng.random(n) > 0.5).astype(np.int32)
            want = _iou_formula(h, m, w, off)
            assert hard_ious(h, m, w, off).tobytes() == want.tobytes()
            assert target.ious(h).tobytes() == want.tobytes()
    empty = IouTarget(np.zeros(4, np.float32), np.ones(4, np.float32), np.array([0, 2]))
    assert empty.ious(np.array([0, 0, 1, 0])).tolist() == [0.0, 0.0]


def test_targets_cache_follows_windows(car) -> None:
    """targets with a cache (the steps of one image) give what targets without one gives,
    when one car's window moves and the other's stays (its arrays then come from the cache)."""
    m2 = builtin_corpus()[50]
    car2 = (m2.pose_vertices(), m2.faces)
    t1, t2 = np.array([-1.0, 1.6, 15.0]), np.array([0.5, 1.8, 18.0])
    masks = render_masks([car, car2], [R_TRUE, R_TRUE], [t1, t2])
    cars = [CarInput(*car, R_TRUE, t1, masks[0]), CarInput(*car2, R_TRUE, t2, masks[1])]
    mboxes = [mask_box(m) for m in masks]
    z = np.array([t1[2], t2[2]])
    cache: dict = {}
    for shift in (0.0, 0.0, 7.0):
        wins = [make_window([mboxes[0]], K, 64),
                make_window([(mboxes[1][0] + shift, mboxes[1][1], mboxes[1][2] + shift,
                              mboxes[1][3])], K, 64)]
        got = targets(cars, wins, z, True, mboxes, cache=cache)
        want = targets(cars, wins, z, True, mboxes)
        for a, b in zip(got[0] + got[1], want[0] + want[1], strict=True):
            np.testing.assert_array_equal(a, b)
        assert got[1][1].min() < 1.0  # the nearer car hides part of the farther one


def test_resample_exact_crop_and_area(mask) -> None:
    m = mask_box(mask)
    w = make_window([m], K, None)
    assert w.native
    crop = resample_to_window(mask, w)
    np.testing.assert_array_equal(crop, mask[w.v0:w.v1, w.u0:w.u1].astype(np.float32))
    # a crop of the array given with an origin is the same
    sub = mask[250:450, 350:600]
    np.testing.assert_array_equal(resample_to_window(sub, w, (350, 250)), crop)
    small = make_window([m], K, 64)
    r = resample_to_window(mask, small)
    s2 = (small.out_w / (small.u1 - small.u0)) * (small.out_h / (small.v1 - small.v0))
    assert r.min() >= 0 and r.max() <= 1
    assert r.sum() == pytest.approx(mask.sum() * s2, rel=1e-4)  # area is conserved


def test_lr_means_metres_at_any_roi_size(car, mask) -> None:
    """The same car refined by SGD at 64 px and at 128 px ROI moves by nearly the same metres
    (the IoU is an area ratio: no factor of the pixel count in its gradient)."""
    start = T_TRUE + [0.3, 0.1, 0.0]
    moves = {}
    for px in (64, 128):
        cfg = RefineConfig(iterations=5, stop_iou=1.0, roi_max_px=px)
        r = refine_car(CarInput(*car, R_TRUE, start, mask), K, cfg)
        moves[px] = r.t_history[-1] - start
    a, b = moves[64], moves[128]
    assert np.linalg.norm(b) > 0.05  # it did move
    assert 0.75 < np.linalg.norm(a) / np.linalg.norm(b) < 1.33
    assert a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) > 0.95


def test_occlusion_weights_leave_out_nearer_cars(car) -> None:
    """Two overlapping cars: the rear one's target ignores the front one's mask pixels, so at
    its true pose its (weighted) IoU is 1, while unweighted it is not."""
    t_front, t_rear = np.array([0.5, 1.6, 12.0]), np.array([1.5, 1.6, 18.0])
    masks = render_masks([car, car], [R_TRUE, R_TRUE], [t_front, t_rear])
    cars = [CarInput(*car, R_TRUE, t_front, masks[0]), CarInput(*car, R_TRUE, t_rear, masks[1])]
    z = np.array([12.0, 18.0])
    wins = [make_window([mask_box(m)], K, None) for m in masks]
    mboxes = [mask_box(m) for m in masks]
    _, weights = targets(cars, wins, z, True, mboxes)
    assert np.all(weights[0] == 1)  # nothing is nearer than the front car
    front_in_rear = resample_to_window(masks[0], wins[1])
    np.testing.assert_array_equal(weights[1], 1 - front_in_rear)
    Rs, ts = np.stack([R_TRUE, R_TRUE]), np.stack([t_front, t_rear])
    plain = native_ious(cars, K, Rs, ts)
    aware = native_ious(cars, K, Rs, ts, occlusion=True)
    assert plain[0] == pytest.approx(1.0) and aware[0] == pytest.approx(1.0)
    assert plain[1] < 0.9 and aware[1] == pytest.approx(1.0)
    r = refine_image(cars, K, RefineConfig(optimizer="rprop", occlusion=True, iterations=0))
    assert r[1].iou_start == pytest.approx(1.0)


def test_candidate_groups_equal_separate_calls() -> None:
    """Candidate meshes of one car refined side by side (``groups``) give exactly what
    refining each candidate in its own call gives, occlusion weights included: the other
    car counts once, and a car's own candidates never occlude it."""
    corpus = builtin_corpus()
    a0, a1, b = ((corpus[m].pose_vertices(), corpus[m].faces) for m in (20, 21, 22))
    t_front, t_rear = np.array([0.6, 1.6, 12.0]), np.array([1.4, 1.6, 17.0])
    masks = render_masks([a0, b], [R_TRUE, R_TRUE], [t_front, t_rear])
    off = np.array([0.15, 0.0, 0.8])
    front = [CarInput(*m, R_TRUE, t_front + off, masks[0]) for m in (a0, a1)]
    rear = [CarInput(*m, R_TRUE, t_rear - off, masks[1]) for m in (b, a1)]
    cfg = RefineConfig(optimizer="rprop", occlusion=True, iterations=6, prior_weight=0.04,
                       depth_search=0.06, depth_search_steps=5)
    together = refine_image([front[0], front[1], rear[0], rear[1]], K, cfg,
                            groups=np.array([0, 0, 1, 1]))
    for k in (0, 1):
        alone = refine_image([front[k], rear[k]], K, cfg)
        for got, want in zip((together[k], together[2 + k]), alone, strict=True):
            np.testing.assert_array_equal(got.t, want.t)
            assert got.iou_start == want.iou_start and got.iou_best == want.iou_best
            assert got.history == want.history and got.reason == want.reason
    # the rear car's weights leave out the front car's mask once (as with one front entry)
    assert together[2].iou_start == refine_image([front[0], rear[0]], K, cfg)[1].iou_start
    assert together[2].iou_start != refine_image(rear[:1], K, cfg)[0].iou_start


# ------------------------------------------------------------------------------------------
# variants, determinism, batching
# ------------------------------------------------------------------------------------------


def test_rotation_variant(car, mask) -> None:
    R_off = euler_to_matrix([0.15, 0.5, np.pi])  # heading off by 0.1 rad
    cfg = RefineConfig(optimizer="rprop", rotation=True)
    r = refine_car(CarInput(*car, R_off, T_TRUE + DELTA, mask), K, cfg)
    assert r.status == REFINED and np.linalg.norm(r.omega) > 0
    np.testing.assert_allclose(r.R, so3_exp(r.omega) @ R_off, atol=1e-12)
    assert r.iou_best > r.iou_start


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="optimizer"):
        RefineConfig(optimizer="lbfgs")
    with pytest.raises(ValueError, match="lr"):
        RefineConfig(lr=0.0)


def test_deterministic(car, mask) -> None:
    c = CarInput(*car, R_TRUE, T_TRUE + DELTA, mask)
    for cfg in (RefineConfig(iterations=6), RefineConfig(optimizer="adam", rotation=True)):
        a, b = refine_car(c, K, cfg), refine_car(c, K, cfg)
        np.testing.assert_array_equal(a.t, b.t)
        np.testing.assert_array_equal(a.R, b.R)
        assert a.history == b.history and a.iou_best == b.iou_best


def test_batched_equals_alone(car) -> None:
    m2 = builtin_corpus()[50]
    car2 = (m2.pose_vertices(), m2.faces)
    R2 = euler_to_matrix([0.17, -1.0, np.pi])
    t1, t2 = np.array([-3.0, 1.6, 15.0]), np.array([4.0, 2.2, 20.0])
    masks = render_masks([car, car2], [R_TRUE, R2], [t1, t2])
    assert not np.any(masks[0] & masks[1])
    cars = [CarInput(*car, R_TRUE, t1 + [0.2, 0, 0.8], masks[0]),
            CarInput(*car2, R2, t2 + [-0.15, 0.1, -1.0], masks[1])]
    for cfg in (RefineConfig(iterations=6), RefineConfig(optimizer="rprop", occlusion=True)):
        both = refine_image(cars, K, cfg)
        for c, rb in zip(cars, both, strict=True):
            ra = refine_car(c, K, cfg)
            np.testing.assert_allclose(rb.t, ra.t, atol=1e-6)
            np.testing.assert_allclose(rb.history, ra.history, atol=1e-6)
            assert rb.iterations == ra.iterations and rb.status == ra.status
            assert rb.iou_best == pytest.approx(ra.iou_best, abs=1e-9)


def test_measured_prior(car, mask, tmp_path) -> None:
    """A prior calibration: fitted per size bin (robust sigma of q residuals), saved and read
    back, looked up by size; per-car sigmas equal to the config's give the same refinement,
    and other sigmas another one."""
    from nmr6d.refine.prior import PriorCalibration, fit_calibration, q_residuals

    rng = np.random.default_rng(2)
    sizes = rng.uniform(10, 300, 400)
    scale = np.where(sizes < np.quantile(sizes, 0.25), 3.0, 1.0)[:, None] * np.array(
        [0.05, 0.02, 0.07])
    cal = fit_calibration(rng.normal(size=(400, 3)) * scale, sizes, bins=4)
    assert len(cal.edges) == 3 and sum(cal.counts) == 400
    small, large = cal.sigma_for(np.array([12.0, 290.0]))
    assert small[2] > 2 * large[2]  # the small cars' depth error is larger
    np.testing.assert_allclose(large, [0.05, 0.02, 0.07], rtol=0.3)
    cal.save(tmp_path / "cal.json")
    assert PriorCalibration.load(tmp_path / "cal.json") == cal
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="bad.json"):
        PriorCalibration.load(tmp_path / "bad.json")
    t = np.array([[1.0, 1.5, 20.0]])
    np.testing.assert_allclose(q_residuals(K, np.array([80.0]), t, t), 0.0)
    start = CarInput(*car, R_TRUE, T_TRUE + DELTA, mask)
    cfg = RefineConfig(optimizer="rprop", prior_weight=0.04, iterations=6)
    plain = refine_image([start], K, cfg)[0]
    same = refine_image([start], K, cfg, prior_sigma=np.array([cfg.prior_sigma]))[0]
    other = refine_image([start], K, cfg, prior_sigma=np.array([[0.01, 0.01, 0.01]]))[0]
    np.testing.assert_array_equal(plain.t, same.t)
    assert not np.array_equal(plain.t, other.t)
    with pytest.raises(ValueError, match="prior_sigma"):
        refine_image([start], K, cfg, prior_sigma=np.ones((2, 3)))
    # many equal sizes: fewer bins (no repeated edge); an empty bin keeps the default scale
    few = fit_calibration(rng.normal(size=(40, 3)), np.r_[np.full(30, 50.0), np.arange(10.0)])
    assert len(few.edges) < 3 and sum(few.counts) == 40
    assert all(s == cfg.prior_sigma for s, n in zip(few.sigma, few.counts, strict=True) if n == 0)
