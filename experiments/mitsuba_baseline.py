"""An external CPU differentiable renderer on the rasteriser benchmark's car and view: Mitsuba 3
(Dr.Jit's LLVM backend, projective sampling for the silhouette's visibility gradient).

Optional: the package's ``bench`` extra (``pip install -e '.[bench]'``, i.e.
``mitsuba==3.5.*``; 3.5.x runs with the system's LLVM 15; not a dependency of the package).
``experiments/bench_raster.py`` adds its row when mitsuba imports and says so when it does
not; ``python experiments/mitsuba_baseline.py`` runs it alone at 256^2 and prints the row.

What it does, for the same car, pose, window and target as the Warp rows: the car is an area
emitter of radiance 1 and nothing else is in the scene, so the rendered image (box pixel
filter, ``--spp`` samples per pixel) is the car's silhouette coverage; the loss is the soft
IoU's negative against the bench's target mask, ``-sum(A M) / sum(A + M - A M)``, and one
forward + backward gives dL/dt through the ``direct_projective`` integrator (its projective
sampling estimates the boundary term; no indirect light, so ``sppi`` 0). The window's
intrinsics become a centred pinhole of focal fx by a linear map of the camera-frame vertices,
``X' = X + (cx - W / 2) Z / fx``, ``Y' = (fy / fx) Y + (cy - H / 2) Z / fx`` (so dL/dt flows
through it). Reported: the median fwd + bwd ms over ``reps`` calls after a warm-up (one
thread), the IoU of Mitsuba's silhouette (> 0.5) with the hard mask, and the cosine of its
dL/dt with the Warp rasteriser's (a different function: the soft IoU at sigma 0.5 px^2) and
with a central difference of the hard silhouette's IoU (what Mitsuba differentiates).

Poses: v_cam = R v + t, t metres, OpenCV camera frame (x right, y down, z forward).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

VERSION_HINT = 'pip install "mitsuba==3.5.*"'


def available() -> str | None:
    """mitsuba's version when it imports with its LLVM variant, else None."""
    try:
        import mitsuba as mi

        mi.set_variant("llvm_ad_rgb")
    except Exception:  # noqa: BLE001 - absent, or no LLVM: the row is skipped
        return None
    return str(mi.__version__)


