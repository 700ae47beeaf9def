"""experiments/check_device.py (the prepared GPU check) runs, CPU against CPU."""

from __future__ import annotations

import importlib.util
from pathlib import Path

_PATH = Path(__file__).resolve().parents[1] / "experiments" / "check_device.py"
_SPEC = importlib.util.spec_from_file_location("check_device", _PATH)
check_device = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(check_device)


def test_check_device_on_cpu(tmp_path) -> None:
    rows, ok = check_device.run("cpu")
    assert ok and all(r["pass"] for r in rows)
    names = {r["check"] for r in rows}
    assert "float64 custom vs generated adjoint" in names and len(rows) >= 15
    assert "float64 cpu logsum vs product: grad" in names
    assert check_device.main(["--device", "cpu", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "check_cpu.md").read_text().count("PASS") >= 15
