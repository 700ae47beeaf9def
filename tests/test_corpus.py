"""Tests of nmr6d.corpus: model table, Kaggle JSON loader / writer, parametric generator."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nmr6d import corpus
from nmr6d.corpus import (
    KAGGLE_TRAIN_IDS,
    MODEL_TABLE,
    CarModel,
    builtin_corpus,
    generate_model,
    load_corpus,
    load_kaggle_model,
    model_id_by_name,
    model_info,
    write_corpus,
    write_kaggle_json,
)

# --------------------------------------------------------------------------------------------
# table
# --------------------------------------------------------------------------------------------


def test_table_rows_and_categories() -> None:
    assert len(MODEL_TABLE) == 79
    assert [m.model_id for m in MODEL_TABLE] == list(range(79))
    for m in MODEL_TABLE:
        want = "2x" if m.model_id <= 14 else ("3x" if m.model_id <= 44 else "SUV")
        assert m.category == want, m
    assert len({m.name for m in MODEL_TABLE}) == 79
    assert MODEL_TABLE[0].name == "baojun-310-2017"
    assert MODEL_TABLE[14].name == "sikeda-jingrui"
    assert MODEL_TABLE[15].name == "fengtian-weichi-2006"
    assert MODEL_TABLE[44].name == "dongnan-V3-lingyue-2011"
    assert MODEL_TABLE[45].name == "dongfeng-yulong-naruijie"
    assert MODEL_TABLE[67].name == "Skoda_Fabia-2011"
    assert MODEL_TABLE[78].name == "dongfeng-fengxing-SX6"


def test_train_ids() -> None:
    want = (2, 6, 7, 8, 9, 12, 14, 16, 18, 19, 20, 23, 25, 27, 28, 31, 32, 35, 37, 40, 43, 46,
            47, 48, 50, 51, 54, 56, 60, 61, 66, 70, 71, 76)
    assert KAGGLE_TRAIN_IDS == want
    assert len(KAGGLE_TRAIN_IDS) == 34


def test_lookup_helpers() -> None:
    for m in MODEL_TABLE:
        assert model_info(m.model_id) == m
        assert model_id_by_name(m.name) == m.model_id
    assert model_id_by_name("mg-gt-2015") == 30  # case-insensitive fallback
    for bad in (79, -1, 1000):
        with pytest.raises(ValueError, match=str(bad)):
            model_info(bad)
    with pytest.raises(ValueError, match="no-such-car"):
        model_id_by_name("no-such-car")


# --------------------------------------------------------------------------------------------
# generator
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def all_models() -> list[CarModel]:
    return [generate_model(i) for i in range(79)]


def test_generator_deterministic_and_independent_of_global_rng() -> None:
    for mid in (0, 33, 77):
        np.random.seed(1)
        a = generate_model(mid)
        np.random.seed(12345)
        np.random.rand(10)
        b = generate_model(mid)
        assert np.array_equal(a.vertices, b.vertices)
        assert np.array_equal(a.faces, b.faces)
        assert (a.model_id, a.name, a.category) == (mid, MODEL_TABLE[mid].name,
                                                     MODEL_TABLE[mid].category)
    assert not np.allclose(generate_model(20).dimensions(), generate_model(21).dimensions())


def test_generated_dims_and_counts(all_models: list[CarModel]) -> None:
    for m in all_models:
        w, h, length = m.dimensions()
        assert 1.6 <= w <= 2.1, (m.model_id, w)
        assert 1.4 <= h <= 1.9, (m.model_id, h)
        assert 3.6 <= length <= 5.3, (m.model_id, length)
        assert 3800 <= len(m.vertices) <= 4400, (m.model_id, len(m.vertices))
        assert 4900 <= len(m.faces) <= 5100, (m.model_id, len(m.faces))
        assert m.vertices.dtype == np.float64 and m.vertices.shape[1] == 3
        assert np.all(np.isfinite(m.vertices))
        assert m.faces.dtype == np.int32 and m.faces.shape[1] == 3
        assert m.faces.min() >= 0 and m.faces.max() < len(m.vertices)
        assert len(np.unique(m.faces)) == len(m.vertices)  # no unused vertices
        centre = 0.5 * (m.vertices.min(0) + m.vertices.max(0))
        assert np.allclose(centre, 0.0, atol=1e-9), (m.model_id, centre)
    dims = np.array([m.dimensions() for m in all_models])
    cats = np.array([m.category for m in all_models])
    assert dims[cats == "SUV", 1].mean() > dims[cats == "3x", 1].mean() + 0.15  # SUVs taller
    assert dims[cats == "2x", 2].mean() < dims[cats == "3x", 2].mean() - 0.4  # 2x shorter


def _top_height(m: CarModel, z0: float, z1: float) -> float:
    """Highest point (m above the lowest point) of the vertices with z0 <= z < z1."""
    v = m.vertices
    sel = (v[:, 2] >= z0) & (v[:, 2] < z1)
    return float(v[:, 1].max() - v[sel, 1].min())


def test_generated_orientation(all_models: list[CarModel]) -> None:
    for m in all_models:
        v = m.vertices
        w, h, length = m.dimensions()
        # roof at -y: the topmost vertices sit in the middle of the car, not at its sides
        roof = v[v[:, 1] < v[:, 1].min() + 0.02]
        assert np.all(np.abs(roof[:, 0]) < 0.45 * w), m.model_id
        assert np.all(np.abs(roof[:, 2]) < 0.45 * length), m.model_id
        # wheels' bottoms at +y max: 4 contact patches, at both sides and both axles
        ground = v[v[:, 1] > v[:, 1].max() - 0.005]
        for sx in (1, -1):
            for sz in (1, -1):
                quad = (np.sign(ground[:, 0]) == sx) & (np.sign(ground[:, 2]) == sz)
                assert np.any(quad), (m.model_id, sx, sz)
        assert np.all(np.abs(ground[:, 2]) > 0.2 * length), m.model_id
        assert np.all(np.abs(ground[:, 0]) > 0.25 * w), m.model_id
        # front at +z: the roof lies behind the middle; the hood end is far below the roof and
        # lower than the tail (trunk / hatch)
        assert roof[:, 2].mean() < 0.0, m.model_id
        zh = length / 2
        front = _top_height(m, 0.8 * zh, zh + 1.0)
        rear = _top_height(m, -zh - 1.0, -0.8 * zh)
        assert front < h - 0.4, (m.model_id, front, h)
        assert front < rear, (m.model_id, front, rear)


def test_pose_vertices_and_trimesh() -> None:
    m = generate_model(3)
    pv = m.pose_vertices()
    assert np.allclose(pv, m.vertices * np.array([-1.0, -1.0, 1.0]))
    assert pv[:, 1].max() == pytest.approx(-m.vertices[:, 1].min())  # roof now at +y
    tm = m.to_trimesh()
    assert len(tm.vertices) == len(m.vertices) and len(tm.faces) == len(m.faces)
    assert np.array_equal(np.asarray(tm.faces), m.faces)
    assert tm.volume > 0  # outward-facing overall


def test_builtin_corpus_cached() -> None:
    a = builtin_corpus()
    b = builtin_corpus()
    assert sorted(a) == list(range(79))
    assert a[10] is b[10]
    assert np.array_equal(a[10].vertices, generate_model(10).vertices)
    with pytest.raises(ValueError):
        a[10].vertices[0, 0] = 1.0  # shared cached arrays are read-only


# --------------------------------------------------------------------------------------------
# Kaggle JSON round trip and loader errors
# --------------------------------------------------------------------------------------------


def test_write_load_round_trip(tmp_path: Path) -> None:
    m = generate_model(46)
    path = tmp_path / f"{m.name}.json"
    write_kaggle_json(m, path)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp file left behind
    raw = json.loads(path.read_text())
    assert raw["car_type"] == "SUV"
    assert np.asarray(raw["faces"]).min() == 1  # one-based on disk
    back = load_kaggle_model(path)
    assert (back.model_id, back.name, back.category) == (46, m.name, "SUV")
    assert np.allclose(back.vertices, m.vertices, atol=1e-6, rtol=0)
    assert np.array_equal(back.faces, m.faces)
    assert back.faces.dtype == np.int32 and back.vertices.dtype == np.float64


def test_write_corpus_load_corpus(tmp_path: Path) -> None:
    models = {i: generate_model(i) for i in (0, 15, 78)}
    paths = write_corpus(tmp_path / "car_models_json", models)
    assert sorted(p.name for p in paths) == sorted(f"{m.name}.json" for m in models.values())
    loaded = load_corpus(tmp_path / "car_models_json")
    assert sorted(loaded) == [0, 15, 78]
    for i, m in models.items():
        assert np.array_equal(loaded[i].faces, m.faces)
        assert np.allclose(loaded[i].vertices, m.vertices, atol=1e-6, rtol=0)


def test_load_corpus_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        load_corpus(tmp_path / "missing")
    with pytest.raises(ValueError, match="no .json"):
        load_corpus(tmp_path)


_NAME = "baojun-310-2017"
_TRI = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


def _doc(**kw: object) -> dict[str, object]:
    d: dict[str, object] = {"car_type": "2x", "vertices": _TRI, "faces": [[1, 2, 3], [1, 3, 4]]}
    d.update(kw)
    return d


@pytest.mark.parametrize(("text", "extra"), [
    ("{not json", "JSON"),
    ("[1, 2, 3]", "object"),
    (json.dumps({"car_type": "2x", "vertices": _TRI}), "faces"),
    (json.dumps({"faces": [[1, 2, 3]], "vertices": _TRI}), "car_type"),
    (json.dumps(_doc(vertices=[[0, 0], [1, 0], [0, 1]])), "vertices"),
    (json.dumps(_doc(vertices=[[0, 0, 0], [1, 0], [0, 1, 0]])), "vertices"),
    (json.dumps(_doc(vertices=[])), "vertices"),
    (json.dumps(_doc(vertices=[[0, 0, 0], [float("nan"), 0, 0], [0, 1, 0], [0, 0, 1]])),
     "row 1"),
    (json.dumps(_doc(vertices=[[0, 0, 0], [1, 0, 0], [0, float("inf"), 0], [0, 0, 1]])),
     "row 2"),
    (json.dumps(_doc(faces=[[1, 2, 3], [0, 2, 3]])), "row 1 has index 0"),
    (json.dumps(_doc(faces=[[1, 2, 3], [1, 2, 3], [2, 5, 3]])), "row 2 has index 5"),
    (json.dumps(_doc(faces=[[1, 2, 3], [-1, 2, 3]])), "index -1"),
    (json.dumps(_doc(faces=[])), "zero faces"),
    (json.dumps(_doc(faces=[[1, 2, 3, 4]])), "faces"),
    (json.dumps(_doc(faces=[[1, 2.5, 3]])), "non-integer"),
    (json.dumps(_doc(faces="abc")), "faces"),
])
def test_loader_errors_name_the_file(tmp_path: Path, text: str, extra: str) -> None:
    path = tmp_path / f"{_NAME}.json"
    path.write_text(text)
    with pytest.raises(ValueError) as ei:
        load_kaggle_model(path)
    msg = str(ei.value)
    assert f"{_NAME}.json" in msg
    assert extra in msg


def test_loader_unknown_name(tmp_path: Path) -> None:
    path = tmp_path / "not-a-car.json"
    path.write_text(json.dumps(_doc()))
    with pytest.raises(ValueError, match="not-a-car.json"):
        load_kaggle_model(path)


def test_degenerate_faces_are_kept(tmp_path: Path) -> None:
    verts = _TRI + [[2.0, 0.0, 0.0]]  # vertex 5 collinear with 1 and 2
    faces = [[1, 2, 3], [1, 1, 2], [1, 2, 5], [1, 3, 4]]  # two zero-area triangles
    path = tmp_path / f"{_NAME}.json"
    path.write_text(json.dumps(_doc(vertices=verts, faces=faces)))
    m = load_kaggle_model(path)
    assert m.model_id == 0 and m.category == "2x"
    assert np.array_equal(m.faces, np.asarray(faces) - 1)
    assert np.array_equal(m.vertices, np.asarray(verts))
    assert len(m.to_trimesh().faces) == 4


def test_atomic_write_leaves_old_file_on_failure(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    m = generate_model(1)
    path = tmp_path / f"{m.name}.json"
    write_kaggle_json(m, path)
    before = path.read_text()

    def boom(fd: int) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(corpus.os, "fsync", boom)
    with pytest.raises(OSError, match="disk full"):
        write_kaggle_json(generate_model(2), path)
    assert path.read_text() == before  # old file untouched
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # temp file removed


def test_module_exports() -> None:
    for name in ("MODEL_TABLE", "KAGGLE_TRAIN_IDS", "ModelInfo", "CarModel", "model_info",
                 "model_id_by_name", "load_kaggle_model", "load_corpus", "write_kaggle_json",
                 "generate_model", "builtin_corpus", "write_corpus"):
        assert hasattr(corpus, name), name
