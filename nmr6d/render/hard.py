"""Hard z-buffer render of many instances at once (cars occlude each other): depth, face and
instance per pixel (:mod:`kernels.hard` for the coverage and depth rules). Not
differentiable: it gives masks, the native-resolution IoU and occlusion."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

import kernels
from kernels import hard as khard
from kernels import project as kproject
from kernels.common import view_layout

from .batch import MeshBatch, ViewSet, check_finite, check_inst_view, check_poses, check_views
from .launch import run_bands
from .settings import DTYPES, NP_DTYPES


@dataclass
class HardRaster:
    """Hard z-buffer output per view: depth (h, w) metres (inf where empty), face (h, w) int32
    (global face index into the MeshBatch, -1 empty), instance (h, w) int32 (-1 empty)."""

    depth: list[np.ndarray]
    face: list[np.ndarray]
    instance: list[np.ndarray]


def _setup(mesh: MeshBatch, R, t, views: ViewSet, inst_view, znear: float, dtype: str,
           device: str):
    """Checks, then (scalar, np dtype, kernels, device, device mesh, inst_view) of a call."""
    kernels.init()
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    if not (math.isfinite(znear) and znear > 0):
        raise ValueError(f"znear must be positive (metres), got {znear!r}")
    B = mesh.n_instances
    check_finite("meshes vertices", mesh.vertices, dtype)
    R, _, t = check_poses(B, R, None, t, dtype, rname="R")
    iv = check_inst_view(B, inst_view, views)
    check_views(views, dtype)
    sc, npd = DTYPES[dtype], NP_DTYPES[dtype]
    d = wp.get_device(device)
    kernels.load(d)  # before any thread launches (see kernels.load)
    return R, t, iv, sc, npd, d


def _project(mesh: MeshBatch, R, t, views: ViewSet, iv, nb: int, sc, npd, d):
    """Vertices to pixels and depth ([nb, V] uv, [V] depth) and the face inputs of a pass."""
    kp = kproject.kernels(sc)
    dev = mesh.device_arrays(d, npd, kp.vec3)
    uv = wp.zeros((nb, len(mesh.vertices)), dtype=kp.vec2)
    depth = wp.zeros(len(mesh.vertices), dtype=sc)
    wp.launch(
        kp.project,
        dim=(nb, len(mesh.vertices)),
        inputs=[
            dev.verts,
            dev.vert_inst,
            wp.array(iv, dtype=wp.int32),
            wp.array(R.astype(npd), dtype=kp.mat33),
            wp.array(t.astype(npd), dtype=kp.vec3),
            wp.array(views.K.astype(npd), dtype=kp.vec4),
        ],
        outputs=[uv, depth],
        record_tape=False,
    )
    layout = view_layout(*(wp.array(a, dtype=wp.int32)
                           for a in (views.w, views.h, views.off, views.sat_off)))
    return dev, uv, depth, [dev.faces, wp.array(iv[mesh.face_inst], dtype=wp.int32), layout]


def hard_rasterize(
    mesh: MeshBatch,
    R,
    t,
    views: ViewSet,
    inst_view=None,
    *,
    znear: float = 0.1,
    area_eps: float = 1e-8,
    threads: int = 1,
    dtype: str = "float32",
    device: str = "cpu",
) -> HardRaster:
    """Z-buffer render of every instance of ``mesh`` at its pose (R (B, 3, 3), t (B, 3) metres,
    camera frame) into its view (``inst_view``, default all into view 0: cars occlude each
    other). See :mod:`kernels.hard` for the coverage and depth rules."""
    R, t, iv, sc, npd, d = _setup(mesh, R, t, views, inst_view, znear, dtype, device)
    kh = khard.kernels(sc)
    nb = int(threads)
    with wp.ScopedDevice(d):
        dev, uv, depth, geo = _project(mesh, R, t, views, iv, nb, sc, npd, d)
        zbuf = wp.full(views.n_pixels, value=np.inf, dtype=sc)
        fid = wp.full(views.n_pixels, value=khard.NO_FACE, dtype=wp.int32)
        for resolve in (0, 1):

            def one(k: int, resolve: int = resolve) -> None:
                wp.launch(
                    kh.zpass,
                    dim=len(mesh.faces),
                    inputs=[uv[k], depth, *geo, sc(znear), sc(area_eps), k, nb, resolve],
                    outputs=[zbuf, fid],
                    record_tape=False,
                )
                wp.synchronize_device(d)

            run_bands(nb, one)
        inst = wp.zeros(views.n_pixels, dtype=wp.int32)
        wp.launch(
            kh.finish,
            dim=views.n_pixels,
            inputs=[fid, dev.face_inst, zbuf],
            outputs=[inst],
            record_tape=False,
        )
    return HardRaster(
        views.split(zbuf.numpy().astype(np.float64)),
        views.split(fid.numpy()),
        views.split(inst.numpy()),
    )


def hard_cover(
    mesh: MeshBatch,
    R,
    t,
    views: ViewSet,
    inst_view=None,
    *,
    znear: float = 0.1,
    area_eps: float = 1e-8,
    threads: int = 1,
    dtype: str = "float32",
    device: str = "cpu",
) -> np.ndarray:
    """Coverage alone, flat [n_pixels] int32 (views packed as :class:`ViewSet` packs them): 1
    where a face of an instance rendered into the pixel's view covers it (the coverage rule of
    :func:`hard_rasterize`, one pass, no depth). Where each view shows one instance this equals
    ``hard_rasterize(...).instance == that instance``, at a fraction of its work. Poses and
    arguments as :func:`hard_rasterize`."""
    R, t, iv, sc, npd, d = _setup(mesh, R, t, views, inst_view, znear, dtype, device)
    kh = khard.kernels(sc)
    nb = int(threads)
    with wp.ScopedDevice(d):
        _, uv, depth, geo = _project(mesh, R, t, views, iv, nb, sc, npd, d)
        covered = wp.zeros(views.n_pixels, dtype=wp.int32)

        def one(k: int) -> None:
            wp.launch(kh.cover, dim=len(mesh.faces),
                      inputs=[uv[k], depth, *geo, sc(znear), sc(area_eps), k, nb],
                      outputs=[covered], record_tape=False)
            wp.synchronize_device(d)

        run_bands(nb, one)
    return covered.numpy()
