"""Timing the whole pipeline: one pass of ``nmr6d run`` + GWME, and the CLI's start-up.

:func:`one_pass` runs predict, GSI and NMR (``nmr6d.pipeline.run``) from scratch into a new
folder, then GWME over two copies of the refined output (the ensemble stage's own cost), and
returns seconds per image per stage; :func:`help_seconds` times ``nmr6d ... --help``;
:func:`cpu_model` names the CPU (``experiments/bench_pipeline.py``).
"""

from __future__ import annotations

import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from nmr6d.ensemble import ensemble
from nmr6d.pipeline import run


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what platform knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def help_seconds(args: list[str], n: int = 5) -> list[float]:
    """Seconds of ``n`` runs of ``python -m nmr6d.cli ARGS`` (a fresh process each)."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "nmr6d.cli", *args], check=True,
                       capture_output=True)
        out.append(time.perf_counter() - t0)
    return out


def one_pass(data: Path, checkpoint: Path, out: Path, workers: int,
             n: int, refine_config: Any = None) -> dict[str, dict[str, float]]:
    """One pass with the detector ``checkpoint`` over the ``n`` images of ``data`` into
    ``out`` (emptied first), the refine stage's settings ``refine_config`` (a
    :class:`nmr6d.refine.settings.StageConfig`; default the package's): per stage its seconds per
    image (``wall`` and the stage's own keys), ``ensemble`` and ``pipeline`` (the stages' wall
    times summed)."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    stages, _ = run(data, [checkpoint], out, refine_config=refine_config, workers=workers,
                    progress=False)
    total = time.perf_counter() - t0
    rows = {s.kind: dict(s.seconds) for s in stages}
    tic = time.perf_counter()
    ensemble([out / "refine_0", out / "refine_0"], data, out / "ensemble", workers=workers,
             progress=False)
    rows["ensemble"] = {"wall": (time.perf_counter() - tic) / n}
    rows["pipeline"] = {"wall": sum(r["wall"] for k, r in rows.items() if k != "ensemble"),
                        "run_incl_metrics": total / n}
    return rows
