"""Every user mistake of issue 20 through ``nmr6d.cli.main``: exit 2, one line on stderr naming
the culprit, no traceback; the warnings that must (not) show; ``eval --data``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from cli_checks import one_error

from nmr6d import formats, synth
from nmr6d.cli import main
from nmr6d.corpus import builtin_corpus

SEED, SCALE, N, IDS = 1, 0.05, 4, (2, 20)
TRAIN = ["--model", "tiny", "--batch-size", "2", "--no-progress", "--threads", "1"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    full = builtin_corpus()
    return synth.generate_dataset(tmp_path_factory.mktemp("cli") / "s", N, SEED, SCALE,
                                  models={i: full[i] for i in IDS}, model_ids=IDS,
                                  progress=False, n_test=1)


@pytest.fixture(scope="module")
def ckpt(folder, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ck") / "c"
    assert main(["train", "--data", str(folder), "--out", str(out), "--max-steps", "1",
                 *TRAIN]) == 0
    return out


def test_synth_seed_differs_from_the_folder(folder, capsys):
    rc = main(["synth", "--out", str(folder), "--images", "1", "--seed", "2", "--scale",
               str(SCALE), "--models", "2,20", "--no-progress"])
    assert rc == 2
    one_error(capsys, "synth", str(folder), "seed")


def test_missing_checkpoint(folder, tmp_path, capsys):
    nope = tmp_path / "nope"
    assert main(["predict", "--data", str(folder), "--ckpt", str(nope), "--out",
                 str(tmp_path / "p"), "--no-progress"]) == 2
    one_error(capsys, "predict", str(nope), "checkpoint not found")


def test_missing_test_images(folder, ckpt, tmp_path, capsys):
    d = tmp_path / "notest"
    shutil.copytree(folder, d, ignore=shutil.ignore_patterns("test_images"))
    assert main(["predict", "--data", str(d), "--ckpt", str(ckpt), "--out", str(tmp_path / "p"),
                 "--part", "test", "--no-progress"]) == 2
    one_error(capsys, "predict", "test_images")


def test_synth_test_part_predicts(folder, ckpt, tmp_path):
    test_ids = sorted(p.stem for p in (folder / "test_images").glob("*.jpg"))
    assert len(test_ids) == 1 and test_ids[0] not in formats.read_train_csv(folder / "train.csv")
    out = tmp_path / "p"
    assert main(["predict", "--data", str(folder), "--ckpt", str(ckpt), "--out", str(out),
                 "--part", "test", "--no-progress", "--score-threshold", "0"]) == 0
    assert sorted(formats.read_submission_csv(out / "submission.csv")) == test_ids


def test_missing_instance_masks(folder, tmp_path, capsys):
    d = tmp_path / "noinst"
    shutil.copytree(folder, d, ignore=shutil.ignore_patterns("train_instances"))
    assert main(["train", "--data", str(d), "--out", str(tmp_path / "c"), *TRAIN]) == 2
    one_error(capsys, "train", "train_instances", "nmr6d prepare")


def test_resume_mismatch(folder, ckpt, capsys):
    assert main(["train", "--data", str(folder), "--out", str(ckpt), "--max-steps", "1",
                 "--seed", "9", *TRAIN]) == 2
    one_error(capsys, "train", "last.pt", "cannot resume", "seed 0 -> 9")


def test_deeply_nested_json_in_eval(folder, tmp_path, capsys):
    res = tmp_path / "res"
    res.mkdir()
    (res / "ID_x.json").write_text("[" * 100_000 + "]" * 100_000)
    assert main(["eval", "--gt", str(folder / "train.csv"), "--pred", str(res), "--metric",
                 "rel"]) == 2
    one_error(capsys, "eval", "ID_x.json", "nested too deeply")


def test_invalid_utf8_names_the_file(folder, tmp_path, capsys):
    bad = tmp_path / "train.csv"
    bad.write_bytes(b"ImageId,PredictionString\nID_\xff\xfe,\n")
    assert main(["eval", "--gt", str(bad), "--pred", str(folder / "train.csv"), "--metric",
                 "rel"]) == 2
    one_error(capsys, "eval", str(bad), "UTF-8")


def test_empty_predictions_warn_and_overflow_stays_quiet(folder, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["eval", "--gt", str(folder / "train.csv"), "--pred", str(empty), "--metric",
                 "rel"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and str(empty) in err and "no predictions" in err
    gt = formats.read_train_csv(folder / "train.csv")
    iid = next(i for i, cars in gt.items() if cars)
    sub = tmp_path / "sub.csv"
    sub.write_text(f"ImageId,PredictionString\n{iid},0.1 0.2 3.1 1e308 1e308 1e308 0.9\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a leaked RuntimeWarning fails here
        assert main(["eval", "--gt", str(folder / "train.csv"), "--pred", str(sub),
                     "--metric", "rel"]) == 0
    assert "Warning" not in capsys.readouterr().err


def test_eval_data_builds_sim_mat_and_gt_areas(folder, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("NMR6D_CACHE", str(tmp_path / "cache"))
    gt = formats.read_train_csv(folder / "train.csv")
    res = tmp_path / "res"
    formats.write_apollo_dir(res, {i: [formats.CarPose(c.model_id, c.pose, 0.9, 5000.0)
                                       for c in cars] for i, cars in gt.items()})
    out = tmp_path / "r.json"
    assert main(["eval", "--data", str(folder), "--pred", str(res), "--metric", "abs",
                 "--official", "--json", str(out)]) == 0
    assert "no mask area" not in capsys.readouterr().err
    rep = json.loads(out.read_text())["abs"]
    assert rep["official_float32"] and rep["official_acos"]
    assert rep["AP"] > 0.9  # predictions equal the ground truth
    assert rep["AP_small"] is not None or rep["AP_medium"] is not None
    assert list((tmp_path / "cache").glob("sim_mat_*.npy"))  # cached for the next run


def test_verbose_names_the_device_and_no_cuda_warning(folder, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    r = subprocess.run([sys.executable, "-m", "nmr6d.cli", "-v", "synth", "--out",
                        str(tmp_path / "v"), "--images", "1", "--scale", "0.02", "--models",
                        "2", "--no-progress"], capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert "Warp CUDA warning" not in r.stderr
    assert r.stderr.count("runs on cpu") == 1
