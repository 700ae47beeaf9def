"""User mistakes with output folders and images (issue 27, "nothing is destroyed", "nothing is
dropped"), each through ``nmr6d.cli.main``: the exit code, the one stderr line naming the
culprit, the input bytes unchanged, the row counts (:mod:`nmr6d.outdir`)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from cli_checks import one_error

from nmr6d import formats, fsutil, outdir, synth
from nmr6d.cli import main
from nmr6d.corpus import builtin_corpus
from nmr6d.data import load_kaggle
from nmr6d.demo import DEMO_CHECKPOINT
from nmr6d.detections import read_detections_doc, write_stage_outputs
from nmr6d.gt_detections import gt_image_detections

N = 3
REFINE = ["--iterations", "1", "--no-progress"]


def tree_hash(root: Path) -> str:
    """Every file's relative path and bytes under ``root`` (or the file itself)."""
    h = hashlib.sha256()
    paths = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
    for p in paths:
        h.update(str(p.relative_to(root.parent)).encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    full = builtin_corpus()
    return synth.generate_dataset(tmp_path_factory.mktemp("mis") / "data", N, 3, 0.1,
                                  models={i: full[i] for i in (2, 20)}, model_ids=(2, 20),
                                  progress=False)


@pytest.fixture(scope="module")
def dets(data, tmp_path_factory) -> Path:
    """A stage folder of detections (the ground truth, jittered), as ``predict`` writes."""
    ds = load_kaggle(data)
    rng = np.random.default_rng(1)
    res = {i: gt_image_detections(ds, i, rng, 0.05, 0.1, min_pixels=20) for i in ds.image_ids}
    out = tmp_path_factory.mktemp("dets")
    write_stage_outputs(out, res, {"stage": "gt"})
    return out


@pytest.fixture(scope="module")
def run_dir(data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "R"
    assert main(["run", "--data", str(data), "--ckpt", str(DEMO_CHECKPOINT), "--out", str(out),
                 *REFINE]) == 0
    return out


def _refine(data: Path, detections: Path, out: Path, *extra: str) -> int:
    return main(["refine", "--data", str(data), "--detections", str(detections), "--out",
                 str(out), *REFINE, *extra])


# ---------------------------------------------------------------------------- synth


def test_synth_into_an_existing_kaggle_folder(tmp_path, capsys):
    kaggle = tmp_path / "kaggle"
    rows = {f"ID_{k:09d}": [formats.CarPose(2, [0.1, 0.2, 3.1, 1.0, 2.0, float(10 + k)])]
            for k in range(12)}
    formats.write_train_csv(kaggle / "train.csv", rows)
    (kaggle / "camera").mkdir()
    (kaggle / "camera" / "camera_intrinsic.txt").write_text("fx = 2304.5479;\n")
    before = tree_hash(kaggle)
    assert main(["synth", "--out", str(kaggle), "--images", "2", "--no-progress"]) == 2
    one_error(capsys, "synth", str(kaggle), "train.csv", "did not write")
    assert tree_hash(kaggle) == before
    assert len(formats.read_train_csv(kaggle / "train.csv")) == 12


def test_synth_into_a_run_folder(run_dir, capsys):
    before = tree_hash(run_dir)
    assert main(["synth", "--out", str(run_dir), "--images", "1", "--no-progress"]) == 2
    one_error(capsys, "synth", str(run_dir), "nmr6d run")
    assert tree_hash(run_dir) == before


def test_synth_rerun_with_other_settings(data, capsys):
    before = tree_hash(data)
    assert main(["synth", "--out", str(data), "--images", str(N), "--seed", "4", "--scale",
                 "0.1", "--models", "2,20", "--no-progress"]) == 2
    one_error(capsys, "synth", str(data), "setting seed")
    assert tree_hash(data) == before


# ---------------------------------------------------------------------------- inputs as --out


def test_refine_out_is_its_detections_folder(data, dets, capsys):
    before = tree_hash(dets)
    assert _refine(data, dets, dets) == 2
    one_error(capsys, "refine", str(dets), "input detections", "never writes where it reads")
    assert tree_hash(dets) == before


def test_refine_out_is_the_folder_of_its_detections_file(data, dets, capsys):
    before = tree_hash(dets)
    assert _refine(data, dets / "detections.json", dets) == 2
    one_error(capsys, "refine", str(dets), "holds the input detections")
    assert tree_hash(dets) == before


def test_refine_out_inside_the_data_folder(data, dets, capsys):
    before = tree_hash(data)
    assert _refine(data, dets, data / "refined") == 2
    one_error(capsys, "refine", "lies inside the input data")
    assert tree_hash(data) == before and not (data / "refined").exists()


def test_predict_out_is_the_checkpoint_folder(data, tmp_path, capsys):
    ck = tmp_path / "ck"
    ck.mkdir()
    shutil.copyfile(DEMO_CHECKPOINT, ck / "last.pt")
    before = tree_hash(ck)
    assert main(["predict", "--data", str(data), "--ckpt", str(ck), "--out", str(ck),
                 "--no-progress"]) == 2
    one_error(capsys, "predict", str(ck), "holds the input checkpoint")
    assert tree_hash(ck) == before


def test_ensemble_out_is_one_of_its_inputs(data, dets, tmp_path, capsys):
    other = tmp_path / "other"
    shutil.copytree(dets, other)
    before = tree_hash(other)
    assert main(["ensemble", "--detections", str(dets), str(other), "--data", str(data),
                 "--out", str(other), "--no-progress"]) == 2
    one_error(capsys, "ensemble", str(other), "input detections.1")
    assert tree_hash(other) == before


def test_train_out_is_the_data_folder(data, capsys):
    before = tree_hash(data)
    assert main(["train", "--data", str(data), "--out", str(data), "--max-steps", "1",
                 "--model", "tiny", "--no-progress"]) == 2
    one_error(capsys, "train", str(data), "is the input data")
    assert tree_hash(data) == before


def test_eval_json_over_its_predictions(data, dets, capsys):
    pred = dets / "submission.csv"
    before = tree_hash(pred)
    assert main(["eval", "--data", str(data), "--pred", str(pred), "--metric", "rel",
                 "--json", str(pred)]) == 2
    one_error(capsys, "eval", "--json", str(pred), "input pred")
    assert tree_hash(pred) == before


# ---------------------------------------------------------------------------- reruns


def test_run_paper_after_a_default_run(data, run_dir, capsys):
    before = tree_hash(run_dir)
    assert main(["run", "--data", str(data), "--ckpt", str(DEMO_CHECKPOINT), "--out",
                 str(run_dir), "--paper", *REFINE]) == 2
    one_error(capsys, "run", str(run_dir), "other settings", "setting refine_config.refine")
    assert tree_hash(run_dir) == before


def test_run_rerun_with_the_same_settings_skips_every_stage(data, run_dir, capsys):
    before = {p: p.read_bytes() for p in run_dir.glob("*_0/detections.json")}
    assert main(["run", "--data", str(data), "--ckpt", str(DEMO_CHECKPOINT), "--out",
                 str(run_dir), *REFINE]) == 0
    assert capsys.readouterr().out.count("(done before)") == 3
    assert {p: p.read_bytes() for p in before} == before


def test_refine_rerun_with_other_settings(data, dets, tmp_path, capsys):
    out = tmp_path / "r"
    assert _refine(data, dets, out) == 0
    capsys.readouterr()
    before = tree_hash(out)
    assert _refine(data, dets, out, "--min-score", "0.5") == 2
    one_error(capsys, "refine", str(out), "setting config.min_score")
    assert tree_hash(out) == before


def test_refine_rerun_on_changed_detections(data, dets, tmp_path, capsys):
    src = tmp_path / "d"
    shutil.copytree(dets, src)
    out = tmp_path / "r"
    assert _refine(data, src, out) == 0
    capsys.readouterr()
    doc = json.loads((src / "detections.json").read_text())
    doc["note"] = "edited"
    (src / "detections.json").write_text(json.dumps(doc))
    before = tree_hash(out)
    assert _refine(data, src, out) == 2
    one_error(capsys, "refine", str(out), "input detections")
    assert tree_hash(out) == before


def test_predict_into_a_refine_folder(data, dets, tmp_path, capsys):
    out = tmp_path / "r"
    assert _refine(data, dets, out) == 0
    capsys.readouterr()
    before = tree_hash(out)
    assert main(["predict", "--data", str(data), "--ckpt", str(DEMO_CHECKPOINT), "--out",
                 str(out), "--no-progress"]) == 2
    one_error(capsys, "predict", str(out), "output of nmr6d refine")
    assert tree_hash(out) == before


def test_predict_into_a_folder_with_foreign_files(data, tmp_path, capsys):
    home = tmp_path / "home"
    home.mkdir()
    (home / "notes.txt").write_text("mine\n")
    assert main(["predict", "--data", str(data), "--ckpt", str(DEMO_CHECKPOINT), "--out",
                 str(home), "--no-progress"]) == 2
    one_error(capsys, "predict", str(home), "notes.txt", "did not write")
    assert sorted(p.name for p in home.iterdir()) == ["notes.txt"]


def test_a_folder_left_with_only_a_marker_is_free(data, dets, tmp_path, capsys):
    """A command that stopped at a bad input leaves only its marker: the fixed rerun goes on."""
    out = tmp_path / "r"
    assert _refine(data, tmp_path / "missing.json", out) == 2
    one_error(capsys, "refine", "missing.json")
    assert sorted(p.name for p in out.iterdir()) == [outdir.MARKER]
    assert _refine(data, dets, out) == 0
    assert (out / "submission.csv").is_file()


# ---------------------------------------------------------------------------- the filesystem


def test_out_is_a_file(data, dets, tmp_path, capsys):
    f = tmp_path / "file.txt"
    f.write_text("keep\n")
    assert _refine(data, dets, f) == 2
    one_error(capsys, "refine", str(f), "is a file, not a folder")
    assert f.read_text() == "keep\n"


def test_out_under_a_file(data, dets, tmp_path, capsys):
    f = tmp_path / "file.txt"
    f.write_text("keep\n")
    assert _refine(data, dets, f / "sub") == 2
    one_error(capsys, "refine", f"--out {f / 'sub'}: cannot write there: Not a directory")
    assert f.read_text() == "keep\n"


@pytest.fixture
def read_only(tmp_path, monkeypatch):
    """A read-only folder (as root, who ignores the mode, its writes fail as a user's would)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    if os.geteuid() == 0:
        real = fsutil.tempfile.mkstemp

        def mkstemp(*a, **k):
            if Path(k.get("dir", "")).resolve() == ro.resolve():
                raise PermissionError(13, "Permission denied", str(ro))
            return real(*a, **k)

        monkeypatch.setattr(fsutil.tempfile, "mkstemp", mkstemp)
    yield ro
    ro.chmod(0o755)


@pytest.mark.parametrize("command", ["refine", "predict", "run", "synth"])
def test_read_only_out(data, dets, read_only, capsys, command):
    ck = ["--ckpt", str(DEMO_CHECKPOINT)]
    argv = {"refine": ["--data", str(data), "--detections", str(dets), *REFINE],
            "predict": ["--data", str(data), *ck, "--no-progress"],
            "run": ["--data", str(data), *ck, *REFINE],
            "synth": ["--images", "1", "--no-progress"]}[command]
    assert main([command, *argv, "--out", str(read_only)]) == 2
    one_error(capsys, command, f"--out {read_only}: cannot write there: Permission denied")
    assert list(read_only.iterdir()) == []


def test_prepare_in_a_read_only_data_folder(data, read_only, capsys):
    for name in ("train.csv", "car_models_json", "train_images"):
        (shutil.copytree if (data / name).is_dir() else shutil.copyfile)(data / name,
                                                                         read_only / name)
    before = tree_hash(read_only)
    assert main(["prepare", "--data", str(read_only), "--no-progress"]) == 2
    one_error(capsys, "prepare", f"--data {read_only}: cannot write there: Permission denied")
    assert tree_hash(read_only) == before


def test_train_into_a_folder_with_foreign_files(data, tmp_path, capsys):
    home = tmp_path / "home"
    home.mkdir()
    (home / "thesis.tex").write_text("mine\n")
    assert main(["train", "--data", str(data), "--out", str(home), "--max-steps", "1",
                 "--model", "tiny", "--no-progress"]) == 2
    one_error(capsys, "train", str(home), "thesis.tex")
    assert sorted(p.name for p in home.iterdir()) == ["thesis.tex"]


def test_eval_json_is_a_folder(data, dets, tmp_path, capsys):
    assert main(["eval", "--data", str(data), "--pred", str(dets / "submission.csv"),
                 "--metric", "rel", "--json", str(tmp_path)]) == 2
    one_error(capsys, "eval", f"--json {tmp_path}: is a folder, not a file")


# ---------------------------------------------------------------------------- images


def _broken(data: Path, tmp_path: Path, how: str) -> tuple[Path, str]:
    copy = tmp_path / "data"
    shutil.copytree(data, copy)
    (copy / outdir.MARKER).unlink()
    ds = load_kaggle(copy)
    iid = ds.image_ids[1]
    p = ds.image_path(iid)
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2] if how == "truncated" else b"not a jpeg at all")
    return copy, iid


@pytest.mark.parametrize("how,why", [("truncated", "truncated JPEG"),
                                     ("corrupt", "cannot decode the image")])
def test_a_bad_jpeg_is_a_failed_image_with_its_row(data, tmp_path, capsys, how, why):
    copy, iid = _broken(data, tmp_path, how)
    before = tree_hash(copy)
    out = tmp_path / "p"
    assert main(["predict", "--data", str(copy), "--ckpt", str(DEMO_CHECKPOINT), "--out",
                 str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nmr6d predict: warning: 1 image(s) failed")
    assert f"{iid}.jpg: {why}" in err[0]
    sub = formats.read_submission_csv(out / "submission.csv")
    assert list(sub) == load_kaggle(copy).image_ids and sub[iid] == []
    assert sorted(p.stem for p in (out / "results").iterdir()) == sorted(sub)
    res, meta = read_detections_doc(out)
    assert list(meta["failed"]) == [iid] and why in meta["failed"][iid]
    assert list(res) == list(sub) and res[iid].detections == []
    assert tree_hash(copy) == before


def test_a_bad_jpeg_in_a_run_keeps_every_row_of_every_stage(data, tmp_path, capsys):
    copy, iid = _broken(data, tmp_path, "truncated")
    out = tmp_path / "R"
    assert main(["run", "--data", str(copy), "--ckpt", str(DEMO_CHECKPOINT), "--out",
                 str(out), *REFINE]) == 0
    err = capsys.readouterr().err
    assert f"{iid}.jpg: truncated JPEG" in err
    for stage in ("predict_0", "gsi_0", "refine_0"):
        sub = formats.read_submission_csv(out / stage / "submission.csv")
        assert len(sub) == N and sub[iid] == [], stage
