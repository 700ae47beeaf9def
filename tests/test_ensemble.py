"""Tests of nmr6d.ensemble: the Geometric Weighted Model Ensemble (GWME) and its stage.

The rule is tested on hand-built detections with tiny masks and IoUs given explicitly (no
rendering); the stage end to end through ``nmr6d.cli.main``, once with every IoU in the inputs
and once with IoUs rendered from a one-model mesh folder.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from nmr6d.cli import main
from nmr6d.detections import (
    S_ENSEMBLED,
    DetectionRecord,
    ImageDetections,
    RefineInfo,
    image_to_json,
    quat_to_label_euler,
    read_detections,
    read_detections_doc,
    write_stage_outputs,
)
from nmr6d.ensemble import BOX_IOU, box_ious, gwme
from nmr6d.geometry import Intrinsics, euler_to_quat

K = Intrinsics(100.0, 100.0, 64.0, 48.0, 128, 96)
CAR_A = (10.0, 10.0, 40.0, 30.0)
CAR_B = (80.0, 50.0, 120.0, 80.0)  # far from A: box IoU 0


def rec(box, t, *, iou: float | None = 0.5, score: float = 0.9, model_id: int = 5,
        yaw: float = 0.0) -> DetectionRecord:
    """A detection at translation t (m) with heading ``yaw`` (rad); a 2 x 2 px mask."""
    q = euler_to_quat(np.array([0.0, yaw, np.pi]))
    pose = np.concatenate([quat_to_label_euler(q), np.asarray(t, np.float64)])
    return DetectionRecord(tuple(float(x) for x in box), score, model_id, 0.8, q, pose,
                           np.ones((2, 2), bool), (int(box[0]), int(box[1])),
                           [(model_id, 0.8), (model_id + 1, 0.1)], 4.0 * (model_id + 1),
                           RefineInfo(iou_before=None if iou is None else iou / 2,
                                      iou_after=iou, iterations=3, status="refined"))


def image(*dets: DetectionRecord) -> ImageDetections:
    return ImageDetections(K.width, K.height, K, list(dets))


def near(box, d: float):
    """``box`` shifted by d px (box IoU with it well above 0.55 for small d)."""
    return tuple(x + d for x in box)


# --------------------------------------------------------------------------------------------
# The rule, on one image
# --------------------------------------------------------------------------------------------


def test_voting_removes_a_one_model_false_positive() -> None:
    inputs = [image(rec(CAR_A, [1, 0, 10])), image(rec(near(CAR_A, 1), [1, 0, 10])),
              image(rec(near(CAR_A, -1), [1, 0, 10]), rec(CAR_B, [3, 1, 20], score=0.99))]
    kept = gwme(inputs)  # default N_v = N_m = 3
    assert len(kept.detections) == 1 and kept.detections[0].box[0] < 50
    assert len(gwme(inputs, votes=2).detections) == 1
    one = gwme(inputs, votes=1)
    assert len(one.detections) == 2
    assert one.detections[0].box == CAR_B  # best score first
    with pytest.raises(ValueError, match="votes must be in 1..3"):
        gwme(inputs, votes=4)
    with pytest.raises(ValueError, match="votes"):
        gwme(inputs, votes=0)


def test_translation_is_the_iou_weighted_mean() -> None:
    ts = [[1.0, 0.0, 10.0], [2.0, -1.0, 12.0], [4.0, 3.0, 20.0]]
    inputs = [image(rec(near(CAR_A, k), ts[k])) for k in range(3)]
    out = gwme(inputs, [[0.5], [0.25], [0.25]]).detections
    assert len(out) == 1
    # (0.5 t0 + 0.25 t1 + 0.25 t2) / 1.0, by hand
    np.testing.assert_array_equal(out[0].t, [2.0, 0.5, 13.0])
    # IoUs read from the records when not given: the same numbers
    recs = [image(rec(near(CAR_A, k), ts[k], iou=w)) for k, w in enumerate([0.5, 0.25, 0.25])]
    np.testing.assert_array_equal(gwme(recs).detections[0].t, [2.0, 0.5, 13.0])
    # a general case against the formula
    w = np.array([0.9, 0.6, 0.3])
    got = gwme(inputs, [[x] for x in w]).detections[0].t
    np.testing.assert_allclose(got, (w[:, None] * np.array(ts)).sum(0) / w.sum(), rtol=1e-12)


def test_the_rest_comes_from_the_highest_iou_member() -> None:
    inputs = [image(rec(CAR_A, [1, 0, 10], score=0.95, model_id=3, yaw=0.1)),
              image(rec(near(CAR_A, 1), [2, 0, 11], score=0.60, model_id=7, yaw=0.7)),
              image(rec(near(CAR_A, -1), [3, 0, 12], score=0.80, model_id=9, yaw=-0.4))]
    out = gwme(inputs, [[0.5], [0.9], [0.7]]).detections
    assert len(out) == 1
    d, src = out[0], inputs[1].detections[0]
    assert d.source == 1 and d.model_id == 7 and d.score == 0.60 and d.box == src.box
    np.testing.assert_array_equal(d.quat, src.quat)
    np.testing.assert_array_equal(d.pose[:3], src.pose[:3])
    assert d.top_models == src.top_models and d.area == src.area
    assert d.class_prob == src.class_prob and d.mask_origin == src.mask_origin
    np.testing.assert_array_equal(d.mask_window, src.mask_window)
    assert d.refine.status == S_ENSEMBLED and d.refine.reason == "gwme"
    # the records' own IoUs are kept (the given ious only order and weigh)
    assert d.refine.iou_after == src.refine.iou_after and d.refine.iou_before == 0.25
    assert d.refine.iterations == 3
    assert not np.array_equal(d.t, src.t)  # the merged translation
    # the inputs are not changed
    assert src.refine.status == "refined" and src.source is None


def test_ties_are_deterministic() -> None:
    a = image(rec(CAR_A, [1, 0, 10], model_id=3))
    b = image(rec(near(CAR_A, 1), [2, 0, 10], model_id=7))
    # equal IoU: the lower model index heads the cluster, whichever model that is
    assert gwme([a, b], [[0.6], [0.6]]).detections[0].model_id == 3
    assert gwme([b, a], [[0.6], [0.6]]).detections[0].model_id == 7
    # equal IoU within one model: the earlier detection
    two = image(rec(CAR_A, [1, 0, 10], model_id=11), rec(near(CAR_A, 1), [5, 0, 10], model_id=12))
    assert gwme([two, b], [[0.6, 0.6], [0.6]]).detections[0].model_id == 11
    # and the same result every time
    runs = {json.dumps(image_to_json(gwme([a, b, two], [[0.6], [0.6], [0.6, 0.6]], votes=1)))
            for _ in range(3)}
    assert len(runs) == 1


def test_box_iou_exactly_at_the_threshold_joins_the_cluster() -> None:
    wide, at, below = (0.0, 0.0, 100.0, 10.0), (0.0, 0.0, 55.0, 10.0), (0.0, 0.0, 54.9, 10.0)
    assert box_ious(wide, np.array([at]))[0] == BOX_IOU == 0.55  # 550 / 1000 exactly
    assert box_ious(wide, np.array([below]))[0] < BOX_IOU
    m0 = image(rec(wide, [1, 0, 10]))
    assert len(gwme([m0, image(rec(at, [1, 0, 10]))]).detections) == 1  # >=: one cluster
    # just below: two clusters of one model each; two votes drop both, one vote keeps both
    assert len(gwme([m0, image(rec(below, [1, 0, 10]))]).detections) == 0
    assert len(gwme([m0, image(rec(below, [1, 0, 10]))], votes=1).detections) == 2
    assert box_ious(wide, np.array([(0.0, 0.0, 0.0, 0.0)]))[0] == 0.0  # zero area: no 0/0


def test_all_zero_ious_fall_back_to_the_plain_mean() -> None:
    inputs = [image(rec(CAR_A, [1, 0, 10])), image(rec(near(CAR_A, 1), [3, 2, 14]))]
    out = gwme(inputs, [[0.0], [0.0]]).detections
    assert len(out) == 1
    np.testing.assert_array_equal(out[0].t, [2.0, 1.0, 12.0])
    assert out[0].source == 0  # a 0-0 tie: the lower model index


def test_a_models_duplicates_count_once() -> None:
    # model 0 boxed the car twice: one vote, and one translation (its best) in the mean
    m0 = image(rec(CAR_A, [1, 0, 10]), rec(near(CAR_A, 1), [9, 0, 10]))
    m1 = image(rec(near(CAR_A, -1), [3, 0, 10]))
    assert len(gwme([m0, image()], [[0.8, 0.4], []]).detections) == 0  # 2 votes needed
    out = gwme([m0, m1], [[0.8, 0.4], [0.2]]).detections
    assert len(out) == 1
    np.testing.assert_allclose(out[0].t, [(0.8 * 1 + 0.2 * 3) / 1.0, 0, 10], rtol=1e-12)


def test_mean_ensemble_orders_by_score_and_averages_plainly() -> None:
    inputs = [image(rec(CAR_A, [1, 0, 10], score=0.95, model_id=3)),
              image(rec(near(CAR_A, 1), [4, 0, 16], score=0.50, model_id=7))]
    ious = [[0.2], [0.8]]
    g = gwme(inputs, ious).detections[0]
    m = gwme(inputs, ious, mean=True).detections[0]
    assert (g.model_id, g.source, g.score) == (7, 1, 0.50)  # highest IoU
    assert (m.model_id, m.source, m.score) == (3, 0, 0.95)  # highest score
    np.testing.assert_allclose(g.t, [0.2 * 1 + 0.8 * 4, 0, 0.2 * 10 + 0.8 * 16], rtol=1e-12)
    np.testing.assert_array_equal(m.t, [2.5, 0.0, 13.0])
    assert m.refine.reason == "mean" and m.refine.status == S_ENSEMBLED


def test_output_best_score_first_and_input_errors() -> None:
    cars = [(0.0, 0.0, 10.0, 10.0), (30.0, 0.0, 40.0, 10.0), (60.0, 0.0, 70.0, 10.0)]
    scores = [0.5, 0.9, 0.7]
    dets = [rec(b, [k, 0, 10], score=s)
            for k, (b, s) in enumerate(zip(cars, scores, strict=True))]
    out = gwme([image(*dets), image(*dets)], [[0.9, 0.1, 0.5]] * 2).detections
    assert [d.score for d in out] == [0.9, 0.7, 0.5]
    with pytest.raises(ValueError, match="model 1, detection 1 has no mesh-mask IoU"):
        gwme([image(rec(CAR_A, [1, 0, 10])), image(rec(CAR_A, [1, 0, 10], iou=None))])
    with pytest.raises(ValueError, match="not in"):
        gwme([image(rec(CAR_A, [1, 0, 10])), image(rec(CAR_A, [1, 0, 10]))], [[0.5], [1.5]])
    other = ImageDetections(64, 48, K, [])
    with pytest.raises(ValueError, match="not the same image"):
        gwme([image(), other])


# --------------------------------------------------------------------------------------------
# The stage, end to end through the command line
# --------------------------------------------------------------------------------------------


def _three_models() -> list[dict[str, ImageDetections]]:
    """Three models' detections of images i0..i2 (IoUs filled); model 2 lacks image i2."""
    rng = np.random.default_rng(7)
    models = []
    for m in range(3):
        res = {}
        for i in range(3 if m < 2 else 2):
            dets = [rec(near(CAR_A, m), [1 + i, 0.1 * m, 10 + m], iou=float(rng.uniform(.3, .9)),
                        score=float(rng.uniform(.5, 1)), model_id=m + i),
                    rec(near(CAR_B, -m), [4, 1, 20 + i], iou=float(rng.uniform(.3, .9)),
                        score=float(rng.uniform(.5, 1)), model_id=10 + m)]
            if m == 1 and i == 0:
                dets.append(rec((50.0, 0.0, 60.0, 8.0), [0, -1, 30], iou=0.99, score=0.99))
            res[f"i{i}"] = image(*dets)
        models.append(res)
    return models


