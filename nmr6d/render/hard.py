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
from .launch import Launches, Uploads, run_bands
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


class HardCover:
    """Coverage alone (:func:`hard_cover`) of one :class:`MeshBatch`, called again and again
    (the depth search's poses, the final check's): the mesh is checked and uploaded once, the
    poses, intrinsics and view layout are refilled in place and the launches replayed
    (:class:`~.launch.Uploads`, :class:`~.launch.Launches`), as the soft rasteriser does."""

    def __init__(self, mesh: MeshBatch, *, znear: float = 0.1, area_eps: float = 1e-8,
                 threads: int = 1, dtype: str = "float32", device: str = "cpu"):
        kernels.init()
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
        if not (math.isfinite(znear) and znear > 0):
            raise ValueError(f"znear must be positive (metres), got {znear!r}")
        check_finite("meshes vertices", mesh.vertices, dtype)
        self.mesh, self.dtype, self.nb = mesh, dtype, int(threads)
        self.sc, self.npd = DTYPES[dtype], NP_DTYPES[dtype]
        self.kp, self.kh = kproject.kernels(self.sc), khard.kernels(self.sc)
        self.device = d = wp.get_device(device)
        kernels.load(d)  # before any thread launches (see kernels.load)
        self.geo = mesh.device_arrays(d, self.npd, self.kp.vec3)
        nv = len(mesh.vertices)
        self.uv = wp.zeros((self.nb, nv), dtype=self.kp.vec2, device=d)
        self.uv_k = [self.uv[k] for k in range(self.nb)]
        self.depth = wp.zeros(nv, dtype=self.sc, device=d)
        self.znear, self.area_eps = self.sc(znear), self.sc(area_eps)
        self._up = Uploads(d, self.npd)
        self._launch = Launches(d)
        self._layout_key = None
        self._inst_view = None
        self.covered = None

    def __call__(self, R, t, views: ViewSet, inst_view=None) -> np.ndarray:
        """Flat [n_pixels] int32 coverage of every instance at (R (B, 3, 3), t (B, 3) metres,
        camera frame) in its view (``inst_view``, default view 0); a new array each call."""
        mesh, up, kp, d = self.mesh, self._up, self.kp, self.device
        R, _, t = check_poses(mesh.n_instances, R, None, t, self.dtype, rname="R")
        iv = check_inst_view(mesh.n_instances, inst_view, views)
        check_views(views, self.dtype)
        key = np.concatenate([views.w, views.h, views.off, views.sat_off])
        if self._layout_key is None or not np.array_equal(key, self._layout_key):
            self.layout = view_layout(*(
                up.buffer(name, a, wp.int32, np_dtype=np.int32)
                for name, a in (("w", views.w), ("h", views.h), ("off", views.off),
                                ("sat_off", views.sat_off))))
            self._layout_key = key
        if self._inst_view is None or not np.array_equal(iv, self._inst_view):
            self.iv = wp.array(iv, dtype=wp.int32, device=d)
            self.face_view = wp.array(iv[mesh.face_inst], dtype=wp.int32, device=d)
            self._inst_view = iv.copy()
        n = views.n_pixels
        if self.covered is None or self.covered.shape != (n,):
            self.covered = wp.zeros(n, dtype=wp.int32, device=d)
        else:
            self.covered.zero_()
        Rw = up.buffer("R", R, kp.mat33)
        tw = up.buffer("t", t, kp.vec3)
        Kw = up.buffer("K", views.K, kp.vec4)
        L, geo = self._launch, self.geo
        with wp.ScopedDevice(d):
            L("project", kp.project, (self.nb, len(mesh.vertices)),
              [geo.verts, geo.vert_inst, self.iv, Rw, tw, Kw], [self.uv, self.depth])
            face_in = [geo.faces, self.face_view, self.layout, self.znear, self.area_eps]
            cmds = [L.prepare(("cover", k), self.kh.cover, len(mesh.faces),
                              [self.uv_k[k], self.depth, *face_in, k, self.nb],
                              [self.covered]) for k in range(self.nb)]

            def one(k: int) -> None:
                cmds[k]()
                wp.synchronize_device(d)

            run_bands(self.nb, one)
        return self.covered.numpy().copy()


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
    arguments as :func:`hard_rasterize`; :class:`HardCover` for many calls on one mesh."""
    return HardCover(mesh, znear=znear, area_eps=area_eps, threads=threads, dtype=dtype,
                     device=device)(R, t, views, inst_view)
