"""Side-by-side timing of code variants, the machinery of experiments/bench_refine.py and
bench_predict.py: each variant (a checkout of the code and settings) runs in a worker process
of its own (the script's ``--serve`` mode, one image id a line in, one JSON line out), and
every image goes to every variant in turn, in a rotating order, for a number of passes, so a
shared machine's load falls on all of them alike."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


class ServeWorker:
    """``python SCRIPT --serve ARGS...`` with ``code`` first on the path (its cwd too)."""

    def __init__(self, script: str | os.PathLike, code: Path, serve_args: Sequence[str]):
        env = dict(os.environ, PYTHONPATH=str(code))
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(script).resolve()), "--serve", *serve_args],
            env=env, cwd=str(code), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def send(self, iid: str) -> dict[str, Any]:
        """The worker's JSON answer for image ``iid``."""
        self.proc.stdin.write(iid + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker ended on image {iid} (exit {self.proc.wait()})")
        return json.loads(line)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def variants(baseline: str | None, here: Path, tries: Sequence[str], this: bool = True
             ) -> dict[str, tuple[Path, dict[str, Any]]]:
    """name -> (code folder, settings): ``baseline`` (a checkout), this code's default, and
    each ``NAME=JSON`` of ``tries`` (this code with those settings)."""
    out: dict[str, tuple[Path, dict[str, Any]]] = {}
    if baseline:
        out["baseline"] = (Path(baseline).resolve(), {})
    if this:
        out["this"] = (here, {})
    for t in tries:
        name, js = t.split("=", 1)
        out[name] = (here, json.loads(js))
    return out


def interleaved(workers: Mapping[str, ServeWorker], ids: Sequence[str], passes: int,
                fields: Sequence[str] = ("seconds",), progress: bool = False
                ) -> tuple[dict[str, dict[str, dict[str, list[float]]]],
                           dict[str, dict[str, Any]],
                           tuple[tuple[float, ...], tuple[float, ...]]]:
    """Every image to every worker in turn (the order rotates by image and pass) after one
    warm-up call each: per field, name -> image -> the values of each pass; name -> image ->
    the last ``result``; the load averages (1, 5, 15 min) before and after. Closes the workers."""
    for w in workers.values():  # warm-up: models loaded, kernels compiled, first allocations
        w.send(ids[0])
    names = list(workers)
    load0 = os.getloadavg()
    vals = {f: {n: {i: [] for i in ids} for n in names} for f in fields}
    results: dict[str, dict[str, Any]] = {n: {} for n in names}
    t0 = time.perf_counter()
    for p in range(passes):
        for k, iid in enumerate(ids):
            for j in range(len(names)):
                n = names[(j + k + p) % len(names)]
                r = workers[n].send(iid)
                for f in fields:
                    vals[f][n][iid].append(r[f])
                results[n][iid] = r["result"]
        if progress:
            print(f"pass {p + 1} of {passes} done ({time.perf_counter() - t0:.0f} s)",
                  flush=True)
    load1 = os.getloadavg()
    for w in workers.values():
        w.close()
    return vals, results, (load0, load1)


__all__ = ["ServeWorker", "interleaved", "variants"]
