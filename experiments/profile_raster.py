"""Where the soft rasteriser's time goes: wall time per kernel launch, one thread.

Run: ``python experiments/profile_raster.py`` (about half a minute). For the bench cars of
``bench_raster.py`` (:mod:`nmr6d.render.bench`: the 5,000-face car at 128^2 and 256^2, the
20k-face one at 256^2; 40 % coverage, sigma 0.5 px^2, cut-off 1e-4, forward + backward of the
soft IoU loss against a shifted silhouette) it times every launch of the default path
(``SoftRasterizer.time_launches``) over ``--reps`` calls and prints, per launch site, the median
milliseconds per call and its share of the call. "Python" is the median of the same calls
with every launch skipped (``SoftRasterizer.skip_kernels``: argument checks, buffer fills,
tapes, packing the launches); "the rest" is the median call minus both, the cost of running the
launches back to back (launch overhead, caches the launches evict from each other). Per pair: the
forward's cost per visited row-span pixel (``span`` pairs of ``nmr6d.render.bench.pair_counts``) and
the backward's per pair record. Saves ``experiments/results/profile_raster.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from nmr6d import reference as ref
from nmr6d.corpus import generate_model
from nmr6d.fsutil import atomic_write_text
from nmr6d.render import MeshBatch, RasterSettings, SoftRasterizer, ViewSet
from nmr6d.render import bench as br
from nmr6d.render.variants import kept_pairs

RESULTS = Path(__file__).resolve().parent / "results"
# launch sites in call order, with what each one is
SITES = {
    "rotations": "so3_exp(omega) R0 per instance",
    "project": "vertices to pixels and depth",
    "scatter[0]": "soft scatter: pair factors 1 - D into the transmittances, pair records",
    "alpha": "A = 1 - transmittance and dA/dlogsum",
    "scatter'[0]": "adjoint of the scatter and of alpha: one pass over the pair records",
    "project'": "adjoint of the projection (project_grad, summed per run of vertices)",
    "rotations'": "Warp's generated adjoint of so3_exp",
}


def profile_case(name: str, v, f, res: int, reps: int) -> dict:
    K = br.framed_view(v, f, res)
    views = ViewSet([K])
    mesh = MeshBatch.pack([(v, f)])
    settings = RasterSettings(sigma=br.SIGMA, eps=br.EPS, threads=1)
    rast = SoftRasterizer(mesh, settings)
    A = rast.forward([br.POSE_R], None, [br.POSE_T], views).alpha.numpy().astype(np.float64)
    mask = br.target_mask(mesh, views)
    g = -ref.soft_iou_ref_grad(A.reshape(K.height, K.width), mask).ravel()

    def call() -> None:
        rast.backward(rast.forward([br.POSE_R], None, [br.POSE_T], views), g)

    for _ in range(3):
        call()
    rast.time_launches()
    total = br.median_ms(call, reps)
    times = rast.launch_times()
    rast.time_launches(False)
    records = int(rast.records.face.numpy()[..., 1].sum())
    span = br.pose_pair_counts(v, f, K)["span"]
    kept, needed = kept_pairs(mesh, br.POSE_R, br.POSE_T, views, settings)
    # the same calls with every launch skipped: what is left is Python and buffer fills
    # (last: they leave the buffers stale)
    rast.skip_kernels()
    python = br.median_ms(call, reps)
    rast.skip_kernels(False)
    sites = {k: 1e3 * float(np.median(t)) for k, t in times.items()}
    return dict(case=name, faces=len(f), total_ms=total, sites=sites, python_ms=python,
                rest_ms=total - sum(sites.values()) - python, pairs_span=span, pairs_kept=kept,
                pairs_needed=needed, records=records,
                ns_per_span_pixel=1e6 * sites.get("scatter[0]", 0.0) / max(span, 1),
                ns_per_record=1e6 * sites.get("scatter'[0]", 0.0) / max(records, 1))


def markdown(cases: list[dict], reps: int) -> str:
    out = ["# Soft rasteriser profile", "",
           f"One thread; forward + backward of the soft IoU loss; medians of {reps} calls "
           f"(sigma {br.SIGMA} px^2, cut-off {br.EPS}, the bench cars at 40 % coverage).", "",
           "| launch | what | " + " | ".join(c["case"] for c in cases) + " |",
           "|---|---|" + "---|" * len(cases)]
    names = list(SITES) + [k for c in cases for k in c["sites"] if k not in SITES]
    for site in dict.fromkeys(names):
        cells = []
        for c in cases:
            ms = c["sites"].get(site)
            cells.append("-" if ms is None else f"{ms:.3f} ms ({100 * ms / c['total_ms']:.0f} %)")
        out.append(f"| {site} | {SITES.get(site, '')} | " + " | ".join(cells) + " |")
    for key, site, what in (
        ("python_ms", "Python", "checks, buffer fills, tapes, packing the launches (measured "
         "with every launch skipped)"),
        ("rest_ms", "the rest", "the call minus the above: launch overhead, and the launches "
         "running back to back rather than one at a time (caches)"),
    ):
        out.append(f"| {site} | {what} | " + " | ".join(
            f"{c[key]:.3f} ms ({100 * c[key] / c['total_ms']:.0f} %)" for c in cases) + " |")
    out.append("| **call** | forward + backward | "
               + " | ".join(f"**{c['total_ms']:.2f} ms**" for c in cases) + " |")
    out += ["", "| case | span pixels visited | pairs kept / needed | records | "
                "scatter ns per span pixel | scatter' ns per record |", "|---|---|---|---|---|---|"]
    for c in cases:
        out.append(f"| {c['case']} | {c['pairs_span']:,} | {c['pairs_kept']:,} / "
                   f"{c['pairs_needed']:,} | {c['records']:,} | {c['ns_per_span_pixel']:.1f} | "
                   f"{c['ns_per_record']:.1f} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=41)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    torch.set_flush_denormal(True)
    m = generate_model(20)
    v5, f5 = m.pose_vertices(), m.faces
    v20, f20 = br.subdivide(v5, f5)
    cases = [profile_case("car 128^2", v5, f5, 128, args.reps),
             profile_case("car 256^2", v5, f5, 256, args.reps),
             profile_case("20k faces 256^2", v20, f20, 256, args.reps)]
    md = markdown(cases, args.reps)
    print(md)
    atomic_write_text(args.out / "profile_raster.md", md)
    atomic_write_text(args.out / "profile_raster.json",
                      json.dumps({"reps": args.reps, "cases": cases}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
