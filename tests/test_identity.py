"""The identity diagnosis (nmr6d.study.identity, identity_gap): the per-car accuracy measures
and their chance levels, the training split recomputed from the ids, the mesh fitted to
another's box, the stage refined with per-car meshes, the top-k expected translation."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from nmr6d import synth
from nmr6d.corpus import CarModel, builtin_corpus
from nmr6d.data import load_kaggle
from nmr6d.detections import RefineInfo, read_detections, write_stage_outputs
from nmr6d.gt_detections import gt_image_detections
from nmr6d.refine.settings import StageConfig
from nmr6d.refine.stage import refine
from nmr6d.study.identity import (
    CarID,
    accuracy,
    chance,
    concentration,
    similarity_order,
    split_of,
    training_log,
)
from nmr6d.study.identity_gap import (
    best_iou,
    expected_size_pairs,
    expected_translation,
    fit_box,
    fit_dims,
    refine_scaled,
)

IDS = [2, 20, 50]


def _car(true: int, pred: int, top=(), rank: int = -1, sim: float = 0.5) -> CarID:
    top = (pred, *[m for m in top if m != pred])
    return CarID("im", 0, true, pred, top, tuple(0.1 for _ in top), 20.0, 40.0, sim, rank)


def test_accuracy_counts_and_chance_levels() -> None:
    sim = np.full((79, 79), 0.5)
    np.fill_diagonal(sim, 1.0)
    sim[2, 20] = sim[20, 2] = 0.9
    order = similarity_order(sim, IDS)
    assert order[2][:2] == [2, 20] and order[50][0] == 50
    cars = [_car(2, 2, (20,), 0, 1.0), _car(2, 20, (2, 50), 1, 0.9),
            _car(50, 20, (2,), 2, 0.5), _car(20, 50, (50,), 2, 0.5)]
    a = accuracy(cars)
    assert a["top1"] == 0.25 and a["top3"] == 0.5 and a["top5"] == 0.5
    assert a["in_5_most_similar"] == 1.0  # 3 models: all are among the 5 most similar
    assert a["mean_sim"] == pytest.approx((1.0 + 0.9 + 0.5 + 0.5) / 4)
    assert a["category"] == 0.25  # 2: 2x, 20: 3x, 50: SUV; only the first car's is right
    ch = chance(cars, sim, IDS)
    assert ch["uniform"]["top1"] == pytest.approx(1 / 3)
    # independent guess: the predicted histogram (2: 1/4, 20: 1/2, 50: 1/4) against the true
    # one (2: 1/2, 20: 1/4, 50: 1/4)
    assert ch["independent"]["top1"] == pytest.approx(0.5 * 0.25 + 0.25 * 0.5 + 0.25 * 0.25)
    c = concentration(cars)
    assert c["distinct_pred"] == 3 and c["most_predicted"][0]["model"] == 20
    assert c["most_predicted"][0]["share"] == 0.5 and c["most_predicted"][0]["precision"] == 0


def test_split_of_is_the_training_runs_split(tmp_path: Path) -> None:
    """The split recomputed from the ids of the whole set equals KaggleDataset.split of the
    generated set, and the first images of a set are those of a longer one."""
    full = builtin_corpus()
    data = synth.generate_dataset(tmp_path / "d", 6, 11, 0.1, models={i: full[i] for i in IDS},
                                  model_ids=IDS, progress=False)
    train, val = load_kaggle(data).split(0.5, 3)
    t, v = split_of(6, 11, 0.5, 3)
    assert (set(train.image_ids), set(val.image_ids)) == (t, v) and len(v) == 3
    assert split_of(6, 11, 0.5, 4) != (t, v)  # another seed, another split


def test_training_log_reads_the_shape_loss(tmp_path: Path) -> None:
    p = tmp_path / "weights.csv"
    rows = ["step,shape,w_shape"] + [f"{k + 1},{4.0 - 0.01 * k},{1.0 - 0.001 * k}"
                                     for k in range(100)]
    p.write_text("\n".join(rows) + "\n")
    log = training_log(p, 34)
    assert len(log["tenths"]) == 10 and log["tenths"][0]["steps"] == [1, 10]
    assert log["shape_first"] == pytest.approx(4.0 - 0.01 * 4.5)
    assert log["shape_drop_last_fifth"] == pytest.approx(0.2)
    assert log["w_shape_last"] == pytest.approx(1.0 - 0.099)
    assert log["uniform_nats"] == pytest.approx(np.log(34))


def test_fit_box_puts_the_mesh_in_the_other_box() -> None:
    rng = np.random.default_rng(0)
    a = CarModel(2, "a", "2x", rng.uniform(-1, 1, (30, 3)) * [0.9, 0.7, 2.0], np.zeros((1, 3)))
    b = CarModel(20, "b", "3x", rng.uniform(-1, 1, (40, 3)) * [1.0, 0.8, 2.4] + [0, -0.1, 0.2],
                 np.zeros((1, 3)))
    f = fit_box(a, b, 1000)
    np.testing.assert_allclose(f.vertices.min(0), b.vertices.min(0), atol=1e-12)
    np.testing.assert_allclose(f.vertices.max(0), b.vertices.max(0), atol=1e-12)
    np.testing.assert_allclose(f.dimensions(), b.dimensions(), atol=1e-12)
    assert f.model_id == 1000 and f.faces is not None
    # the shape is a's: the vertices are an axis-wise affine map of a's
    s = b.dimensions() / a.dimensions()
    np.testing.assert_allclose(np.diff(f.vertices, axis=0), np.diff(a.vertices, axis=0) * s,
                               atol=1e-12)
    g = fit_dims(a, np.array([1.5, 1.2, 4.0]), 1001)
    np.testing.assert_allclose(g.dimensions(), [1.5, 1.2, 4.0], atol=1e-12)
    np.testing.assert_allclose(g.vertices.min(0) + g.vertices.max(0),
                               a.vertices.min(0) + a.vertices.max(0), atol=1e-12)  # same centre


def test_expected_size_pairs_average_the_candidates_boxes(scene) -> None:
    _, _, res = scene
    full = builtin_corpus()
    iid = next(iter(res))
    d = dataclasses.replace(res[iid].detections[0], model_id=2, class_prob=0.6,
                            top_models=[(2, 0.6), (20, 0.3), (50, 0.1)])
    (pair,) = expected_size_pairs({iid: res[iid].replace_detections([d])}, full, 2)[iid]
    assert pair[:2] == [0, 2]
    want = (0.6 * full[2].dimensions() + 0.3 * full[20].dimensions()) / 0.9
    np.testing.assert_allclose(pair[2], want)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    full = builtin_corpus()
    root = tmp_path_factory.mktemp("identity")
    data = synth.generate_dataset(root / "data", 2, 29, 0.2, models={i: full[i] for i in IDS},
                                  model_ids=IDS, progress=False)
    ds = load_kaggle(data)
    rng = np.random.default_rng(2)
    res = {i: gt_image_detections(ds, i, rng, 0.08, 0.1, min_pixels=40) for i in ds.image_ids}
    write_stage_outputs(root / "start", res, {"stage": "gt"})
    return data, root, res


def test_refine_scaled_with_unscaled_meshes_is_the_stage(scene, tmp_path: Path) -> None:
    """Every car refined with its own mesh fitted to its own box (an identity) gives the
    stage's poses; fitted to another model's box, the poses change; the detections keep their
    model ids."""
    data, root, res = scene
    kw = {"optimizer": "rprop", "iterations": 6, "occlusion": True}
    plain = refine(data, root / "start", tmp_path / "plain", StageConfig(gsi="off", refine=kw),
                   progress=False)
    same = {i: [[j, d.model_id, d.model_id] for j, d in enumerate(im.detections)]
            for i, im in res.items()}
    got, _ = refine_scaled(data, root / "start", tmp_path / "same", kw, same, workers=1)
    n = 0
    for iid in res:
        for p, g, d in zip(plain[iid].detections, got[iid].detections, res[iid].detections,
                           strict=True):
            np.testing.assert_allclose(g.pose, p.pose, atol=1e-9)
            assert g.model_id == d.model_id and g.refine.status == p.refine.status
            n += 1
    assert n > 0
    other = {i: [[j, d.model_id, 50 if d.model_id != 50 else 2]
                 for j, d in enumerate(im.detections)] for i, im in res.items()}
    moved, _ = refine_scaled(data, root / "start", tmp_path / "other", kw, other, workers=1)
    diff = [not np.allclose(m.t, p.t) for iid in res
            for m, p in zip(moved[iid].detections, plain[iid].detections, strict=True)]
    assert any(diff)
    assert [d.model_id for d in moved[next(iter(res))].detections] == \
        [d.model_id for d in res[next(iter(res))].detections]
    assert read_detections(tmp_path / "other").keys() == res.keys()


def test_expected_translation_weights_the_candidates(scene) -> None:
    _, _, res = scene
    iid = next(iter(res))
    d = res[iid].detections[0]
    d = dataclasses.replace(d, model_id=2, class_prob=0.6,
                            top_models=[(2, 0.6), (20, 0.3), (50, 0.1)])
    im = res[iid].replace_detections([d])
    ts = [np.array([1.0, 0.0, 10.0]), np.array([2.0, 0.0, 20.0]), np.array([4.0, 0.0, 40.0])]
    ious = [0.5, 0.8, 0.9]
    runs = [{iid: im.replace_detections([d.with_t(t, refine=RefineInfo(0.4, iou, 3,
                                                                          "refined", ""))])}
            for t, iou in zip(ts, ious, strict=True)]
    for w, weights in (("p", [0.6, 0.3]), ("iou", [0.5, 0.8]), ("p*iou", [0.3, 0.24])):
        got = expected_translation(runs, 2, w)[iid].detections[0]
        np.testing.assert_allclose(got.t, np.average(ts[:2], axis=0, weights=weights))
        np.testing.assert_array_equal(got.quat, d.quat)
        assert got.model_id == 2
    got = expected_translation(runs, 3, "p")[iid].detections[0]
    np.testing.assert_allclose(got.t, np.average(ts, axis=0, weights=[0.6, 0.3, 0.1]))
    # a candidate the stage skipped does not count
    runs[1][iid] = im.replace_detections([d.with_t(ts[1], refine=RefineInfo(
        None, None, 0, "skipped", "unknown_model"))])
    got = expected_translation(runs, 2, "p")[iid].detections[0]
    np.testing.assert_allclose(got.t, ts[0])
    assert best_iou(runs, 3)[iid].detections[0].t[2] == 40.0


RESULTS = Path(__file__).resolve().parents[1] / "experiments" / "results"


def _committed() -> dict:
    import json

    return json.loads((RESULTS / "identity_diagnosis.json").read_text())


def test_committed_identity_report_is_rendered_from_its_json() -> None:
    from nmr6d.study.identity_report import identity_markdown

    assert identity_markdown(_committed()) == (RESULTS / "identity_diagnosis.md").read_text()


def test_gap_split_parts_add_up_both_ways_round() -> None:
    from nmr6d.study.identity_report import gap_split

    rows = {n: {"rel": v, "abs": {"AP": v / 2}} for n, v in (
        ("predicted", 0.10), ("predicted shape, true size", 0.15),
        ("true shape, predicted size", 0.11), ("true", 0.17))}
    g = gap_split(rows, "rel")
    assert g["gap"] == pytest.approx(0.07)
    assert g["size (shape predicted)"] == pytest.approx(0.05)
    assert g["shape (size true)"] == pytest.approx(0.02)
    assert g["shape (size predicted)"] == pytest.approx(0.01)
    assert g["size (shape true)"] == pytest.approx(0.06)
    assert gap_split(rows, "abs")["gap"] == pytest.approx(0.035)


def test_findings_follow_the_numbers() -> None:
    """The verdicts flip when the numbers they rest on do."""
    import copy

    from nmr6d.study.identity_report import findings

    rep = _committed()
    text = "\n".join(findings(rep))
    s1, s2 = rep["sections"]["1"], rep["sections"]["2"]
    under = s2["trained on"]["accuracy"]["top1"] - s1["accuracy"]["top1"] < 0.05
    assert ("**Undertrained**" in text) == under and ("**Overfitted**" in text) != under
    big = max(s1["by_length"], key=lambda r: r["bin"][0])
    assert ("**Starved for pixels**" in text) == (big["top1"] >= 0.2)
    flip = copy.deepcopy(rep)
    f1, f2 = flip["sections"]["1"], flip["sections"]["2"]
    f2["trained on"]["accuracy"]["top1"] = f1["accuracy"]["top1"] + (0.0 if not under else 0.3)
    max(f1["by_length"], key=lambda r: r["bin"][0])["top1"] = 0.1 if big["top1"] >= 0.2 else 0.4
    text2 = "\n".join(findings(flip))
    assert ("**Undertrained**" in text2) != under
    assert ("**Starved for pixels**" in text2) != (big["top1"] >= 0.2)
    # every finding quotes its numbers
    assert f"{100 * s1['accuracy']['top1']:.1f} %" in text
