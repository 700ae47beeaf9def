"""``--mesh-choice expected`` (nmr6d.refine.expected, the refine stage's "expected" choice):
the weighted mean equals its formula, equal candidates give that candidate, a candidate of
probability 0 has no weight, the recorded IoU is the fused pose's, the option parses, is
refused without --top-k >= 2 and is part of the stage's identity."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nmr6d.cli import build_parser, main
from nmr6d.corpus import builtin_corpus
from nmr6d.detections import (
    S_REFINED,
    DetectionRecord,
    ImageDetections,
    RefineInfo,
    quat_to_label_euler,
)
from nmr6d.errors import UsageError
from nmr6d.geometry import Intrinsics, euler_to_quat, quat_to_matrix
from nmr6d.refine import expected as ex
from nmr6d.refine import stage
from nmr6d.refine.cli import config_from_args
from nmr6d.refine.settings import StageConfig
from nmr6d.refine.windows import native_ious, projected_box

K = Intrinsics.kaggle(0.25)
T0 = np.array([1.0, 1.6, 15.0])
TS = np.array([[1.0, 1.6, 15.0], [1.3, 1.5, 18.0], [0.7, 1.9, 12.0]])


# --- the mean ----------------------------------------------------------------------------------


def test_weighted_mean_in_metres_is_the_formula():
    w = np.array([0.5, 0.3, 0.2])
    got = ex.mean_translation(TS, w, "metres")
    want = (0.5 * TS[0] + 0.3 * TS[1] + 0.2 * TS[2]) / 1.0
    np.testing.assert_allclose(got, want, rtol=1e-15)
    # weights need not sum to 1
    np.testing.assert_allclose(ex.mean_translation(TS, 4 * w, "metres"), want, rtol=1e-15)


def test_weighted_mean_in_image_coordinates_is_the_formula():
    w = np.array([0.5, 0.3, 0.2])
    z = np.exp(0.5 * np.log(15.0) + 0.3 * np.log(18.0) + 0.2 * np.log(12.0))
    x = z * (0.5 * 1.0 / 15 + 0.3 * 1.3 / 18 + 0.2 * 0.7 / 12)
    y = z * (0.5 * 1.6 / 15 + 0.3 * 1.5 / 18 + 0.2 * 1.9 / 12)
    np.testing.assert_allclose(ex.mean_translation(TS, w, "image"), [x, y, z], rtol=1e-14)


@pytest.mark.parametrize("rule", ex.RULES, ids=lambda r: r.name)
def test_equal_candidates_give_that_candidate(rule):
    ts = np.stack([TS[1]] * 3)
    got = ex.expected_translation(ts, [0.5, 0.3, 0.2], [0.7, 0.8, 0.6], rule, 0)
    np.testing.assert_array_equal(got, TS[1])


@pytest.mark.parametrize("space", ex.SPACES)
def test_a_zero_probability_candidate_has_no_weight(space):
    rule = ex.ExpectedRule("p", space, "best")
    far = TS.copy()
    far[2] = [50.0, -20.0, 90.0]  # wherever candidate 2 went, it does not count
    a = ex.expected_translation(far, [0.6, 0.4, 0.0], [0.8, 0.8, 0.8], rule, 0)
    b = ex.expected_translation(TS[:2], [0.6, 0.4], [0.8, 0.8], rule, 0)
    np.testing.assert_allclose(a, b, rtol=1e-14)
    # p*iou too; and an IoU of 0 removes a candidate from the iou weights
    pi = ex.ExpectedRule("p*iou", space, "best")
    np.testing.assert_allclose(ex.expected_translation(far, [0.6, 0.4, 0.0], [0.8, 0.7, 0.9],
                                                       pi, 0),
                               ex.expected_translation(TS[:2], [0.6, 0.4], [0.8, 0.7], pi, 0),
                               rtol=1e-14)
    io = ex.ExpectedRule("iou", space, "best")
    np.testing.assert_allclose(ex.expected_translation(far, [0.6, 0.4, 0.3], [0.8, 0.7, 0.0],
                                                       io, 0),
                               ex.expected_translation(TS[:2], [0.6, 0.4], [0.8, 0.7], io, 0),
                               rtol=1e-14)


def test_no_weight_at_all_keeps_the_fallback_candidate():
    got = ex.expected_translation(TS, [0.0, 0.0, 0.0], [0.5, 0.5, 0.5], ex.CHOSEN, 2)
    np.testing.assert_array_equal(got, TS[2])


def test_a_bad_rule_is_refused():
    with pytest.raises(ValueError, match="weights"):
        ex.ExpectedRule("q", "image", "best")


# --- the stage ---------------------------------------------------------------------------------


def _detection(top: list[tuple[int, float]]) -> DetectionRecord:
    """A detection whose box mask is where the predicted mesh projects at T0 (so IoUs move
    with the translation)."""
    q = euler_to_quat(np.array([0.15, 0.4, np.pi]))
    v = builtin_corpus()[top[0][0]].pose_vertices()
    box = tuple(float(np.round(b)) for b in
                projected_box(v, quat_to_matrix(q), T0, K, 0.1))
    pose = np.concatenate([quat_to_label_euler(q), T0])
    mask = np.ones((int(box[3] - box[1]), int(box[2] - box[0])), bool)
    return DetectionRecord(box, 0.9, top[0][0], top[0][1], q, pose, mask,
                           (int(box[0]), int(box[1])), top, float(mask.sum()),
                           RefineInfo(iou_before=0.4, iou_after=0.4, iterations=0,
                                      status="unchanged"))


TOP = [(20, 0.5), (5, 0.3), (60, 0.2)]
FITTED = {20: 0.6, 5: 0.9, 60: 0.7}  # the IoUs "NMR fitted": model 5 is the best refined
SHIFT = {20: [0.0, 0.0, 0.0], 5: [0.3, -0.1, 2.0], 60: [-0.2, 0.1, -1.5]}


def _fake_refiner(monkeypatch):
    def fake(cars, K_, cfg, rc, timing, groups, soft=None, renders=None):
        return [stage._Outcome(c.t, c.t + SHIFT[c.model_id], c.R, 0.4, FITTED[c.model_id], 3,
                               True, "stop_iou") for c in cars]

    monkeypatch.setattr(stage, "_refine_cars", fake)


def _run(monkeypatch, choice, top=TOP):
    _fake_refiner(monkeypatch)
    corpus = builtin_corpus()
    models = {m: corpus[m] for m, _ in top}
    im = ImageDetections(K.width, K.height, K, [_detection(top)])
    cfg = StageConfig(gsi="off", top_k=3, mesh_choice="expected")
    res, _ = stage.refine_detections_choices(im, models, cfg, [choice])
    return res[0].detections[0], models


def test_the_stage_takes_the_chosen_rules_mean_and_pose(monkeypatch):
    """The car's translation is the rule's mean of the candidates' refined translations, its
    model and class probability the best refined IoU's candidate's, its status refined."""
    rule = ex.ExpectedRule("p", "metres", "best")
    d, _ = _run(monkeypatch, rule)
    want = sum(p * (T0 + SHIFT[m]) for m, p in TOP) / sum(p for _, p in TOP)
    np.testing.assert_allclose(d.t, want, rtol=1e-12)
    assert d.model_id == 5 and d.class_prob == 0.3 and d.refine.status == S_REFINED
    d1, _ = _run(monkeypatch, ex.ExpectedRule("p", "metres", "top-1"))
    assert d1.model_id == 20 and d1.class_prob == 0.5
    np.testing.assert_allclose(d1.t, want, rtol=1e-12)


def test_the_stage_default_expected_is_the_chosen_rule(monkeypatch):
    _fake_refiner(monkeypatch)
    corpus = builtin_corpus()
    models = {m: corpus[m] for m, _ in TOP}
    im = ImageDetections(K.width, K.height, K, [_detection(TOP)])
    cfg = StageConfig(gsi="off", top_k=3, mesh_choice="expected")
    a, _ = stage.refine_detections(im, models, cfg)
    b, _ = stage.refine_detections_choices(im, models, cfg, [ex.CHOSEN])
    np.testing.assert_array_equal(a.detections[0].t, b[0].detections[0].t)
    assert a.detections[0].refine == b[0].detections[0].refine


def test_the_recorded_iou_is_the_fused_poses(monkeypatch):
    """refine.iou_after is the hard IoU against the binarised mask of the chosen mesh at the
    fused translation: not the fitted IoU, nor the chosen candidate's unfused one."""
    rule = ex.ExpectedRule("p", "image", "best")
    d, models = _run(monkeypatch, rule)
    car = stage.car_input(d, models[d.model_id])
    fused = native_ious([car], K, car.R[None], d.t[None])[0]
    unfused = native_ious([car], K, car.R[None], (T0 + SHIFT[5])[None])[0]
    assert abs(fused - unfused) > 1e-3  # the test can tell them apart
    assert d.refine.iou_after == pytest.approx(fused, abs=1e-12)
    assert d.refine.iou_after != FITTED[5]