def _write_ply(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    head = (f"ply\nformat ascii 1.0\nelement vertex {len(v)}\nproperty float x\n"
            f"property float y\nproperty float z\nelement face {len(f)}\n"
            "property list uchar int vertex_indices\nend_header\n")
    body = "\n".join(f"{a:.9g} {b:.9g} {c:.9g}" for a, b, c in v)
    faces = "\n".join(f"3 {a} {b} {c}" for a, b, c in f)
    path.write_text(head + body + "\n" + faces + "\n")


def run(v: np.ndarray, f: np.ndarray, R: np.ndarray, t: np.ndarray, K: Any,
        mask: np.ndarray, reps: int = 5, spp: int = 1, threads: int = 1) -> dict[str, Any]:
    """Mitsuba's fwd + bwd of -IoU for vertices v (N, 3) m, faces f (M, 3), pose R, t (m), the
    window K (:class:`nmr6d.geometry.Intrinsics`) and the target mask (H, W) 0/1.
    Returns ms (median), the silhouette (H, W) and dL/dt (3,) per metre."""
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    dr.set_thread_count(threads)
    W, H = K.width, K.height
    with tempfile.TemporaryDirectory() as tmp:
        ply = Path(tmp) / "car.ply"
        _write_ply(ply, v, f)
        scene = mi.load_dict({
            "type": "scene",
            # spp continuous and primary-boundary samples a pixel, no indirect ones
            # (passing spp=0 to render keeps these counts)
            "integrator": {"type": "direct_projective", "sppc": spp, "sppp": spp, "sppi": 0},
            "sensor": {
                "type": "perspective", "fov_axis": "x",
                "fov": float(np.degrees(2 * np.arctan(W / (2 * K.fx)))),
                "to_world": mi.ScalarTransform4f.look_at(origin=[0, 0, 0], target=[0, 0, 1],
                                                         up=[0, -1, 0]),
                "film": {"type": "hdrfilm", "width": W, "height": H,
                         "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                "sampler": {"type": "independent", "sample_count": spp},
            },
            "car": {"type": "ply", "filename": str(ply), "face_normals": True,
                    "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}},
        })
    params = mi.traverse(scene)
    key = "car.vertex_positions"
    vc = mi.Point3f(*[mi.Float(np.ascontiguousarray((v @ R.T)[:, k], np.float32))
                      for k in range(3)])
    M = mi.TensorXf(np.ascontiguousarray(mask, np.float32))
    sx, sy, ay = (K.cx - W / 2) / K.fx, (K.cy - H / 2) / K.fx, K.fy / K.fx

    def call(seed: int):
        tt = mi.Point3f(*[mi.Float(float(x)) for x in t])
        dr.enable_grad(tt)
        p = vc + tt
        params[key] = dr.ravel(mi.Point3f(p.x + sx * p.z, ay * p.y + sy * p.z, p.z))
        params.update()
        img = mi.render(scene, params, spp=0, seed=seed)
        A = img[:, :, 0]
        inter = dr.sum(dr.ravel(A * M))
        union = dr.sum(dr.ravel(A + M - A * M))
        loss = -inter / union
        dr.backward(loss)
        g = dr.grad(tt)
        return np.array(A, np.float64), np.array([g.x[0], g.y[0], g.z[0]], np.float64)

    A, g = call(0)  # warm-up: the kernels are traced and compiled here
    ts = []
    for k in range(reps):
        t0 = time.perf_counter()
        A, g = call(k + 1)
        ts.append(time.perf_counter() - t0)
    return {"fwd_bwd_ms": 1e3 * float(np.median(ts)), "alpha": A, "grad_t": g,
            "reps": reps, "spp": spp}


def compare(v, f, K, reps: int = 5, spp: int = 1) -> dict[str, Any]:
    """:func:`run` on the bench pose and target; with the IoU of the silhouettes and the
    cosine of the gradients against the Warp rasteriser's (one thread)."""
    from nmr6d import reference as ref
    from nmr6d.render import MeshBatch, RasterSettings, SoftRasterizer, ViewSet, hard_rasterize
    from nmr6d.render import bench as br

    views = ViewSet([K])
    mesh = MeshBatch.pack([(v, f)])
    mask = br.target_mask(mesh, views).reshape(K.height, K.width)
    out = run(v, f, br.POSE_R, br.POSE_T, K, mask, reps, spp)
    hard = hard_rasterize(mesh, [br.POSE_R], [br.POSE_T], views).instance[0] >= 0
    sil = out["alpha"] > 0.5
    rast = SoftRasterizer(mesh, RasterSettings(sigma=br.SIGMA, eps=br.EPS, threads=1))
    A = rast.forward([br.POSE_R], None, [br.POSE_T], views).alpha.numpy().astype(np.float64)
    g = -ref.soft_iou_ref_grad(A.reshape(K.height, K.width), mask).ravel()
    ours = rast.backward(rast.forward([br.POSE_R], None, [br.POSE_T], views), g).t.numpy()[0]
    ours = np.asarray(ours, np.float64)
    # Mitsuba differentiates the anti-aliased hard silhouette's IoU, a function other than
    # the soft one: its gradient is checked against that IoU's central difference (our hard
    # rasteriser, +-1 cm), and compared with ours
    m = mask.ravel()

    def hard_loss(t: np.ndarray) -> float:
        a = (hard_rasterize(mesh, [br.POSE_R], [t], views).instance[0] >= 0).ravel()
        return -float((a * m).sum() / (a + m - a * m).sum())

    h = 0.01
    fd = np.array([(hard_loss(br.POSE_T + e) - hard_loss(br.POSE_T - e)) / (2 * h)
                   for e in np.eye(3) * h])
    gm = out["grad_t"]

    def cos(a: np.ndarray, b: np.ndarray) -> float:
        return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-300))

    return {"fwd_bwd_ms": out["fwd_bwd_ms"], "reps": reps, "spp": spp,
            "iou_vs_hard": float((sil & hard).sum() / max((sil | hard).sum(), 1)),
            "grad_cosine_vs_warp": cos(gm, ours), "grad_cosine_vs_hard_fd": cos(gm, fd),
            "grad_t": gm.tolist(), "grad_t_warp": ours.tolist(), "hard_fd": fd.tolist()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--spp", type=int, default=1)
    ap.add_argument("--out", default=None, help="also save the result (JSON) here")
    args = ap.parse_args(argv)
    version = available()
    if version is None:
        print(f"mitsuba is not installed (or has no LLVM variant): {VERSION_HINT}")
        return 0
    from nmr6d.corpus import generate_model
    from nmr6d.render import bench as br

    m = generate_model(20)
    v, f = m.pose_vertices(), m.faces
    import os

    load0 = os.getloadavg()
    r = compare(v, f, br.framed_view(v, f, args.res), args.reps, args.spp)
    text = json.dumps({"mitsuba": version, "res": args.res, "load_before": load0,
                       "load_after": os.getloadavg(), **r}, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