def test_stage_end_to_end(tmp_path, capsys) -> None:
    models = _three_models()
    paths = []
    for m, res in enumerate(models):
        write_stage_outputs(tmp_path / f"m{m}", res, {"stage": "refine"})
        paths.append(str(tmp_path / f"m{m}" / "detections.json"))
    paths[0] = str(tmp_path / "m0")  # a stage folder works as well as its file
    base = ["ensemble", "--detections", *paths, "--no-progress"]
    assert main([*base, "--out", str(tmp_path / "o1")]) == 0
    err = capsys.readouterr().err
    assert "1 image(s) missing from" in err and "m2" in err and "i2" in err

    got, meta = read_detections_doc(tmp_path / "o1")
    assert list(got) == ["i0", "i1", "i2"]
    # the stage's default N_v is a majority (2 of 3), not the paper's all (3)
    assert meta["stage"] == "ensemble" and meta["votes"] == 2 and meta["mean"] is False
    assert meta["inputs"][0].endswith("detections.json") and len(meta["inputs"]) == 3
    # the mean of the per-image seconds the runner recorded (out/images/<id>.json)
    per_image = [json.loads((tmp_path / "o1" / "images" / f"{i}.json").read_text())
                 ["result"]["seconds"] for i in got]
    assert min(per_image) > 0
    assert meta["seconds_per_image"] == pytest.approx(float(np.mean(per_image)), rel=1e-12)
    for iid in got:  # the stage is gwme per image (a missing image: no detections)
        ins = [res.get(iid, image()) for res in models]
        assert image_to_json(got[iid]) == image_to_json(gwme(ins, votes=2))
    assert len(got["i0"].detections) == 2  # model 1's extra car has one vote of 3
    assert len(got["i2"].detections) == 2  # model 2 saw nothing there: 2 of 3 still agree
    # the paper's N_v = N_m: a car must be seen by all three, so i2 keeps none
    assert main([*base, "--out", str(tmp_path / "o5"), "--votes", "3"]) == 0
    assert read_detections(tmp_path / "o5")["i2"].detections == []
    assert (tmp_path / "o1" / "submission.csv").read_text().startswith("ImageId")
    assert sorted(p.name for p in (tmp_path / "o1" / "results").iterdir())[:2] == [
        "i0.json", "i1.json"]

    # --votes 1 keeps model 1's extra car; --mean is a different merge
    assert main([*base, "--out", str(tmp_path / "o3"), "--votes", "1"]) == 0
    assert len(read_detections(tmp_path / "o3")["i0"].detections) == 3
    assert main([*base, "--out", str(tmp_path / "o4"), "--mean"]) == 0
    mean = read_detections(tmp_path / "o4")
    assert [d.refine.reason for d in mean["i0"].detections] == ["mean", "mean"]
    assert not np.array_equal(mean["i0"].detections[0].t, got["i0"].detections[0].t)

    # two processes: the same detections
    assert main([*base, "--out", str(tmp_path / "o2"), "--workers", "2"]) == 0
    two = read_detections(tmp_path / "o2")
    assert {k: image_to_json(v) for k, v in two.items()} == {
        k: image_to_json(v) for k, v in got.items()}


