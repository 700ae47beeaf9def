"""Smoke tests of experiments/refine_synthetic.py (the refiner / GSI experiment, nmr6d.study).

One synthetic image (generated into tmp_path), a few refiner iterations, tiny benchmarks: the
outputs must exist and every table must hold finite numbers. Plus the seeded start-pose and
mask-degradation models, and that a failing refiner call is recorded, not fatal.
"""

from __future__ import annotations

import importlib.util
import json
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from nmr6d.study import perturb
from nmr6d.study import run as study_run
from nmr6d.study.pipelines import pipelines

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def exp():
    spec = importlib.util.spec_from_file_location(
        "refine_synthetic", ROOT / "experiments" / "refine_synthetic.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["refine_synthetic"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("refine_data")


def _args(out: Path, data: Path, *extra: str) -> list[str]:
    return ["--images", "1", "--iterations", "3", "--out", str(out), "--data", str(data),
            "--bench-cars", "1", "--bench-images", "1", "--bench-iterations", "2",
            "--bench-reps", "1", "--overlay-cars", "2", "--no-progress", *extra]


def _finite(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


def test_experiment_writes_finite_tables(exp, data_dir, tmp_path):
    out = tmp_path / "res"
    result = exp.main(_args(out, data_dir))
    for name in ("refine_synthetic.md", "refine_synthetic.json", "refine_iou_curves.png",
                 "refine_overlays.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 100, name
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*.tmp"))
    doc = json.loads((out / "refine_synthetic.json").read_text())
    assert doc["data"]["n_cars"] >= 1 and doc["errors"] == []
    for cond in ("gt", "degraded"):
        rows = doc["summary"][cond]
        assert set(rows) == set(pipelines(3))
        for name, row in rows.items():
            for key in ("trans_abs_median_m", "trans_rel_median", "iou_given_mean",
                        "iou_gt_mean", "rot_median_deg"):
                assert _finite(row[key]), (cond, name, key)
            assert _finite(row["a3dp_abs"]["AP"]) and _finite(row["a3dp_rel"]["mAP"])
            assert 0.0 <= row["iou_gt_mean"] <= 1.0
            if name != "perturbed":
                assert _finite(row["time_per_car_ms"])
            if pipelines(3)[name].config is not None:
                curve = row["convergence"]["mean_iou_per_iteration"]
                assert len(curve) == 4 and all(_finite(v) for v in curve)
    # keep-best: a refiner never returns a pose worse than its start on the given mask
    for car in doc["cars"]:
        for cond, d in car["out"].items():
            assert d["rprop"]["iou_given"] >= d["gsi"]["iou_given"] - 1e-9, cond
    # the markdown tables: every row of every table holds numbers, none NaN
    md = (out / "refine_synthetic.md").read_text()
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| pip")
            and not ln.startswith("| opt")]
    assert len(rows) >= 2 * 2 * len(pipelines(3))
    for ln in rows:
        body = "|".join(ln.strip("|").split("|")[1:])
        nums = re.findall(r"-?\d+(?:\.\d+)?", body)
        assert nums and all(math.isfinite(float(c)) for c in nums), ln
        assert "nan" not in body.lower() and "inf" not in body.lower(), ln
    # 2 benchmark iterations and 3 refiner iterations are not the targets' settings: N/A
    verdicts = [t for t in result["targets_text"] if t.startswith(("PASS", "MISS", "N/A"))]
    assert len(verdicts) == 4
    assert all(t.startswith("N/A") for t in verdicts[:3])
    assert all(t.startswith(("PASS", "MISS", "N/A", "info")) for t in result["targets_text"])


def test_start_poses_and_masks_are_seeded():
    from nmr6d.geometry import euler_to_matrix, rotation_angle_deg

    R, t = euler_to_matrix([0.17, 0.3, np.pi]), np.array([2.0, 6.0, 40.0])
    a = perturb.perturb_pose(R, t, perturb.car_rng(0, 3, 1, 7), 0.07, 0.02, 3.0)
    b = perturb.perturb_pose(R, t, perturb.car_rng(0, 3, 1, 7), 0.07, 0.02, 3.0)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    for k in range(50):
        R0, t0 = perturb.perturb_pose(R, t, perturb.car_rng(0, k, 0, 7), 0.07, 0.02, 3.0)
        assert 0.035 - 1e-12 <= abs(t0[2] / t[2] - 1) <= 0.105 + 1e-12
        assert 1.5 - 1e-6 <= float(rotation_angle_deg(R0, R)) <= 4.5 + 1e-6
    m = np.zeros((120, 200), bool)
    m[40:90, 30:170] = True
    d1 = perturb.degrade_mask(m, perturb.car_rng(0, 0, 0, 9))
    d2 = perturb.degrade_mask(m, perturb.car_rng(0, 0, 0, 9))
    assert np.array_equal(d1, d2) and d1.any()
    iou = (d1 & m).sum() / (d1 | m).sum()
    assert 0.6 < iou < 0.999  # degraded, but the same car


def test_failures_are_recorded_not_fatal(exp, data_dir, tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("injected")

    monkeypatch.setattr(study_run, "refine_image", boom)
    failed: list[int] = []
    real = study_run.refine_car

    def flaky(car, K, cfg=None):
        if cfg is not None and cfg.iterations == 3 and not failed:  # not the warm-up call
            failed.append(1)
            raise RuntimeError("injected car failure")
        return real(car, K, cfg)

    monkeypatch.setattr(study_run, "refine_car", flaky)
    result = exp.main(_args(tmp_path / "res", data_dir, "--pipelines", "rprop",
                            "--conditions", "gt", "--no-bench"))
    errs = result["errors"]
    assert any("refine_image failed" in e for e in errs)
    assert any("refine_car failed" in e and "injected car failure" in e for e in errs)
    row = result["summary"]["gt"]["rprop"]
    assert row["n_cars"] >= 1 and math.isfinite(row["trans_rel_median"])
