"""Tests of nmr6d.synth (synthetic Kaggle-format sets), nmr6d.data (loaders) and
nmr6d.similarity (shape similarity matrix). Small: 4 images at scale 0.1, 4 car models."""

from __future__ import annotations

import json
import math
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from nmr6d import data, formats, similarity, synth
from nmr6d.corpus import builtin_corpus, load_corpus
from nmr6d.errors import UsageError
from nmr6d.formats import CarPose
from nmr6d.geometry import Intrinsics, euler_to_matrix
from nmr6d.render import MeshBatch, ViewSet, hard_rasterize

SEED = 3
SCALE = 0.1
N_IMAGES = 4
IDS = (2, 20, 50, 66)  # "2x", "3x", "SUV", "SUV"


@pytest.fixture(scope="module")
def corpus():
    full = builtin_corpus()
    return {i: full[i] for i in IDS}


def _generate(out: Path, corpus, seed: int = SEED, **kw) -> Path:
    return synth.generate_dataset(out, N_IMAGES, seed, SCALE, models=corpus, model_ids=IDS,
                                  progress=False, **kw)


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory, corpus) -> Path:
    return _generate(tmp_path_factory.mktemp("synth") / "a", corpus)


@pytest.fixture(scope="module")
def ds(synth_dir) -> data.KaggleDataset:
    return data.load_kaggle(synth_dir)