def test_choices_made_from_the_same_candidates_do_not_change_each_other(monkeypatch):
    """The candidates' outcomes are copied, not edited: with mask probabilities fitted, the
    "refined" choice re-measures its IoUs against the binarised mask, and an expected choice
    made after it still picks its pose by the IoUs NMR fitted."""
    _fake_refiner(monkeypatch)
    corpus = builtin_corpus()
    models = {m: corpus[m] for m, _ in TOP}
    d = dataclasses.replace(_detection(TOP), mask_probs=np.full((28, 28), 0.9, np.float32))
    im = ImageDetections(K.width, K.height, K, [d])
    cfg = StageConfig(gsi="off", top_k=3, mesh_choice="expected")
    rule = ex.ExpectedRule("p", "metres", "best")
    alone, _ = stage.refine_detections_choices(im, models, cfg, [rule])
    both, _ = stage.refine_detections_choices(im, models, cfg, ["refined", rule])
    assert alone[0].detections[0].model_id == 5
    assert both[1].detections[0].model_id == 5
    assert both[1].detections[0].refine == alone[0].detections[0].refine
    np.testing.assert_array_equal(both[1].detections[0].t, alone[0].detections[0].t)
    assert both[0].detections[0].model_id == 5  # the best fitted IoU's candidate
    np.testing.assert_array_equal(both[0].detections[0].t, T0 + SHIFT[5])


