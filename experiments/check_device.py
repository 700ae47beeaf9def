"""Check the Warp kernels on another device (a GPU) against the CPU, in one short run.

Run: ``python experiments/check_device.py`` (default ``--device cuda``; about a minute). With no
such device it says so and exits 0. It renders the bench car (``nmr6d.render.bench``'s framing, 40 %
of the window) with the soft rasteriser on both devices and compares, per case:

* the soft silhouette A (float32; max |difference|), the hard coverage by-product, and the
  gradient of the soft IoU loss w.r.t. t and omega (norm-relative difference) at 128^2 and
  256^2. The CPU multiplies each pixel's factors in a serial launch ("product"); the device
  adds their logs by atomic adds in whatever order its threads run ("logsum", the formulation
  that is correct in parallel), so the two agree to float32 rounding of the sums;
* the same in float64 (the device's logsum path against the CPU's product path: rounding
  only, 1e-12 in A and 1e-10 in the gradient), and, on the device, the custom kernel's
  gradient against Warp's generated adjoint;
* in float64 at 64^2, the device's silhouette and gradient against the numpy reference
  rasteriser (``nmr6d.reference``: independent code, so an error shared by the CPU and the
  device kernels, e.g. in an adjoint, fails here; eps 1e-12, so the interior skip is exact);
* on the CPU, its own logsum path against its product path (what the tests hold equal);
* the hard z-buffer (depth, instance ids) of two overlapping cars;
* timing of forward and forward + backward at 256^2 on both devices (medians).

It prints a table and saves ``experiments/results/check_<device>.{md,json}``; the exit status
is 1 when a comparison exceeds its tolerance. ``--device cpu`` runs the same checks CPU against
CPU (the "device" side in the logsum formulation): the reference rows then check the CPU
kernels against independent code.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

import kernels
from nmr6d import reference as ref
from nmr6d.corpus import generate_model
from nmr6d.fsutil import atomic_write_text
from nmr6d.geometry import euler_to_matrix
from nmr6d.render import MeshBatch, RasterSettings, SoftRasterizer, ViewSet, hard_rasterize
from nmr6d.render import bench as br
from nmr6d.render.variants import rasterizer

RESULTS = Path(__file__).resolve().parent / "results"
# coverage / ids: a pixel centre exactly on an edge may fall either way under the device's
# own rounding (fused multiply-adds), so a few pixels may differ
TOL = {"A": 2e-5, "cover": 3, "grad": 1e-4, "A64": 1e-12, "grad64dev": 1e-10, "grad64": 1e-9,
       "depth": 1e-5, "inst": 0.999, "Aref": 1e-10, "gradref": 1e-8}
OMEGA = np.array([0.01, -0.02, 0.015])


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def soft_case(v, f, res: int, device: str, dtype: str = "float32", kernel: str = "custom",
              accumulate: str = "auto", eps: float = 1e-4):
    """(A, cover, dL/d(t, omega)) of the soft IoU loss against a shifted silhouette
    (accumulate "auto": product on the CPU, logsum on a GPU)."""
    K = br.framed_view(v, f, res)
    views = ViewSet([K])
    mesh = MeshBatch.pack([(v, f)])
    mask = br.target_mask(mesh, views)
    rast = rasterizer(mesh, RasterSettings(dtype=dtype, kernel=kernel, device=device,
                                           accumulate=accumulate, eps=eps))
    out = rast.forward([br.POSE_R], [OMEGA], [br.POSE_T], views)
    cover = out.cover.numpy().copy()
    gt, go = rast.iou_backward(rast.iou_forward(out, mask.ravel()), -np.ones(len(views)))
    grad = np.concatenate([gt.numpy()[0], go.numpy()[0]]).astype(np.float64)
    return out.alpha.numpy().astype(np.float64), cover, grad, rast, views


def reference_case(v, f, res: int, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """(A, dL/d(t, omega)) of :func:`soft_case`'s loss from the numpy reference rasteriser."""
    K = br.framed_view(v, f, res)
    mask = br.target_mask(MeshBatch.pack([(v, f)]), ViewSet([K]))
    sigma = RasterSettings().sigma
    A = ref.render_soft_ref(v, f, br.POSE_R, OMEGA, br.POSE_T, K, sigma=sigma, eps=eps)
    _, gt, go = ref.loss_and_grad_ref(v, f, br.POSE_R, OMEGA, br.POSE_T, K, mask,
                                      sigma=sigma, eps=eps)
    return A.ravel(), np.concatenate([gt, go])


def reference_checks(v, f, device: str) -> list[tuple[str, float, float, bool]]:
    """(check, value, tolerance, pass): the device's float64 silhouette and gradient at 64^2
    against the numpy reference's (eps 1e-12)."""
    A_d, _, g_d = soft_case(v, f, 64, device, "float64", "custom", "logsum", eps=1e-12)[:3]
    A_r, g_r = reference_case(v, f, 64, 1e-12)
    d, e = float(np.abs(A_d - A_r).max()), _rel(g_d, g_r)
    return [(f"float64 A 64^2 {device} vs numpy reference max |diff|", d, TOL["Aref"],
             d <= TOL["Aref"]),
            (f"float64 grad 64^2 {device} vs numpy reference", e, TOL["gradref"],
             e <= TOL["gradref"])]


