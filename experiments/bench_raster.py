"""Benchmark the soft silhouette: Warp kernels vs the numpy reference vs dense torch autograd.

Run: ``python experiments/bench_raster.py`` (about 15 minutes on 2 cores; ``--quick`` skips the
slow dense baselines at 256^2). Prints a markdown table and saves it with a JSON twin under
``experiments/results/bench_raster.{md,json}``.

What is measured (one thread unless stated; median of ``--reps`` runs after a warm-up, and of
``--passes`` such passes over all the cases, minutes apart, the lowest median; the slow
dense baselines run once, and are labelled so). Three passes by default: the cores are shared
with other tenants, and one quick run measured the two-thread 256^2 case at 4.22, 4.05 and
6.19 ms (medians of 41 calls, seconds apart):
* forward, and forward + backward (dL/dA given, back to t and omega), of
  - ``plain``: per-face scatter over each face's box grown by the cut-off radius, plain
    per-pair formula, Warp's generated adjoint: the internal baseline;
  - ``spans``: + per-row spans (boxes at least 4r + 2 px wide) and exact distance shortcuts
    (generated adjoint);
  - ``custom``: + groups of 8 pixels per row (SIMD distances); the forward stores a
    16-byte record per pair it adds and the backward is one pass over the records (no
    replay, no pair recomputed);
  - ``custom+skip``: + the deep-interior skip (the forward stops adding to a pixel whose
    partial product is saturated; saturated pixels have a zero adjoint, so their records are
    skipped): the DEFAULT settings;
  - ``custom+skip+bound``: + the forward bound pass (skip_radius 0.75 px);
  - ``custom+skip x2``: the default settings with two threads (row bands of the pixels);
  - ``numpy``: the dense float64 reference (every pixel against every face);
  - ``torch``: the same formula dense in torch autograd (float32, face chunks checkpointed);
* a corpus car (5,000 faces) framed to cover 40% of 128^2, 256^2, 512^2 windows, and in the
  quarter-scale cropped Kaggle frame (846 x 308) at a typical pose;
* 1k / 5k / 20k faces of the same car at 256^2 and the same 40% coverage (the 20k mesh is the
  5k one split 1-to-4, the 1k one a vertex-clustering decimation).
Pairs: ``box`` = face-pixel pairs in the grown boxes (what ``plain`` visits), ``span`` = those
in the per-row spans (what ``spans`` and ``custom`` visit), ``kept`` = pairs inside a face or
within the cut-off radius (what contributes), ``needed`` = the kept pairs at pixels that end
unsaturated (A < 1 - eps): every exact method must evaluate these, while a saturated pixel
needs only enough terms to show that it saturates. ns/pair divides the time by the pairs that
variant visits. The needed pairs bound the face-count scaling from below: at equal coverage
4x the faces need about 1.6x the pairs, since each small face brings its own halo of radius
r around its edges.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import mitsuba_baseline as mb  # experiments/mitsuba_baseline.py (mitsuba itself is optional)
import numpy as np
import torch
import warp as wp

from nmr6d import reference as ref
from nmr6d.corpus import generate_model
from nmr6d.fsutil import atomic_write_text
from nmr6d.geometry import Intrinsics
from nmr6d.render import MeshBatch, RasterSettings, ViewSet
from nmr6d.render.bench import (
    EPS,
    POSE_R,
    POSE_T,
    SIGMA,
    decimate,
    framed_view,
    median_ms,
    pose_pair_counts,
    subdivide,
    target_mask,
)
from nmr6d.render.variants import kept_pairs, rasterizer

RESULTS = Path(__file__).resolve().parent / "results"


# --- baselines -------------------------------------------------------------------------------


def _softplus_t(x):
    return torch.nn.functional.softplus(x)


def _chunk_logsum(uv, fa, px, py, sigma, r2):
    a, b, c = uv[fa[:, 0]], uv[fa[:, 1]], uv[fa[:, 2]]
    p = torch.stack([px, py], -1)[None]  # (1, P, 2)

    def seg(a, b):
        e = (b - a)[:, None]
        s = (((p - a[:, None]) * e).sum(-1) / (e * e).sum(-1)).clamp(0, 1)
        q = p - a[:, None] - s[..., None] * e
        return (q * q).sum(-1)

    def cross(a, b):
        e = (b - a)[:, None]
        w = p - a[:, None]
        return e[..., 0] * w[..., 1] - e[..., 1] * w[..., 0]

    d2 = torch.minimum(torch.minimum(seg(a, b), seg(b, c)), seg(c, a))
    c0, c1, c2 = cross(a, b), cross(b, c), cross(c, a)
    inside = ((c0 >= 0) & (c1 >= 0) & (c2 >= 0)) | ((c0 <= 0) & (c1 <= 0) & (c2 <= 0))
    x = torch.where(inside, d2 / sigma, -d2 / sigma)
    keep = inside | (d2 <= r2)
    return torch.where(keep, -_softplus_t(x), torch.zeros_like(x)).sum(0)


def torch_dense(v, f, K: Intrinsics, t: torch.Tensor, chunk: int = 48) -> torch.Tensor:
    """The same soft silhouette, dense (every pixel x every face) in torch autograd."""
    from torch.utils.checkpoint import checkpoint

    Rt = torch.as_tensor(POSE_R, dtype=torch.float32)
    P = torch.as_tensor(v, dtype=torch.float32) @ Rt.T + t
    uv = torch.stack([K.fx * P[:, 0] / P[:, 2] + K.cx, K.fy * P[:, 1] / P[:, 2] + K.cy], 1)
    z = P[:, 2].detach()
    fa = torch.as_tensor(f, dtype=torch.int64)
    a, b, c = uv[fa[:, 0]], uv[fa[:, 1]], uv[fa[:, 2]]
    area = ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]).abs()
    active = (z[fa] > 0.1).all(1) & (area.detach() > 1e-8)
    fa = fa[active]
    jj, ii = torch.meshgrid(torch.arange(K.height), torch.arange(K.width), indexing="ij")
    px, py = ii.reshape(-1).float() + 0.5, jj.reshape(-1).float() + 0.5
    r2 = SIGMA * math.log((1 - EPS) / EPS)
    logsum = torch.zeros(K.height * K.width)
    for s in range(0, len(fa), chunk):
        logsum = logsum + checkpoint(_chunk_logsum, uv, fa[s:s + chunk], px, py, SIGMA, r2,
                                     use_reentrant=False)
    return 1 - torch.exp(logsum)


# --- pair counts -----------------------------------------------------------------------------


# --- timing ----------------------------------------------------------------------------------


DEFAULT = "custom+skip"  # RasterSettings() defaults
WARP_VARIANTS = {
    "plain": dict(kernel="plain", interior_skip=False, threads=1),
    "spans": dict(kernel="generated", interior_skip=False, threads=1),
    "custom": dict(kernel="custom", interior_skip=False, threads=1),
    "custom+skip": dict(kernel="custom", interior_skip=True, threads=1),
    "custom+skip+bound": dict(kernel="custom", interior_skip=True, skip_radius=0.75, threads=1),
    "custom+skip x2": dict(kernel="custom", interior_skip=True, threads=2),
}


def _visited(variant: str, box: int, span: int) -> int:
    """Pairs a Warp variant visits: ``plain`` the grown boxes, the others the row spans."""
    return box if variant == "plain" else span


def bench_case(name: str, v, f, K: Intrinsics, reps: int, baselines: bool) -> list[dict]:
    views = ViewSet([K])
    mesh = MeshBatch.pack([(v, f)])
    mask = target_mask(mesh, views)
    counts = pose_pair_counts(v, f, K)
    rows = []
    kept = None

    def row(variant: str, fwd_ms: float, fwd_bwd_ms: float, ns_per_pair: float, reps: int):
        rows.append(dict(case=name, variant=variant, faces=len(f), width=K.width,
                         height=K.height, coverage=coverage, pairs_box=counts["box"],
                         pairs_span=counts["span"], pairs_kept=kept, pairs_needed=needed,
                         fwd_ms=fwd_ms, fwd_bwd_ms=fwd_bwd_ms, ns_per_pair=ns_per_pair,
                         reps=reps))

    for vname, kw in WARP_VARIANTS.items():
        settings = RasterSettings(sigma=SIGMA, eps=EPS, **kw)
        rast = rasterizer(mesh, settings)
        A = rast.forward([POSE_R], None, [POSE_T], views).alpha.numpy().astype(np.float64)
        g = -ref.soft_iou_ref_grad(A.reshape(K.height, K.width), mask).ravel()
        if kept is None:
            kept, needed = kept_pairs(mesh, POSE_R, POSE_T, views, settings)
            coverage = float((A > 0.5).mean())
        fwd = median_ms(lambda r=rast: r.forward([POSE_R], None, [POSE_T], views), reps)

        def fb(r=rast, g=g):
            r.backward(r.forward([POSE_R], None, [POSE_T], views), g)

        both = median_ms(fb, reps)
        visited = _visited(vname, counts["box"], counts["span"])
        row(vname, fwd, both, 1e6 * both / visited, reps)
    if baselines:
        t0 = time.perf_counter()
        A = ref.render_soft_ref(v, f, POSE_R, np.zeros(3), POSE_T, K, sigma=SIGMA, eps=EPS)
        t1 = time.perf_counter()
        g = -ref.soft_iou_ref_grad(A, mask)
        ref.render_soft_ref_vjp(v, f, POSE_R, np.zeros(3), POSE_T, K, g, sigma=SIGMA, eps=EPS)
        t2 = time.perf_counter()
        n_all = len(f) * K.width * K.height
        row("numpy", 1e3 * (t1 - t0), 1e3 * (t2 - t0), 1e9 * (t2 - t0) / n_all, 1)
        t = torch.tensor(POSE_T, dtype=torch.float32, requires_grad=True)
        t0 = time.perf_counter()
        with torch.no_grad():
            torch_dense(v, f, K, t)
        t1 = time.perf_counter()
        At = torch_dense(v, f, K, t)
        At.backward(torch.as_tensor(g.ravel(), dtype=torch.float32))
        t2 = time.perf_counter()
        assert np.abs(At.detach().numpy() - A.ravel()).max() < 1e-3, "torch baseline differs"
        row("torch", 1e3 * (t1 - t0), 1e3 * (t2 - t1), 1e9 * (t2 - t1) / n_all, 1)
    return rows


# --- report ----------------------------------------------------------------------------------


def mitsuba_section(external: dict | None, ours_ms: float) -> list[str]:
    """The external renderer's lines: its row beside the default Warp path, or why none."""
    out = ["", "## External CPU differentiable renderer (optional extra)", ""]
    if external is None:
        return out + [f"Mitsuba 3 not run: not installed ({mb.VERSION_HINT}), or --no-mitsuba."]
    e = external
    return out + [
        "| renderer | case | fwd+bwd ms | nmr6d default (1 thread) | silhouette IoU vs hard "
        "mask | gradient cosine vs nmr6d / vs hard-IoU central difference |",
        "|---|---|---|---|---|---|",
        f"| Mitsuba {e['version']} (Dr.Jit LLVM, direct_projective, {e['spp']} spp, one "
        f"thread) | car 256^2 | {e['fwd_bwd_ms']:.1f} | {ours_ms:.2f} ms "
        f"(Mitsuba / nmr6d: {e['fwd_bwd_ms'] / ours_ms:.0f}x) | {e['iou_vs_hard']:.3f} | "
        f"{e['grad_cosine_vs_warp']:.2f} / {e['grad_cosine_vs_hard_fd']:.2f} |",
        "", "Mitsuba differentiates the anti-aliased hard silhouette's IoU (median of "
        f"{e['reps']} calls after a warm-up), nmr6d the soft IoU at sigma {SIGMA} px^2: "
        "different functions of the pose, so their gradients need not point the same way."]