# --- the option --------------------------------------------------------------------------------

REFINE = ["refine", "--data", "d", "--detections", "x.json", "--out", "o"]


def test_the_option_parses_into_the_stage_config():
    args = build_parser(REFINE).parse_args([*REFINE, "--top-k", "5", "--mesh-choice",
                                            "expected"])
    cfg = config_from_args(args)
    assert cfg.mesh_choice == "expected" and cfg.top_k == 5


@pytest.mark.parametrize("extra", [[], ["--top-k", "1"]])
def test_expected_without_top_k_2_is_refused(capsys, extra, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main([*REFINE, "--mesh-choice", "expected", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nmr6d refine: error: ") and "--top-k" in err[0]
    with pytest.raises(UsageError, match="--top-k 2"):
        StageConfig(top_k=1, mesh_choice="expected")


def test_the_mesh_choice_and_the_rule_are_in_the_stage_key(monkeypatch):
    base = StageConfig(top_k=3, mesh_choice="refined")
    e = dataclasses.replace(base, mesh_choice="expected")
    assert base.to_json() != e.to_json()
    assert StageConfig.from_json(e.to_json()) == e
    before = e.to_json()
    monkeypatch.setattr(ex, "CHOSEN", ex.ExpectedRule("iou", "metres", "top-1"))
    assert e.to_json() != before  # a changed rule is not resumed


# --- the choice on validation -----------------------------------------------------------------


def test_the_choice_is_the_best_a3dp_rel_among_the_expected_rows():
    from nmr6d.study.mesh_expected import agrees, choice_name, choose

    def row(rel):
        return {"rel": rel, "abs": {"AP": 0.1}}

    a, b = ex.RULES[0], ex.RULES[3]
    rows = {"top-1": row(0.9), choice_name(5, "refined"): row(0.8),
            choice_name(3, a): row(0.2), choice_name(5, b): row(0.3), choice_name(5, a): row(0.1)}
    c = choose(rows)
    assert c["row"] == choice_name(5, b) and c["K"] == 5
    assert ex.ExpectedRule(**c["rule"]) == b
    assert agrees({"rel": 0.01, "abs": 0.002}, {"rel": 0.003, "abs": 0.0001})
    assert not agrees({"rel": 0.01, "abs": 0.002}, {"rel": 0.003, "abs": -0.0001})
