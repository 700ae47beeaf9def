"""The user's mistakes at the command line (issue 27, items 5 and 6): one line on stderr naming
the culprit, exit 2, never a traceback -- option values out of range, the file system (read-only,
full, not a directory), a device torch cannot use, DDP with a relative --out -- and the CLI's
conventions (--version, bare nmr6d, python -m nmr6d, -v after the command, plain help, --no-
forms, eval's default metric, named progress lines, run --overlays)."""

from __future__ import annotations

import argparse
import errno
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest
from cli_checks import one_error

from nmr6d import __version__, formats, fsutil
from nmr6d.cli import COMMANDS, build_parser, main
from nmr6d.errors import user_message

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
SYNTH = ["--images", "1", "--scale", "0.02", "--models", "2", "--no-progress"]


def _refused_at_parse(capsys, argv: list[str], *culprits: str) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    return one_error(capsys, argv[0], *culprits)


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    p = build_parser()
    return next(a for a in p._actions if a.dest == "command").choices


# --------------------------------------------------------------------------------------------
# option values out of range: refused at parse time, before any work
# --------------------------------------------------------------------------------------------

REFINE = ["refine", "--data", "d", "--detections", "x.json", "--out", "o"]
RUN = ["run", "--data", "d", "--ckpt", "c", "--out", "o"]
PREDICT = ["predict", "--data", "d", "--ckpt", "c", "--out", "o"]
TRAIN = ["train", "--data", "d", "--out", "o"]


def test_top_k_99_is_refused(capsys):
    line = _refused_at_parse(capsys, [*REFINE, "--top-k", "99"], "argument --top-k", "99")
    assert "1..5" in line  # the detector records its top 5 sub-classes


def test_top_k_5_is_the_detectors_top_classes():
    from nmr6d.detector import TOP_K_CLASSES

    args = build_parser([*REFINE, "--top-k", "5"]).parse_args([*REFINE, "--top-k", "5"])
    assert args.top_k == TOP_K_CLASSES == 5


def test_score_threshold_2_is_refused_by_predict(capsys):
    _refused_at_parse(capsys, [*PREDICT, "--score-threshold", "2"],
                      "argument --score-threshold", "[0, 1]", "2")


def test_score_threshold_2_is_refused_by_run(capsys):
    _refused_at_parse(capsys, [*RUN, "--score-threshold", "2"], "argument --score-threshold")


@pytest.mark.parametrize("argv, option", [
    ([*RUN, "--workers", "0"], "--workers"),
    ([*RUN, "--votes", "0"], "--votes"),
    ([*RUN, "--iterations", "-1"], "--iterations"),
    ([*TRAIN, "--epochs", "0"], "--epochs"),
    ([*TRAIN, "--val-fraction", "1"], "--val-fraction"),
    ([*TRAIN, "--lr", "-0.1"], "--lr"),
    ([*TRAIN, "--batch-size", "0"], "--batch-size"),
    ([*TRAIN, "--crop-top", "1.5"], "--crop-top"),
    ([*TRAIN, "--world-size", "0"], "--world-size"),
    ([*TRAIN, "--soft-labels", "0"], "--soft-labels"),
    (["synth", "--out", "o", "--images", "0"], "--images"),
    (["synth", "--out", "o", "--images", "1", "--scale", "0"], "--scale"),
    (["synth", "--out", "o", "--images", "1", "--models", "2,99"], "--models"),
    (["ensemble", "--detections", "a", "b", "--out", "o", "--votes", "0"], "--votes"),
    (["prepare", "--data", "d", "--workers", "0"], "--workers"),
    (["demo", "--one-car", "--model", "79"], "--model"),
])
def test_out_of_range_values_are_refused(capsys, argv, option):
    _refused_at_parse(capsys, argv, f"argument {option}")


def test_not_a_number_is_refused(capsys):
    _refused_at_parse(capsys, [*REFINE, "--top-k", "two"], "argument --top-k",
                      "expected an integer", "'two'")


def test_nan_is_refused(capsys):
    _refused_at_parse(capsys, [*PREDICT, "--score-threshold", "nan"], "finite")


