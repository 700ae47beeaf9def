"""Kaggle / ApolloScape row formats: parsing, errors naming file/line/field, round trips."""

from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pytest

from nmr6d.formats import (
    CarPose,
    atomic_write_text,
    format_prediction_string,
    parse_prediction_string,
    read_apollo_dir,
    read_submission_csv,
    read_train_csv,
    write_apollo_dir,
    write_submission_csv,
    write_train_csv,
)

TRAIN_ROW = "16 0.254839 -2.57534 -3.10256 7.96539 3.20066 11.0225 56 0.181647 -1.46947 -3.12159 9.60332 4.66632 19.339"  # noqa: E501


# ----------------------------------------------------------------------------- CarPose


def test_carpose_validates_and_compares_by_value():
    c = CarPose(5, [0.1, 0.2, 0.3, 1, 2, 3], 0.5, 100)
    assert c.pose.dtype == np.float64 and c.area == 100.0 and c.model_id == 5
    assert np.array_equal(c.angles, [0.1, 0.2, 0.3]) and np.array_equal(c.translation, [1, 2, 3])
    assert c == CarPose(5, np.array([0.1, 0.2, 0.3, 1, 2, 3]), 0.5, 100.0)
    assert c != CarPose(5, [0.1, 0.2, 0.3, 1, 2, 3.5], 0.5, 100)
    assert c != CarPose(None, [0.1, 0.2, 0.3, 1, 2, 3], 0.5, 100)
    for bad in ([1, 2, 3], [0, 0, 0, 0, 0, np.nan]):
        with pytest.raises(ValueError, match="pose"):
            CarPose(1, bad)
    with pytest.raises(ValueError, match="model_id"):
        CarPose(79, [0] * 6)
    with pytest.raises(ValueError, match="area"):
        CarPose(1, [0] * 6, area=-1)


# ----------------------------------------------------------------------------- strings


def test_parse_train_and_submission_strings():
    cars = parse_prediction_string(TRAIN_ROW, kind="train")
    assert [c.model_id for c in cars] == [16, 56]
    assert cars[1].pose[5] == 19.339 and cars[0].pose[0] == 0.254839 and cars[0].score == 1.0
    sub = parse_prediction_string("0.1 0.2 0.3 1 2 30 0.75 0.1 0.2 0.3 4 5 60 0.5",
                                  kind="submission")
    assert [c.model_id for c in sub] == [None, None] and [c.score for c in sub] == [0.75, 0.5]
    assert sub[1].pose[3:].tolist() == [4.0, 5.0, 60.0]
    assert parse_prediction_string("") == [] and parse_prediction_string("  ") == []
    assert parse_prediction_string(None, kind="submission") == []
    # model ids written as floats ("5.0") are accepted
    assert parse_prediction_string("5.0 0 0 0 1 2 3")[0].model_id == 5


@pytest.mark.parametrize("row, kind, message", [
    ("16 0.1 0.2 0.3 1 2 3 56 0.1 0.2 0.3 1 2 abc", "train",
     "train.csv line 12, car 2, field z: 'abc' is not a number"),
    ("16 0.1 0.2 0.3 1 2", "train",
     "train.csv line 12, field PredictionString: 6 numbers is not a multiple of 7"),
    ("79 0.1 0.2 0.3 1 2 3", "train", "train.csv line 12, car 1, field model_id: '79' is not a "
                                      "car model id"),
    ("-1 0.1 0.2 0.3 1 2 3", "train", "car 1, field model_id"),
    ("2.5 0.1 0.2 0.3 1 2 3", "train", "car 1, field model_id"),
    ("2 0.1 nan 0.3 1 2 3", "train", "train.csv line 12, car 1, field b: 'nan' is not finite"),
    ("2 0.1 0.2 0.3 inf 2 3", "train", "car 1, field x: 'inf' is not finite"),
    ("2 0.1 0.2 0.3 1_0 2 3", "train", "car 1, field x: '1_0' is not a number"),
    ("0.1 0.2 0.3 1 2 3 nan", "submission", "car 1, field confidence: 'nan' is not finite"),
    ("0.1 0.2 0.3 1 2 3 0.5 0.1", "submission", "8 numbers is not a multiple of 7"),
])
def test_parse_errors_name_file_line_car_and_field(row, kind, message):
    with pytest.raises(ValueError) as e:
        parse_prediction_string(row, kind=kind, source="train.csv", line=12)
    assert message in str(e.value)


def test_format_prediction_string_round_trips_exactly():
    rng = np.random.default_rng(0)
    cars = [CarPose(int(rng.integers(79)), rng.normal(size=6) * 10, float(rng.random()))
            for _ in range(5)]
    back = parse_prediction_string(format_prediction_string(cars, kind="train"), kind="train")
    assert [c.model_id for c in back] == [c.model_id for c in cars]
    assert all(np.array_equal(a.pose, b.pose) for a, b in zip(back, cars, strict=True))
    sub = parse_prediction_string(format_prediction_string(cars), kind="submission")
    assert [c.score for c in sub] == [c.score for c in cars]
    with pytest.raises(ValueError, match="model_id"):
        format_prediction_string([CarPose(None, [0] * 6)], kind="train")


