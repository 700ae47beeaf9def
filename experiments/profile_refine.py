"""Where the refine stage's time goes, per image: GSI, the depth search, the gradient steps
(windows, targets, the soft kernels, the Python around them, the optimiser), the final native
check, the binarised-mask IoUs and writing the result.

Run: ``python experiments/profile_refine.py`` (a few minutes on 2 cores). On a quarter-scale
synthetic set (``--images``, seed ``--data-seed``, bench_pipeline's) with the shipped
detector's predictions (made once under ``--work``, reused), it runs the refine stage's
per-image work (:func:`nmr6d.refine.stage.refine_detections`, the default settings, one process,
one thread) with every step's functions wrapped in timers: each label's time is exclusive (a
wrapped call inside another is counted once, in the inner label). The soft rasteriser's
launches are timed too (``SoftRasterizer.time_launches``): "soft kernels" are its launches,
"soft Python" the rest of its forward / IoU / backward calls (checks, uploads, tapes). Also
per image: the soft calls (steps), the hard renders, the cars and their stop reasons.
Saves ``experiments/results/profile_refine.{md,json}`` with the CPU, the load average before
and after, and the spread over ``--passes`` passes (the median pass per label shown).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


class Timers:
    """Exclusive wall time per label of wrapped functions (a stack of running calls)."""

    def __init__(self) -> None:
        self.excl: dict[str, float] = collections.defaultdict(float)
        self.calls: dict[str, int] = collections.defaultdict(int)
        self._stack: list[list[float]] = []  # per running call: [child seconds]
        self._undo: list[tuple[Any, str, Any]] = []
        self.phase = ["stage"]  # the phase a shared helper's time is booked under

    def wrap(self, owner: Any, attr: str, label: str, phase: str | None = None) -> None:
        """Time ``owner.attr`` under ``label`` ("{phase}" in it: the running phase's name);
        ``phase``: calls inside it belong to that phase."""
        fn = getattr(owner, attr)
        timers = self

        def timed(*a, **k):
            if phase:
                timers.phase.append(phase)
            lab = label.format(phase=timers.phase[-1])
            timers._stack.append([0.0])
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                dt = time.perf_counter() - t0
                child = timers._stack.pop()[0]
                timers.excl[lab] += dt - child
                timers.calls[lab] += 1
                if timers._stack:
                    timers._stack[-1][0] += dt
                if phase:
                    timers.phase.pop()

        setattr(owner, attr, timed)
        self._undo.append((owner, attr, fn))

    @contextlib.contextmanager
    def region(self, label: str) -> Iterator[None]:
        self._stack.append([0.0])
        t0 = time.perf_counter()
        try:
            yield
        finally:
            dt = time.perf_counter() - t0
            child = self._stack.pop()[0]
            self.excl[label] += dt - child
            self.calls[label] += 1
            if self._stack:
                self._stack[-1][0] += dt

    def restore(self) -> None:
        for owner, attr, fn in reversed(self._undo):
            setattr(owner, attr, fn)
        self._undo.clear()


def instrument(timers: Timers, rasts: list) -> None:
    """Wrap the refine stage's functions (module attributes, looked up at call time)."""
    from nmr6d.refine import core, gsi, optim, stage, windows
    from nmr6d.render import batch, soft

    for owner, attr, label, phase in (
            (gsi, "geometric_state_init", "GSI: Python", "GSI"),
            (core, "_depth_search", "depth search: Python", "depth search"),
            (core, "_final_check", "final check: Python", "final check"),
            (core, "_steps", "steps: Python (loop, bookkeeping)", "steps"),
            (stage, "_binary_ious", "binarised-mask IoUs: Python", "binarised-mask IoUs"),
            (core, "make_window", "{phase}: windows", None),
            (core, "projected_box", "{phase}: windows", None),
            (windows, "make_window", "{phase}: windows", None),
            (windows, "projected_box", "{phase}: windows", None),
            (windows, "projected_boxes", "{phase}: windows", None),
            (core, "targets", "{phase}: targets", None),
            (core, "hard_ious", "{phase}: hard IoU (numpy)", None),
            (windows, "hard_ious", "{phase}: hard IoU (numpy)", None),
            (windows.IouTarget, "__init__", "{phase}: hard IoU (numpy)", None),
            (windows.IouTarget, "ious", "{phase}: hard IoU (numpy)", None),
            (core._Track, "see", "steps: Python (loop, bookkeeping)", None),
            (optim._ImageAligned, "step", "steps: optimiser", None),
            (optim.SGD, "step", "steps: optimiser", None),
            (batch.ViewSet, "__init__", "{phase}: ViewSet, pack", None),
            (batch.ViewSet, "pack", "{phase}: ViewSet, pack", None),
            (soft.SoftRasterizer, "forward", "soft Python", None),
            (soft.SoftRasterizer, "iou_forward", "soft Python", None),
            (soft.SoftRasterizer, "iou_backward", "soft Python", None),
            (soft.SoftRasterizer, "__init__", "soft: new rasteriser", None),
            (windows.HardCover, "__call__", "{phase}: hard renders", None),
            (windows, "targets", "{phase}: targets", None),
            (core._Image, "of", "setup (pack meshes, sizes)", None),
    ):
        timers.wrap(owner, attr, label, phase)
    init = soft.SoftRasterizer.__init__

    def init_timed(self, *a, **k):
        init(self, *a, **k)
        self.time_launches()
        rasts.append(self)

    soft.SoftRasterizer.__init__ = init_timed
    timers._undo.append((soft.SoftRasterizer, "__init__", init))


def kernel_seconds(rasts: list) -> dict[str, float]:
    out: dict[str, float] = collections.defaultdict(float)
    for r in rasts:
        for site, ts in r.launch_times().items():
            out[site.split("[")[0]] += float(np.sum(ts))
    return out


def profile_pass(dets: dict, models: Any, cfg: Any) -> dict[str, Any]:
    """Per image: exclusive seconds per label, kernel seconds per site, counts."""
    from nmr6d.detections import image_to_json
    from nmr6d.refine.stage import refine_detections

    per = []
    for iid, im in dets.items():
        timers, rasts = Timers(), []
        instrument(timers, rasts)
        try:
            t0 = time.perf_counter()
            with timers.region("other (stage: checks, records, inputs)"):
                res, _ = refine_detections(im, models, cfg)
                with timers.region("writing (result to JSON)"):
                    json.dumps(image_to_json(res))
            total = time.perf_counter() - t0
        finally:
            timers.restore()
        ks = kernel_seconds(rasts)
        excl = dict(timers.excl)
        excl["soft Python"] = excl.get("soft Python", 0.0) - sum(ks.values())
        for site, s in ks.items():
            excl[f"soft kernel: {site}"] = s
        n_soft = sum(len(r.launch_times().get("alpha", [])) for r in rasts)
        reasons = collections.Counter(d.refine.reason for d in res.detections)
        per.append({"image": iid, "total": total, "excl": excl,
                    "calls": dict(timers.calls), "soft_calls": n_soft,
                    "hard_calls": sum(v for k, v in timers.calls.items()
                                      if k.endswith("hard renders")),
                    "cars": len(im.detections), "reasons": dict(reasons)})
    return {"images": per}


def summarise(passes: list[dict]) -> dict[str, Any]:
    """Per label: the mean ms per image of each pass; the median pass."""
    labels = sorted({k for p in passes for im in p["images"] for k in im["excl"]})
    n = len(passes[0]["images"])
    rows = {}
    for lab in labels:
        per_pass = [1e3 * sum(im["excl"].get(lab, 0.0) for im in p["images"]) / n
                    for p in passes]
        rows[lab] = {"median_ms": float(np.median(per_pass)), "passes_ms": per_pass}
    totals = [1e3 * sum(im["total"] for im in p["images"]) / n for p in passes]
    return {"rows": rows, "total_ms": float(np.median(totals)), "total_passes_ms": totals}


def markdown(summ: dict, passes: list[dict], meta: dict) -> str:
    p0 = passes[0]["images"]
    n = len(p0)
    cars = sum(im["cars"] for im in p0)
    reasons = collections.Counter()
    for im in p0:
        reasons.update(im["reasons"])
    lines = [f"# Refine stage profile: {meta['images']} quarter-scale synthetic images (seed "
             f"{meta['data_seed']}), the shipped detector's predictions, the default settings",
             "", f"CPU: {meta['cpu']}, {os.cpu_count()} cores; load average before "
             f"{meta['load_before'][0]:.2f}, after {meta['load_after'][0]:.2f} (1 min; the "
             "machine was shared: absolute times are inflated by the load, the shares are "
             f"what to read); one process, one thread; {len(passes)} passes, the median pass "
             "per row, every pass in the JSON.", "",
             "| where | ms / image | share | passes (ms / image) |", "|---|---|---|---|"]
    total = summ["total_ms"]
    order = sorted(summ["rows"].items(), key=lambda kv: -kv[1]["median_ms"])
    for lab, r in order:
        lines.append(f"| {lab} | {r['median_ms']:.2f} | {100 * r['median_ms'] / total:.1f} % "
                     f"| {', '.join(f'{x:.1f}' for x in r['passes_ms'])} |")
    lines.append(f"| **per image** | **{total:.1f}** | 100 % | "
                 f"{', '.join(f'{x:.1f}' for x in summ['total_passes_ms'])} |")
    kern = sum(r["median_ms"] for lab, r in summ["rows"].items()
               if lab.startswith("soft kernel"))
    soft_calls = sum(im["soft_calls"] for im in p0) / n
    lines += ["", f"Soft kernels {kern:.1f} ms of {total:.1f} ms per image "
              f"({100 * kern / total:.0f} %). Per image: {soft_calls:.1f} "
              f"soft calls (steps), {sum(im['hard_calls'] for im in p0) / n:.1f} hard renders "
              f"(GSI, depth search, final check, binarised IoUs), {cars / n:.1f} detections; stop "
              "reasons: " + ", ".join(f"{k or '(none)'} {v}" for k, v in reasons.most_common())
              + "."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=20)
    ap.add_argument("--data-seed", type=int, default=5151)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--work", default="/tmp/nmr6d_profile_refine")
    ap.add_argument("--out", default=str(RESULTS / "profile_refine"),
                    help="table path without suffix")
    args = ap.parse_args(argv)
    from nmr6d import synth
    from nmr6d.demo import DEMO_CHECKPOINT
    from nmr6d.detections import read_detections
    from nmr6d.fsutil import atomic_write_text
    from nmr6d.predict import predict
    from nmr6d.refine.settings import default_config
    from nmr6d.refine.stage import load_models
    from nmr6d.study.pipeline_bench import cpu_model

    work = Path(args.work)
    data = synth.generate_dataset(work / "data", args.images, args.data_seed, 0.25,
                                  progress=False)
    predict(data, DEMO_CHECKPOINT, work / "predict", workers=1, progress=False)
    dets = read_detections(work / "predict")
    models = load_models(str(data))
    cfg = default_config()
    profile_pass(dict(list(dets.items())[:2]), models, cfg)  # warm-up: kernels, meshes
    load0 = os.getloadavg()
    passes: list[dict] = [profile_pass(dets, models, cfg) for _ in range(args.passes)]
    load1 = os.getloadavg()
    meta = {"images": len(dets), "data_seed": args.data_seed, "cpu": cpu_model(),
            "load_before": load0, "load_after": load1}
    summ = summarise(passes)
    table = markdown(summ, passes, meta)
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out.with_suffix(".md"), table)
    atomic_write_text(out.with_suffix(".json"), json.dumps(
        {**meta, "summary": summ, "passes": passes}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