def test_stage_renders_missing_ious_from_the_data_folder(tmp_path, capsys) -> None:
    from nmr6d.corpus import builtin_corpus, write_corpus
    from nmr6d.synth import render_alone

    cm = builtin_corpus()[20]
    write_corpus(tmp_path / "data" / "car_models_json", {20: cm})
    Kd = Intrinsics.kaggle(0.1)
    pose = np.array([0.1, 0.4, np.pi, 1.0, 1.5, 15.0])
    mask, u0, v0, _ = render_alone([(cm.pose_vertices(), cm.faces)], pose[None], Kd)[0]
    box = (float(u0), float(v0), float(u0 + mask.shape[1]), float(v0 + mask.shape[0]))
    q = euler_to_quat(pose[:3])

    def det(t, model_id=20) -> DetectionRecord:
        return DetectionRecord(box, 0.9, model_id, 0.9, q, np.concatenate([pose[:3], t]),
                               mask, (u0, v0))

    shifted = pose[3:] + [0.4, 0.0, 0.5]
    for m, t in enumerate([pose[3:], shifted]):
        res = {"a": ImageDetections(Kd.width, Kd.height, Kd, [det(t)]),
               "b": ImageDetections(Kd.width, Kd.height, Kd, [det(t, model_id=33)])}
        write_stage_outputs(tmp_path / f"p{m}", res, {"stage": "predict"})
    args = ["ensemble", "--detections", str(tmp_path / "p0"), str(tmp_path / "p1"),
            "--no-progress", "--out", str(tmp_path / "o")]

    # no --data: one line naming the file that lacks IoUs
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "p0" in err[0] and "--data" in err[0]

    assert main([*args, "--data", str(tmp_path / "data")]) == 0
    err = capsys.readouterr().err
    assert "1 image(s) failed" in err and "model id 33" in err  # reported, not fatal
    out, meta = read_detections_doc(tmp_path / "o")
    assert list(out) == ["a", "b"] and meta["computed_ious"] == 2 and "b" in meta["failed"]
    assert out["b"].detections == []  # a failed image keeps its (empty) row
    (d,) = out["a"].detections
    assert d.source == 0 and d.refine.iou_after > 0.99  # the pose that made the mask
    assert d.refine.iou_before == d.refine.iou_after
    # the other model's IoU is lower, so its weight is smaller: t nearer the true one
    assert np.linalg.norm(d.t - pose[3:]) < np.linalg.norm(d.t - shifted)


@pytest.mark.parametrize("extra, names", [
    (["--detections", "ONE"], "at least 2"),
    (["--detections", "ONE", "MISSING"], "MISSING"),
    (["--detections", "ONE", "ONE", "--votes", "3"], "--votes must be in 1..2"),
])
def test_cli_errors_are_one_line(tmp_path, capsys, extra, names) -> None:
    write_stage_outputs(tmp_path / "one", {"x": image(rec(CAR_A, [1, 0, 10]))})
    one = str(tmp_path / "one" / "detections.json")
    extra = [one if a == "ONE" else str(tmp_path / "nope.json") if a == "MISSING" else a
             for a in extra]
    names = str(tmp_path / "nope.json") if names == "MISSING" else names
    assert main(["ensemble", *extra, "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nmr6d ensemble: error:") and names in err[0]
