"""The stage contract, the per-image runner and the refine stage, end to end on a tiny set."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from nmr6d import synth
from nmr6d.cli import main
from nmr6d.corpus import builtin_corpus
from nmr6d.data import load_kaggle
from nmr6d.detections import (
    S_REFINED,
    S_SKIPPED,
    S_UNCHANGED,
    Frame,
    ImageDetections,
    read_detections,
    read_detections_doc,
    write_detections,
    write_stage_outputs,
)
from nmr6d.formats import read_apollo_dir, read_submission_csv
from nmr6d.gt_detections import gt_image_detections
from nmr6d.metrics import evaluate_rel
from nmr6d.refine import CarInput, as_mask
from nmr6d.refine.settings import StageConfig
from nmr6d.refine.stage import refine, refine_detections
from nmr6d.runner import map_images

IDS = [2, 20]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    full = builtin_corpus()
    return synth.generate_dataset(tmp_path_factory.mktemp("pipe") / "data", 3, 11, 0.2,
                                  models={i: full[i] for i in IDS}, model_ids=IDS,
                                  progress=False)


@pytest.fixture(scope="module")
def gt_dets(data, tmp_path_factory) -> Path:
    ds = load_kaggle(data)
    rng = np.random.default_rng(4)
    res = {i: gt_image_detections(ds, i, rng, 0.06, 0.15, min_pixels=40) for i in ds.image_ids}
    out = tmp_path_factory.mktemp("gtdet")
    write_stage_outputs(out, res, {"stage": "gt"})
    return out


# ---------------------------------------------------------------------------- the format


def test_detections_round_trip(gt_dets, tmp_path):
    res, meta = read_detections_doc(gt_dets)
    assert meta["stage"] == "gt" and meta["version"] == 2
    write_detections(tmp_path / "d.json", res, {"stage": "copy"})
    again = read_detections(tmp_path / "d.json")
    assert list(again) == list(res)
    for iid in res:
        a, b = res[iid], again[iid]
        assert (a.width, a.height, a.frame) == (b.width, b.height, b.frame)
        assert a.frame == Frame(0.2, (0.0, 0.0)) or a.frame.scale == pytest.approx(0.2)
        for x, y in zip(a.detections, b.detections, strict=True):
            np.testing.assert_array_equal(x.mask_window, y.mask_window)
            np.testing.assert_array_equal(x.pose, y.pose)
            assert x.area == y.area and x.top_models == y.top_models
            assert x.area == pytest.approx(x.mask_window.sum() / 0.04)
    # beside it: the Kaggle submission and the ApolloScape results
    sub = read_submission_csv(gt_dets / "submission.csv")
    apollo = read_apollo_dir(gt_dets / "results")
    assert set(sub) == set(apollo) == set(res)
    first = next(iter(res))
    assert [c.model_id for c in apollo[first]] == [d.model_id for d in res[first].detections]


def test_detections_errors_name_file_and_field(gt_dets, tmp_path):
    doc = json.loads((gt_dets / "detections.json").read_text())
    iid = next(iter(doc["images"]))
    doc["images"][iid]["detections"][0]["pose"] = [1, 2, 3]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"bad\.json, image .*, detection 1, field pose"):
        read_detections(bad)
    doc["version"] = 99
    bad.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="version 99"):
        read_detections(bad)
    bad.write_text("{")
    with pytest.raises(ValueError, match="bad.json line 1"):
        read_detections(bad)
    with pytest.raises(FileNotFoundError):
        read_detections(tmp_path / "none.json")


# ---------------------------------------------------------------------------- masks


def test_mask_value_ranges():
    assert as_mask(np.array([[0, 255]], np.uint8)).dtype == bool
    assert as_mask(np.array([[0, 255]], np.uint8))[0, 1]
    np.testing.assert_array_equal(as_mask(np.array([[0, 1]], np.int32)), [[0, 1]])
    assert as_mask(np.array([[0.25, 1.0]])).dtype == np.float64
    for bad, msg in [(np.array([[0, 7]], np.uint8), "0/1 or 0/255"),
                     (np.array([[0.0, 2.0]]), r"\[0, 1\]"),
                     (np.array([[np.nan, 1.0]]), "NaN"), (np.zeros(3), "2-D")]:
        with pytest.raises(ValueError, match=msg):
            as_mask(bad, "target")
    with pytest.raises(ValueError, match="mask: integer"):
        CarInput(np.zeros((3, 3)), np.zeros((1, 3), int), np.eye(3), [0, 0, 10],
                 np.full((4, 4), 3, np.uint8))


# ---------------------------------------------------------------------------- the runner


def _square(context, image_id):
    if image_id == "boom":
        raise RuntimeError("bad image")
    return {"v": int(image_id) ** 2 + context["add"]}


def test_runner_isolates_errors_resumes_and_matches_processes(tmp_path):
    ids = ["1", "2", "boom", "3"]
    r1 = map_images(_square, {"add": 1}, ids, stage_dir=tmp_path / "s", progress=False)
    assert [r1[i].get("v") for i in ids] == [2, 5, None, 10]
    assert "bad image" in r1["boom"]["error"]
    assert sorted(p.name for p in (tmp_path / "s" / "images").iterdir()) == [
        "1.json", "2.json", "3.json"]  # failures are not stored: retried on a rerun
    # a rerun resumes: stored results are read, not recomputed (marked by editing one)
    p = tmp_path / "s" / "images" / "2.json"
    doc = json.loads(p.read_text())
    doc["result"]["v"] = -7
    p.write_text(json.dumps(doc))
    r2 = map_images(_square, {"add": 1}, ids, stage_dir=tmp_path / "s", progress=False)
    assert r2["2"]["v"] == -7
    # another context recomputes
    r3 = map_images(_square, {"add": 2}, ids, stage_dir=tmp_path / "s", progress=False)
    assert r3["2"]["v"] == 6
    # processes give the same results
    r4 = map_images(_square, {"add": 1}, ids, workers=2, progress=False)
    assert [r4[i].get("v") for i in ids] == [r1[i].get("v") for i in ids]


# ---------------------------------------------------------------------------- refine


def test_refine_detections_improves_iou_and_keeps_bad_ones(data, gt_dets):
    from nmr6d.refine.stage import load_models

    res = read_detections(gt_dets)
    iid = max(res, key=lambda i: len(res[i].detections))
    im = res[iid]
    dets = list(im.detections)
    import dataclasses

    dets.append(dataclasses.replace(dets[0], model_id=77))  # no mesh for it
    dets.append(dataclasses.replace(dets[0], mask_window=np.zeros((3, 3), bool)))
    dets.append(dataclasses.replace(dets[0], pose=np.r_[dets[0].pose[:5], np.nan]))
    out, timing = refine_detections(im.replace_detections(dets), load_models(str(data)),
                                    StageConfig(refine={"optimizer": "rprop",
                                                        "iterations": 8}))
    reasons = [d.refine.reason for d in out.detections[-3:]]
    assert reasons == ["unknown_model", "empty_mask", "invalid_pose"]
    assert all(d.refine.status == S_SKIPPED for d in out.detections[-3:])
    good = out.detections[:-3]
    assert all(d.refine.iou_after >= d.refine.iou_before - 1e-9 for d in good)
    assert np.mean([d.refine.iou_after - d.refine.iou_before for d in good]) > 0.02
    assert any(d.refine.status == S_REFINED for d in good)
    assert timing["nmr"] > 0 and timing["gsi"] > 0


def test_iou_before_is_kept_from_the_first_refining_stage(data, gt_dets):
    """``refine.iou_before`` is the IoU before the first refining stage: a stage keeps the one
    its input carries and fills an empty one with its own start IoU (the detector's pose here,
    GSI off), so a chain of stages reports its whole gain."""
    import dataclasses

    from nmr6d.refine.records import car_input
    from nmr6d.refine.stage import load_models
    from nmr6d.refine.windows import native_ious

    res = read_detections(gt_dets)
    im = res[max(res, key=lambda i: len(res[i].detections))]
    models = load_models(str(data))
    marked = [dataclasses.replace(d, refine=dataclasses.replace(d.refine, iou_before=0.25))
              if k % 2 else d for k, d in enumerate(im.detections)]
    out, _ = refine_detections(im.replace_detections(marked), models,
                               StageConfig(gsi="off", refine={"optimizer": "rprop",
                                                              "iterations": 4}))
    cars = [car_input(d, models[d.model_id]) for d in im.detections]
    start = native_ious(cars, im.intrinsics, np.stack([c.R for c in cars]),
                        np.stack([c.t for c in cars]))
    assert len(out.detections) >= 2
    for k, d in enumerate(out.detections):
        assert d.refine.status in (S_REFINED, S_UNCHANGED)
        if k % 2:
            assert d.refine.iou_before == 0.25
        else:
            assert d.refine.iou_before == pytest.approx(float(start[k]), abs=1e-12)


def test_refine_stage_cli_resume_and_workers(data, gt_dets, tmp_path, capsys):
    args = ["refine", "--data", str(data), "--detections", str(gt_dets), "--iterations", "4",
            "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    a = read_detections(tmp_path / "a")
    assert (tmp_path / "a" / "submission.csv").is_file()
    assert (tmp_path / "a" / "results").is_dir()
    # workers give the same result, bit for bit
    assert main(args + ["--out", str(tmp_path / "b"), "--workers", "2"]) == 0
    b = read_detections(tmp_path / "b")
    for iid in a:
        for x, y in zip(a[iid].detections, b[iid].detections, strict=True):
            np.testing.assert_array_equal(x.pose, y.pose)
            assert x.refine == y.refine
    # an interrupted run (one image's result gone, the merged file gone) resumes to the same
    first = sorted((tmp_path / "a" / "images").iterdir())[0]
    first.unlink()
    (tmp_path / "a" / "detections.json").unlink()
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    c = read_detections(tmp_path / "a")
    assert list(c) == list(a)
    for iid in a:
        for x, y in zip(a[iid].detections, c[iid].detections, strict=True):
            np.testing.assert_array_equal(x.pose, y.pose)


def test_refine_gsi_only_and_paper(data, gt_dets, tmp_path):
    res = refine(data, gt_dets, tmp_path / "g", StageConfig(gsi="paper", nmr=False),
                 progress=False)
    for r in res.values():
        for d in r.detections:
            assert d.refine.iterations == 0
            assert d.refine.status in (S_REFINED, S_UNCHANGED)
            assert d.refine.reason.startswith("gsi_")
    _, meta = read_detections_doc(tmp_path / "g")
    assert meta["stage"] == "gsi" and meta["config"]["nmr"] is False


def test_refine_cli_errors(data, gt_dets, tmp_path, capsys):
    base = ["refine", "--detections", str(gt_dets), "--out", str(tmp_path / "o")]
    assert main(base + ["--data", str(tmp_path / "nodata")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "car_models_json" in err[0]
    assert main(["refine", "--data", str(data), "--detections", str(tmp_path / "x.json"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "x.json" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # refused when the command line is read
        main(base + ["--data", str(data), "--top-k", "0"])
    assert e.value.code == 2 and "--top-k" in capsys.readouterr().err
    bad = tmp_path / "d"
    shutil.copytree(gt_dets, bad)
    (bad / "detections.json").write_text('{"format": "nmr6d-detections", "version": 2, '
                                         '"images": {"a": {"width": 1}}}')
    assert main(["refine", "--data", str(data), "--detections", str(bad), "--out",
                 str(tmp_path / "o")]) == 2
    assert "image a" in capsys.readouterr().err


def test_image_detections_frame_defaults():
    from nmr6d.geometry import Intrinsics

    im = ImageDetections(4, 4, Intrinsics(1, 1, 2, 2, 4, 4), [])
    assert im.frame.area_factor() == 1.0


def test_ray_local_instance_equals_serial(data, gt_dets, tmp_path):
    import ray  # the dev extra installs it; the project's own code needs it only for --ray
    cfg = StageConfig(refine={"iterations": 3})
    a = refine(data, gt_dets, tmp_path / "serial", cfg, progress=False)
    try:
        b = refine(data, gt_dets, tmp_path / "ray", cfg, ray="local", progress=False)
        assert ray.is_initialized()
        assert ray.cluster_resources().get("CPU") == 2
    finally:
        ray.shutdown()
    for iid in a:
        for x, y in zip(a[iid].detections, b[iid].detections, strict=True):
            np.testing.assert_array_equal(x.pose, y.pose)
            assert x.refine == y.refine


# ---------------------------------------------------------------------------- run and demo


@pytest.fixture(scope="module")
def tiny_ckpt(data, tmp_path_factory) -> Path:
    from nmr6d.train import TrainConfig, train

    out = tmp_path_factory.mktemp("tinyck")
    train(TrainConfig(data=str(data), out=str(out), epochs=1, seed=1, batch_size=1,
                      model="tiny", progress=False, warmup=1, save_every=1000, threads=1))
    return out


def _check_run_metrics(data: Path, out: Path, metrics: dict) -> None:
    """Each stage's row is A3DP-Rel of that stage's own output, scored here from its files."""
    ds = load_kaggle(data)
    gt = {i: ds.cars(i) for i in ds.image_ids}
    for stage in ("predict_0", "refine_0", "ensemble"):
        res = read_detections(out / stage)
        want = evaluate_rel({i: gt[i] for i in res},
                            {i: [d.car_pose() for d in r.detections] for i, r in res.items()})
        assert metrics[stage]["rel"]["mAP"] == pytest.approx(want.map, abs=1e-12), stage


def test_run_end_to_end_resumes_and_reruns_from_a_stage(data, tiny_ckpt, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["run", "--data", str(data), "--ckpt", str(tiny_ckpt), str(tiny_ckpt), "--out",
            str(out), "--score-threshold", "0.2", "--iterations", "2", "--no-progress"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    for stage in ("predict_0", "gsi_0", "refine_0", "predict_1", "refine_1", "ensemble"):
        assert (out / stage / "detections.json").is_file(), stage
        assert (out / stage / "submission.csv").is_file() and (out / stage / "results").is_dir()
        assert stage in printed
    assert "A3DP-Rel" in printed and "+ GSI + NMR + GWME" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= {"predict_0", "gsi_0", "refine_0", "ensemble"}
    _check_run_metrics(data, out, metrics)
    before = read_detections(out / "refine_0")
    # a rerun skips every finished stage
    assert main(args) == 0
    assert capsys.readouterr().out.count("(done before)") == 7
    # --from refine reruns refine and ensemble only, with the same result
    assert main(args + ["--from", "refine"]) == 0
    assert capsys.readouterr().out.count("(done before)") == 4
    after = read_detections(out / "refine_0")
    for iid in before:
        for x, y in zip(before[iid].detections, after[iid].detections, strict=True):
            np.testing.assert_array_equal(x.pose, y.pose)
            assert x.refine == y.refine
    # the ensemble of two copies of one model keeps every refined car (this checkpoint finds
    # none at 0.2; the demo checkpoint's run below holds it with cars)
    ens = read_detections(out / "ensemble")
    ref = read_detections(out / "refine_0")
    assert list(ens) == list(ref)
    assert [len(r.detections) for r in ens.values()] == [len(r.detections) for r in ref.values()]
    assert main(args + ["--from", "nope"]) == 2
    assert "--from" in capsys.readouterr().err
    # a missing checkpoint: one line naming it
    assert main(["run", "--data", str(data), "--ckpt", str(tmp_path / "none.pt"), "--out",
                 str(tmp_path / "x"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.pt" in err[0]
    # --workers 2 gives the same detections as --workers 1, stage by stage
    assert main(args[:6] + ["--out", str(tmp_path / "w2"), "--workers", "2"] + args[8:]) == 0
    for stage in ("predict_0", "refine_0", "ensemble"):
        a, b = read_detections(out / stage), read_detections(tmp_path / "w2" / stage)
        assert list(a) == list(b)
        for iid in a:
            for x, y in zip(a[iid].detections, b[iid].detections, strict=True):
                np.testing.assert_array_equal(x.pose, y.pose)
                np.testing.assert_array_equal(x.mask_window, y.mask_window)


def test_run_gsi_stage_keeps_the_predicted_mesh_with_top_k(tmp_path):
    """With --top-k the GSI stage runs GSI on the predicted mesh only; the refine stage makes
    the mesh choice among the candidates. Two copies of the demo checkpoint: their ensemble
    keeps every refined car, and the run's metrics are its stages' own."""
    from nmr6d.demo import DEMO_CHECKPOINT

    data = synth.generate_dataset(tmp_path / "data", 2, 31, 0.25, progress=False)
    out = tmp_path / "run"
    ck = str(DEMO_CHECKPOINT)
    assert main(["run", "--data", str(data), "--ckpt", ck, ck, "--out", str(out),
                 "--top-k", "2", "--iterations", "2", "--no-progress"]) == 0
    pred, gsi = read_detections(out / "predict_0"), read_detections(out / "gsi_0")
    assert sum(len(im.detections) for im in pred.values()) > 0
    # the ensemble of two copies of one model keeps the refined cars where they went: GWME of
    # the refined detections twice (its NMS also merges one model's own overlapping boxes)
    from nmr6d.ensemble import gwme

    ens, ref = read_detections(out / "ensemble"), read_detections(out / "refine_0")
    assert list(ens) == list(ref)
    for iid in ref:
        got = sorted(tuple(np.round(d.t, 9)) for d in ens[iid].detections)
        want = gwme([ref[iid], ref[iid]], votes=2)
        assert got == sorted(tuple(np.round(d.t, 9)) for d in want.detections), iid
        assert set(got) <= {tuple(np.round(d.t, 9)) for d in ref[iid].detections}
        assert len(got) >= (1 if ref[iid].detections else 0)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["refine_0"]["rel"]["mAP"] > 0
    _check_run_metrics(data, out, metrics)
    for iid in pred:
        assert [d.model_id for d in gsi[iid].detections] == [
            d.model_id for d in pred[iid].detections]
    _, meta = read_detections_doc(out / "gsi_0")
    _, rmeta = read_detections_doc(out / "refine_0")
    assert meta["config"]["top_k"] == 1 and rmeta["config"]["top_k"] == 2


def test_pipeline_demo_writes_overlays_and_table(tiny_ckpt, tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--images", "2", "--ckpt", str(tiny_ckpt),
                 "--workers", "1", "--no-progress", "--seed", "77"]) == 0
    out = capsys.readouterr().out
    assert "A3DP-Rel mAP" in out and "overlays" in out
    pngs = sorted((tmp_path / "overlays").glob("*.png"))
    assert len(pngs) == 2
    import cv2

    img = cv2.imread(str(pngs[0]))
    assert img.shape[:2] == (678, 846)


def test_shipped_detector_loads_and_is_small():
    import torch

    from nmr6d.checkpoint import load_checkpoint, load_detector
    from nmr6d.demo import DEMO_CHECKPOINT

    assert DEMO_CHECKPOINT.stat().st_size <= 8 * 1024 * 1024
    ck = load_checkpoint(DEMO_CHECKPOINT)
    assert ck["exported"]["half"] and all(
        v.dtype == torch.float16 for v in ck["model"].values() if v.is_floating_point())
    model = load_detector(DEMO_CHECKPOINT)
    assert next(model.parameters()).dtype == torch.float32  # fp16 weights load into fp32


def test_a_dying_worker_costs_one_image_not_the_run(tmp_path):
    from nmr6d.runner import _crash_task

    ids = ["a", "b", "c", "d"]
    res = map_images(_crash_task, {"crash_on": "b"}, ids, stage_dir=tmp_path / "s", workers=2,
                     progress=False)
    assert "died" in res["b"]["error"]
    # an image in flight beside the crash may be reported too; the rest finish
    assert res["d"]["v"] == "d"
    assert sum("error" in r for r in res.values()) <= 2


# ---------------------------------------------------------------------------- soft masks


def test_paste_probs_equals_the_detectors_paste() -> None:
    """The mask probabilities pasted in numpy (detections) equal the detector's torch paste
    before its threshold, for boxes at fractional positions and partly outside the image."""
    import torch

    from nmr6d.detections import paste_probs
    from nmr6d.detector import paste_mask

    rng = np.random.default_rng(3)
    for box in [(10.3, 5.7, 60.2, 31.9), (-4.5, 20.25, 17.75, 44.0), (70.1, 2.0, 99.6, 9.4)]:
        probs = rng.uniform(0, 1, (28, 28)).astype(np.float32)
        win, origin = paste_mask(torch.from_numpy(probs), box, 90, 50, threshold=None)
        got = paste_probs(probs, box, origin, tuple(win.shape))
        np.testing.assert_allclose(got, win.numpy(), atol=2e-6)
        assert win.shape[0] > 0 and win.shape[1] > 0


def test_soft_mask_target(data, gt_dets, tmp_path):
    """mask_probs survive the file (to 1/255); --mask-target soft refines against them; a
    detection without them is kept with its reason, not refined against the binary mask."""
    import dataclasses

    from nmr6d.detections import paste_probs
    from nmr6d.refine.records import K_NO_PROBS
    from nmr6d.refine.stage import load_models

    res = read_detections(gt_dets)
    iid = max(res, key=lambda i: len(res[i].detections))
    im = res[iid]
    dets = []
    for d in im.detections:
        # probabilities over the box whose paste is the detection's own mask, softened
        h, w = d.mask_window.shape
        u, v = d.mask_origin
        box = (u, v, u + w, v + h)
        probs = 0.9 * cv2.resize(d.mask_window.astype(np.float32), (28, 28),
                                 interpolation=cv2.INTER_AREA) + 0.05
        dets.append(dataclasses.replace(d, box=box, mask_probs=probs))
        assert paste_probs(probs, box, d.mask_origin, (h, w)).shape == (h, w)
    dets.append(dataclasses.replace(dets[0], mask_probs=None))
    write_stage_outputs(tmp_path / "soft", {iid: im.replace_detections(dets)}, {"stage": "t"})
    back = read_detections(tmp_path / "soft")[iid].detections
    for a, b in zip(dets[:-1], back[:-1], strict=True):
        assert np.abs(a.mask_probs - b.mask_probs).max() <= 0.5 / 255 + 1e-7
        np.testing.assert_allclose(b.soft_window(), a.soft_window(), atol=1 / 255)
    assert back[-1].mask_probs is None
    models = load_models(str(data))
    kw = {"optimizer": "rprop", "iterations": 6}
    soft, _ = refine_detections(im.replace_detections(back), models,
                                StageConfig(refine=kw, mask_target="soft"))
    hard, _ = refine_detections(im.replace_detections(back), models,
                                StageConfig(refine=kw, mask_target="binary"))
    # the default ("auto"): the probabilities where a detection has them, else the binary mask
    auto, _ = refine_detections(im.replace_detections(back), models, StageConfig(refine=kw))
    assert StageConfig().mask_target == "auto"
    for a, s_ in zip(auto.detections[:-1], soft.detections[:-1], strict=True):
        np.testing.assert_array_equal(a.pose, s_.pose)
    alone, _ = refine_detections(im.replace_detections(back[-1:]), models,
                                 StageConfig(refine=kw, mask_target="binary"))
    assert auto.detections[-1].refine.status != S_SKIPPED
    np.testing.assert_array_equal(auto.detections[-1].t, alone.detections[0].t)
    assert soft.detections[-1].refine.reason == K_NO_PROBS
    assert soft.detections[-1].refine.status == S_SKIPPED
    moved = [d for d in soft.detections[:-1] if d.refine.status == S_REFINED]
    assert moved
    # the recorded IoUs are against the binarised mask whatever was fitted
    from nmr6d.refine.records import car_input
    from nmr6d.refine.windows import native_ious

    cars = [car_input(d, models[d.model_id]) for d in moved]
    iou = native_ious(cars, im.intrinsics, np.stack([c.R for c in cars]),
                      np.stack([c.t for c in cars]))
    np.testing.assert_allclose([d.refine.iou_after for d in moved], iou, rtol=0, atol=1e-12)
    # a different target gives different poses (the probabilities are not the binary mask)
    assert any(not np.array_equal(a.pose, b.pose)
               for a, b in zip(soft.detections[:-1], hard.detections[:-1], strict=True))


def test_stage_prior_calibration(data, gt_dets, tmp_path) -> None:
    """--prior-calibration: a readable file changes the refinement; an unreadable one is a
    usage error naming it."""
    from nmr6d.errors import UsageError
    from nmr6d.refine.prior import PriorCalibration
    from nmr6d.refine.stage import load_models

    cal = PriorCalibration((60.0,), ((0.01, 0.01, 0.01), (0.02, 0.02, 0.02)), (5, 5))
    cal.save(tmp_path / "cal.json")
    res = read_detections(gt_dets)
    iid = max(res, key=lambda i: len(res[i].detections))
    kw = {"optimizer": "rprop", "iterations": 6, "prior_weight": 0.5}
    models = load_models(str(data))
    a, _ = refine_detections(res[iid], models, StageConfig(refine=kw))
    b, _ = refine_detections(res[iid], models, StageConfig(
        refine=kw, prior_calibration=str(tmp_path / "cal.json")))
    assert any(not np.array_equal(x.pose, y.pose)
               for x, y in zip(a.detections, b.detections, strict=True))
    with pytest.raises(UsageError, match="nope.json"):
        StageConfig(prior_calibration=str(tmp_path / "nope.json"))
    # the task context round trip (a resume key holds the file's digest)
    cfg = StageConfig(refine={**kw, "prior_sigma": (0.1, 0.2, 0.3)},
                      prior_calibration=str(tmp_path / "cal.json"))
    assert "prior_calibration_digest" in cfg.to_json()
    assert StageConfig.from_json(cfg.to_json()) == cfg


def test_refinable_cars_are_what_the_stage_refines(data, gt_dets) -> None:
    import dataclasses

    from nmr6d.refine.records import refinable_cars
    from nmr6d.refine.stage import load_models

    res = read_detections(gt_dets)
    iid = max(res, key=lambda i: len(res[i].detections))
    dets = list(res[iid].detections)
    dets.append(dataclasses.replace(dets[0], model_id=77))  # no mesh: left out
    im = res[iid].replace_detections(dets)
    idx, cars = refinable_cars(im, load_models(str(data)))
    assert idx == list(range(len(dets) - 1)) and len(cars) == len(idx)
    np.testing.assert_array_equal(cars[0].t, dets[0].t)
    assert cars[0].model_id == dets[0].model_id