def _files(root: Path) -> dict[str, bytes]:
    """Every data file under root (relative path -> bytes), corpus and config excluded."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and "car_models_json" not in p.parts}


# --------------------------------------------------------------------------------------------
# round trip
# --------------------------------------------------------------------------------------------


def test_generated_set_round_trips_through_the_loaders(synth_dir, ds, corpus):
    assert len(ds) == N_IMAGES
    assert ds.image_ids == [synth.image_id_for(SEED, k) for k in range(N_IMAGES)]
    K = Intrinsics.kaggle(SCALE)
    assert ds.intrinsics() == K
    n_cars = 0
    for iid in ds:
        meta = ds.meta(iid)
        assert meta is not None and meta["image_id"] == iid
        cars = ds.labels[iid]
        assert [c.model_id for c in cars] == [m["model_id"] for m in meta["cars"]]
        for c, m in zip(cars, meta["cars"], strict=True):
            assert np.array_equal(c.pose, np.array(m["pose"]))  # exact float round trip
            assert c.model_id in IDS
            a, b, cc, x, y, z = c.pose
            assert abs(a) <= math.pi / 2 and -math.pi < b <= math.pi and -math.pi < cc <= math.pi
            assert 5.0 <= z <= 120.0
            assert 0 < m["visible_pixels"] <= m["alone_pixels"]
            assert m["visible_fraction"] == pytest.approx(m["visible_pixels"] / m["alone_pixels"])
        img = ds.load_image(iid)
        assert img.shape == (K.height, K.width, 3) and img.dtype == np.uint8
        inst = ds.instance_mask(iid)
        assert inst.dtype == np.uint16 and inst.shape == (K.height, K.width)
        assert set(np.unique(inst)) <= set(range(len(cars) + 1))
        for k, m in enumerate(meta["cars"], 1):
            assert int((inst == k).sum()) == m["visible_pixels"]
        assert (ds.ignore_mask(iid) is not None) == meta["has_mask"]
        poses = ds.cars(iid)
        assert [p.visible_rate for p in poses] == [m["visible_fraction"] for m in meta["cars"]]
        n_cars += len(cars)
    assert n_cars >= N_IMAGES
    loaded = load_corpus(synth_dir / "car_models_json")
    assert sorted(loaded) == sorted(corpus)
    for i in corpus:
        assert np.array_equal(loaded[i].vertices, corpus[i].vertices)
        assert np.array_equal(loaded[i].faces, corpus[i].faces)
    K2, sized = data.read_camera_file(synth_dir / data.CAMERA_FILE)
    assert sized and K2 == K
    # the generator's in-memory image is what was written
    im = synth.generate_image(1, SEED, SCALE, corpus, IDS)
    assert np.array_equal(im.instance, ds.instance_mask(ds.image_ids[1]))
    assert im.cars == ds.labels[ds.image_ids[1]]


def _render_labels(ds: data.KaggleDataset, models, iid: str) -> np.ndarray:
    arr = ds.label_array(iid)
    meshes = [(models[int(r[0])].pose_vertices(), models[int(r[0])].faces) for r in arr]
    return synth.render_instances(meshes, arr[:, 1:], ds.intrinsics()).instance[0]


def test_instance_masks_match_rerendered_labels(synth_dir, ds):
    models = load_corpus(synth_dir / "car_models_json")
    checked = 0
    for iid in ds:
        if not ds.labels[iid]:
            continue
        inst = ds.instance_mask(iid)
        ren = _render_labels(ds, models, iid)
        for k in range(len(ds.labels[iid])):
            a, b = inst == k + 1, ren == k
            if a.sum() < 50:
                continue
            iou = (a & b).sum() / (a | b).sum()
            assert iou > 0.99, (iid, k, iou)
            checked += 1
    assert checked >= 3


def test_nearer_cars_occlude_farther_ones(ds, synth_dir, corpus):
    # constructed: the same car 10 m and 20 m ahead, one behind the other
    m = corpus[20]
    mesh = (m.pose_vertices(), m.faces)
    poses = np.array([[0.17, 0.0, math.pi, 0.0, 1.5 + 0.17 * 20 - 0.75, 20.0],  # on the road
                      [0.17, 0.0, math.pi, 0.3, 1.5 + 0.17 * 10 - 0.75, 10.0]])
    K = Intrinsics.kaggle(SCALE)
    inst = synth.render_instances([mesh, mesh], poses, K).instance[0]
    alone = synth.render_alone([mesh, mesh], poses, K)
    near, u0, v0, _ = alone[1]
    assert (inst == 1).sum() == near.sum()  # the near car is whole
    assert 0 < (inst == 0).sum() < alone[0][0].sum()  # the far one is partly hidden
    far_mask = np.zeros_like(inst, bool)
    fm, fu, fv, _ = alone[0]
    far_mask[fv:fv + fm.shape[0], fu:fu + fm.shape[1]] = fm
    near_mask = np.zeros_like(inst, bool)
    near_mask[v0:v0 + near.shape[0], u0:u0 + near.shape[1]] = near
    assert (far_mask & near_mask).any() and np.all(inst[far_mask & near_mask] == 1)

    # generated set: where two labelled cars overlap, the pixel shows the nearer one
    models = load_corpus(synth_dir / "car_models_json")
    pairs = 0
    for iid in ds:
        arr = ds.label_array(iid)
        if len(arr) < 2:
            continue
        meshes = [(models[int(r[0])].pose_vertices(), models[int(r[0])].faces) for r in arr]
        al = synth.render_alone(meshes, arr[:, 1:], ds.intrinsics())
        inst = ds.instance_mask(iid)
        H, W = inst.shape
        depth = np.full((len(arr), H, W), np.inf)
        for k, (mk, u, v, dk) in enumerate(al):
            sub = depth[k, v:v + mk.shape[0], u:u + mk.shape[1]]
            sub[mk] = dk[mk]
        covered = np.isfinite(depth).sum(0) >= 2
        if not covered.any():
            continue
        pairs += 1
        nearest = np.argmin(depth, 0) + 1
        agree = (inst[covered] == nearest[covered]).mean()
        assert agree > 0.99, (iid, agree)
        occluded = [m["visible_fraction"] < 1 for m in ds.meta(iid)["cars"]]
        assert any(occluded)
    assert pairs >= 1


def test_ignore_masks_cover_unlabelled_cars_only(ds):
    seen = 0
    for iid in ds:
        mask = ds.ignore_mask(iid)
        if mask is None:
            continue
        seen += 1
        inst = ds.instance_mask(iid)
        assert mask.any()
        assert not np.any(mask & (inst > 0))  # never over a labelled car
        for c in ds.meta(iid)["ignored_cars"]:
            u0, v0, u1, v1 = c["bbox"]
            assert mask[v0:v1, u0:u1].any()
    assert seen >= 1


def test_canonical_euler_keeps_a_small_and_the_rotation():
    rng = np.random.default_rng(0)
    for abc in rng.uniform(-np.pi, np.pi, (200, 3)):
        R = euler_to_matrix(abc)
        e = synth.canonical_euler(R)
        assert abs(e[0]) <= math.pi / 2 + 1e-12 and np.all(np.abs(e) <= math.pi)
        assert np.allclose(euler_to_matrix(e), R, atol=1e-9)
    # a car on the road, driving along it, facing away / oncoming
    th = math.atan(0.17)
    flip = np.diag([-1.0, -1.0, 1.0])
    for psi, a_want in ((0.0, th), (math.pi, -th)):
        e = synth.canonical_euler(euler_to_matrix([-th, 0, 0]) @ flip
                                  @ euler_to_matrix([0, psi, 0]))
        assert e[0] == pytest.approx(a_want) and abs(abs(e[2]) - math.pi) < 1e-9


# --------------------------------------------------------------------------------------------
# bad rows
# --------------------------------------------------------------------------------------------


def _tiny_folder(tmp_path: Path, rows: list[str], header: str = "ImageId,PredictionString"):
    root = tmp_path / "kag"
    (root / "train_images").mkdir(parents=True, exist_ok=True)
    for iid in ("ID_a", "ID_b"):
        cv2.imwrite(str(root / "train_images" / f"{iid}.jpg"), np.zeros((27, 34, 3), np.uint8))
    (root / "train.csv").write_text("\n".join([header, *rows]) + "\n", encoding="utf-8")
    return root


GOOD = "ID_b,2 0.1 0.2 3.1 1.0 2.0 30.0"
BAD_ROWS = [
    # (row, line, field or None: formats names no field for count / column errors)
    ("ID_a,2 0.1 0.2 x 1 2 3", 2, "c"),
    ("ID_a,2 nan 0.2 3.1 1 2 3", 2, "a"),
    ("ID_a,2 0.1 0.2 3.1 inf 2 3", 2, "x"),
    ("ID_a,99 0.1 0.2 3.1 1 2 3", 2, "model_id"),
    ("ID_a,1.5 0.1 0.2 3.1 1 2 3", 2, "model_id"),
    ("ID_a,2 0.1 0.2 3.1 1 2 3 4", 2, None),
    ("ID_a,2 0.1 0.2 3.1 1 2 3,extra", 2, None),
    (",2 0.1 0.2 3.1 1 2 3", 2, "ImageId"),
    ("ID_zz,2 0.1 0.2 3.1 1 2 3", 2, "ImageId"),  # no such image file
]


@pytest.mark.parametrize("row,line,field", BAD_ROWS)
def test_bad_rows_name_file_line_and_field(tmp_path, row, line, field):
    root = _tiny_folder(tmp_path, [row, GOOD])
    with pytest.raises(ValueError) as e:
        data.load_kaggle(root)
    msg = str(e.value)
    assert "train.csv" in msg and f"line {line}" in msg, msg
    if field is not None:
        assert f"field {field}" in msg, msg
    with pytest.warns(UserWarning, match="skipped"):
        lenient = data.load_kaggle(root, strict=False)
    assert lenient.skipped == 1 and len(lenient.errors) == 1
    assert lenient.image_ids == ["ID_b"]
    assert lenient.labels["ID_b"][0].model_id == 2


def test_duplicate_id_and_header_errors(tmp_path):
    root = _tiny_folder(tmp_path, [GOOD, GOOD])
    with pytest.raises(ValueError, match=r"train\.csv line 3, field ImageId"):
        data.load_kaggle(root)
    root = _tiny_folder(tmp_path, [GOOD], header="Image,Pred")
    with pytest.raises(ValueError, match=r"train\.csv line 1"):
        data.load_kaggle(root, strict=False)  # a bad header always raises


def test_camera_file_errors_and_fallback(tmp_path):
    p = tmp_path / "camera_intrinsic.txt"
    p.write_text("fx = 2304.5479;\nfy = 2305.8757;\nCx = abc;\nCy = 1354.9849;\n")
    with pytest.raises(ValueError, match=r"camera_intrinsic\.txt line 3, field cx"):
        data.read_camera_file(p)
    p.write_text("fx = 2304.5479;\nfy = 2305.8757;\nCx = 1686.2379;\nCy = 1354.9849;\n")
    K, sized = data.read_camera_file(p)  # Kaggle's own file: full frame
    assert not sized and K == Intrinsics.kaggle()
    root = _tiny_folder(tmp_path, [GOOD])
    (root / "camera").mkdir()
    (root / data.CAMERA_FILE).write_text("fx = nope\n")
    ds = data.load_kaggle(root)
    with pytest.warns(UserWarning, match="line 1"):
        K = ds.intrinsics()
    assert K == Intrinsics.kaggle().scaled(34 / 3384).with_size(34, 27)
    (root / data.CAMERA_FILE).unlink()
    ds = data.load_kaggle(root)
    assert ds.intrinsics((846, 678)) == Intrinsics.kaggle(0.25)


def test_apollo_errors_and_lenient_skip(tmp_path):
    folder = tmp_path / "apollo"
    folder.mkdir()
    (folder / "ID_a.json").write_text(json.dumps([{"car_id": 2, "pose": [0, 0, 3, 1, 2, 30]}]))
    (folder / "ID_b.json").write_text(json.dumps([{"car_id": 99, "pose": [0, 0, 3, 1, 2, 30]}]))
    with pytest.raises(ValueError, match=r"ID_b\.json, car 1, field car_id"):
        data.load_apollo_poses(folder)
    with pytest.warns(UserWarning):
        t = data.load_apollo_poses(folder, strict=False)
    assert t.skipped == 1 and list(t) == ["ID_a"]


# --------------------------------------------------------------------------------------------
# writers, split
# --------------------------------------------------------------------------------------------


def test_writers_read_back_equal(ds, tmp_path):
    ds.write_train_csv(tmp_path / "train.csv")
    back = formats.read_train_csv(tmp_path / "train.csv")
    assert list(back) == ds.image_ids
    assert all(back[i] == ds.labels[i] for i in ds)
    ds.write_apollo(tmp_path / "apollo")
    ap = data.load_apollo_poses(tmp_path / "apollo")
    want = ds.poses()
    assert sorted(ap) == sorted(want) and all(ap[i] == want[i] for i in want)
    rng = np.random.default_rng(0)
    preds = {i: [CarPose(None, c.pose, float(rng.random())) for c in ds.labels[i]] for i in ds}
    formats.write_submission_csv(tmp_path / "sub.csv", preds)
    sub = formats.read_submission_csv(tmp_path / "sub.csv")
    assert all(sub[i] == preds[i] for i in preds)
    K = Intrinsics(123.25, 120.5, 60.125, 40.0625, 120, 80)
    data.write_camera_file(tmp_path / "cam" / "c.txt", K)
    assert data.read_camera_file(tmp_path / "cam" / "c.txt") == (K, True)


def test_split_is_seeded_and_disjoint(ds):
    tr, va = ds.split(0.25, seed=1)
    assert len(va) == 1 and len(tr) == N_IMAGES - 1
    assert set(tr.image_ids) | set(va.image_ids) == set(ds.image_ids)
    assert not set(tr.image_ids) & set(va.image_ids)
    tr2, va2 = ds.split(0.25, seed=1)
    assert tr2.image_ids == tr.image_ids and va2.image_ids == va.image_ids
    assert all(va.labels[i] == ds.labels[i] for i in va)
    with pytest.raises(ValueError):
        ds.split(1.0)


# --------------------------------------------------------------------------------------------
# determinism, resume
# --------------------------------------------------------------------------------------------


def test_same_seed_gives_identical_files(synth_dir, corpus, tmp_path):
    other = _generate(tmp_path / "b", corpus)
    a, b = _files(synth_dir), _files(other)
    assert a.keys() == b.keys()
    assert a["train.csv"] == b["train.csv"]
    for k in a:
        if k.startswith(("train_instances", "train_images", "train_meta")):
            assert a[k] == b[k], k
    diff = synth.generate_image(0, SEED + 1, SCALE, corpus, IDS)
    assert diff.cars != data.load_kaggle(synth_dir).labels[synth.image_id_for(SEED, 0)]


def test_resume_after_interruption_matches_uninterrupted_run(synth_dir, corpus, tmp_path):
    out = tmp_path / "c"

    def stop(index: int, iid: str) -> None:
        if index == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _generate(out, corpus, on_image=stop)
    assert not (out / "train.csv").exists()
    # a half-written image: its JPEG is missing, a temp file was left behind
    iid1 = synth.image_id_for(SEED, 1)
    (out / "train_images" / f"{iid1}.jpg").unlink()
    (out / "train_images" / f".{iid1}.jpg.abc.tmp").write_bytes(b"partial")
    redone = []
    _generate(out, corpus, on_image=lambda i, _id: redone.append(i))
    assert redone == [1, 3]  # finished images are not redone
    assert _files(out) == _files(synth_dir)
    with pytest.raises(UsageError, match="setting seed"):  # nmr6d.outdir's refusal
        _generate(out, corpus, seed=SEED + 1)


# --------------------------------------------------------------------------------------------
# similarity
# --------------------------------------------------------------------------------------------


def test_similarity_matrix_properties_and_cache(corpus, tmp_path, monkeypatch):
    path = tmp_path / "sim_mat.npy"
    sim = similarity.similarity_matrix(corpus, cache_path=path)
    assert sim.shape == (79, 79) and path.is_file()
    idx = np.array(IDS)
    sub = sim[np.ix_(idx, idx)]
    assert np.array_equal(sub, sub.T)
    assert np.all(np.diag(sub) == 1.0)
    assert np.all((sub >= 0) & (sub <= 1))
    off = sub[~np.eye(len(IDS), dtype=bool)]
    assert off.max() < 1.0 and off.min() > 0.3
    # a model is more similar to itself than to one of another category
    for i in IDS:
        for j in IDS:
            if builtin_corpus()[i].category != builtin_corpus()[j].category:
                assert sim[i, i] > sim[i, j]
    others = np.setdiff1d(np.arange(79), idx)
    assert np.all(np.isnan(sim[others][:, others]))

    def boom(*a, **k):
        raise AssertionError("recomputed")

    monkeypatch.setattr(similarity, "compute_similarity", boom)
    again = similarity.similarity_matrix(corpus, cache_path=path)
    assert np.array_equal(again, sim, equal_nan=True)
    monkeypatch.undo()
    smaller = {i: corpus[i] for i in IDS[:2]}
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        s2 = similarity.similarity_matrix(smaller, cache_path=path)  # another corpus: redone
    assert any("another corpus" in str(x.message) for x in w)
    assert s2[IDS[0], IDS[1]] == sim[IDS[0], IDS[1]]
    assert np.isnan(s2[IDS[2], IDS[3]])


def test_similarity_upside_down_views_give_the_same_iou(corpus):
    """a = c = 0 renders cars upside down; c = pi turns the image by 180 degrees exactly."""
    ms = [corpus[2], corpus[50]]
    mesh = MeshBatch.pack([(m.pose_vertices(), m.faces) for m in ms])
    K = similarity.SIM_INTRINSICS
    t = np.repeat(similarity.SIM_TRANSLATION[None], 2, 0)
    ious = []
    for c in (0.0, math.pi):
        R = np.repeat(euler_to_matrix(np.array([0.0, 0.7, c]))[None], 2, 0)
        hr = hard_rasterize(mesh, R, t, ViewSet([K, K]), np.arange(2))
        a, b = (hr.instance[0] >= 0), (hr.instance[1] >= 0)
        ious.append((a & b).sum() / (a | b).sum())
        if c == 0.0:
            up0 = a
        else:
            flipped = np.rot90(up0, 2)
            assert (flipped & a).sum() / (flipped | a).sum() > 0.995
    assert ious[0] == pytest.approx(ious[1], abs=2e-3)


def test_cli_registers_synth(tmp_path, corpus, monkeypatch):
    import argparse

    parser = argparse.ArgumentParser()
    synth.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["synth", "--out", str(tmp_path / "d"), "--images", "1",
                              "--scale", "0.05", "--models", "2,20", "--no-progress"])
    assert args.models == [2, 20] and args.scale == 0.05
    monkeypatch.setattr(synth.dataset, "builtin_corpus", lambda: dict(corpus))
    assert args.func(args) == 0
    assert (tmp_path / "d" / "train.csv").read_text().startswith("ImageId,PredictionString\n")
    shutil.rmtree(tmp_path / "d")


def test_render_alone_whole_frame_and_rotation_pairs(corpus):
    # crop=False renders each car into the whole frame, as one hard_rasterize call of it alone;
    # a pair (R, t) gives the same as the Euler poses it came from
    m = corpus[20]
    mesh = (m.pose_vertices(), m.faces)
    poses = np.array([[0.17, 0.3, math.pi, 1.0, 2.9, 18.0],
                      [0.17, -0.4, math.pi, -2.0, 3.0, 14.0]])
    K = Intrinsics.kaggle(0.125)
    R = euler_to_matrix(poses[:, :3])
    whole = synth.render_alone([mesh, mesh], (R, poses[:, 3:]), K, crop=False)
    cropped = synth.render_alone([mesh, mesh], poses, K)
    for k in range(2):
        alone = hard_rasterize(MeshBatch.pack([mesh]), [R[k]], [poses[k, 3:]], ViewSet([K]))
        mk, u0, v0, dk = whole[k]
        assert (u0, v0) == (0, 0) and mk.shape == (K.height, K.width)
        assert np.array_equal(mk, alone.instance[0] >= 0) and mk.any()
        cm, cu, cv, _ = cropped[k]  # its own window: the same silhouette up to edge rounding
        sub = mk[cv:cv + cm.shape[0], cu:cu + cm.shape[1]]
        assert np.count_nonzero(sub != cm) <= 0.01 * mk.sum()
        assert sub.sum() == mk.sum()  # nothing of the car outside its window
