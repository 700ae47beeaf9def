"""Resolution is data, not luck (nmr6d.resolution, predict, refine windows): the same scene at
two scales gives the same detections; a checkpoint records what its network saw per
full-resolution pixel (old ones are derived or assumed, as documented); a folder whose size
or intrinsics cannot be resolved is refused with one line; the refiner's windows and checks
cost the same per car at any frame resolution."""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from cli_checks import one_error

from nmr6d import synth
from nmr6d.checkpoint import export_checkpoint, load_checkpoint
from nmr6d.cli import main
from nmr6d.corpus import builtin_corpus
from nmr6d.data import CAMERA_FILE
from nmr6d.detections import read_detections_meta
from nmr6d.errors import UsageError
from nmr6d.geometry import Intrinsics, quat_to_matrix, rotation_angle_deg
from nmr6d.predict import predict
from nmr6d.resolution import INPUT_KEY, checkpoint_resolution

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "nmr6d" / "assets" / "detector_demo.pt"
SEED = 3  # image 0: seven cars the shipped detector finds at 0.5 and 0.25


def _experiment():
    spec = importlib.util.spec_from_file_location(
        "full_resolution", ROOT / "experiments" / "full_resolution.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("full_resolution", mod)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def scales(tmp_path_factory) -> tuple[Path, Path]:
    """One synthetic scene rendered at half scale (1692 x 1355) and the same image downscaled
    by 2 (quarter scale, the shipped detector's training resolution)."""
    root = tmp_path_factory.mktemp("res")
    half = synth.generate_dataset(root / "half", 1, SEED, 0.5, progress=False)
    _experiment().downscale_folder(half, root / "quarter", 2)
    return half, root / "quarter"


@pytest.fixture(scope="module")
def predicted(scales, tmp_path_factory):
    half, quarter = scales
    out = tmp_path_factory.mktemp("pred")
    return (predict(half, SHIPPED, out / "half", progress=False),
            predict(quarter, SHIPPED, out / "quarter", progress=False), out)


def test_same_scene_at_two_scales_gives_the_same_detections(predicted):
    a, b, out = predicted
    (iid,) = a
    da, db = a[iid].detections, b[iid].detections
    assert a[iid].width == 2 * b[iid].width and len(da) == len(db) >= 5
    box_err, rot_err, z_err, area_ratio = [], [], [], []
    for y in db:  # the half-scale detection of the nearest box (orders may swap on ties)
        x = min(da, key=lambda d: np.abs(np.array(d.box) / 2 - y.box).max())
        box_err.append(np.abs(np.array(x.box) / 2 - y.box).max())  # quarter px
        rot_err.append(rotation_angle_deg(quat_to_matrix(x.quat), quat_to_matrix(y.quat)))
        z_err.append(abs(x.pose[5] / y.pose[5] - 1))
        area_ratio.append(x.area / y.area)  # both in full-resolution px
        assert x.mask_window.sum() > 3 * y.mask_window.sum()  # masks at each folder's own px
    # all cars but one within 2 quarter px (the one: a half-hidden car at score 0.37 whose
    # mask-box pass lands 4.6 px apart); medians of the pose and area differences small
    assert sorted(box_err)[-2] <= 2.0 and np.median(box_err) <= 0.5, box_err
    assert np.median(rot_err) < 1.0 and np.median(z_err) < 0.01, (rot_err, z_err)
    assert abs(np.median(area_ratio) - 1) < 0.02, area_ratio
    assert read_detections_meta(out / "half")["input_scale"] == pytest.approx(0.5)
    assert read_detections_meta(out / "quarter")["input_scale"] == pytest.approx(1.0)


def _strip_record(path: Path, data: str | None) -> Path:
    """The shipped checkpoint as written before the record existed, trained on ``data``."""
    raw = torch.load(SHIPPED, map_location="cpu", weights_only=True)
    raw.pop(INPUT_KEY)
    raw["train_config"] = {**raw["train_config"], "data": data}
    torch.save(raw, path)
    return path


def test_the_shipped_checkpoint_records_quarter_scale():
    r = checkpoint_resolution(load_checkpoint(SHIPPED), SHIPPED)
    assert (r.camera_scale, r.source) == (0.25, "recorded")
    assert r.input_scale(Intrinsics.kaggle()) == 0.25
    assert r.input_scale(Intrinsics.kaggle(0.25)) == pytest.approx(1.0, abs=1e-12)


def test_an_old_checkpoint_without_the_record(scales, predicted, tmp_path):
    half, quarter = scales
    old = _strip_record(tmp_path / "old.pt", str(tmp_path / "gone"))
    with pytest.warns(UserWarning, match="records no input resolution.*quarter-scale"):
        r = checkpoint_resolution(load_checkpoint(old), old)
    assert (r.camera_scale, r.source) == (0.25, "assumed")
    # its training folder, when it still exists, says what it saw: here half-scale frames
    old2 = _strip_record(tmp_path / "old2.pt", str(half))
    r2 = checkpoint_resolution(load_checkpoint(old2), old2)
    assert (r2.camera_scale, r2.source) == (pytest.approx(0.5), "training folder")
    # predictions with the assumed record equal those of the recorded one
    with pytest.warns(UserWarning, match="records no input resolution"):
        res = predict(half, old, tmp_path / "p", progress=False)
    (iid,) = res
    ref = predicted[0][iid].detections
    assert [d.box for d in res[iid].detections] == [d.box for d in ref]


def test_input_scale_override_and_the_record_survives_export(scales, tmp_path):
    _, quarter = scales
    res = predict(quarter, SHIPPED, tmp_path / "p", progress=False, input_scale=0.5)
    meta = read_detections_meta(tmp_path / "p")
    assert meta["input_scale"] == 0.5 and meta["resolution_source"] == "--input-scale"
    assert all(r.width == 846 for r in res.values())
    exported = export_checkpoint(SHIPPED, tmp_path / "e.pt")
    assert load_checkpoint(exported)[INPUT_KEY] == load_checkpoint(SHIPPED)[INPUT_KEY]


def test_an_image_of_no_scale_of_the_camera_is_refused(scales, tmp_path, capsys):
    _, quarter = scales
    bad = tmp_path / "bad"
    shutil.copytree(quarter, bad)
    img = next((bad / "train_images").glob("*.jpg"))
    cv2.imwrite(str(img), np.zeros((500, 846, 3), np.uint8))  # 846 x 500: not 3384 x 2710 / 4
    before = img.read_bytes()
    rc = main(["predict", "--data", str(bad), "--ckpt", str(SHIPPED), "--out",
               str(tmp_path / "p"), "--no-progress"])
    assert rc == 2
    one_error(capsys, "predict", str(img), "846x500", "at any one scale")
    assert img.read_bytes() == before and not (tmp_path / "p" / "detections.json").exists()


def test_intrinsics_of_another_frame_size_are_refused(scales, tmp_path, capsys):
    _, quarter = scales
    bad = tmp_path / "bad"
    shutil.copytree(quarter, bad)
    cam = bad / CAMERA_FILE  # quarter-scale values without the size they refer to
    cam.write_text("fx = 576.136975;\nfy = 576.468925;\nCx = 421.559475;\nCy = 338.746225;\n")
    rc = main(["predict", "--data", str(bad), "--ckpt", str(SHIPPED), "--out",
               str(tmp_path / "p"), "--no-progress"])
    assert rc == 2
    one_error(capsys, "predict", str(cam), "principal point", "another frame size")


def test_a_bad_input_scale_is_refused(scales, tmp_path, capsys):
    _, quarter = scales
    with pytest.raises(SystemExit) as e:  # argparse's own error path: exit 2, one line
        main(["predict", "--data", str(quarter), "--ckpt", str(SHIPPED), "--out",
              str(tmp_path / "p"), "--no-progress", "--input-scale", "0"])
    assert e.value.code == 2
    one_error(capsys, "predict", "--input-scale", "> 0")
    with pytest.raises(UsageError, match="--input-scale must be > 0"):  # the library's check
        predict(quarter, SHIPPED, tmp_path / "q", progress=False, input_scale=-1.0)


def test_training_records_the_resolution(tmp_path):
    full = builtin_corpus()
    ids = (2, 20)
    data = synth.generate_dataset(tmp_path / "s", 2, 1, 0.05, models={i: full[i] for i in ids},
                                  model_ids=ids, progress=False)
    out = tmp_path / "ck"
    assert main(["train", "--data", str(data), "--out", str(out), "--max-steps", "1",
                 "--model", "tiny", "--batch-size", "1", "--no-progress", "--threads", "1",
                 "--input-scale", "2"]) == 0
    rec = load_checkpoint(out)[INPUT_KEY]
    assert rec["camera_scale"] == pytest.approx(0.1) and rec["data_frame_scale"] == \
        pytest.approx(0.05)
    assert checkpoint_resolution(load_checkpoint(out), out).source == "recorded"


def test_refine_windows_cost_the_same_per_car_at_full_resolution():
    from nmr6d.refine.windows import make_window, max_window_scale

    Kf, Kq = Intrinsics.kaggle(), Intrinsics.kaggle(0.25)
    assert max_window_scale(Kq) == 1.0 and max_window_scale(Kf) == pytest.approx(0.25)
    for box in [(400.0, 420.0, 440.0, 445.0), (100.0, 400.0, 500.0, 600.0)]:
        for max_px in (None, 128):
            wq = make_window([box], Kq, max_px)
            wf = make_window([tuple(4 * b for b in box)], Kf, max_px)
            assert abs(wf.out_w - wq.out_w) <= 2 and abs(wf.out_h - wq.out_h) <= 2, (wq, wf)


def test_native_iou_at_full_resolution_matches_quarter():
    from nmr6d.refine import CarInput
    from nmr6d.refine.windows import native_ious
    from nmr6d.render import MeshBatch, ViewSet, hard_rasterize

    car = builtin_corpus()[2]
    V, F = car.pose_vertices(), car.faces
    R, t = np.eye(3)[None], np.array([[1.0, 1.5, 12.0]])
    Kq, Kf = Intrinsics.kaggle(0.25), Intrinsics.kaggle()
    hr = hard_rasterize(MeshBatch.pack([(V, F)]), R, t, ViewSet([Kq]), np.arange(1))
    mq = (hr.instance[0] == 0).astype(np.float32)
    mq = np.roll(mq, 2, axis=1)  # the "detected" mask: 2 px off, so the IoU is not 1
    mf = np.kron(mq, np.ones((4, 4), np.float32))[:Kf.height, :Kf.width]
    cq = CarInput(V, F, R[0], t[0], mq, None, 2)
    cf = CarInput(V, F, R[0], t[0], mf, None, 2)
    iq, i_f = native_ious([cq], Kq, R, t)[0], native_ious([cf], Kf, R, t)[0]
    assert 0.5 < iq < 0.98 and abs(iq - i_f) < 0.02, (iq, i_f)


def test_shrink_mask_averages_blocks_aligned_to_the_image():
    from nmr6d.refine.windows import shrink_mask, working_factor, working_intrinsics

    m, origin = shrink_mask(np.ones((3, 6), bool), (5, 2), 4)  # image px [5, 11) x [2, 5)
    assert origin == (1, 0) and m.shape == (2, 2)
    # blocks: columns 4-7 hold 3 of its columns, 8-11 the other 3; rows 0-3 hold 2, 4-7 one
    np.testing.assert_allclose(m, [[6 / 16, 6 / 16], [3 / 16, 3 / 16]])
    assert working_factor(Intrinsics.kaggle()) == 4 and working_factor(Intrinsics.kaggle(0.5)) == 2
    assert working_factor(Intrinsics.kaggle(0.25)) == 1
    Kw = working_intrinsics(Intrinsics.kaggle(), 4)
    assert (Kw.fx, Kw.cx, Kw.width, Kw.height) == (pytest.approx(576.136975),
                                                    pytest.approx(421.559475), 846, 678)


def test_refine_at_full_resolution_equals_quarter_scale(predicted):
    """The quarter-scale detections, and the same detections at 4x (boxes x 4, every mask
    pixel a 4 x 4 block, full-resolution intrinsics): the refine stage moves each car to the
    same pose."""
    import dataclasses

    from nmr6d.detections import Frame
    from nmr6d.refine.settings import default_config
    from nmr6d.refine.stage import refine_detections

    _, quarter, _ = predicted
    (iid,) = quarter
    im = quarter[iid].replace_detections(quarter[iid].detections[:3])
    big = [dataclasses.replace(d, box=tuple(4 * b for b in d.box),
                               mask_window=np.kron(d.mask_window, np.ones((4, 4), bool)),
                               mask_origin=(4 * d.mask_origin[0], 4 * d.mask_origin[1]))
           for d in im.detections]
    K4 = im.intrinsics.scaled(4.0)
    im4 = dataclasses.replace(im, width=K4.width, height=K4.height, intrinsics=K4,
                              detections=big, frame=Frame(1.0))
    models = builtin_corpus()  # the synthetic folders' meshes
    a, _ = refine_detections(im, models, default_config())
    b, _ = refine_detections(im4, models, default_config())
    for x, y in zip(a.detections, b.detections, strict=True):
        assert x.refine.status == y.refine.status
        np.testing.assert_allclose(y.pose, x.pose, atol=1e-6)
        assert y.refine.iou_after == pytest.approx(x.refine.iou_after, abs=1e-6)
    assert any(x.refine.status == "refined" for x in a.detections)
