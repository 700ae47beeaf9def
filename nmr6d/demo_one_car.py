"""``nmr6d demo --one-car``: refine one car's translation on built-in data (no download).

A corpus car at a realistic Kaggle pose is rendered with the hard z-buffer into the
quarter-scale Kaggle frame; its silhouette is the target mask. The translation is perturbed the
way a regressor errs (depth by ``--z-error``, about 10%, plus a lateral offset) and refined by
gradient descent on -IoU through the Warp kernels (:func:`nmr6d.refine.refine_car`): once with
the paper's settings (plain SGD, lr 0.05, 20 iterations) and once with our rprop optimiser
(sign-based steps in image-aligned units). The demo prints the hard IoU and the translation
error before and after each, and writes an overlay PNG: the target mask in grey, the start
pose's outline in red, the paper-SGD result in yellow and the rprop result in green.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .fsutil import atomic_write_image
from .geometry import Intrinsics, euler_to_matrix
from .overlay import outline

# the optimisers compared (nmr6d.refine.types.OPTIMIZERS; the refiner, Warp and the meshes load
# when there is work, so ``nmr6d demo --help`` stays light)
OPTIMIZERS = ("sgd", "rprop", "adam")


@dataclass
class DemoRun:
    """One optimiser's outcome: refined translation (3,) metres (camera frame), hard IoU,
    iterations taken and wall time."""

    optimizer: str
    t: np.ndarray
    iou: float
    iterations: int
    seconds: float


@dataclass
class DemoResult:
    """What the demo found: true and start translations (3,) metres, the start's hard IoU and
    one :class:`DemoRun` per optimiser."""

    t_true: np.ndarray
    t_start: np.ndarray
    iou_start: float
    runs: list[DemoRun]
    overlay: Path | None


def render_mask(vertices: np.ndarray, faces: np.ndarray, R: np.ndarray, t: np.ndarray,
                K: Intrinsics) -> np.ndarray:
    """Hard silhouette (K.height, K.width) bool of one car at (R, t), t in metres."""
    from .render import MeshBatch, ViewSet, hard_rasterize

    out = hard_rasterize(MeshBatch.pack([(vertices, faces)]), [R], [t], ViewSet([K]))
    return out.instance[0] >= 0


OUTLINE_BGR = [(40, 40, 255), (40, 220, 240), (60, 220, 60)]  # red, yellow, green


def write_overlay(path: Path, target: np.ndarray, outlines: list[np.ndarray],
                  margin: int = 20) -> Path:
    """PNG crop around the car: target mask grey, then each mask's outline in OUTLINE_BGR order
    (start red, paper SGD yellow, rprop green). Written atomically (temporary file, rename)."""
    img = np.full(target.shape + (3,), 30, np.uint8)
    img[target] = (150, 150, 150)
    union = target.copy()
    for m, colour in zip(outlines, OUTLINE_BGR, strict=False):
        img[outline(m, 0)] = colour
        union |= m
    ys, xs = np.nonzero(union)
    if len(ys):
        y0, y1 = max(ys.min() - margin, 0), min(ys.max() + margin + 1, target.shape[0])
        x0, x1 = max(xs.min() - margin, 0), min(xs.max() + margin + 1, target.shape[1])
        img = img[y0:y1, x0:x1]
    scale = max(1, int(400 / max(img.shape[:2])))
    img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    return atomic_write_image(path, img)


def run_demo(model_id: int = 20, seed: int = 0, z_error: float = 0.10, lateral: float = 0.3,
             scale: float = 0.25, optimizers: tuple[str, ...] = ("sgd", "rprop"),
             iterations: int = 20, out: Path | None = Path("demo_out")) -> DemoResult:
    """Run the demo; see the module docstring. ``z_error`` is relative, ``lateral`` in metres."""
    from .corpus import builtin_corpus
    from .refine import CarInput, RefineConfig, ours_settings, refine_car

    corpus = builtin_corpus()
    if model_id not in corpus:
        raise ValueError(f"--model must be a corpus id 0..78, got {model_id}")
    car = corpus[model_id]
    v, f = car.pose_vertices(), car.faces
    rng = np.random.default_rng(seed)
    K = Intrinsics.kaggle(scale)
    z = 16.0
    t_true = np.array([1.5, 1.5 + 0.17 * z - 0.8, z])  # on the road, which tilts with the camera
    R = euler_to_matrix([0.16, 0.35, np.pi - 0.02])  # tilt, heading, c near pi
    target = render_mask(v, f, R, t_true, K)
    sign = rng.choice([-1.0, 1.0], size=2)
    t_start = t_true + np.array([sign[0] * lateral, 0.0, sign[1] * z_error * z])
    runs, iou_start = [], 0.0
    for name in optimizers:
        cfg = RefineConfig(optimizer=name, iterations=iterations, **ours_settings(name))
        t0 = time.perf_counter()
        res = refine_car(CarInput(v, f, R, t_start, target, model_id=model_id), K, cfg)
        runs.append(DemoRun(name, res.t, res.iou_best, res.iterations, time.perf_counter() - t0))
        iou_start = res.iou_start
    overlay = None
    if out is not None:
        masks = [render_mask(v, f, R, t, K) for t in [t_start] + [r.t for r in runs]]
        overlay = write_overlay(Path(out) / "demo_overlay.png", target, masks)
    return DemoResult(t_true, t_start, iou_start, runs, overlay)


def _report(r: DemoResult) -> str:
    def err(t: np.ndarray) -> str:
        d = t - r.t_true
        return (f"|dt| {np.linalg.norm(d):.3f} m (x {d[0]:+.3f}, y {d[1]:+.3f}, z {d[2]:+.3f}), "
                f"relative {np.linalg.norm(d) / np.linalg.norm(r.t_true):.4f}")

    lines = [
        f"true t      = {np.array2string(r.t_true, precision=3)} m (camera frame)",
        f"start       : hard IoU {r.iou_start:.4f}  {err(r.t_start)}",
    ]
    for run in r.runs:
        lines.append(f"{run.optimizer:<5} ({run.iterations:2d} it): hard IoU {run.iou:.4f}  "
                     f"{err(run.t)}  [{run.seconds * 1e3:.0f} ms]")
    if r.overlay is not None:
        lines.append(f"overlay     : {r.overlay} (grey target, red start, yellow sgd, "
                     "green rprop)")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The one-car demo's options (on ``nmr6d demo``)."""
    from .cliargs import finite_float, float_in, int_in, positive_int

    p.add_argument("--model", type=int_in(0, 78), default=20,
                   help="--one-car: corpus model id (0-78)")
    p.add_argument("--z-error", type=float_in(-0.5, 0.5), default=0.10,
                   help="--one-car: relative depth error, -0.5 to 0.5")
    p.add_argument("--lateral", type=finite_float, default=0.3,
                   help="--one-car: lateral error, metres")
    p.add_argument("--optimizers", nargs="+", choices=OPTIMIZERS, default=["sgd", "rprop"],
                   help="--one-car: optimisers to compare")
    p.add_argument("--iterations", type=positive_int, default=20,
                   help="--one-car: NMR iterations")


def main(args: argparse.Namespace) -> int:
    """Run the one-car demo on parsed ``nmr6d demo --one-car`` arguments."""
    r = run_demo(args.model, args.seed if args.seed is not None else 0, args.z_error,
                 args.lateral,
                 optimizers=tuple(args.optimizers), iterations=args.iterations, out=args.out)
    print(_report(r))
    return 0
