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
  - ``custom+skip x2``: the default settings with two threads (interleaved face shares);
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
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nmr6d import reference as ref  # noqa: E402
from nmr6d.corpus import generate_model  # noqa: E402
from nmr6d.fsutil import atomic_write_text  # noqa: E402
from nmr6d.geometry import Intrinsics, euler_to_matrix, project, transform  # noqa: E402
from nmr6d.raster import (  # noqa: E402
    MeshBatch,
    RasterSettings,
    SoftRasterizer,
    ViewSet,
    hard_rasterize,
)

RESULTS = Path(__file__).resolve().parent / "results"
POSE_R = euler_to_matrix([0.16, 0.35, np.pi])  # a typical Kaggle car: tilt, heading, c ~ pi
POSE_T = np.array([0.0, 1.6, 12.0])
SIGMA, EPS = 0.5, 1e-4


# --- meshes and framing ----------------------------------------------------------------------


def subdivide(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle 1-to-4 at its edge midpoints (same surface, 4x the faces)."""
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(edges, 1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    mid = len(v) + inv.reshape(3, -1).T  # (F, 3): midpoints of edges 01, 12, 20
    v2 = np.concatenate([v, 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])])
    a, b, c = f.T
    m01, m12, m20 = mid.T
    f2 = np.concatenate([np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1),
                         np.stack([m20, m12, c], 1), np.stack([m01, m12, m20], 1)])
    return v2, f2.astype(np.int32)


def decimate(v: np.ndarray, f: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-clustering decimation to about ``target`` faces (bisection on the cell size)."""

    def cluster(cell: float):
        q = np.floor(v / cell).astype(np.int64)
        _, lab, cnt = np.unique(q, axis=0, return_inverse=True, return_counts=True)
        lab = lab.ravel()
        vn = np.zeros((len(cnt), 3))
        np.add.at(vn, lab, v)
        vn /= cnt[:, None]
        fn = lab[f]
        fn = fn[(fn[:, 0] != fn[:, 1]) & (fn[:, 1] != fn[:, 2]) & (fn[:, 0] != fn[:, 2])]
        fn = np.unique(np.sort(fn, 1), axis=0)
        return vn, fn.astype(np.int32)

    lo, hi = 1e-4, 1.0
    for _ in range(30):
        mid = math.sqrt(lo * hi)
        n = len(cluster(mid)[1])
        if n > target:
            lo = mid
        else:
            hi = mid
    return cluster(hi)


def framed_view(v, f, res: int, coverage: float = 0.4) -> Intrinsics:
    """A res x res window centred on the car, sized so the hard mask covers ``coverage``."""
    K = Intrinsics.kaggle()
    uv, _ = project(transform(v, POSE_R, POSE_T), K)
    centre = (uv.min(0) + uv.max(0)) / 2
    side = float((uv.max(0) - uv.min(0)).max())
    mesh = MeshBatch.pack([(v, f)])
    for _ in range(4):
        box = (centre[0] - side / 2, centre[1] - side / 2, centre[0] + side / 2,
               centre[1] + side / 2)
        roi = K.roi(box, res, res)
        cov = (hard_rasterize(mesh, [POSE_R], [POSE_T], ViewSet([roi])).instance[0] >= 0).mean()
        side *= math.sqrt(cov / coverage)
    return roi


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


def pair_counts(uv: np.ndarray, z: np.ndarray, f: np.ndarray, K: Intrinsics) -> dict:
    """Face-pixel pairs in the grown boxes, in the per-row spans, and kept (numpy mirror of the
    kernels' loops, float64)."""
    r2 = SIGMA * math.log((1 - EPS) / EPS)
    r = math.sqrt(r2)
    fa = ref.active_faces_ref(uv, z, f, 0.1, 1e-8)
    tri = uv[f[fa]]
    lo, hi = tri.min(1) - r, tri.max(1) + r
    i0 = np.clip(np.ceil(lo[:, 0] - 0.5), 0, K.width - 1)
    i1 = np.clip(np.floor(hi[:, 0] - 0.5), -1, K.width - 1)
    j0 = np.clip(np.ceil(lo[:, 1] - 0.5), 0, K.height - 1)
    j1 = np.clip(np.floor(hi[:, 1] - 0.5), -1, K.height - 1)
    box = np.clip(i1 - i0 + 1, 0, None) * np.clip(j1 - j0 + 1, 0, None)
    span_total = 0
    for t_, a0, a1, b0, b1 in zip(tri, i0, i1, j0, j1, strict=True):
        if a1 < a0 or b1 < b0:
            continue
        if a1 - a0 < 4.0 * r + 2.0:  # a narrow box keeps its width (kernels/soft.row_span)
            span_total += int((a1 - a0 + 1) * (b1 - b0 + 1))
            continue
        py = np.arange(b0, b1 + 1) + 0.5
        xs_lo = np.full(len(py), np.inf)
        xs_hi = np.full(len(py), -np.inf)
        for k in range(3):
            a, b = t_[k], t_[(k + 1) % 3]
            dy = b[1] - a[1]
            if dy != 0:
                ta, tb = (py - r - a[1]) / dy, (py + r - a[1]) / dy
                s0 = np.maximum(0.0, np.minimum(ta, tb))
                s1 = np.minimum(1.0, np.maximum(ta, tb))
                ok = s0 <= s1
                xa, xb = a[0] + s0 * (b[0] - a[0]), a[0] + s1 * (b[0] - a[0])
                xs_lo = np.where(ok, np.minimum(xs_lo, np.minimum(xa, xb)), xs_lo)
                xs_hi = np.where(ok, np.maximum(xs_hi, np.maximum(xa, xb)), xs_hi)
            else:
                ok = (a[1] >= py - r) & (a[1] <= py + r)
                xs_lo = np.where(ok, np.minimum(xs_lo, min(a[0], b[0])), xs_lo)
                xs_hi = np.where(ok, np.maximum(xs_hi, max(a[0], b[0])), xs_hi)
        s_lo = np.maximum(np.ceil(xs_lo - r - 0.5), a0)
        s_hi = np.minimum(np.floor(xs_hi + r - 0.5), a1)
        span_total += int(np.clip(s_hi - s_lo + 1, 0, None).sum())
    return {"box": int(box.sum()), "span": span_total}


def pose_pair_counts(v: np.ndarray, f: np.ndarray, K: Intrinsics) -> dict:
    """:func:`pair_counts` of the mesh at the bench pose in view K."""
    uv, z = ref.project_ref(v, POSE_R, np.zeros(3), POSE_T, K)
    return pair_counts(uv, z, f, K)


def target_mask(mesh: MeshBatch, views: ViewSet) -> np.ndarray:
    """The bench's target: the hard silhouette (views' layout, float64 0/1) of the mesh
    shifted from the bench pose by (0.05, 0.03, 0.4) m, so the soft IoU loss has a gradient."""
    shifted = POSE_T + [0.05, 0.03, 0.4]
    return (hard_rasterize(mesh, [POSE_R], [shifted], views).instance[0] >= 0).astype(np.float64)


def kept_pairs(rast: SoftRasterizer) -> tuple[int, int]:
    """(kept, needed): the pairs that contribute (D_f >= eps), and those of them at pixels
    that end unsaturated (log-sum >= ln eps, so A < 1 - eps and the gradient is not zero).
    Every exact method must evaluate the needed pairs; a saturated pixel needs only enough
    terms to show that it saturates. Counted by the kernel itself: with 1/sigma ~ 0 every kept
    pair adds exactly -log 2 (the cut-off radius unchanged). Call after a forward (its
    log-sum tells the saturated pixels); the log-sum is overwritten."""
    assert rast.nb == 1, "count with a one-thread rasteriser"
    unsat = rast.log_sum() >= math.log(rast.s.eps)
    rast.logsum.zero_()
    wp.launch(rast.ks.scatter["generated"], dim=len(rast.mesh.faces),
              inputs=rast.scatter_inputs(0, rast.scalar(rast.s.r2), rast.no_skip, 1e-30),
              outputs=[rast.logsum, rast.cover], record_tape=False)
    per_pixel = -rast.logsum.numpy().astype(np.float64) / math.log(2)
    return int(round(per_pixel.sum())), int(round(per_pixel[unsat].sum()))


# --- timing ----------------------------------------------------------------------------------


def median_ms(fn, reps: int) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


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
        rast = SoftRasterizer(mesh, RasterSettings(sigma=SIGMA, eps=EPS, **kw))
        A = rast.forward([POSE_R], None, [POSE_T], views).numpy().astype(np.float64)
        g = -ref.soft_iou_ref_grad(A.reshape(K.height, K.width), mask).ravel()
        if kept is None:
            kept, needed = kept_pairs(rast)
            coverage = float((A > 0.5).mean())
        fwd = median_ms(lambda r=rast: r.forward([POSE_R], None, [POSE_T], views), reps)

        def fb(r=rast, g=g):
            r.forward([POSE_R], None, [POSE_T], views)
            r.backward(g)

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
    md = markdown(rows, _meta(args), checks)
    print(md)
    atomic_write_text(args.out / "bench_raster.md", md)
    atomic_write_text(args.out / "bench_raster.json",
                 json.dumps({"meta": _meta(args), "rows": rows,
                             "targets": [dict(what=w, ok=o, detail=d) for w, o, d in checks]},
                            indent=1))
    return 0


def _meta(args) -> dict:
    return {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
            "warp": wp.config.version, "torch": torch.__version__, "reps": args.reps,
            "passes": args.passes}


if __name__ == "__main__":
    sys.exit(main())