# ----------------------------------------------------------------------------- CSV files


def test_read_train_csv(tmp_path):
    p = tmp_path / "train.csv"
    p.write_text("ImageId,PredictionString\nID_a," + TRAIN_ROW + "\nID_b,\n\nID_c,2 0 0 0 1 1 9\n")
    t = read_train_csv(p)
    assert list(t) == ["ID_a", "ID_b", "ID_c"] and t.skipped == 0
    assert len(t["ID_a"]) == 2 and t["ID_b"] == [] and t["ID_c"][0].model_id == 2
    # a UTF-8 byte-order mark before the header is accepted
    p.write_bytes(b"\xef\xbb\xbfImageId,PredictionString\nID_a,2 0 0 0 1 1 9\n")
    assert list(read_train_csv(p)) == ["ID_a"]


def test_csv_errors_name_file_and_line(tmp_path):
    p = tmp_path / "train.csv"
    p.write_text("ImageId,PredictionString\nID_a,2 0 0 0 1 1 9\nID_b,2 0 0 0 1 x 9\n")
    with pytest.raises(ValueError, match=r"train\.csv line 3, car 1, field y: 'x' is not a"):
        read_train_csv(p)
    p.write_text("ImageId,Wrong\nID_a,\n")
    with pytest.raises(ValueError, match=r"train\.csv line 1: header"):
        read_train_csv(p)
    p.write_text("")
    with pytest.raises(ValueError, match="header"):
        read_train_csv(p)
    p.write_text("ImageId,PredictionString\nID_a,\nID_a,\n")
    with pytest.raises(ValueError, match=r"line 3, field ImageId: duplicate image id 'ID_a'"):
        read_train_csv(p)
    p.write_text("ImageId,PredictionString\nID_a,,extra\n")
    with pytest.raises(ValueError,
                       match="line 2, fields ImageId,PredictionString: expected 2 columns"):
        read_train_csv(p)
    p.write_text("ImageId,PredictionString\n,2 0 0 0 1 1 9\n")
    with pytest.raises(ValueError, match="line 2, field ImageId: empty"):
        read_train_csv(p)
    s = tmp_path / "sub.csv"
    s.write_text("ImageId,PredictionString\nID_a,0 0 0 1 1 9 0.5 0 0 0 1 1 9\n")
    with pytest.raises(ValueError, match=r"sub\.csv line 2, field PredictionString: 13 numbers"):
        read_submission_csv(s)
    with pytest.raises(FileNotFoundError):
        read_train_csv(tmp_path / "missing.csv")


def test_lenient_read_skips_and_counts_bad_rows(tmp_path):
    p = tmp_path / "sub.csv"
    p.write_text("ImageId,PredictionString\nID_a,0 0 0 1 1 9 0.5\nID_b,0 0 0 1 1 9\n"
                 "ID_c,0 0 0 1 1 9 0.7\nID_d,0 0 0 1 1 nan 0.7\n")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        t = read_submission_csv(p, strict=False)
    assert list(t) == ["ID_a", "ID_c"] and t.skipped == 2 and len(w) == 2
    assert "sub.csv line 3" in t.errors[0] and "line 5, car 1, field z" in t.errors[1]
    assert "sub.csv line 3" in str(w[0].message)
    assert t["ID_c"][0].score == 0.7


# ----------------------------------------------------------------------------- ApolloScape


def test_read_apollo_dir(tmp_path):
    d = tmp_path / "res"
    d.mkdir()
    (d / "180116_053951717_Camera_5.json").write_text(json.dumps([
        {"area": 1278, "car_id": 71, "pose": [0.19, 0.2, -3.03, 10.9, 24.7, 129.5],
         "visible_rate": 1.0},
        {"car_id": 6, "pose": [0.19, 0.0, -3.06, 3, 5.6, 24.3], "score": 0.85, "area": 26.5},
    ]))
    (d / "empty.json").write_text("[]")
    (d / "notes.txt").write_text("ignored")
    t = read_apollo_dir(d)
    assert list(t) == ["180116_053951717_Camera_5", "empty"] and t["empty"] == []
    a, b = t["180116_053951717_Camera_5"]
    assert a.model_id == 71 and a.area == 1278.0 and a.score == 1.0 and a.visible_rate == 1.0
    assert b.score == 0.85 and b.visible_rate is None and b.pose[5] == 24.3