def markdown(rows: list[dict], meta: dict, checks: list[tuple[str, bool, str]]) -> str:
    out = ["# Soft silhouette benchmark", "",
           f"Machine: {meta['machine']}; Warp {meta['warp']}, torch {meta['torch']}; "
           f"sigma {SIGMA} px^2, cut-off {EPS}; Warp times are medians of {meta['reps']} runs, the "
           f"lowest of {meta['passes']} passes over all cases (shared cores), "
           "numpy and torch run once (marked 1).", ""]
    out.append("| case | faces | image | cover | pairs box / span / kept / needed | variant | "
               "fwd ms | fwd+bwd ms | ns/pair | vs plain | vs numpy | vs torch | runs |")
    out.append("|" + "---|" * 13)
    for case in dict.fromkeys(r["case"] for r in rows):
        rs = [r for r in rows if r["case"] == case]
        by = {r["variant"]: r for r in rs}
        for r in rs:
            def ratio(base: str, r=r, by=by) -> str:
                return f"{by[base]['fwd_bwd_ms'] / r['fwd_bwd_ms']:.1f}x" if base in by else "-"

            out.append(
                f"| {case} | {r['faces']} | {r['width']}x{r['height']} | {r['coverage']:.2f} | "
                f"{r['pairs_box']:,} / {r['pairs_span']:,} / {r['pairs_kept']:,} / "
                f"{r['pairs_needed']:,} | "
                f"{r['variant']} | {r['fwd_ms']:.2f} | {r['fwd_bwd_ms']:.2f} | "
                f"{r['ns_per_pair']:.1f} | {ratio('plain')} | {ratio('numpy')} | "
                f"{ratio('torch')} | {r['reps']} |")
    out += ["", "## Targets", ""]
    for what, ok, detail in checks:
        out.append(f"- {'PASS' if ok else 'MISS'}: {what} ({detail})")
    return "\n".join(out) + "\n"