def timing(rast: SoftRasterizer, views: ViewSet, reps: int = 11) -> tuple[float, float]:
    g = np.ones(views.n_pixels)

    def fwd():
        rast.forward([br.POSE_R], None, [br.POSE_T], views)
        wp.synchronize_device(rast.device)

    def both():
        rast.backward(rast.forward([br.POSE_R], None, [br.POSE_T], views), g)
        wp.synchronize_device(rast.device)

    return br.median_ms(fwd, reps), br.median_ms(both, reps)


def run(device: str) -> tuple[list[dict], bool]:
    kernels.init()
    m = generate_model(20)
    v, f = m.pose_vertices(), m.faces
    rows, ok = [], True

    def add(name: str, value: float, tol: float, passed: bool) -> None:
        nonlocal ok
        ok &= passed
        rows.append({"check": name, "value": value, "tolerance": tol, "pass": bool(passed)})

    for res in (128, 256):
        A0, c0, g0, r0, views = soft_case(v, f, res, "cpu")
        # (the device side names logsum: what a GPU gets by default, and what --device cpu
        # then checks on the CPU)
        A1, c1, g1, r1, _ = soft_case(v, f, res, device, accumulate="logsum")
        d = float(np.abs(A1 - A0).max())
        add(f"soft A {res}^2 max |diff|", d, TOL["A"], d <= TOL["A"])
        n = int((c1 != c0).sum())
        add(f"coverage {res}^2 pixels differing", n, TOL["cover"], n <= TOL["cover"])
        e = _rel(g1, g0)
        add(f"grad (t, omega) {res}^2 rel diff", e, TOL["grad"], e <= TOL["grad"])
        if res == 256:
            for dev, rast in (("cpu", r0), (device, r1)):
                tf, tb = timing(rast, views)
                rows.append({"check": f"time 256^2 {dev}", "value": f"fwd {tf:.2f} ms, "
                             f"fwd+bwd {tb:.2f} ms", "tolerance": "-", "pass": True})
    A_cpu, _, g_cpu = soft_case(v, f, 128, "cpu", "float64")[:3]
    A_c, _, g_c = soft_case(v, f, 128, device, "float64", "custom", "logsum")[:3]
    d = float(np.abs(A_c - A_cpu).max())
    add(f"float64 A 128^2 {device} vs cpu max |diff|", d, TOL["A64"], d <= TOL["A64"])
    e = _rel(g_c, g_cpu)
    add(f"float64 grad 128^2 {device} vs cpu", e, TOL["grad64dev"], e <= TOL["grad64dev"])
    g_g = soft_case(v, f, 128, device, "float64", "generated")[2]
    e = _rel(g_c, g_g)
    add("float64 custom vs generated adjoint", e, TOL["grad64"], e <= TOL["grad64"])
    for row in reference_checks(v, f, device):
        add(*row)
    A_l, _, g_l = soft_case(v, f, 128, "cpu", "float64", accumulate="logsum")[:3]
    d, e = float(np.abs(A_l - A_cpu).max()), _rel(g_l, g_cpu)
    add("float64 cpu logsum vs product: A", d, TOL["A64"], d <= TOL["A64"])
    add("float64 cpu logsum vs product: grad", e, TOL["grad64dev"], e <= TOL["grad64dev"])

    K = br.framed_view(v, f, 256)
    mesh = MeshBatch.pack([(v, f), (v, f)])
    Rs = [br.POSE_R, euler_to_matrix([0.1, 1.0, np.pi])]
    ts = [br.POSE_T, br.POSE_T + [0.8, 0.0, 3.0]]
    h0 = hard_rasterize(mesh, Rs, ts, ViewSet([K]))
    h1 = hard_rasterize(mesh, Rs, ts, ViewSet([K]), device=device)
    fin = np.isfinite(h0.depth[0])
    same = bool(np.array_equal(np.isfinite(h1.depth[0]), fin))
    dz = float(np.abs(h1.depth[0][fin] - h0.depth[0][fin]).max()) if same else float("inf")
    add("hard depth max rel diff", dz / float(np.median(h0.depth[0][fin])), TOL["depth"],
        same and dz / float(np.median(h0.depth[0][fin])) <= TOL["depth"])
    agree = float((h1.instance[0] == h0.instance[0]).mean())
    add("hard instance ids agreeing", agree, TOL["inst"], agree >= TOL["inst"])
    return rows, ok


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    kernels.init()  # (not wp.init(): kernels.init sets the kernel cache folder first)
    if args.device != "cpu" and not wp.is_cuda_available():
        print(f"no {args.device} device here: nothing checked")
        return 0
    t0 = time.perf_counter()
    rows, ok = run(args.device)
    lines = [f"# Warp kernels on {args.device} vs the CPU", "",
             "| check | value | tolerance | pass |", "|---|---|---|---|"]
    for r in rows:
        val = r["value"] if isinstance(r["value"], str) else f"{r['value']:.3g}"
        lines.append(f"| {r['check']} | {val} | {r['tolerance']} | "
                     f"{'PASS' if r['pass'] else 'FAIL'} |")
    lines.append("")
    lines.append(f"Device: {wp.get_device(args.device)}; run {time.perf_counter() - t0:.0f} s.")
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    name = f"check_{args.device.replace(':', '')}"
    atomic_write_text(args.out / f"{name}.md", text)
    atomic_write_text(args.out / f"{name}.json", json.dumps({"rows": rows, "ok": ok}, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