@pytest.mark.parametrize("doc, message", [
    ('[{"pose": [0, 0, 0, 1, 2, 3]}]', "img.json, car 1, field car_id: missing"),
    ('[{"car_id": 80, "pose": [0, 0, 0, 1, 2, 3]}]', "car 1, field car_id: 80 is not a car"),
    ('[{"car_id": 1, "pose": [0, 0, 0, 1, 2]}]', "car 1, field pose: expected 6 numbers"),
    ('[{"car_id": 1, "pose": [0, 0, 0, 1, 2, 3]}, {"car_id": 1, "pose": [0, 0, "a", 1, 2, 3]}]',
     "img.json, car 2, field pose.c: 'a' is not a number"),
    ('[{"car_id": 1, "pose": [0, 0, 0, NaN, 2, 3]}]', "car 1, field pose.x: nan is not finite"),
    ('[{"car_id": 1, "pose": [0, 0, 0, 1, 2, 3], "score": "high"}]', "field score: 'high'"),
    ('[{"car_id": 1, "pose": [0, 0, 0, 1, 2, 3], "area": -5}]', "field area: -5.0 is negative"),
    ('{"car_id": 1}', "img.json: expected a JSON list"),
    ('[1]', "img.json, car 1: expected a JSON object"),
    ('[\n{"car_id": 1,\n "pose": [0, 0, 0, 1, 2, 3],,}]', "img.json line 3: invalid JSON"),
])
def test_apollo_errors_name_file_car_and_field(tmp_path, doc, message):
    (tmp_path / "img.json").write_text(doc)
    with pytest.raises(ValueError) as e:
        read_apollo_dir(tmp_path)
    assert message in str(e.value)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        t = read_apollo_dir(tmp_path, strict=False)
    assert t.skipped == 1 and "img" not in t and message in t.errors[0]


def test_apollo_dir_must_exist(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_apollo_dir(tmp_path / "nope")
    (tmp_path / "f").write_text("")
    with pytest.raises(NotADirectoryError):
        read_apollo_dir(tmp_path / "f")


# ----------------------------------------------------------------------------- writers


def _random_cars(rng, n, with_model=True, with_area=True):
    return [CarPose(int(rng.integers(79)) if with_model else None,
                    rng.normal(size=6) * [0.3, 2, 3, 10, 5, 40], float(rng.random()),
                    float(rng.integers(10, 90000)) + 0.5 if with_area else None)
            for _ in range(n)]


def test_submission_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    preds = {f"ID_{k}": _random_cars(rng, k, with_model=False, with_area=False) for k in range(4)}
    p = tmp_path / "sub.csv"
    write_submission_csv(p, preds)
    back = read_submission_csv(p)
    assert back == preds
    assert p.read_text().splitlines()[0] == "ImageId,PredictionString"
    assert p.read_text().splitlines()[1] == "ID_0,"
    # model id and area are not part of the format
    write_submission_csv(p, {"x": _random_cars(rng, 1)})
    assert read_submission_csv(p)["x"][0].model_id is None


def test_train_csv_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    cars = {f"ID_{k}": _random_cars(rng, k, with_area=False) for k in range(3)}
    for cs in cars.values():
        for c in cs:
            c.score = 1.0
    write_train_csv(tmp_path / "t.csv", cars)
    assert read_train_csv(tmp_path / "t.csv") == cars


def test_apollo_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    preds = {f"180116_0539{k}_Camera_5": _random_cars(rng, k) for k in range(4)}
    preds["180116_05390_Camera_5"] = [CarPose(3, [0, 0, 0, 1, 2, 3], 1.0, None, 0.5)]
    write_apollo_dir(tmp_path / "res", preds)
    back = read_apollo_dir(tmp_path / "res")
    assert back == dict(sorted(preds.items()))
    doc = json.loads((tmp_path / "res" / "180116_05391_Camera_5.json").read_text())
    assert set(doc[0]) == {"car_id", "pose", "area", "score"}


def test_writers_are_atomic_and_validate_first(tmp_path):
    p = tmp_path / "sub.csv"
    p.write_text("old")
    write_submission_csv(p, {"a": []})
    assert p.read_text() == "ImageId,PredictionString\na,\n"
    assert sorted(os.listdir(tmp_path)) == ["sub.csv"]  # no temporary file left
    # a failing write leaves the old file and no temporary file
    with pytest.raises(ValueError, match="image id"):
        write_submission_csv(p, {"a,b": []})
    assert p.read_text() == "ImageId,PredictionString\na,\n"
    assert sorted(os.listdir(tmp_path)) == ["sub.csv"]
    # ApolloScape needs car ids; nothing is written when one is missing
    with pytest.raises(ValueError, match="car_id"):
        write_apollo_dir(tmp_path / "res", {"a": [CarPose(1, [0] * 6)],
                                            "b": [CarPose(None, [0] * 6)]})
    assert not (tmp_path / "res").exists()
    with pytest.raises(ValueError, match="file name"):
        write_apollo_dir(tmp_path / "res", {"../x": []})
    # the shared atomic writer creates missing folders
    atomic_write_text(tmp_path / "new" / "dir" / "f.txt", "x")
    assert (tmp_path / "new" / "dir" / "f.txt").read_text() == "x"
    assert os.listdir(tmp_path / "new" / "dir") == ["f.txt"]


def test_atomic_write_failure_cleans_up(tmp_path, monkeypatch):
    target = tmp_path / "out.json"
    target.write_text("keep")

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(target, "new")
    assert target.read_text() == "keep" and sorted(os.listdir(tmp_path)) == ["out.json"]
