"""``nmr6d prepare``: instance masks and meta of real-format folders, rebuilt equal to what
``synth`` wrote; dirty rows and files reported and skipped (fatal with --strict); the
ApolloScape car-instance loader on hand-written files in its layout."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from nmr6d import data, formats, prepare, synth
from nmr6d.cli import main
from nmr6d.corpus import builtin_corpus, write_corpus
from nmr6d.geometry import KAGGLE_HEIGHT, KAGGLE_WIDTH

SEED, SCALE, N = 5, 0.05, 3
IDS = (2, 20, 50)
VIS_KEYS = ("model_id", "pose", "visible_pixels", "alone_pixels", "visible_fraction", "bbox")


@pytest.fixture(scope="module")
def corpus():
    full = builtin_corpus()
    return {i: full[i] for i in IDS}


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory, corpus) -> Path:
    return synth.generate_dataset(tmp_path_factory.mktemp("prep") / "s", N, SEED, SCALE,
                                  models=corpus, model_ids=IDS, progress=False)


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    shutil.rmtree(dst / "train_instances")
    shutil.rmtree(dst / "train_meta")
    return dst


def test_prepare_rebuilds_what_synth_wrote(synth_dir, tmp_path):
    d = _copy(synth_dir, tmp_path / "k")
    report = prepare.prepare(d, progress=False)
    assert report.written == N and report.skipped == 0
    for iid in data.load_kaggle(synth_dir).image_ids:
        a = cv2.imread(str(synth_dir / "train_instances" / f"{iid}.png"), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(d / "train_instances" / f"{iid}.png"), cv2.IMREAD_UNCHANGED)
        assert a.dtype == b.dtype == np.uint16 and np.array_equal(a, b)
        ma = json.loads((synth_dir / "train_meta" / f"{iid}.json").read_text())
        mb = json.loads((d / "train_meta" / f"{iid}.json").read_text())
        assert mb["has_mask"] == ma["has_mask"]
        assert len(ma["cars"]) == len(mb["cars"])
        for ca, cb in zip(ma["cars"], mb["cars"], strict=True):
            assert {k: ca[k] for k in VIS_KEYS} == {k: cb[k] for k in VIS_KEYS}
            assert cb["area"] == pytest.approx(ca["area"], rel=1e-9)
    # resumable: a rerun renders nothing; a changed row re-renders that image only
    again = prepare.prepare(d, progress=False)
    assert again.written == 0 and again.done == N
    table = formats.read_train_csv(d / "train.csv")
    first = next(i for i, cars in table.items() if cars)
    table[first] = table[first][:1]
    formats.write_train_csv(d / "train.csv", table)
    third = prepare.prepare(d, progress=False)
    assert third.written == 1 and third.done == N - 1
    assert len(json.loads((d / "train_meta" / f"{first}.json").read_text())["cars"]) == 1


def test_dirty_rows_and_files_are_reported_and_skipped(synth_dir, tmp_path, capsys):
    d = _copy(synth_dir, tmp_path / "dirty")
    ids = data.load_kaggle(synth_dir).image_ids
    lines = (d / "train.csv").read_text().splitlines()
    lines.append("ID_nofile,2 0.1 0.2 3.1 1.0 2.0 20.0")  # a row naming a missing image
    lines.append("ID_badcar,99 0.1 0.2 3.1 1.0 2.0 20.0")  # car id outside 0-78
    (d / "train.csv").write_text("\n".join(lines) + "\n")
    shutil.copy(d / "train_images" / f"{ids[0]}.jpg", d / "train_images" / "ID_norow.jpg")
    cv2.imwrite(str(d / "train_masks" / f"{ids[1]}.jpg"), np.zeros((7, 9), np.uint8))
    assert main(["prepare", "--data", str(d), "--no-progress"]) == 0
    err = capsys.readouterr().err
    for kind, culprit in (("missing image", "ID_nofile"), ("bad row", "model id"),
                          ("image without row", "ID_norow.jpg"), ("mask size", ids[1])):
        line = next(x for x in err.splitlines() if f"x {kind}:" in x)
        assert "skipped 1" in line and culprit in line
    assert (d / "train_instances" / f"{ids[0]}.png").is_file()
    assert not (d / "train_instances" / f"{ids[1]}.png").exists()
    # --strict: the first problem is fatal, one line naming the file
    assert main(["prepare", "--data", str(d), "--no-progress", "--strict"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nmr6d prepare: error:") and "train.csv" in err[0]


def _apollo_folder(root: Path, corpus) -> tuple[Path, dict[str, list]]:
    """A hand-written ApolloScape car-instance folder at 1/20 of the full frame."""
    (root / "images").mkdir(parents=True)
    (root / "car_poses").mkdir()
    (root / "camera").mkdir()
    (root / "split").mkdir()
    write_corpus(root / "car_models_json", corpus)
    w, h = round(KAGGLE_WIDTH * SCALE), round(KAGGLE_HEIGHT * SCALE)
    fx, fy, cx, cy = data.APOLLO_CAMERAS["Camera_5"]
    (root / "camera" / "intrinsic_Camera_5.txt").write_text(
        f"fx = {fx * SCALE};\nfy = {fy * SCALE};\ncx = {cx * SCALE};\ncy = {cy * SCALE};\n"
        f"width = {w};\nheight = {h};\n")
    poses = {
        "180116_053947113_Camera_5": [
            {"car_id": 2, "area": 21278, "visible_rate": 1.0,
             "pose": [0.158, 0.136, -3.077, 1.8, 3.2, 14.0]},
            {"car_id": 20, "pose": [0.154, 0.015, -3.096, 1.5, 3.4, 20.0]}],
        "180116_053947909_Camera_5": [
            {"car_id": 50, "pose": [0.16, 0.5, 3.1, -2.0, 3.0, 12.0]}],
        "180116_053947909_Camera_6": [{"car_id": 2, "pose": [0.16, 0.0, 3.1, 0.0, 3.0, 12.0]}],
        "180116_000000000_Camera_5": [{"car_id": 2, "pose": [0.1, 0.0, 3.1]}],  # bad pose
    }
    for name, cars in poses.items():
        (root / "car_poses" / f"{name}.json").write_text(json.dumps(cars))
        cv2.imwrite(str(root / "images" / f"{name}.jpg"), np.full((h, w, 3), 90, np.uint8))
    (root / "split" / "val.txt").write_text("180116_053947909_Camera_5.jpg\n")
    return root, poses


def test_apollo_loader_reads_its_layout(tmp_path, corpus):
    root, poses = _apollo_folder(tmp_path / "apollo", corpus)
    ds = data.load_apollo_instance(root, strict=False)
    assert ds.image_ids == ["180116_053947113_Camera_5", "180116_053947909_Camera_5"]
    assert ds.other_cameras == ["180116_053947909_Camera_6"]
    assert len(ds.errors) == 1 and "180116_000000000_Camera_5.json" in ds.errors[0]
    assert "field pose" in ds.errors[0]
    car = ds.labels["180116_053947113_Camera_5"][0]
    assert car.model_id == 2 and car.area == 21278 and car.visible_rate == 1.0
    np.testing.assert_array_equal(car.pose, [0.158, 0.136, -3.077, 1.8, 3.2, 14.0])
    assert ds.intrinsics.fx == pytest.approx(data.APOLLO_CAMERAS["Camera_5"][0] * SCALE)
    assert ds.splits == {"val": ["180116_053947909_Camera_5"]}
    with pytest.raises(ValueError, match="car_poses.*field pose"):
        data.load_apollo_instance(root)  # strict: the bad file is fatal, named
    # without a camera file, the built-in full-frame values of the named camera
    shutil.rmtree(root / "camera")
    K6 = data.load_apollo_instance(root, camera="Camera_6", strict=False).intrinsics
    assert (K6.fx, K6.width, K6.height) == (data.APOLLO_CAMERAS["Camera_6"][0], 3384, 2710)


def test_prepare_converts_an_apollo_folder(tmp_path, corpus, capsys):
    root, poses = _apollo_folder(tmp_path / "apollo", corpus)
    out = tmp_path / "kaggle"
    assert main(["prepare", "--data", str(root), "--out", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "x other camera:" in err and "x bad pose file:" in err
    ds = data.load_kaggle(out)
    assert ds.image_ids == ["180116_053947113_Camera_5", "180116_053947909_Camera_5"]
    iid = ds.image_ids[0]
    inst = ds.instance_mask(iid)
    assert inst.shape == (round(KAGGLE_HEIGHT * SCALE), round(KAGGLE_WIDTH * SCALE))
    assert set(np.unique(inst)) == {0, 1, 2}  # both cars visible
    cars = ds.cars(iid)
    assert cars[0].area == pytest.approx((inst == 1).sum() / SCALE ** 2)
    assert 0 < cars[0].visible_rate <= 1.0
