"""This checkout's production kernels beside a baseline checkout's, launch by launch.

    git archive <commit> | tar -x -C /tmp/nmr6d_base      # the code to compare with
    python experiments/bench_kernels_ab.py --baseline /tmp/nmr6d_base

The baseline's ``kernels`` package is imported under another name (``kernels_base``: its own
Warp modules), and both versions of each kernel are replayed on the same inputs in one
process, alternating round by round, so the shared cores' swings (1.5x within minutes here)
hit both alike: the hard coverage pass (``hard.cover``, the native IoUs' renders), the soft
scatter (``soft.scatter_rec``, "product": its transmittances, coverage and the records each
face wrote), its adjoint (``soft.scatter_rec_grad``) and the projection's adjoint
(``project.project_grad``). The inputs are the bench car (5k faces,
``nmr6d.render.bench``) framed at 40 % of 32^2 to 256^2 windows, sigma 0.5 px^2 (the
annealing's start) and 0.05 px^2 (its end), one thread. Each round times ``--reps`` launches
of each version (the outputs reset between launches, untimed); the table gives the median
launch time of each, the median and quartiles of the per-round ratio (baseline / this) and
whether the outputs are bit-equal. Saves ``experiments/results/bench_kernels_ab.{md,json}``
(``--out``) with the CPU and the load average before and after.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def load_baseline_kernels(root: Path):
    """The ``kernels`` package of the checkout at ``root``, imported as ``kernels_base``."""
    pkg = root / "kernels"
    spec = importlib.util.spec_from_file_location(
        "kernels_base", pkg / "__init__.py", submodule_search_locations=[str(pkg)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["kernels_base"] = mod
    spec.loader.exec_module(mod)
    return mod


class Case:
    """One kernel's launch in both versions: ``cmds`` (name -> recorded command), ``reset``
    (clears the outputs), ``outputs`` (numpy copies of what to compare)."""

    def __init__(self, cmds: dict, reset, outputs):
        self.cmds, self.reset, self.outputs = cmds, reset, outputs


def soft_cases(rast, kb, wp) -> dict[str, Case]:
    """The scatter, its adjoint and the projection's adjoint of ``rast``'s last forward."""

    sc = rast.scalar
    ks_b = kb["soft"].kernels(sc)
    kp_b = kb["project"].kernels(sc)
    lay = rast.layout
    lay_b = kb["common"].view_layout(lay.w, lay.h, lay.off, lay.sat_off)
    marks = rast.marks
    marks_b = kb["common"].sat_marks(marks.sat, marks.satsum, marks.use_skip)
    ins = rast.scatter_inputs(0, True)
    ins_b = [lay_b if a is lay else marks_b if a is marks else a for a in ins]
    outs = rast.scatter_outputs(0)
    px, recs = rast.px, rast.records
    cases = {}

    def reset_scatter():
        px.trans.fill_(1.0)
        px.cover.zero_()
        recs.count.zero_()

    def scatter_out():
        # the records each face wrote (a face reserves its box's slots and fills a prefix;
        # the rest of the buffer is uninitialised)
        rec, pix = recs.k[0]
        fr = recs.face_k[0].numpy().copy()
        slots = np.concatenate([np.arange(b, b + c) for b, c in fr if c > 0] or [[]])
        slots = slots.astype(np.int64)
        return [px.trans.numpy().copy(), px.cover.numpy().copy(), fr,
                rec.numpy()[slots].copy(), pix.numpy()[slots].copy()]

    cases["scatter"] = Case(
        {"this": wp.launch(rast.ks.scatter_rec["product"], dim=len(rast.mesh.faces),
                           inputs=ins, outputs=outs, record_cmd=True),
         "baseline": wp.launch(ks_b.scatter_rec["product"], dim=len(rast.mesh.faces),
                               inputs=ins_b, outputs=outs, record_cmd=True)},
        reset_scatter, scatter_out)
    # the adjoints read the records of one scatter: run it once more for them
    reset_scatter()
    cases["scatter"].cmds["this"].launch()
    rec, pix = recs.k[0]
    alpha = rast.px.alpha
    g_ins = [rast.uv_k[0], rast.geo.faces, recs.face_k[0], rec, pix, alpha.grad, px.dA]
    g_out = rast.uv_grad_k[0]
    cases["scatter'"] = Case(
        {"this": wp.launch(rast.ks.scatter_rec_grad, dim=len(rast.mesh.faces), inputs=g_ins,
                           outputs=[g_out], record_cmd=True),
         "baseline": wp.launch(ks_b.scatter_rec_grad, dim=len(rast.mesh.faces), inputs=g_ins,
                               outputs=[g_out], record_cmd=True)},
        g_out.zero_, lambda: [g_out.numpy().copy()])
    nv = len(rast.mesh.vertices)
    chunk = rast._proj_chunk
    p_ins = [rast.geo.verts, rast.geo.vert_inst, rast.inst_view, rast.R, rast._up.bufs["t"],
             rast.K, chunk]
    uv_adj = rast.uv.grad
    R_adj, t_adj = rast.R.grad, rast._up.bufs["t"].grad
    p_outs = [uv_adj, R_adj, t_adj]
    dim = (1, -(-nv // chunk))

    def reset_proj():
        R_adj.zero_()
        t_adj.zero_()

    cases["project'"] = Case(
        {"this": wp.launch(rast.kp.project_grad, dim=dim, inputs=p_ins, outputs=p_outs,
                           record_cmd=True),
         "baseline": wp.launch(kp_b.project_grad, dim=dim, inputs=p_ins, outputs=p_outs,
                               record_cmd=True)},
        reset_proj, lambda: [R_adj.numpy().copy(), t_adj.numpy().copy()])
    return cases


def cover_case(hc, kb, wp, views) -> Case:
    """The hard coverage pass of ``hc``'s last call, in both versions."""
    kh_b = kb["hard"].kernels(hc.sc)
    lay = hc.layout
    lay_b = kb["common"].view_layout(lay.w, lay.h, lay.off, lay.sat_off)
    ins = [hc.uv_k[0], hc.depth, hc.geo.faces, hc.face_view, lay, hc.znear, hc.area_eps, 0, 1]
    ins_b = [lay_b if a is lay else a for a in ins]
    out = wp.zeros(views.n_pixels, dtype=wp.int32)
    n = len(hc.mesh.faces)
    return Case({"this": wp.launch(hc.kh.cover, dim=n, inputs=ins, outputs=[out],
                                   record_cmd=True),
                 "baseline": wp.launch(kh_b.cover, dim=n, inputs=ins_b, outputs=[out],
                                       record_cmd=True)},
                out.zero_, lambda: [out.numpy().copy()])


