"""How long ``nmr6d <command> --help`` takes, and what it imports.

Run: ``python experiments/bench_cli_help.py [--repeats 5]`` (about a minute). Each command's
``--help`` runs in a fresh interpreter (``python -m nmr6d <command> --help``), ``--repeats``
times; the table gives the best and the median wall time, the interpreter's own start-up
(``python -c pass``) and ``import numpy`` for comparison, and which of torch / Warp / trimesh /
cv2 / numpy the help loaded. Target: synth, predict and train <= 0.3 s. Written to
``experiments/results/cli_help.md``. Times on a loaded machine are an upper bound.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "warp", "trimesh", "cv2", "numpy")
PROBE = ("import runpy, sys\nsys.argv = ['nmr6d', {cmd!r}, '--help']\n"
         "try:\n    runpy.run_module('nmr6d', run_name='__main__')\nexcept SystemExit:\n    pass\n"
         "print('LOADED', ','.join(m for m in {heavy!r} if m in sys.modules), file=sys.stderr)")


def _time(argv: list[str], repeats: int) -> tuple[list[float], str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    times, loaded = [], ""
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=ROOT, check=True)
        times.append(time.perf_counter() - t0)
        for line in r.stderr.splitlines():
            if line.startswith("LOADED"):
                loaded = line[len("LOADED"):].strip()
    return times, loaded


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results" / "cli_help.md")
    args = ap.parse_args(argv)
    from nmr6d.cli import COMMANDS

    rows = [("python -c pass", [sys.executable, "-c", "pass"]),
            ("import numpy", [sys.executable, "-c", "import numpy"])]
    rows += [(f"nmr6d {c} --help", [sys.executable, "-c", PROBE.format(cmd=c, heavy=HEAVY)])
             for c in COMMANDS]
    lines = ["# `nmr6d <command> --help`: wall time (s) in a fresh interpreter", "",
             f"{args.repeats} runs each; load average {os.getloadavg()[0]:.1f} on "
             f"{os.cpu_count()} cores.", "",
             "| what | best | median | loads |", "|---|---|---|---|"]
    for name, cmd in rows:
        t, loaded = _time(cmd, args.repeats)
        lines.append(f"| {name} | {min(t):.3f} | {statistics.median(t):.3f} | "
                     f"{loaded or '-'} |")
        print(lines[-1], flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
