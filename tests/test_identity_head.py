"""The identity head (nmr6d.detector.identity) and its training on a frozen detector
(nmr6d.train.identity): every other output stays the source detector's, only the head's
weights move, the loss falls, a run is seeded and resumes, and settings that differ are
refused."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from test_detector import _cfg, _make_folder

from nmr6d.checkpoint import load_checkpoint, load_detector
from nmr6d.cli import main as cli_main
from nmr6d.detector import DetectorConfig, DualHeadsDetector
from nmr6d.train import train
from nmr6d.train.identity import IdentityConfig, train_identity, with_identity_head


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return _make_folder(tmp_path_factory.mktemp("kaggle_id"), n=4)


@pytest.fixture(scope="module")
def source(folder, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("src")
    train(_cfg(folder, out, epochs=2, val_fraction=0.25))
    return out


def _icfg(source: Path, folder: Path, out: Path, **kw) -> IdentityConfig:
    base = dict(detector=str(source), data=str(folder), out=str(out), epochs=3, seed=1,
                batch_size=2, warmup=2, lr=5e-3, progress=False)
    base.update(kw)
    return IdentityConfig(**base)


def test_the_head_replaces_only_the_sub_class_logits():
    torch.manual_seed(0)
    cfg = DetectorConfig.tiny(dims_head=True)
    src = DualHeadsDetector(cfg).eval()
    ck = {"config": cfg.to_dict(), "model": src.state_dict()}
    net = with_identity_head(ck).eval()
    assert net.cfg.identity_head and net.roi_heads.identity is not None
    img = torch.randint(0, 255, (1, 3, 64, 96), dtype=torch.uint8)
    K = torch.tensor([[80.0, 80.0, 48.0, 32.0]])
    a = src.detect(img, K, score_threshold=0.0, max_detections=5)[0]
    b = net.detect(img, K, score_threshold=0.0, max_detections=5)[0]
    assert len(a) == len(b) == 5
    for name in ("boxes", "scores", "quats", "t", "masks", "dims"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert not torch.equal(a.top_probs, b.top_probs)
    with pytest.raises(ValueError, match="already has an identity head"):
        with_identity_head({"config": net.cfg.to_dict(), "model": net.state_dict()})


def test_training_moves_only_the_head_and_the_loss_falls(folder, source, tmp_path):
    out = tmp_path / "id"
    res = train_identity(_icfg(source, folder, out, epochs=6))
    assert res["epochs"] == 6 and res["cars"] > 0
    old, new = load_checkpoint(source)["model"], load_checkpoint(out)["model"]
    head = {k for k in new if k.startswith("roi_heads.identity.")}
    assert head and set(new) - head == set(old)
    for k in old:
        assert torch.equal(old[k], new[k]), k
    log = json.loads((out / "identity_log.json").read_text())
    assert [r["epoch"] for r in log] == list(range(1, 7))
    assert log[-1]["loss"] < log[0]["loss"]
    model = load_detector(out)  # a detector checkpoint like any other
    assert model.cfg.identity_head
    # the same split the source held out is scored, not trained on
    held = json.loads((out / "val_ids.json").read_text())
    assert held == json.loads((source / "val_ids.json").read_text())
    assert "box_recall" in res["val"]


def test_seeded_resumed_and_refused(folder, source, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    train_identity(_icfg(source, folder, a, epochs=2))
    train_identity(_icfg(source, folder, b, epochs=1))
    with pytest.raises(ValueError, match="epochs 1 -> 2"):
        train_identity(_icfg(source, folder, b, epochs=2))
    c = tmp_path / "c"
    train_identity(_icfg(source, folder, c, epochs=2))
    pa, pc = load_checkpoint(a)["model"], load_checkpoint(c)["model"]
    assert all(torch.equal(pa[k], pc[k]) for k in pa)
    # another source detector or another folder is refused too, naming which
    other_src = tmp_path / "src2"
    train(_cfg(folder, other_src, epochs=1, seed=5))
    with pytest.raises(ValueError, match="another --detector"):
        train_identity(_icfg(other_src, folder, b, epochs=1))
    other_data = _make_folder(tmp_path / "data2", n=3)
    with pytest.raises(ValueError, match="another --data"):
        train_identity(_icfg(source, other_data, b, epochs=1))
    other = train_identity(_icfg(source, folder, tmp_path / "d", epochs=2, seed=2))
    pd = load_checkpoint(other["checkpoint"])["model"]
    assert not all(torch.equal(pa[k], pd[k]) for k in pa)


def test_a_run_in_parts_gives_the_same_weights(folder, source, tmp_path):
    whole, part = tmp_path / "whole", tmp_path / "part"
    train_identity(_icfg(source, folder, whole))
    first = train_identity(_icfg(source, folder, part, stop_after=1))
    assert first["epochs"] == 1 and "val" not in first
    assert json.loads((part / "identity_log.json").read_text())[-1]["epoch"] == 1
    train_identity(_icfg(source, folder, part))
    pw, pp = load_checkpoint(whole)["model"], load_checkpoint(part)["model"]
    assert all(torch.equal(pw[k], pp[k]) for k in pw)


def test_cli_trains_and_names_a_missing_detector(folder, source, tmp_path, capsys):
    out = tmp_path / "cli"
    assert cli_main(["train-identity", "--detector", str(source), "--data", str(folder),
                     "--out", str(out), "--epochs", "1", "--batch-size", "2",
                     "--no-progress"]) == 0
    assert load_detector(out).cfg.identity_head
    assert cli_main(["train-identity", "--detector", str(tmp_path / "none.pt"), "--data",
                     str(folder), "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "none.pt" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # a bad input claims no output folder
    assert cli_main(["train-identity", "--detector", str(out), "--data", str(folder), "--out",
                     str(tmp_path / "y"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "already has an identity head" in err


def test_config_round_trip_keeps_the_head():
    cfg = replace(DetectorConfig.tiny(), identity_head=True)
    assert DetectorConfig.from_dict(cfg.to_dict()) == cfg
    assert DetectorConfig.from_dict(DetectorConfig.tiny().to_dict()).identity_head is False