def test_unknown_option_is_one_line(capsys):
    _refused_at_parse(capsys, [*RUN, "--bogus"], "unrecognized arguments: --bogus")


# --------------------------------------------------------------------------------------------
# devices
# --------------------------------------------------------------------------------------------


def test_train_device_cuda_without_cuda(tmp_path, monkeypatch, capsys):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "ck"
    assert main(["train", "--data", str(tmp_path / "nodata"), "--out", str(out), "--device",
                 "cuda", "--model", "tiny", "--no-progress"]) == 2
    one_error(capsys, "train", "--device cuda", "no CUDA device", "--device cpu")
    assert not out.exists()  # refused before any work


def test_train_world_size_beyond_the_gpus(tmp_path, monkeypatch, capsys):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "ck"), "--device",
                 "cuda", "--world-size", "2", "--model", "tiny", "--no-progress"]) == 2
    one_error(capsys, "train", "--world-size 2", "needs 2 GPUs", "sees 1")


# --------------------------------------------------------------------------------------------
# the file system
# --------------------------------------------------------------------------------------------


def _fail_under(root: Path, code: int, monkeypatch) -> None:
    """Make creating a folder or a file under ``root`` fail with ``code`` (as a read-only file
    system does: root ignores permission bits, so a chmod cannot test it)."""
    real_mkdir, real_open = os.mkdir, os.open

    def under(p: object) -> bool:
        return os.path.abspath(os.fspath(p)).startswith(str(root))

    def mkdir(p, *a, **k):
        if under(p):
            raise OSError(code, os.strerror(code), os.fspath(p))
        return real_mkdir(p, *a, **k)

    def open_(p, flags, *a, **k):
        if under(p) and flags & (os.O_CREAT | os.O_WRONLY | os.O_RDWR):
            raise OSError(code, os.strerror(code), os.fspath(p))
        return real_open(p, flags, *a, **k)

    monkeypatch.setattr(os, "mkdir", mkdir)
    monkeypatch.setattr(os, "open", open_)


def test_read_only_out(tmp_path, monkeypatch, capsys):
    out = tmp_path / "ro"
    _fail_under(out, errno.EROFS, monkeypatch)
    assert main(["synth", "--out", str(out), *SYNTH]) == 2
    one_error(capsys, "synth", str(out), "Read-only file system", "choose another --out")
    assert not out.exists()


def test_read_only_file_in_out(tmp_path, monkeypatch, capsys):
    out = tmp_path / "ro"
    out.mkdir()
    _fail_under(out, errno.EROFS, monkeypatch)
    assert main(["synth", "--out", str(out), *SYNTH]) == 2
    one_error(capsys, "synth", str(out), "Read-only file system")
    assert list(out.iterdir()) == []


class _FullDisk:
    """The ``os`` module as fsutil sees it on a full disk: every write of a file fails with
    ENOSPC and, as a real write does, names no file."""

    class _File:
        def __init__(self, fh):
            self.fh = fh

        def write(self, data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def __getattr__(self, name):
            return getattr(self.fh, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    def fdopen(self, fd, *a, **k):
        return self._File(os.fdopen(fd, *a, **k))

    def __getattr__(self, name):
        return getattr(os, name)


def test_full_disk_names_the_file(tmp_path, monkeypatch, capsys):
    out = tmp_path / "full"
    monkeypatch.setattr(fsutil, "os", _FullDisk())
    assert main(["synth", "--out", str(out), *SYNTH]) == 2
    line = one_error(capsys, "synth", str(out), "No space left on device", "disk is full")
    assert re.search(r": No space left on device", line)
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]  # no temporary left


def test_out_through_a_file_is_not_a_directory(tmp_path, capsys):
    f = tmp_path / "file.txt"
    f.write_text("mine\n")
    assert main(["synth", "--out", str(f / "sub"), *SYNTH]) == 2
    one_error(capsys, "synth", str(f), "Not a directory")
    assert f.read_text() == "mine\n"


def test_train_out_through_a_file(tmp_path, capsys):
    f = tmp_path / "file.txt"
    f.write_text("mine\n")
    assert main(["train", "--data", str(tmp_path), "--out", str(f / "ck"), "--model", "tiny",
                 "--no-progress"]) == 2
    one_error(capsys, "train", str(f), "Not a directory")


def test_user_message_of_file_system_errors():
    assert user_message(OSError(errno.EROFS, os.strerror(errno.EROFS), "/o/x")) == (
        "/o/x: Read-only file system (the file system is read-only: choose another --out)")
    assert "disk is full" in user_message(OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)))


