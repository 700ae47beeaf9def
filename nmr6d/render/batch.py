"""What a render call takes in, packed and checked: meshes, views, poses, masks.

* :class:`MeshBatch` packs B instance meshes: vertices [V, 3] metres in each model's pose frame
  (Kaggle meshes after :func:`nmr6d.geometry.stored_to_pose_frame`), faces [F, 3] zero-based.
* :class:`ViewSet` holds views (images or ROI windows), each with its
  :class:`~nmr6d.geometry.Intrinsics`; per-pixel buffers are flat, view after view
  ([n_pixels] = sum of h * w), and :meth:`ViewSet.split` gives [h, w] images.
* Poses: base rotation R0 [B, 3, 3], rotation parameter omega [B, 3] radians (a left so(3)
  increment, R = so3_exp(omega) @ R0), translation t [B, 3] metres, camera frame (OpenCV: x
  right, y down, z forward); ``inst_view`` [B] says which view each instance renders into.

Every check raises a ValueError naming the argument, before any launch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import warp as wp

from ..geometry import Intrinsics
from .settings import NP_DTYPES

_INT32_MAX = (1 << 31) - 1
# |R R^T - I| above this is not a rotation (a pose file's rounding stays far below it)
_ROT_TOL = 1e-3


def check_finite(name: str, a: np.ndarray, dtype: str = "float64") -> None:
    """ValueError naming ``name`` when ``a`` holds NaN or inf, or a value that overflows
    ``dtype`` (float64 input to a float32 rasteriser: 1e39 would become inf there)."""
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise ValueError(f"{name} holds a non-finite value (NaN or inf) at index {tuple(bad)}")
    big = float(np.finfo(NP_DTYPES[dtype]).max)
    if a.size and float(np.abs(a).max()) > big:
        bad = np.argwhere(np.abs(a) > big)[0]
        raise ValueError(
            f"{name} holds {a[tuple(bad)]!r} at index {tuple(bad)}, beyond {dtype}'s range "
            f"(|x| <= {big:.3g}): rescale it or use dtype='float64'"
        )


@dataclass
class MeshBatch:
    """B meshes packed for one launch. vertices (V, 3) metres (pose frame), faces (F, 3) int32
    global vertex indices, vert_inst (V,) and face_inst (F,) the instance of each."""

    vertices: np.ndarray
    faces: np.ndarray
    vert_inst: np.ndarray
    face_inst: np.ndarray
    n_instances: int
    face_offsets: np.ndarray = field(repr=False, default=None)
    _device: dict = field(repr=False, default_factory=dict, compare=False)

    def device_arrays(self, device, np_dtype, vec3) -> SimpleNamespace:
        """The mesh on a Warp device (vertices as ``vec3`` of ``np_dtype``, faces, vert_inst,
        face_inst), uploaded once per (device, dtype) and reused: renderers called per step or
        per depth-search factor would otherwise copy the mesh every call. The arrays are
        read-only by convention (the kernels never write them)."""
        key = (str(device), np.dtype(np_dtype).name)
        if key not in self._device:
            with wp.ScopedDevice(device):
                self._device[key] = SimpleNamespace(
                    verts=wp.array(self.vertices.astype(np_dtype), dtype=vec3),
                    faces=wp.array(self.faces, dtype=wp.vec3i),
                    vert_inst=wp.array(self.vert_inst, dtype=wp.int32),
                    face_inst=wp.array(self.face_inst, dtype=wp.int32),
                )
        return self._device[key]

    @staticmethod
    def pack(meshes: list[tuple[np.ndarray, np.ndarray]]) -> MeshBatch:
        """Pack [(vertices (Ni, 3), faces (Mi, 3) zero-based), ...], validating each mesh."""
        if len(meshes) == 0:
            raise ValueError("meshes: need at least one mesh")
        vs, fs, vi, fi, foff = [], [], [], [], [0]
        base = 0
        for b, (v, f) in enumerate(meshes):
            v = np.asarray(v, dtype=np.float64)
            f = np.asarray(f)
            if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
                raise ValueError(
                    f"meshes[{b}].vertices must be a non-empty (N, 3) array, got shape {v.shape}"
                )
            if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
                raise ValueError(
                    f"meshes[{b}].faces must be a non-empty (M, 3) array, got shape {f.shape}"
                )
            if not np.issubdtype(f.dtype, np.integer):
                raise ValueError(f"meshes[{b}].faces must be integers, got {f.dtype}")
            check_finite(f"meshes[{b}].vertices", v)
            if f.min() < 0 or f.max() >= len(v):
                row = int(np.argwhere((f < 0) | (f >= len(v)))[0][0])
                raise ValueError(
                    f"meshes[{b}].faces row {row} = {f[row].tolist()} is out of range "
                    f"0..{len(v) - 1}"
                )
            vs.append(v)
            fs.append(f.astype(np.int64) + base)
            vi.append(np.full(len(v), b, np.int32))
            fi.append(np.full(len(f), b, np.int32))
            foff.append(foff[-1] + len(f))
            base += len(v)
        return MeshBatch(
            np.concatenate(vs),
            np.concatenate(fs).astype(np.int32),
            np.concatenate(vi),
            np.concatenate(fi),
            len(meshes),
            np.asarray(foff, np.int64),
        )


@dataclass
class ViewSet:
    """Views (images or ROI windows), each with its intrinsics; pixels packed view after view."""

    intrinsics: list[Intrinsics]

    def __post_init__(self) -> None:
        if len(self.intrinsics) == 0:
            raise ValueError("views: need at least one view")
        total = total_sat = 0
        for k, K in enumerate(self.intrinsics):
            if not isinstance(K, Intrinsics):
                raise ValueError(f"views[{k}] must be an Intrinsics, got {type(K).__name__}")
            w, h = int(K.width), int(K.height)
            if not (0 < w <= _INT32_MAX and 0 < h <= _INT32_MAX):
                raise ValueError(f"views[{k}]: width and height must lie in 1..2^31-1, got "
                                 f"{w} x {h}")
            total += w * h
            total_sat += (w + 1) * (h + 1)
        # the kernels index pixels (and the summed-area tables) with int32
        if total_sat > _INT32_MAX:
            raise ValueError(f"views: {total} pixels in all ({total_sat} summed-area entries) "
                             "overflow the kernels' int32 pixel index (at most 2^31 - 1)")
        self.w = np.array([K.width for K in self.intrinsics], np.int32)
        self.h = np.array([K.height for K in self.intrinsics], np.int32)
        sizes = self.w.astype(np.int64) * self.h
        self.off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32)
        self.n_pixels = int(sizes.sum())
        self.K = np.stack([K.as_array() for K in self.intrinsics])
        self.sat_off = np.concatenate(
            [[0], np.cumsum((self.w.astype(np.int64) + 1) * (self.h + 1))[:-1]]
        ).astype(np.int32)
        self.n_sat = int(((self.w.astype(np.int64) + 1) * (self.h + 1)).sum())

    def __len__(self) -> int:
        return len(self.intrinsics)

    def pix_view(self) -> np.ndarray:
        """(n_pixels,) int32: the view of each packed pixel."""
        return np.repeat(np.arange(len(self), dtype=np.int32), self.w.astype(np.int64) * self.h)

    def split(self, flat: np.ndarray) -> list[np.ndarray]:
        """Flat per-pixel buffer (n_pixels, ...) -> list of (h, w, ...) images, one per view."""
        flat = np.asarray(flat)
        return [
            flat[o : o + h * w].reshape((h, w) + flat.shape[1:])
            for o, h, w in zip(self.off, self.h, self.w, strict=True)
        ]

    def pack(self, images: list[np.ndarray], name: str = "images") -> np.ndarray:
        """List of (h, w) images, one per view -> flat (n_pixels,) buffer."""
        if len(images) != len(self):
            raise ValueError(f"{name}: need {len(self)} images, got {len(images)}")
        out = []
        for k, im in enumerate(images):
            im = np.asarray(im)
            if im.shape[:2] != (self.h[k], self.w[k]):
                raise ValueError(
                    f"{name}[{k}] has shape {im.shape}, view {k} is {self.h[k]}x{self.w[k]} (h x w)"
                )
            out.append(im.reshape(-1))
        return np.concatenate(out)


def check_poses(B: int, R0, omega, t, dtype: str = "float64",
                 rname: str = "R0") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R0 [B, 3, 3], omega [B, 3] rad, t [B, 3] m) as float64, one per instance, finite in
    ``dtype`` and R0 a rotation (named ``rname`` in errors); omega None is zeros."""
    R0 = np.asarray(R0, dtype=np.float64).reshape(-1, 3, 3)
    omega = np.zeros((B, 3)) if omega is None else np.asarray(omega, np.float64).reshape(-1, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    for name, a in ((rname, R0), ("omega", omega), ("t", t)):
        if len(a) != B:
            raise ValueError(f"{name}: need one per instance ({B}), got {len(a)}")
        check_finite(name, a, dtype)
    check_rotations(rname, R0)
    return R0, omega, t


def check_rotations(name: str, R: np.ndarray) -> None:
    """ValueError naming ``name`` unless every R[b] is a rotation: orthonormal to
    ``_ROT_TOL`` with determinant +1 (a scaled or reflected matrix would render another
    shape with no error)."""
    err = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((err > _ROT_TOL) | (det <= 0))
    if len(bad):
        b = int(bad[0])
        raise ValueError(f"{name}[{b}] is not a rotation: |R R^T - I| = {err[b]:.3g} "
                         f"(tolerance {_ROT_TOL:g}), det = {det[b]:.6g}")


_K_FIELDS = ("fx", "fy", "cx", "cy")


def check_views(views: ViewSet, dtype: str) -> None:
    """ValueError naming the view and the field when an intrinsic is not finite in ``dtype``
    (fx = 1e39 is finite in float64 but inf in a float32 rasteriser: NaN gradients)."""
    big = float(np.finfo(NP_DTYPES[dtype]).max)
    if np.all(np.abs(views.K) <= big):  # (False for NaN and inf too)
        return
    for k, row in enumerate(views.K):
        for name, x in zip(_K_FIELDS, row, strict=True):
            if not (math.isfinite(x) and abs(x) <= big):
                raise ValueError(f"views[{k}].{name} = {float(x)!r} is beyond {dtype}'s range "
                                 f"(|x| <= {big:.3g}): rescale the view or use "
                                 "dtype='float64'")


def check_inst_view(B: int, inst_view, views: ViewSet) -> np.ndarray:
    iv = np.zeros(B, np.int32) if inst_view is None else np.asarray(inst_view).reshape(-1)
    if iv.dtype.kind not in "iu":  # a float index would be truncated silently
        raise ValueError(f"inst_view must hold integer view indices, got dtype {iv.dtype} "
                         f"({iv.tolist()})")
    if len(iv) != B or (B and (iv.min() < 0 or iv.max() >= len(views))):
        raise ValueError(
            f"inst_view must hold {B} view indices in 0..{len(views) - 1}, got {iv.tolist()}"
        )
    return iv.astype(np.int32)


def mask_values(name: str, a: np.ndarray, weight: bool = False) -> np.ndarray:
    """A target mask's values (or, with ``weight``, a per-pixel weight's) checked and made
    float: a mask may be bool, integers 0/1 or 0/255 (an 8-bit image: divided by 255), or floats
    in [0, 1] (soft); a weight floats or integers >= 0. Anything else is a ValueError naming
    ``name`` (a 0/255 mask taken as is would weigh the target 255 times)."""
    a = np.asarray(a)
    if a.dtype == np.bool_:
        return a.astype(np.float64)
    if a.dtype.kind not in "iuf":
        raise ValueError(f"{name}: need numbers or bools, got dtype {a.dtype}")
    if a.dtype.kind == "f":
        check_finite(name, a)
    if a.size == 0:
        return a.astype(np.float64)
    lo, hi = a.min(), a.max()
    if weight:
        if lo < 0:
            raise ValueError(f"{name}: weights must be >= 0, got a minimum of {lo!r}")
        return a
    if lo >= 0 and hi <= 1:
        return a
    if a.dtype.kind in "iu" and np.all((a == 0) | (a == 255)):
        return a / 255.0
    kind = "integers 0/1 or 0/255" if a.dtype.kind in "iu" else "floats in [0, 1]"
    raise ValueError(f"{name}: a mask must hold {kind} (or bools), got values {lo!r}..{hi!r}")