def measure(case: Case, rounds: int, reps: int) -> dict[str, Any]:
    """Per version the median launch seconds over the rounds (each the mean of ``reps``
    launches), the per-round ratios baseline / this, and whether the outputs are equal."""
    got, times = {}, {k: [] for k in case.cmds}
    for k, cmd in case.cmds.items():  # warm-up and the outputs to compare
        case.reset()
        cmd.launch()
        got[k] = case.outputs()
    for _ in range(rounds):
        for k, cmd in case.cmds.items():
            t = 0.0
            for _ in range(reps):
                case.reset()
                t0 = time.perf_counter()
                cmd.launch()
                t += time.perf_counter() - t0
            times[k].append(t / reps)
    ratio = np.array(times["baseline"]) / np.array(times["this"])
    same = all(np.array_equal(a, b) for a, b in zip(got["this"], got["baseline"], strict=True))
    return {"this_s": float(np.median(times["this"])),
            "baseline_s": float(np.median(times["baseline"])),
            "ratio_median": float(np.median(ratio)),
            "ratio_q": [float(np.quantile(ratio, 0.25)), float(np.quantile(ratio, 0.75))],
            "bit_equal": bool(same), "rounds": {k: v for k, v in times.items()}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", required=True, type=Path,
                    help="a checkout of the code to compare with")
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--sizes", default="32,64,128,256")
    ap.add_argument("--out", type=Path, default=RESULTS / "bench_kernels_ab")
    args = ap.parse_args(argv)
    if args.baseline.resolve() == Path(__file__).resolve().parent.parent:
        ap.error("--baseline must be another checkout than this one")
    if not (args.baseline / "kernels" / "__init__.py").is_file():
        ap.error(f"--baseline {args.baseline}: no kernels/ package there")

    import kernels
    from nmr6d.corpus import generate_model
    from nmr6d.fsutil import atomic_write_text
    from nmr6d.render import HardCover, MeshBatch, RasterSettings, SoftRasterizer, ViewSet
    from nmr6d.render.bench import EPS, POSE_R, POSE_T, framed_view
    from nmr6d.study.pipeline_bench import cpu_model

    kernels.init()
    import warp as wp

    base = load_baseline_kernels(args.baseline)
    kb = {m: importlib.import_module(f"kernels_base.{m}")
          for m in ("common", "soft", "project", "hard")}
    base.load("cpu")
    kernels.load("cpu")
    m = generate_model(20)
    v, f = m.pose_vertices(), m.faces
    mesh = MeshBatch.pack([(v, f)])
    load0 = os.getloadavg()
    rows = []
    for res in [int(x) for x in args.sizes.split(",")]:
        K = framed_view(v, f, res)
        views = ViewSet([K])
        hc = HardCover(mesh)
        hc([POSE_R], [POSE_T], views)
        r = measure(cover_case(hc, kb, wp, views), args.rounds, args.reps)
        rows.append({"kernel": "hard cover", "res": res, "sigma": None, **r})
        print(f"hard cover {res}^2: {r['ratio_median']:.2f}x", flush=True)
        for sigma in (0.5, 0.05):
            rast = SoftRasterizer(mesh, RasterSettings(sigma=sigma, eps=EPS, threads=1))
            out = rast.forward([POSE_R], None, [POSE_T], views)
            g = np.random.default_rng(0).normal(size=views.n_pixels)
            rast.backward(out, g)
            for name, case in soft_cases(rast, kb, wp).items():
                r = measure(case, args.rounds, args.reps)
                rows.append({"kernel": name, "res": res, "sigma": sigma, **r})
                print(f"{name} {res}^2 sigma {sigma}: {r['ratio_median']:.2f}x", flush=True)
    load1 = os.getloadavg()
    meta = {"cpu": cpu_model(), "cores": os.cpu_count(), "load_before": load0,
            "load_after": load1, "baseline": str(args.baseline), "rounds": args.rounds,
            "reps": args.reps, "warp": wp.config.version}
    lines = [f"# Production kernels: this checkout against `{args.baseline}`, launch by launch",
             "", f"CPU: {meta['cpu']}, {meta['cores']} cores; load average before "
             f"{load0[0]:.2f}, after {load1[0]:.2f} (1 min; the cores are shared: the ratios "
             "are what to read); Warp " + str(meta["warp"]) + "; one thread; the bench car "
             f"(5k faces) at 40 % of each window; {args.rounds} rounds alternating the "
             f"versions, {args.reps} launches each.", "",
             "| kernel | window | sigma px^2 | baseline ms | this ms | baseline / this: median "
             "(quartiles) | outputs |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        sig = "-" if r["sigma"] is None else f"{r['sigma']:g}"
        lines.append(f"| {r['kernel']} | {r['res']}^2 | {sig} | {1e3 * r['baseline_s']:.3f} | "
                     f"{1e3 * r['this_s']:.3f} | {r['ratio_median']:.2f}x "
                     f"({r['ratio_q'][0]:.2f}-{r['ratio_q'][1]:.2f}) | "
                     f"{'bit-equal' if r['bit_equal'] else 'DIFFER'} |")
    table = "\n".join(lines) + "\n"
    print(table)
    atomic_write_text(args.out.with_suffix(".md"), table)
    atomic_write_text(args.out.with_suffix(".json"),
                      json.dumps({"meta": meta, "rows": rows}, indent=1))
    return 0 if all(r["bit_equal"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