def test_a_bug_keeps_its_traceback(monkeypatch):
    from nmr6d import evaluate

    def boom(args):
        raise OSError(errno.EBADF, "Bad file descriptor")  # not the user's file system

    monkeypatch.setattr(evaluate, "_run", boom)
    with pytest.raises(OSError):
        main(["eval", "--gt", "g.csv", "--pred", "p.csv"])


# --------------------------------------------------------------------------------------------
# DDP with a relative --out
# --------------------------------------------------------------------------------------------


def test_train_world_size_2_relative_out_rendezvous_is_absolute(tmp_path, monkeypatch):
    import torch.multiprocessing as mp

    from nmr6d.train import rendezvous_url

    seen = {}

    def spawn(fn, args, nprocs, join):  # no processes: what they would be given
        cfg, init_file, result_dir = args
        seen.update(init_file=init_file, nprocs=nprocs)
        Path(result_dir, "summary.json").write_text(json.dumps({"steps": 0}))

    monkeypatch.setattr(mp, "spawn", spawn)
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--data", "nodata", "--out", "relative/dir", "--world-size", "2",
                 "--model", "tiny", "--no-progress"]) == 0
    f = seen["init_file"]
    assert seen["nprocs"] == 2 and os.path.isabs(f)
    assert f.startswith(str(tmp_path / "relative" / "dir"))
    url = urlparse(rendezvous_url(f))
    assert url.scheme == "file" and url.netloc == "" and url.path == f


def test_rendezvous_url_refuses_a_relative_file():
    from nmr6d.train import rendezvous_file, rendezvous_url

    assert os.path.isabs(rendezvous_file("rel/dir"))
    with pytest.raises(ValueError, match="absolute"):
        rendezvous_url("rel/dir/rendezvous")


# --------------------------------------------------------------------------------------------
# conventions
# --------------------------------------------------------------------------------------------


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"nmr6d {__version__}"


