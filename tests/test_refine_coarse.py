"""The optional coarse-to-fine setting (``RefineConfig.coarse_steps``, ``--coarse-steps``): the
first N gradient steps render their windows at half the window scale, their IoUs neither
compete for keep-best nor stop a car; off (the default) the steps are what they were.

The scene is test_refine's: corpus car 20 at a=0.15, b=0.4, c=pi, t* = (1.0, 1.6, 15) m in
Intrinsics.kaggle(0.25).
"""

from __future__ import annotations

import numpy as np
import pytest
from cli_checks import one_error
from scene import R_TRUE, T_TRUE, K

from nmr6d.cli import main
from nmr6d.refine import CarInput, RefineConfig, core, refine_car
from nmr6d.refine.types import COARSE_SCALE, R_CONVERGED, R_STOP_IOU

DELTA = np.array([0.2, 0.0, 1.05])


def _windows(monkeypatch) -> list[tuple[float, object]]:
    """Spy on the steps' windows: (scale, window) per make_window call of core."""
    calls: list[tuple[float, object]] = []
    real = core.make_window

    def spy(boxes, K_, max_px, margin=0.1, margin_px=4.0, scale=1.0):
        w = real(boxes, K_, max_px, margin, margin_px, scale)
        if boxes:  # not the inactive cars' dummy window
            calls.append((scale, w, real(boxes, K_, max_px, margin, margin_px)))
        return w

    monkeypatch.setattr(core, "make_window", spy)
    return calls


def test_coarse_steps_halve_the_early_windows(car, mask, monkeypatch) -> None:
    """With coarse_steps=4 the steps' first 4 windows hold the same image pixels at half the
    window pixels a side, the rest are the normal windows; the history keeps one IoU per step
    and the chosen pose is a fine step's (or the start)."""
    calls = _windows(monkeypatch)
    cfg = RefineConfig(optimizer="rprop", iterations=8, coarse_steps=4, stop_iou=1.0)
    r = refine_car(CarInput(*car, R_TRUE, T_TRUE + DELTA, mask), K, cfg)
    assert len(calls) == 9 and len(r.history) == 9
    for k, (scale, w, normal) in enumerate(calls):
        assert scale == (COARSE_SCALE if k < 4 else 1.0)
        assert (w.u0, w.v0, w.u1, w.v1) == (normal.u0, normal.v0, normal.u1, normal.v1)
        if k < 4:
            assert abs(w.out_w - 0.5 * normal.out_w) <= 1 and abs(w.out_h - 0.5 * normal.out_h) <= 1
        else:
            assert w == normal
    assert r.best_iteration == 0 or r.best_iteration >= 4
    assert r.iou_best > r.iou_start


def test_coarse_steps_off_are_the_normal_steps(car, mask, monkeypatch) -> None:
    """coarse_steps=0 (the default) renders every step at the normal scale and gives what a
    configuration without the field gives, bit for bit."""
    calls = _windows(monkeypatch)
    c = CarInput(*car, R_TRUE, T_TRUE + DELTA, mask)
    a = refine_car(c, K, RefineConfig(optimizer="rprop", iterations=6, coarse_steps=0))
    assert calls and all(scale == 1.0 for scale, _, _ in calls)
    b = refine_car(c, K, RefineConfig(optimizer="rprop", iterations=6))
    np.testing.assert_array_equal(a.t, b.t)
    assert a.history == b.history and a.iou_best == b.iou_best


def test_a_coarse_step_neither_stops_a_car_nor_is_kept(car, mask) -> None:
    """At the truth a car stops at once (IoU > stop_iou); with coarse steps it takes them all
    before its first fine IoU may stop it, and keep-best never picks a coarse step."""
    c = CarInput(*car, R_TRUE, T_TRUE, mask)
    plain = refine_car(c, K, RefineConfig(optimizer="rprop", iterations=6))
    assert plain.iterations == 0 and plain.reason == R_STOP_IOU
    coarse = refine_car(c, K, RefineConfig(optimizer="rprop", iterations=6, coarse_steps=3))
    assert coarse.iterations >= 3
    assert coarse.best_iteration == 0 or coarse.best_iteration >= 3
    moved = refine_car(CarInput(*car, R_TRUE, T_TRUE + DELTA, mask), K,
                       RefineConfig(optimizer="rprop", iterations=6, coarse_steps=5,
                                    stop_iou=1.0))
    assert moved.best_iteration in (0, 5, 6)
    # rprop's step-size stop waits for the first fine step too (stop_step 0.99: at once)
    quick = refine_car(CarInput(*car, R_TRUE, T_TRUE + DELTA, mask), K,
                       RefineConfig(optimizer="rprop", iterations=6, coarse_steps=3,
                                    stop_step=0.99, stop_iou=1.0))
    assert quick.iterations >= 4 and quick.reason == R_CONVERGED


def test_coarse_steps_validation_and_cli(capsys) -> None:
    """coarse_steps must be an integer in [0, iterations]; --coarse-steps sets it (absent or
    0: the preset's settings unchanged) and a bad value is one error line."""
    from nmr6d.cli import build_parser
    from nmr6d.refine.cli import config_from_args

    for bad in (-1, 21, 1.5, True):
        with pytest.raises(ValueError, match="coarse_steps"):
            RefineConfig(coarse_steps=bad)
    assert RefineConfig(iterations=5, coarse_steps=5).coarse_steps == 5
    p = build_parser()
    base = ["refine", "--data", "d", "--detections", "x", "--out", "o"]
    assert "coarse_steps" not in config_from_args(p.parse_args(base)).refine
    assert "coarse_steps" not in config_from_args(p.parse_args([*base, "--coarse-steps", "0"])
                                                  ).refine
    assert config_from_args(p.parse_args([*base, "--coarse-steps", "5"])
                            ).refine["coarse_steps"] == 5
    assert main([*base, "--coarse-steps", "30"]) == 2
    one_error(capsys, "refine", "coarse_steps", "30")