def best_of_passes(passes: list[list[dict]]) -> list[dict]:
    """Rows of the first pass, each Warp time replaced by its lowest median over the passes
    (the machine's cores are shared with other tenants: a slow phase lasting minutes slows a
    whole pass; the passes are minutes apart). Dense baselines run in the first pass only."""
    rows = [dict(r) for r in passes[0]]
    for r in rows:
        same = [q for p in passes for q in p
                if q["case"] == r["case"] and q["variant"] == r["variant"]]
        for key in ("fwd_ms", "fwd_bwd_ms"):
            r[key] = min(q[key] for q in same)
        if r["variant"] not in ("numpy", "torch"):
            r["ns_per_pair"] = 1e6 * r["fwd_bwd_ms"] / _visited(r["variant"], r["pairs_box"],
                                                                 r["pairs_span"])
        r["passes"] = len(same)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--quick", action="store_true", help="dense baselines at 128^2 only")
    ap.add_argument("--passes", type=int, default=3,
                    help="timing passes over all cases; each Warp time is the lowest pass median")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--no-mitsuba", action="store_true",
                    help="skip the optional Mitsuba 3 row (skipped anyway when not installed)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    m = generate_model(20)
    v5, f5 = m.pose_vertices(), m.faces
    v20, f20 = subdivide(v5, f5)
    v1, f1 = decimate(v5, f5, 1000)
    crop = Intrinsics.kaggle(0.25, crop_top=True)
    cases = [(f"car {res}^2", v5, f5, framed_view(v5, f5, res),
              res == 128 or (res == 256 and not args.quick)) for res in (128, 256, 512)]
    cases.append(("Kaggle crop 846x308", v5, f5, crop, False))
    for name, (v, f) in (("1k faces", (v1, f1)), ("20k faces", (v20, f20))):
        cases.append((f"{name} 256^2", v, f, framed_view(v, f, 256), False))
    load0 = os.getloadavg()
    passes: list[list[dict]] = []
    for k in range(args.passes):
        rows_k: list[dict] = []
        for name, v, f, K, dense in cases:
            rows_k += bench_case(name, v, f, K, args.reps, baselines=dense and k == 0)
            print(f"pass {k + 1}: {name} done", flush=True)
        passes.append(rows_k)
    rows = best_of_passes(passes)

    def get(case: str, variant: str) -> float:
        return next(r["fwd_bwd_ms"] for r in rows if r["case"] == case and r["variant"] == variant)

    c256, c128 = get("car 256^2", DEFAULT), get("car 128^2", DEFAULT)
    x2 = get("car 256^2", DEFAULT + " x2")
    checks = [
        ("5k-face car at 256^2 (40%), fwd+bwd <= 10 ms, one thread", c256 <= 10, f"{c256:.2f} ms"),
        ("stretch: <= 5 ms", min(c256, x2) <= 5, f"1 thread {c256:.2f} ms, 2 threads {x2:.2f} ms"),
        ("same at 128^2 <= 4 ms", c128 <= 4, f"{c128:.2f} ms"),
        # issue 30's targets
        ("256^2 fwd+bwd <= 4 ms, one thread", c256 <= 4, f"{c256:.2f} ms"),
        ("128^2 fwd+bwd <= 2.5 ms, one thread", c128 <= 2.5, f"{c128:.2f} ms"),
        ("two threads >= 1.6x one thread at 256^2", c256 / x2 >= 1.6, f"{c256 / x2:.2f}x"),
    ]
    for res in (128, 256):
        case = f"car {res}^2"
        if any(r["case"] == case and r["variant"] == "numpy" for r in rows):
            rn = get(case, "numpy") / get(case, DEFAULT)
            rt = get(case, "torch") / get(case, DEFAULT)
            checks.append((f">= 300x faster than numpy at {res}^2", rn >= 300, f"{rn:.0f}x"))
            checks.append((f">= 100x faster than dense torch at {res}^2", rt >= 100, f"{rt:.0f}x"))
    r4 = get("20k faces 256^2", DEFAULT) / c256

    def pairs(case: str, key: str) -> int:
        return next(r[key] for r in rows if r["case"] == case)

    kept4 = pairs("20k faces 256^2", "pairs_kept") / pairs("car 256^2", "pairs_kept")
    need4 = pairs("20k faces 256^2", "pairs_needed") / pairs("car 256^2", "pairs_needed")
    checks.append(("4x the faces at equal coverage <= 1.5x the time", r4 <= 1.5,
                   f"{r4:.2f}x; pairs kept {kept4:.2f}x, needed {need4:.2f}x"))
    external = None
    if not args.no_mitsuba and (version := mb.available()) is not None:
        v256 = framed_view(v5, f5, 256)
        external = {"version": version, **mb.compare(v5, f5, v256, reps=5)}
        print(f"mitsuba {version}: {external['fwd_bwd_ms']:.1f} ms", flush=True)
    args.load = (load0, os.getloadavg())
    md = markdown(rows, _meta(args), checks) + "\n".join(mitsuba_section(external, c256)) + "\n"
    print(md)
    atomic_write_text(args.out / "bench_raster.md", md)
    atomic_write_text(args.out / "bench_raster.json",
                 json.dumps({"meta": _meta(args), "rows": rows, "external": external,
                             "targets": [dict(what=w, ok=o, detail=d) for w, o, d in checks]},
                            indent=1))
    return 0


def _meta(args) -> dict:
    from nmr6d.study.pipeline_bench import cpu_model

    load = getattr(args, "load", None)
    where = f"{cpu_model()}, {os.cpu_count()} cores"
    if load is not None:
        where += f", load average before {load[0][0]:.2f}, after {load[1][0]:.2f} (1 min)"
    return {"machine": where, "warp": wp.config.version, "torch": torch.__version__,
            "reps": args.reps, "passes": args.passes,
            "load_before": None if load is None else load[0],
            "load_after": None if load is None else load[1]}


if __name__ == "__main__":
    sys.exit(main())