def test_bare_nmr6d_prints_the_help_exit_2(capsys):
    assert main([]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err.startswith("usage: nmr6d")
    assert all(name in cap.err for name in COMMANDS) and "--version" in cap.err


def test_python_m_nmr6d():
    r = subprocess.run([sys.executable, "-m", "nmr6d", "--help"], capture_output=True,
                       text=True, env=ENV, timeout=120, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.startswith("usage: nmr6d"), r.stderr
    r = subprocess.run([sys.executable, "-m", "nmr6d", "--version"], capture_output=True,
                       text=True, env=ENV, timeout=120, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.strip() == f"nmr6d {__version__}"


def test_verbose_and_debug_after_the_command():
    argv = ["eval", "--gt", "g.csv", "--pred", "p.csv"]
    after = build_parser(argv).parse_args([*argv, "-v", "--debug"])
    before = build_parser(argv).parse_args(["-v", "--debug", *argv])
    neither = build_parser(argv).parse_args(argv)
    assert after.verbose and after.debug and before.verbose and before.debug
    assert not neither.verbose and not neither.debug


def test_debug_after_the_command_shows_the_traceback(tmp_path, capsys):
    missing = tmp_path / "nope.csv"
    assert main(["eval", "--gt", str(missing), "--pred", str(missing), "--debug"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("nmr6d eval: error:")


_MARKUP = re.compile(r"``|:[a-z]+:`|\w::(\s|$)")


def test_every_help_text_is_plain():
    helps = {"nmr6d": build_parser().format_help()}
    helps.update({f"nmr6d {n}": p.format_help() for n, p in _subparsers().items()})
    assert set(helps) == {"nmr6d", *(f"nmr6d {n}" for n in COMMANDS)}
    for name, text in helps.items():
        m = _MARKUP.search(text)
        assert m is None, (name, text[max(0, m.start() - 60):m.end() + 60])


def test_help_imports_neither_torch_nor_warp():
    code = ("import sys\nfrom nmr6d.cli import main\n"
            f"for c in {sorted(COMMANDS)!r}:\n"
            "    try:\n        main([c, '--help'])\n    except SystemExit:\n        pass\n"
            "print('HEAVY', sorted(m for m in ('torch', 'warp', 'trimesh') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV,
                       timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "HEAVY []" in r.stdout


@pytest.mark.parametrize("command", ["train", "predict", "synth"])
def test_help_imports_no_opencv(command):
    """``--help`` of the commands whose options need no image code loads no OpenCV either
    (cv2 is imported where an image is read or drawn), nor numpy: these three answer in about
    0.1 s (experiments/bench_cli_help.py), their options live in light modules."""
    code = ("import sys\nfrom nmr6d.cli import main\n"
            f"try:\n    main([{command!r}, '--help'])\nexcept SystemExit:\n    pass\n"
            "print('HEAVY', sorted(m for m in ('cv2', 'torch', 'warp', 'numpy')\n"
            "                      if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert f"usage: nmr6d {command}" in r.stdout
    assert "HEAVY []" in r.stdout


def test_every_on_by_default_switch_has_its_no_form():
    for name, p in _subparsers().items():
        opts = {s for a in p._actions for s in a.option_strings}
        for a in p._actions:
            if isinstance(a, argparse._StoreTrueAction):
                assert a.default is not True, (name, a.option_strings)
            if isinstance(a, argparse._StoreFalseAction):
                raise AssertionError(f"{name} {a.option_strings}: use --x / --no-x")
        for s in opts:
            if s.startswith("--no-"):
                assert "--" + s[5:] in opts, (name, s)  # BooleanOptionalAction's pair
    run = _subparsers()["run"]
    assert run.parse_args(["--data", "d", "--ckpt", "c", "--out", "o"]).progress is True
    assert run.parse_args(["--data", "d", "--ckpt", "c", "--out", "o", "--no-progress"]
                          ).progress is False


def test_no_occlusion_turns_the_default_presets_occlusion_off():
    from nmr6d.refine.cli import config_from_args

    p = _subparsers()["refine"]
    base = ["--data", "d", "--detections", "x", "--out", "o"]
    assert config_from_args(p.parse_args(base)).refine["occlusion"] is True
    assert config_from_args(p.parse_args([*base, "--no-occlusion"])).refine["occlusion"] is False
    assert config_from_args(p.parse_args([*base, "--no-rotation"])).refine["rotation"] is False


def test_early_stop_is_the_defaults_and_the_flags_add_or_remove_it():
    """The default preset stops converged cars early (its ablation rows are measured so);
    --no-early-stop runs every step, --early-stop adds the rules, also on top of --paper."""
    from nmr6d.refine.cli import config_from_args
    from nmr6d.refine.settings import STOP_RULES

    p = _subparsers()["refine"]
    base = ["--data", "d", "--detections", "x", "--out", "o"]
    default = config_from_args(p.parse_args(base)).refine
    assert {k: default[k] for k in STOP_RULES} == STOP_RULES == {"stop_patience": 3,
                                                                 "stop_step": 0.25}
    assert not set(STOP_RULES) & set(config_from_args(p.parse_args([*base, "--paper"])).refine)
    kw = config_from_args(p.parse_args([*base, "--paper", "--early-stop"])).refine
    assert {k: kw[k] for k in STOP_RULES} == STOP_RULES
    for extra in ([], ["--paper"]):
        kw = config_from_args(p.parse_args([*base, *extra, "--early-stop",
                                            "--no-early-stop"])).refine
        assert not set(STOP_RULES) & set(kw)
    kw = config_from_args(p.parse_args([*base, "--no-early-stop"])).refine
    assert kw == {k: v for k, v in default.items() if k not in STOP_RULES}


@pytest.fixture
def eval_files(tmp_path) -> dict[str, Path]:
    cars = {"ID_a": [formats.CarPose(2, [0.1, 0.2, 3.0, 1.0, 1.5, 20.0], 1.0, 5000.0)],
            "ID_b": [formats.CarPose(20, [0.1, -0.4, 3.1, -2.0, 1.5, 30.0], 1.0, 3000.0)]}
    f = {"gt": tmp_path / "gt", "pred": tmp_path / "pred", "sub": tmp_path / "sub.csv",
         "sim": tmp_path / "sim.npy"}
    formats.write_apollo_dir(f["gt"], cars)
    formats.write_apollo_dir(f["pred"], {i: [formats.CarPose(c.model_id, c.pose, 0.9, c.area)
                                             for c in cs] for i, cs in cars.items()})
    formats.write_submission_csv(f["sub"], {i: [formats.CarPose(None, c.pose, 0.9)
                                                for c in cs] for i, cs in cars.items()})
    np.save(f["sim"], np.eye(79))
    return f


def test_eval_metric_defaults_to_both(eval_files, capsys):
    f = eval_files
    out = f["gt"].parent / "r.json"
    assert main(["eval", "--gt", str(f["gt"]), "--pred", str(f["pred"]), "--sim-mat",
                 str(f["sim"]), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert set(rep) >= {"abs", "rel"} and rep["abs"]["AP"] > 0.9 and rep["rel"]["mAP"] > 0.9
    assert "note" not in capsys.readouterr().err


def test_eval_default_leaves_out_abs_with_a_note_where_it_cannot(eval_files, capsys):
    f = eval_files
    out = f["gt"].parent / "r.json"
    assert main(["eval", "--gt", str(f["gt"]), "--pred", str(f["sub"]), "--sim-mat",
                 str(f["sim"]), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert "abs" not in rep and rep["rel"]["mAP"] > 0.9
    err = capsys.readouterr().err
    assert "A3DP-Abs left out" in err and str(f["sub"]) in err
    # asked for explicitly, it is still an error (after the line saying which matrix)
    assert main(["eval", "--gt", str(f["gt"]), "--pred", str(f["sub"]), "--sim-mat",
                 str(f["sim"]), "--metric", "both"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("nmr6d eval: error: ") and "car model" in last


def test_progress_is_plain_named_lines_off_a_terminal(tmp_path, capsys):
    from nmr6d.runner import _crash_task, map_images

    ids = [f"ID_{i}" for i in range(20)]
    map_images(_crash_task, {"ckpt": "/x/models/a.pt"}, ids, stage_dir=tmp_path / "predict_0",
               desc="predict", progress=True)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert "\r" not in err and len(lines) == 11  # 0 %, then every tenth
    assert lines[0] == "predict_0 (model a.pt): 0/20 img (0%)"
    assert lines[-1].startswith("predict_0 (model a.pt): 20/20 img (100%), ")
    map_images(_crash_task, {}, ids[:3], stage_dir=tmp_path / "gsi_0", desc="refine",
               progress=True)
    assert capsys.readouterr().err.startswith("refine gsi_0: 0/3 img")


def test_progress_off_writes_nothing(tmp_path, capsys):
    from nmr6d.runner import _crash_task, map_images

    map_images(_crash_task, {}, ["ID_1"], stage_dir=tmp_path / "s", progress=False)
    assert capsys.readouterr().err == ""


def test_run_overlays_with_a_legend(tmp_path, capsys):
    from nmr6d import synth
    from nmr6d.demo import DEMO_CHECKPOINT, DEMO_SCALE
    from nmr6d.overlay import legend

    data = synth.generate_dataset(tmp_path / "d", 2, 5, DEMO_SCALE, progress=False)
    out = tmp_path / "r"
    assert main(["run", "--data", str(data), "--ckpt", str(DEMO_CHECKPOINT), "--out", str(out),
                 "--iterations", "1", "--overlays", "--no-progress"]) == 0
    folder = out / "overlays" / "refine_0"
    ids = sorted(p.stem for p in (data / "train_images").glob("*.jpg"))
    assert sorted(p.stem for p in folder.glob("*.png")) == ids
    assert (folder / "legend.txt").read_text() == legend() + "\n"
    stdout = capsys.readouterr().out
    assert f"overlays: {folder}/<ImageId>.png" in stdout and legend() in stdout
