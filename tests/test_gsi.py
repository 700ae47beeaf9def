"""Tests of nmr6d.refine.gsi: Geometric State Initialisation and its two acceptance rules."""

from __future__ import annotations

import numpy as np
import pytest
from scene import R_TRUE, T_TRUE, K

from nmr6d.geometry import Intrinsics
from nmr6d.refine import CarInput, mask_box
from nmr6d.refine.gsi import (
    G_BEHIND,
    G_FAR,
    G_GAIN,
    G_IMPROVED,
    G_NEAR,
    G_NO_BOX,
    G_NO_GAIN,
    G_NOT_IMPROVED,
    GSIConfig,
    box_centre_translation,
    geometric_state_init,
    gsi_accept,
)


def test_hand_computed_candidate() -> None:
    Ks = Intrinsics(fx=100.0, fy=200.0, cx=50.0, cy=40.0, width=100, height=80)
    # box centre (70, 60) px: x = 10 (70 - 50) / 100 = 2, y = 10 (60 - 40) / 200 = 1
    t = box_centre_translation(np.array([9.0, -3.0, 10.0]), np.array([60.0, 50.0, 80.0, 70.0]), Ks)
    np.testing.assert_allclose(t, [2.0, 1.0, 10.0])
    tb = box_centre_translation(np.array([[0, 0, 10.0], [0, 0, 20.0]]),
                                np.array([[50, 40, 50, 40], [40.0, 20, 40, 20]]), Ks)
    np.testing.assert_allclose(tb, [[0, 0, 10], [-2.0, -2.0, 20]])


def test_paper_rule() -> None:
    assert gsi_accept(15.0, 0.5, 0.51) == (True, G_IMPROVED)
    assert gsi_accept(15.0, 0.5, 0.5) == (False, G_NOT_IMPROVED)
    assert gsi_accept(50.0, 0.5, 0.4) == (False, G_NOT_IMPROVED)


def test_release_rule_regimes() -> None:
    cfg = GSIConfig(rule="release")
    assert gsi_accept(30.0, 0.8, 0.1, cfg) == (True, G_FAR)  # always beyond 28 m
    assert gsi_accept(9.0, 0.1, 0.9, cfg) == (False, G_NEAR)  # never within 10 m
    assert gsi_accept(20.0, 0.5, 0.56, cfg) == (True, G_GAIN)  # in between: gain > 0.05
    assert gsi_accept(20.0, 0.5, 0.54, cfg) == (False, G_NO_GAIN)
    assert gsi_accept(28.0, 0.5, 0.5, cfg) == (False, G_NO_GAIN)  # 28 m: middle regime
    assert gsi_accept(10.0, 0.5, 0.6, cfg) == (True, G_GAIN)  # 10 m: middle regime
    with pytest.raises(ValueError, match="rule"):
        GSIConfig(rule="sometimes")


def test_gsi_batched_on_a_rendered_car(car, mask) -> None:
    box = mask_box(mask)
    off = CarInput(*car, R_TRUE, T_TRUE + [0.6, -0.3, 0.0], mask, box=box)
    exact = CarInput(*car, R_TRUE, T_TRUE, mask, box=box)
    res = geometric_state_init([off, exact], K)
    r0, r1 = res
    # the candidate follows the formula
    uc, vc = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
    np.testing.assert_allclose(r0.t_candidate, [15 * (uc - K.cx) / K.fx,
                                                15 * (vc - K.cy) / K.fy, 15.0])
    assert r0.replaced and r0.reason == G_IMPROVED and r0.iou_new > r0.iou_old
    # the box centre is not the projected origin (perspective, heading): closer, not exact
    assert np.linalg.norm(r0.t - T_TRUE) < 0.5 * np.linalg.norm(off.t - T_TRUE)
    np.testing.assert_array_equal(r0.t, r0.t_candidate)
    # the exact state has IoU 1: the box-centre candidate cannot beat it
    assert r1.iou_old == pytest.approx(1.0) and not r1.replaced
    np.testing.assert_array_equal(r1.t, T_TRUE)
    # the release rule at 15 m needs a gain > 0.05
    rel = geometric_state_init([off], K, GSIConfig(rule="release"))[0]
    assert rel.replaced == (rel.iou_new - rel.iou_old > 0.05)
    assert rel.iou_old == pytest.approx(r0.iou_old) and rel.iou_new == pytest.approx(r0.iou_new)


def test_gsi_skips(car, mask) -> None:
    empty = np.zeros_like(mask)
    res = geometric_state_init([CarInput(*car, R_TRUE, [1.0, 1.6, -2.0], mask),
                                CarInput(*car, R_TRUE, T_TRUE, empty)], K)
    assert [r.reason for r in res] == [G_BEHIND, G_NO_BOX]
    for r, t in zip(res, ([1.0, 1.6, -2.0], T_TRUE), strict=True):
        assert not r.replaced
        np.testing.assert_array_equal(r.t, t)


def test_skipped_cars_report_their_own_state_as_the_candidate(car, mask) -> None:
    """A skipped car's candidate is its old state and its IoUs are the old one's (no
    box-centre candidate of a missing box)."""
    res = geometric_state_init([CarInput(*car, R_TRUE, [1.0, 1.6, -2.0], mask),
                                CarInput(*car, R_TRUE, T_TRUE, np.zeros_like(mask))], K)
    for r, t in zip(res, ([1.0, 1.6, -2.0], T_TRUE), strict=True):
        np.testing.assert_array_equal(r.t_candidate, t)
        assert r.iou_new == r.iou_old


def test_a_mask_window_without_a_box_centres_on_its_image_box(car, mask) -> None:
    """Without a detector box the candidate centres on the mask's box in the image frame: a
    mask given as a window at an origin gives exactly what the whole-image mask gives."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    v0, u0 = int(rows[0]) - 3, int(cols[0]) - 5
    window = mask[v0:int(rows[-1]) + 4, u0:int(cols[-1]) + 6]
    t0 = T_TRUE + [0.6, -0.3, 0.0]
    whole, win = geometric_state_init(
        [CarInput(*car, R_TRUE, t0, mask), CarInput(*car, R_TRUE, t0, window,
                                                    mask_origin=(u0, v0))], K)
    box = (cols[0], rows[0], cols[-1] + 1, rows[-1] + 1)  # the mask's pixels, u1/v1 exclusive
    uc, vc = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
    np.testing.assert_allclose(whole.t_candidate, [15 * (uc - K.cx) / K.fx,
                                                   15 * (vc - K.cy) / K.fy, 15.0], rtol=1e-12)
    np.testing.assert_array_equal(win.t_candidate, whole.t_candidate)
    assert (win.replaced, win.iou_new, win.iou_old) == (whole.replaced, whole.iou_new,
                                                        whole.iou_old)
