"""experiments/check_device.py (the prepared GPU check) runs, CPU against CPU, and checks the
kernels against the independent numpy reference too (an error the CPU and the device share
fails it)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from nmr6d.corpus import generate_model

_PATH = Path(__file__).resolve().parents[1] / "experiments" / "check_device.py"
_SPEC = importlib.util.spec_from_file_location("check_device", _PATH)
check_device = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(check_device)


def test_check_device_on_cpu(tmp_path) -> None:
    rows, ok = check_device.run("cpu")
    assert ok and all(r["pass"] for r in rows)
    names = {r["check"] for r in rows}
    assert "float64 custom vs generated adjoint" in names and len(rows) >= 17
    assert "float64 cpu logsum vs product: grad" in names
    ref_rows = [r for r in rows if "numpy reference" in r["check"]]
    assert len(ref_rows) == 2 and all(r["value"] <= r["tolerance"] for r in ref_rows)
    assert check_device.main(["--device", "cpu", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "check_cpu.md").read_text().count("PASS") >= 17


def test_reference_rows_catch_an_error_both_devices_share(monkeypatch) -> None:
    """A gradient 0.1 % off on every device alike (the CPU-vs-device rows cannot see it) fails
    the rows against the numpy reference; the silhouette rows still pass."""
    real = check_device.rasterizer

    def off(mesh, settings):
        rast = real(mesh, settings)
        back = rast.iou_backward

        def scaled(io, g):
            gt, go = back(io, g)
            for a in (gt, go):
                a.assign(a.numpy() * 1.001)
            return gt, go

        rast.iou_backward = scaled
        return rast

    m = generate_model(20)
    v, f = m.pose_vertices(), m.faces
    good = check_device.reference_checks(v, f, "cpu")
    assert all(r[3] for r in good)
    monkeypatch.setattr(check_device, "rasterizer", off)
    bad = check_device.reference_checks(v, f, "cpu")
    assert bad[0][3] and not bad[1][3]
