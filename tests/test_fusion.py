"""Fusion of the refined translation with the start (nmr6d.refine.fusion): the fitted weights,
the fused translation, the calibration file, and the stage's --fusion against the fused
translation and IoU computed by hand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nmr6d import synth
from nmr6d.corpus import builtin_corpus
from nmr6d.data import load_kaggle
from nmr6d.detections import S_REFINED, read_detections, write_stage_outputs
from nmr6d.errors import UsageError
from nmr6d.geometry import Intrinsics, project
from nmr6d.gt_detections import gt_image_detections
from nmr6d.refine import RefineConfig
from nmr6d.refine.fusion import FusionCalibration, fit_fusion, fuse_translation
from nmr6d.refine.settings import StageConfig
from nmr6d.refine.stage import load_models, refine

K = Intrinsics(500.0, 510.0, 320.0, 240.0, 640, 480)


def test_fit_fusion_is_the_inverse_variance_weight() -> None:
    """Independent errors of sigma 1 (start) and 2 (fit): the best weight of the fit is
    1 / (1 + 4) = 0.2; errors the fit shares with the start move the weight as least squares
    says; a coordinate the fit never moved keeps weight 1; weights stay in [0, 1]."""
    rng = np.random.default_rng(0)
    n = 40000
    r0 = rng.normal(0, 1.0, (n, 3))
    rf = rng.normal(0, 2.0, (n, 3))
    rf[:, 1] = 1.5 * r0[:, 1]  # the fit amplifies the start's error: a negative weight
    rf[:, 2] = r0[:, 2]  # never moved
    cal = fit_fusion(r0, rf, np.full(n, 50.0), bins=1)
    w = np.asarray(cal.weight[0])
    assert abs(w[0] - 0.2) < 0.01
    assert w[1] == 0.0  # least squares wants a negative weight: clipped
    assert w[2] == 1.0
    # two size bins with different noise get their own weights
    s = np.r_[np.full(n // 2, 20.0), np.full(n // 2, 200.0)]
    rf2 = np.where(s[:, None] < 100, rng.normal(0, 3.0, (n, 3)), rng.normal(0, 0.5, (n, 3)))
    cal2 = fit_fusion(r0, rf2, s, bins=2)
    lo, hi = cal2.weight_for(np.array([20.0, 200.0]))
    assert abs(lo[0] - 0.1) < 0.02 and abs(hi[0] - 0.8) < 0.02
    assert cal2.counts == (n // 2, n // 2)


def test_fuse_translation_blends_image_position_and_log_depth() -> None:
    t0 = np.array([[1.0, 0.5, 10.0], [-2.0, 1.0, 30.0]])
    tf = np.array([[1.3, 0.4, 12.0], [-2.2, 1.1, 27.0]])
    S = np.array([80.0, 30.0])
    np.testing.assert_allclose(fuse_translation(K, S, t0, tf, np.zeros((2, 3))), t0, atol=1e-12)
    np.testing.assert_allclose(fuse_translation(K, S, t0, tf, np.ones((2, 3))), tf, atol=1e-12)
    half = fuse_translation(K, S, t0, tf, np.full((2, 3), 0.5))
    np.testing.assert_allclose(half[:, 2], np.sqrt(t0[:, 2] * tf[:, 2]))
    uv = [project(t, K)[0] for t in (t0, tf, half)]
    np.testing.assert_allclose(uv[2], 0.5 * (uv[0] + uv[1]), atol=1e-9)
    # S only picks the bin: the blend is the same at any size
    np.testing.assert_allclose(fuse_translation(K, 3 * S, t0, tf, np.full((2, 3), 0.5)), half)


def test_calibration_file_round_trip_and_errors(tmp_path: Path) -> None:
    kw = {"optimizer": "rprop", "prior_sigma": (0.1, 0.2, 0.3)}
    cal = FusionCalibration((40.0,), ((0.1, 0.2, 0.3), (0.5, 0.6, 1.0)), (3, 4), kw)
    cal.save(tmp_path / "f.json")
    back = FusionCalibration.load(tmp_path / "f.json")
    assert back == cal
    assert back.holds_for(RefineConfig(**kw))
    assert not back.holds_for(RefineConfig(optimizer="rprop"))
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        FusionCalibration((40.0,), ((0.1, 0.2, 1.5), (0.5, 0.6, 1.0)), (3, 4))
    with pytest.raises(ValueError, match="edges must increase"):
        FusionCalibration((40.0, 30.0), ((0.1, 0.2, 0.3),) * 3, (1, 1, 1))
    with pytest.raises(ValueError, match="one weight and count per bin"):
        FusionCalibration((40.0,), ((0.1, 0.2, 0.3),), (1,))
    with pytest.raises(ValueError, match="optimizer"):
        FusionCalibration((), ((0.1, 0.2, 0.3),), (3,), {"optimizer": "nope"})
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "nmr6d-prior-calibration"}))
    with pytest.raises(ValueError, match="bad.json.*format"):
        FusionCalibration.load(bad)


IDS = [2, 20]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    full = builtin_corpus()
    root = tmp_path_factory.mktemp("fusion")
    data = synth.generate_dataset(root / "data", 3, 23, 0.2, models={i: full[i] for i in IDS},
                                  model_ids=IDS, progress=False)
    ds = load_kaggle(data)
    rng = np.random.default_rng(5)
    res = {i: gt_image_detections(ds, i, rng, 0.08, 0.15, min_pixels=40) for i in ds.image_ids}
    write_stage_outputs(root / "start", res, {"stage": "gt"})
    return data, root


def _fused_by_hand(K_: Intrinsics, S: float, t0: np.ndarray, tf: np.ndarray,
                   w: tuple[float, float, float]) -> np.ndarray:
    """q0 + w (q_fit - q0) in q = (u_c / S, v_c / S, ln z), written out (m, camera frame)."""
    def q(t):
        return np.array([(K_.fx * t[0] / t[2] + K_.cx) / S, (K_.fy * t[1] / t[2] + K_.cy) / S,
                         np.log(t[2])])

    a, b = q(t0), q(tf)
    u, v, lz = a + np.asarray(w) * (b - a)
    z = np.exp(lz)
    return np.array([(u * S - K_.cx) * z / K_.fx, (v * S - K_.cy) * z / K_.fy, z])


def _full_frame_iou(d, im, model) -> float:
    """The hard IoU of detection d's mesh at its pose against its binarised mask, whole
    image (one car alone: no occlusion)."""
    from nmr6d.geometry import quat_to_matrix
    from nmr6d.render import MeshBatch, ViewSet, hard_rasterize

    h = hard_rasterize(MeshBatch.pack([(model.pose_vertices(), model.faces)]),
                       [quat_to_matrix(d.quat)], [d.t], ViewSet([im.intrinsics])).instance[0] == 0
    m = d.full_mask(im.width, im.height)
    return float((h & m).sum() / (h | m).sum())


def test_stage_fusion_equals_fusion_afterwards(scene, tmp_path: Path) -> None:
    """``refine --fusion`` moves each refined car to q0 + w (q_fit - q0) of its start and the
    unfused stage's translation (written out here, not through the fusion code), keeps the
    refined rotation, and records the hard IoU of the fused pose (rendered here, whole frame);
    cars it did not move come back as the unfused stage left them; a calibration of other
    refiner settings is refused, naming the file."""
    from nmr6d.refine.fusion import box_size
    from nmr6d.study.fusion import calibrate

    data, root = scene
    kw = {"optimizer": "rprop", "iterations": 8}
    w = (0.5, 0.25, 0.75)
    start = read_detections(root / "start")
    plain = refine(data, root / "start", tmp_path / "plain", StageConfig(gsi="off", refine=kw),
                   progress=False)
    cal = calibrate(load_kaggle(data), start, plain, kw, bins=1)
    cal = FusionCalibration(cal.edges, (w,), cal.counts, kw)
    cal.save(tmp_path / "fusion.json")
    cfg = StageConfig(gsi="off", refine=kw, fusion=str(tmp_path / "fusion.json"))
    assert "fusion_digest" in cfg.to_json() and StageConfig.from_json(cfg.to_json()) == cfg
    fused = refine(data, root / "start", tmp_path / "fused", cfg, progress=False)
    models = load_models(str(data))
    n = n_iou_moved = 0
    for iid in start:
        im = fused[iid]
        for d0, p, f in zip(start[iid].detections, plain[iid].detections, im.detections,
                            strict=True):
            if p.refine.status == S_REFINED and not np.array_equal(p.t, d0.t):
                n += 1
                want = _fused_by_hand(im.intrinsics, box_size(p), d0.t, p.t, w)
                np.testing.assert_allclose(f.t, want, rtol=1e-12, atol=1e-12)
                np.testing.assert_array_equal(f.quat, p.quat)
                iou = _full_frame_iou(f, im, models[int(f.model_id)])
                assert f.refine.iou_after == pytest.approx(iou, abs=1e-9)
                n_iou_moved += abs(iou - p.refine.iou_after) > 1e-6
                assert f.refine.iou_before == p.refine.iou_before
            else:
                np.testing.assert_array_equal(f.pose, p.pose)
                assert f.refine == p.refine
    assert n > 0 and n_iou_moved > 0  # (fusion moved cars, and their IoUs with them)
    with pytest.raises(UsageError, match="fusion.json was measured"):
        StageConfig(gsi="off", refine={"optimizer": "rprop"}, fusion=str(tmp_path / "fusion.json"))


def test_the_size_that_picks_the_bin_is_the_box_long_side() -> None:
    from nmr6d.detections import DetectionRecord
    from nmr6d.refine.fusion import box_size

    def det(box):
        return DetectionRecord(box, 0.9, 2, 0.9, np.array([1.0, 0, 0, 0]), np.zeros(6),
                               np.ones((1, 1), bool))

    assert box_size(det((10.0, 20.0, 90.0, 50.0))) == 80.0  # wide
    assert box_size(det((10.0, 20.0, 40.0, 120.5))) == 100.5  # tall
    cal = FusionCalibration((50.0,), ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)), (1, 1))
    np.testing.assert_array_equal(cal.weight_for(np.array([box_size(det((0, 0, 80, 30)))])),
                                  [[1.0, 1.0, 1.0]])


def test_the_bin_follows_the_car_not_the_frame_resolution(monkeypatch) -> None:
    """A calibration measured on quarter-scale frames picks the same bin for the same car in
    a full-resolution frame (its box 4x longer): fusion bins by the refiner's working px."""
    from nmr6d.detections import S_REFINED, DetectionRecord, ImageDetections, RefineInfo
    from nmr6d.geometry import Intrinsics
    from nmr6d.refine import fusion as fz

    def det(scale):
        box = tuple(float(v) * scale * 4 for v in (100, 200, 180, 240))  # 80 px at 0.25
        return DetectionRecord(box, 0.9, 2, 0.9, np.array([1.0, 0, 0, 0]),
                               np.array([0.1, 0.2, 3.0, 1.0, 1.5, 20.0]),
                               np.ones((1, 1), bool), refine=RefineInfo(0.5, 0.6, 3, S_REFINED))

    cal = FusionCalibration((100.0,), ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)), (1, 1))
    asked = []
    real = FusionCalibration.weight_for
    monkeypatch.setattr(FusionCalibration, "weight_for",
                        lambda self, s: asked.append(np.asarray(s).tolist()) or real(self, s))
    monkeypatch.setattr(fz, "native_ious", lambda cars, K, R, t: np.zeros(len(cars)))
    models = {2: type("M", (), {"pose_vertices": lambda self: np.eye(3), "faces":
                                np.array([[0, 1, 2]])})()}
    monkeypatch.setattr(fz, "car_input",
                        lambda d, m, sized=False: type("C", (), {"R": np.eye(3)})())
    for scale in (0.25, 1.0):
        K = Intrinsics.kaggle(scale)
        im = ImageDetections(int(K.width), int(K.height), K, [det(scale)])
        fz.fuse_detections(im, [np.array([1.0, 1.5, 22.0])], cal, models)
    assert asked == [[80.0], [80.0]]
    assert fz.bin_size(det(1.0), Intrinsics.kaggle(1.0)) == fz.box_size(det(0.25)) == 80.0
