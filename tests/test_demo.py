"""The README's main job: ``nmr6d demo`` on built-in data."""

from __future__ import annotations

import numpy as np

from nmr6d.cli import main
from nmr6d.demo_one_car import run_demo


def test_demo_refines_and_writes_overlay(tmp_path):
    r = run_demo(out=tmp_path)
    err0 = np.linalg.norm(r.t_start - r.t_true)
    by = {run.optimizer: run for run in r.runs}
    assert by["sgd"].iou >= r.iou_start  # keep-best: never worse than the start
    assert by["rprop"].iou > 0.9 > r.iou_start
    assert np.linalg.norm(by["rprop"].t - r.t_true) < 0.5 * err0
    assert r.overlay is not None and r.overlay.stat().st_size > 1000


def test_cli_demo(tmp_path, capsys):
    assert main(["demo", "--one-car", "--out", str(tmp_path), "--optimizers", "rprop"]) == 0
    out = capsys.readouterr().out
    assert "rprop" in out and "hard IoU" in out
    assert (tmp_path / "demo_overlay.png").exists()
