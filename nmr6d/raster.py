"""Front end of the Warp rasterisers: packing, validation, launches, tapes and threads.

Shapes and conventions
----------------------
* A :class:`MeshBatch` packs B instance meshes: vertices (V, 3) metres in each model's pose frame
  (Kaggle meshes after :func:`nmr6d.geometry.stored_to_pose_frame`), faces (F, 3) zero-based.
* A pose per instance: base rotation ``R0`` (B, 3, 3), rotation parameter ``omega`` (B, 3) radians
  (a left so(3) increment, ``R = so3_exp(omega) @ R0``), translation ``t`` (B, 3) metres, camera
  frame (OpenCV: x right, y down, z forward).
* A :class:`ViewSet` holds one or more views (images or ROI windows) with their own
  :class:`~nmr6d.geometry.Intrinsics`; ``inst_view`` (B,) says which view each instance renders
  into. The soft silhouette of a view is a flat float buffer (sum of h * w over views); use
  :meth:`ViewSet.split` to get (h, w) images.

Gradients: ``wp.Tape`` objects order the backward (projection, then one tape per thread's
share of the faces, then the per-pixel pass; ``backward`` runs them in reverse), but on the
default path most of what they replay is hand-written: the scatter and alpha are forward-only
kernels whose adjoint is one hand-written Warp kernel (``scatter_rec_grad``, kernels/soft.py:
an envelope-theorem derivative over the per-pair records the forward stored, with alpha's
dA/dlogsum folded in), and the projection's adjoint is hand-written too (``project_grad``,
kernels/project.py); only the rotations' adjoint (and, in the "generated" and "plain"
variants, every kernel's) is Warp's generated one. The hand-written adjoints are recorded with
``tape.record_func`` and the tests hold them equal to Warp's generated adjoints (float64 to
1e-9) and to finite differences of the numpy reference (docs/rasteriser.md).

Buffers: per-pixel buffers grow (with slack) and are viewed at each call's size; the pose,
intrinsics, mask and weight arrays are refilled in place. So the arrays a call returns (``A``,
``t.grad``, ...) are overwritten by the next call (copy what you keep; the torch bridge asks for
a fresh ``A``).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass, field, replace
from types import SimpleNamespace

import numpy as np
import warp as wp

import kernels
from kernels import hard as khard
from kernels import iou as kiou
from kernels import project as kproject
from kernels import soft as ksoft

from .geometry import Intrinsics

_DTYPES = {"float32": wp.float32, "float64": wp.float64}
_NP = {"float32": np.float32, "float64": np.float64}
_INT32_MAX = (1 << 31) - 1
# |R R^T - I| above this is not a rotation (a pose file's rounding stays far below it)
_ROT_TOL = 1e-3
# per-pixel buffers larger than this (elements) shrink back when a call needs under a quarter
_SHRINK_MIN = 1 << 20  # (smaller ones are a few MB: not worth reallocating)


class RasterMemoryError(MemoryError, ValueError):
    """A call needs more buffer memory than ``RasterSettings.max_buffer_mb`` allows."""


def _finite(name: str, a: np.ndarray, dtype: str = "float64") -> None:
    """ValueError naming ``name`` when ``a`` holds NaN or inf, or a value that overflows
    ``dtype`` (float64 input to a float32 rasteriser: 1e39 would become inf there)."""
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise ValueError(f"{name} holds a non-finite value (NaN or inf) at index {tuple(bad)}")
    big = float(np.finfo(_NP[dtype]).max)
    if a.size and float(np.abs(a).max()) > big:
        bad = np.argwhere(np.abs(a) > big)[0]
        raise ValueError(
            f"{name} holds {a[tuple(bad)]!r} at index {tuple(bad)}, beyond {dtype}'s range "
            f"(|x| <= {big:.3g}): rescale it or use dtype='float64'"
        )


@dataclass(frozen=True)
class RasterSettings:
    """Soft-rasteriser settings.

    sigma: sharpness in px^2 (D = sigmoid(+-d^2 / sigma)); eps: cut-off, outside pairs with
    D < eps are dropped and pixels with 1 - A < eps are saturated; znear: metres, faces with a
    vertex at depth <= znear are dropped; area_eps: px^2, faces with a smaller doubled screen
    area are dropped; threads: shares of the faces rasterised concurrently; interior_skip: the
    deep-interior skip: saturated pixels (1 - A < eps) get A = 1 and no gradient, and the
    forward stops adding to a pixel once its partial product shows it saturated; skip_radius
    (px): when > 0, a forward-only bound pass over the pairs within this radius also finds
    saturated pixels before the soft pass, which skips them (off by default: on the small
    faces of real car meshes it costs more than it saves, see experiments/bench_raster.py);
    kernel: "custom" (row spans in 8-pixel lane groups, the partial-product skip, and an adjoint
    over the per-pair records the forward stored: no pair is recomputed), "generated" (row
    spans one pixel at a time, Warp's generated adjoint, which replays every iteration) or
    "plain" (every pixel of each face's grown box, the plain formula, generated adjoint: the
    baseline the others are
    measured against); accumulate (the "custom" kernel): how a pixel's factors are gathered,
    "product" (a plain read-modify-write of the transmittance, exact in a serial launch: the
    CPU's fast path), "logsum" (an atomic add of log(1 - D), correct in a parallel launch:
    CUDA's) or "auto" (product on the CPU, logsum elsewhere); dtype: "float32" or "float64";
    device: Warp device ("cpu", "cuda"); max_buffer_mb: the most memory (MiB) one
    rasteriser's per-call buffers (pixel buffers and the pair records) may take: a call that
    needs more raises :class:`RasterMemoryError` naming this setting before it allocates.
    """

    sigma: float = 0.5
    eps: float = 1e-4
    znear: float = 0.1
    area_eps: float = 1e-8
    threads: int = 1
    interior_skip: bool = True
    skip_radius: float = 0.0
    kernel: str = "custom"
    dtype: str = "float32"
    device: str = "cpu"
    accumulate: str = "auto"
    max_buffer_mb: float = 4096.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"sigma must be positive and finite (px^2), got {self.sigma!r}")
        if self.dtype not in _DTYPES:
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        # the kernels take sigma, 1 / sigma and r2 in their dtype: none may round to 0 or inf
        npd = _NP[self.dtype]
        with np.errstate(over="ignore", divide="ignore", under="ignore"):
            sig = npd(self.sigma)
            inv, r2 = npd(1.0) / sig, npd(self.sigma * math.log(1e30))  # eps >= 1e-30
        if not (sig > 0 and np.isfinite(inv) and np.isfinite(r2)):
            raise ValueError(
                f"sigma = {self.sigma!r} px^2 is out of {self.dtype}'s range: 1 / sigma or the "
                "cut-off radius would be 0 or inf"
            )
        # (below 1e-30 float32 has no room: the default forward caps x = d^2 / sigma at 80)
        if not (1e-30 <= self.eps < 0.5):
            raise ValueError(f"eps (cut-off) must lie in [1e-30, 0.5), got {self.eps!r}")
        if not (math.isfinite(self.znear) and self.znear > 0):
            raise ValueError(f"znear must be positive (metres), got {self.znear!r}")
        if not (math.isfinite(self.skip_radius) and self.skip_radius >= 0):
            raise ValueError(f"skip_radius must be >= 0 (px), got {self.skip_radius!r}")
        if not (self.area_eps >= 0):
            raise ValueError(f"area_eps must be >= 0, got {self.area_eps!r}")
        if int(self.threads) < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads!r}")
        if self.kernel not in ("custom", "generated", "plain"):
            raise ValueError(
                f"kernel must be 'custom', 'generated' or 'plain', got {self.kernel!r}"
            )
        if self.accumulate not in ("auto", *ksoft.ACCUMULATE):
            raise ValueError(
                f"accumulate must be 'auto', 'product' or 'logsum', got {self.accumulate!r}"
            )
        if self.accumulate == "product" and not str(self.device).startswith("cpu"):
            raise ValueError(
                f"accumulate='product' is exact only in a serial (CPU) launch, got device "
                f"{self.device!r}: use 'logsum' or 'auto'"
            )
        if not (math.isfinite(self.max_buffer_mb) and self.max_buffer_mb > 0):
            raise ValueError(f"max_buffer_mb must be positive (MiB), got {self.max_buffer_mb!r}")

    def accumulation(self) -> str:
        """The accumulation the custom kernel uses on this device ("auto" resolved)."""
        if self.accumulate != "auto":
            return self.accumulate
        return "product" if str(self.device).startswith("cpu") else "logsum"

    @property
    def r2(self) -> float:
        """Squared cut-off radius (px^2): an outside pair beyond it has D < eps."""
        return self.sigma * math.log((1.0 - self.eps) / self.eps)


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
            _finite(f"meshes[{b}].vertices", v)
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


def _check_poses(B: int, R0, omega, t, dtype: str = "float64",
                 rname: str = "R0") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    R0 = np.asarray(R0, dtype=np.float64).reshape(-1, 3, 3)
    omega = np.zeros((B, 3)) if omega is None else np.asarray(omega, np.float64).reshape(-1, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    for name, a in ((rname, R0), ("omega", omega), ("t", t)):
        if len(a) != B:
            raise ValueError(f"{name}: need one per instance ({B}), got {len(a)}")
        _finite(name, a, dtype)
    _check_rotations(rname, R0)
    return R0, omega, t


def _check_rotations(name: str, R: np.ndarray) -> None:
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


def _check_inst_view(B: int, inst_view, views: ViewSet) -> np.ndarray:
    iv = np.zeros(B, np.int32) if inst_view is None else np.asarray(inst_view).reshape(-1)
    if iv.dtype.kind not in "iu":  # a float index would be truncated silently
        raise ValueError(f"inst_view must hold integer view indices, got dtype {iv.dtype} "
                         f"({iv.tolist()})")
    if len(iv) != B or (B and (iv.min() < 0 or iv.max() >= len(views))):
        raise ValueError(
            f"inst_view must hold {B} view indices in 0..{len(views) - 1}, got {iv.tolist()}"
        )
    return iv.astype(np.int32)


@dataclass(frozen=True)
class ForwardCall:
    """One :meth:`SoftRasterizer.forward` (``rast.call`` after it): its number and settings.
    The rasteriser's tapes and buffers hold this call's state until the next forward; a
    backward given it checks that they still do."""

    generation: int
    settings: RasterSettings
    requires_grad: bool


class _Pool:
    """Threads that each launch one share of the work; each flushes denormals to zero."""

    _lock = threading.Lock()
    _pools: dict[int, ThreadPoolExecutor] = {}

    @classmethod
    def get(cls, n: int) -> ThreadPoolExecutor:
        with cls._lock:
            if n not in cls._pools:
                cls._pools[n] = ThreadPoolExecutor(
                    n, thread_name_prefix="nmr6d-band", initializer=_flush_denormals
                )
            return cls._pools[n]


def _flush_denormals() -> None:
    try:
        import torch

        torch.set_flush_denormal(True)
    except Exception:  # noqa: BLE001 - an optimisation only
        pass


class _Launches:
    """Warp launches replayed from their packed parameters (``wp.launch(record_cmd=True)``).

    A refiner step makes a dozen launches whose arrays are mostly the same objects as the step
    before; packing every argument again costs more Python time than some of the kernels
    take. A launch site (``key``) keeps its recorded command while its kernel, dimensions and
    array arguments are the same objects (the entry holds them, so their ids stay theirs), and
    sets changed scalar arguments in place. ``adjoint=True`` launches Warp's generated adjoint
    (as ``wp.Tape.backward`` does for a recorded launch)."""

    def __init__(self, device):
        self.device = device
        self.cmds: dict = {}
        # per-site wall times in seconds while profiling (SoftRasterizer.launch_times)
        self.timing: dict[str, list[float]] | None = None
        # profiling the Python side: launches are prepared as usual but not run
        self.skip = False

    def __call__(self, key, kernel, dim, inputs: list, outputs: list, adj_inputs=None,
                 adj_outputs=None) -> None:
        self.prepare(key, kernel, dim, inputs, outputs, adj_inputs, adj_outputs)()

    def adjoint(self, key, kernel, dim, inputs: list, outputs: list) -> None:
        """Launch Warp's generated adjoint of a launch, with each array argument's gradient
        as its adjoint argument (as ``wp.Tape.backward`` does for a recorded launch)."""
        self(key, kernel, dim, inputs, outputs, _adjoints(inputs), _adjoints(outputs))

    def prepare(self, key, kernel, dim, inputs: list, outputs: list, adj_inputs=None,
                adj_outputs=None) -> Callable[[], None]:
        """The launch as a callable, its arguments set now: a band thread then only calls it
        (packing them there would wait for the GIL while another thread's Python runs)."""
        adjoint = adj_inputs is not None
        args = list(inputs) + list(outputs)
        adj = [] if not adjoint else list(adj_inputs) + list(adj_outputs)
        sig = (kernel, dim, tuple(id(a) if isinstance(a, wp.array) else None
                                  for a in args + adj))
        ent = self.cmds.get(key)
        if ent is None or ent[0] != sig:
            cmd = wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs,
                            adj_inputs=adj_inputs or [], adj_outputs=adj_outputs or [],
                            adjoint=adjoint, device=self.device, record_cmd=True,
                            record_tape=False)
            self.cmds[key] = ent = (sig, cmd, args + adj)
        else:
            cmd, old = ent[1], ent[2]
            for i, a in enumerate(args):
                if not isinstance(a, wp.array) and _value(a) != _value(old[i]):
                    cmd.set_param_at_index(i, a)
                    old[i] = a
        if self.skip:
            return _no_launch
        if self.timing is None:
            return cmd.launch
        timing = self.timing
        name = key if isinstance(key, str) else f"{key[0]}[{key[1]}]"

        def timed() -> None:
            t0 = time.perf_counter()
            cmd.launch()
            wp.synchronize_device(self.device)  # a GPU launch returns before the kernel ends
            timing.setdefault(name, []).append(time.perf_counter() - t0)

        return timed


def _no_launch() -> None:
    pass


def _value(a):
    """A kernel argument's value (Warp scalars wrap theirs)."""
    return getattr(a, "value", a)


def _adjoints(args: list) -> list:
    """The adjoint arguments ``wp.Tape.backward`` passes for ``args``: each array's gradient
    (None without one), None for the rest."""
    return [a.grad if isinstance(a, wp.array) else None for a in args]


def record(tape: wp.Tape, kernel, dim, inputs: list, outputs: list, device) -> None:
    """Launch ``kernel`` and record it on ``tape`` explicitly.

    ``with tape:`` uses one global active tape, so threads launching at once cannot each record
    on their own; recording by hand gives each band its own tape, whose backward can then run
    concurrently with the others'."""
    wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device, record_tape=False)
    tape.record_launch(kernel, dim, 0, inputs, outputs, device)


def run_bands(n: int, fn: Callable[[int], object]) -> None:
    """Run fn(k) for k in 0..n-1, concurrently when n > 1 (Warp releases the GIL during a
    launch): share 0 on the calling thread, the others on the pool. Returns when every share
    has ended, then re-raises the first exception a share raised (so no share is still
    writing when the caller sees an error)."""
    if n == 1:
        fn(0)
        return
    futures = [_Pool.get(n - 1).submit(fn, k) for k in range(1, n)]
    try:
        fn(0)
    finally:
        wait(futures)
    for fut in futures:
        fut.result()


class SoftRasterizer:
    """Differentiable soft silhouettes of a :class:`MeshBatch` (Warp kernels + tapes).

    Usage::

        rast = SoftRasterizer(MeshBatch.pack([(v, f)]), RasterSettings())
        A = rast.forward(R0, omega, t, ViewSet([K]))   # flat (n_pixels,) Warp array
        rast.backward(grad_A)                          # fills rast.t.grad, rast.omega.grad

    ``forward`` accepts numpy arrays, or Warp arrays of the right dtype for ``omega`` and ``t``
    (used as they are, zero-copy: the torch bridge passes DLPack views of torch tensors).
    ``backward`` belongs to the latest ``forward`` (it may run more than once: every gradient
    buffer is reset first); pass it that forward's ``rast.call`` to have a stale one raise.
    """

    def __init__(self, mesh: MeshBatch, settings: RasterSettings | None = None):
        kernels.init()
        self.mesh = mesh
        self.s = settings or RasterSettings()
        self.scalar = _DTYPES[self.s.dtype]
        self.np_dtype = _NP[self.s.dtype]
        self.kp = kproject.kernels(self.scalar)
        self.ks = ksoft.kernels(self.scalar)
        self.ki = kiou.kernels(self.scalar)
        self.device = wp.get_device(self.s.device)
        d = self.device
        self.nb = int(self.s.threads)
        self.accumulate = self.s.accumulation() if d.is_cpu else "logsum"
        if self.s.accumulate == "product" and not d.is_cpu:
            raise ValueError(f"accumulate='product' needs a CPU device, got {d}")
        _finite("meshes vertices", mesh.vertices, self.s.dtype)
        kernels.load(d)  # before any thread launches (see kernels.load)
        dev = mesh.device_arrays(d, self.np_dtype, self.kp.vec3)
        self.verts, self.faces, self.vert_inst = dev.verts, dev.faces, dev.vert_inst
        # retain_grad: keep dL/duv readable after the projection's adjoint (one write per
        # element, and every backward zeroes it first)
        self.uv = wp.zeros(
            (self.nb, len(mesh.vertices)),
            dtype=self.kp.vec2,
            device=d,
            requires_grad=True,
            retain_grad=True,
        )
        # per-share views, made once (indexing a Warp array builds a new array object)
        self.uv_k = [self.uv[k] for k in range(self.nb)]
        self.uv_grad_k = [self.uv.grad[k] for k in range(self.nb)]
        self.depth = wp.zeros(len(mesh.vertices), dtype=self.scalar, device=d)
        self._pix_cap = self._sat_cap = 0  # per-pixel buffer capacities (_ensure_pixels)
        self._pix_n = self._sat_n = -1
        self._generation = 0
        self.use_skip = wp.zeros(1, dtype=wp.int32, device=d)
        self.no_skip = wp.zeros(1, dtype=wp.int32, device=d)
        self.gtab = self.ks.make_gtab(d)
        # the instances' rotations so3_exp(omega) @ R0, formed per forward (kernels/project)
        self.R = wp.zeros(mesh.n_instances, dtype=self.kp.mat33, device=d, requires_grad=True)
        # vertices per thread of the projection's adjoint: a CPU thread sums a long run and adds
        # once; a GPU takes one vertex a thread (atomics are cheap there, parallelism is not)
        self._proj_chunk = 256 if d.is_cpu else 1
        # the custom forward's pair records (grown on demand) and each face's slots in them
        self.face_rec = wp.zeros(len(mesh.faces), dtype=wp.vec2i, device=d)
        # one int64 counter per share (a sum of box areas may pass 2^31), each on a cache line
        # of its own (8 int64 = 64 bytes apart): every face adds to its share's counter, and
        # counters sharing a line would bounce it between the cores
        self.rec_count = wp.zeros(self.nb * 8, dtype=wp.int64, device=d)
        self.rec_count_k = [self.rec_count[8 * k : 8 * k + 1] for k in range(self.nb)]
        # each face reserves its grown box's pixels (at least about (2 r + 1)^2, 28 at the
        # default sigma); 128 a face covers a car's faces in a 256 px window. The buffers are
        # allocated uninitialised, so the operating system commits only the pages written.
        self._rec_base_cap = 128 * (len(mesh.faces) // self.nb + 1)
        self._rec_cap = 0
        self._rec_shrink = 0  # a smaller record capacity to take at the next forward
        self._grow_records(self._rec_base_cap)
        self._sat_dirty = False  # sat / use_skip hold marks to clear
        self._layout = None  # the last uploaded view layout (_upload_views)
        self._inst_view_np = None
        self._bufs: dict[str, wp.array] = {}  # pose and intrinsics buffers (_buffer)
        self._launch = _Launches(d)
        self._np_views: dict[int, tuple[wp.array, np.ndarray]] = {}  # (_fill)
        self.iou = None  # soft IoU buffers, allocated by the first iou_forward

    @property
    def log_eps(self) -> float:
        """ln(eps) with the deep-interior skip (a pixel whose log-sum, or a partial sum of it,
        falls below it is saturated), else a value no log-sum reaches."""
        return math.log(self.s.eps) if self.s.interior_skip else -1.0e30

    @property
    def eps_sat(self) -> float:
        """The same level for a transmittance (the custom path): eps, or 0 without the skip."""
        return self.s.eps if self.s.interior_skip else 0.0

    def log_sum(self) -> np.ndarray:
        """The last forward's per-pixel log-sum, sum over faces of log(1 - D_f) (flat, float64;
        -inf where the custom path's product reached 0). Where the forward stopped adding to a
        saturated pixel this is its partial sum, already below ln(eps)."""
        if self.s.kernel != "custom":
            return self.logsum.numpy().astype(np.float64)
        with np.errstate(divide="ignore"):
            return np.log(self.trans.numpy().astype(np.float64))

    @property
    def _shared_uv(self) -> bool:
        """Whether all thread shares read one projection (row 0 of uv): the custom scatter's
        adjoints write rows of their own, summed before the projection's adjoint; the
        generated variants' adjoints add into the gradient of what they read, so there each
        share projects and reads its own row."""
        return self.s.kernel == "custom"

    def time_launches(self, on: bool = True) -> None:
        """From now on record the wall time of every kernel launch of the default path
        (``on``; clears what was recorded), or stop recording. Read them with
        :meth:`launch_times` (``experiments/profile_raster.py``). A timed launch waits for its
        kernel to finish, so on a GPU timing slows the run."""
        self._launch.timing = {} if on else None

    def skip_kernels(self, on: bool = True) -> None:
        """From now on prepare every kernel launch of the default path but do not run it
        (``on``), or run them again. For profiling only: what is left of a call is its Python
        (argument checks, buffer fills, tapes, packing the launches) and its buffer fills;
        the outputs are stale meanwhile (``experiments/profile_raster.py``)."""
        self._launch.skip = bool(on)

    def launch_times(self) -> dict[str, list[float]]:
        """Seconds per launch by launch site since :meth:`time_launches`: ``"scatter[k]"``
        is thread share k's scatter, a trailing ``'`` marks an adjoint (``"project'"``)."""
        return {k: list(v) for k, v in (self._launch.timing or {}).items()}

    def set_sigma(self, sigma: float) -> None:
        """Use ``sigma`` (px^2) from the next :meth:`forward` on (e.g. an annealing schedule);
        the cut-off radius follows (``RasterSettings.r2``)."""
        self.s = replace(self.s, sigma=float(sigma))

    # -- buffers ---------------------------------------------------------------------------
    def _ensure_pixels(self, views: ViewSet) -> None:
        """Per-pixel buffers for ``views``: views of the first n_pixels of buffers that only
        grow (by a quarter beyond the need), so a refiner whose windows change size by a pixel
        per step does not reallocate every step."""
        n, ns = views.n_pixels, views.n_sat
        if n == self._pix_n and ns == self._sat_n:
            return
        if n >= 1 << 29:  # a pair record packs pixel * 4 + edge into an int32
            raise ValueError(f"views: at most 2^29 pixels per call, got {n}")
        d, sc, nb = self.device, self.scalar, self.nb
        # grow to the need with a quarter of slack, or shrink back when the need fell below a
        # quarter of what is held (a large call does not pin its buffers for good)
        grow = n > self._pix_cap or (self._pix_cap > _SHRINK_MIN and 4 * n < self._pix_cap)
        if grow or ns > self._sat_cap or (self._sat_cap > _SHRINK_MIN and 4 * ns < self._sat_cap):
            cap = n + n // 4 if grow else self._pix_cap
            scap = ns + ns // 4
            self._check_memory(self._pixel_bytes(cap, scap) + self._record_bytes(self._rec_cap),
                               f"{n} pixels")
        if grow:
            cap = n + n // 4
            # one buffer per thread's share of the faces (rows), and their total: log-sums
            # for the generated variants, transmittances (their exp) for the custom path
            self._parts_base = wp.zeros((nb, cap), dtype=sc, device=d, requires_grad=True)
            self._sum_base = (
                None if nb == 1 else wp.zeros(cap, dtype=sc, device=d, requires_grad=True)
            )
            self._A_base = wp.zeros(cap, dtype=sc, device=d, requires_grad=True)
            self._pix_base = {
                name: wp.zeros(cap, dtype=dt, device=d)
                for name, dt in (("dA", sc), ("insum", sc), ("sat", wp.int32),
                                 ("cover", wp.int32), ("mask", sc), ("weight", sc))
            }
            self._insum_parts_base = wp.zeros((nb, cap), dtype=sc, device=d)
            self.parts_k = [self._parts_base[k] for k in range(nb)]
            self._pix_cap = cap
        if ns > self._sat_cap or (self._sat_cap > _SHRINK_MIN and 4 * ns < self._sat_cap):
            self._satsum_base = wp.zeros(ns + ns // 4, dtype=wp.int32, device=d)
            self._sat_cap = ns + ns // 4
        # the rows of the per-share buffers stay whole (the kernels index below n)
        self.logsum_parts = self._parts_base
        self.logsum = (self._parts_base[0] if nb == 1 else self._sum_base)[:n]
        # the custom path's names for the same buffers (a rasteriser takes one path)
        self.trans_parts, self.trans = self.logsum_parts, self.logsum
        self._A_view = self._A_base[:n]
        pb = self._pix_base
        self.dA = pb["dA"]  # dA/dlogsum (custom path; kernels index below n)
        self.sat = pb["sat"][:n]
        self.cover = pb["cover"][:n]
        self._mask, self._weight = pb["mask"][:n], pb["weight"][:n]
        self.insum_parts = self._insum_parts_base
        self.insum = self._insum_parts_base[0] if nb == 1 else pb["insum"]
        self.satsum = self._satsum_base[:ns]
        self.sat.zero_()
        self._pix_n, self._sat_n = n, ns

    def _pixel_bytes(self, cap: int, sat_cap: int) -> int:
        """Bytes of the per-pixel buffers for ``cap`` pixels and ``sat_cap`` summed-area
        entries (see _ensure_pixels; a fresh output A per call counted too)."""
        b = np.dtype(self.np_dtype).itemsize
        per_pixel = b * (2 * self.nb + 8) + 4 * 2  # parts, insum parts, A, sums; sat, cover
        return cap * per_pixel + 4 * sat_cap

    def _record_bytes(self, cap: int) -> int:
        """Bytes of the pair records for ``cap`` records per thread share (_grow_records)."""
        return self.nb * cap * (3 * np.dtype(self.np_dtype).itemsize + 4)

    def _check_memory(self, nbytes: int, what: str) -> None:
        """RasterMemoryError (before anything is allocated) when ``nbytes`` of buffers would
        exceed ``RasterSettings.max_buffer_mb``."""
        limit = self.s.max_buffer_mb * 2**20
        if nbytes > limit:
            raise RasterMemoryError(
                f"this call ({what}) needs {nbytes / 2**20:.0f} MiB of rasteriser buffers, "
                f"more than RasterSettings.max_buffer_mb = {self.s.max_buffer_mb:g} MiB allows "
                "(raise it, or render fewer or smaller views or faces per call)"
            )

    def _upload_views(self, views: ViewSet, inst_view: np.ndarray) -> None:
        """The views' intrinsics and layout on the device. A refiner's windows move every step
        and change size by a pixel now and then: the small arrays are refilled in place, the
        per-face view index only when ``inst_view`` changes."""
        d = self.device
        self.views = views
        self.K = self._buffer("K", views.K, self.kp.vec4)
        layout = np.concatenate([views.w, views.h, views.off, views.sat_off])
        if not np.array_equal(layout, self._layout):
            self._layout = layout
            lay = {"view_w": views.w, "view_h": views.h, "view_off": views.off,
                   "sat_off": views.sat_off}
            for name, a in lay.items():
                setattr(self, name, self._buffer(name, a, wp.int32, np_dtype=np.int32))
        if not np.array_equal(inst_view, self._inst_view_np):
            self._inst_view_np = inst_view.copy()
            self.inst_view = wp.array(inst_view, dtype=wp.int32, device=d)
            self.face_view = wp.array(inst_view[self.mesh.face_inst], dtype=wp.int32, device=d)

    def _pose_array(self, a, dtype, name: str, requires_grad: bool):
        if isinstance(a, wp.array):
            if a.dtype != dtype or a.shape != (self.mesh.n_instances,):
                raise ValueError(
                    f"{name}: Warp array must be ({self.mesh.n_instances},) of "
                    f"{dtype}, got {a.shape} of {a.dtype}"
                )
            if requires_grad and a.grad is None:
                a.requires_grad = True
            return a
        return self._buffer(name, a, dtype, requires_grad)

    def _buffer(self, name: str, a, dtype, requires_grad: bool = False,
                np_dtype=None) -> wp.array:
        """``a`` (numpy) in a Warp buffer kept for the next call of the same shape: filled in
        place (on the CPU through a shared numpy view) instead of a new array per call."""
        a = np.asarray(a, dtype=self.np_dtype if np_dtype is None else np_dtype)
        n = len(a)
        buf = self._bufs.get(name)
        if buf is None or buf.shape != (n,) or (requires_grad and buf.grad is None):
            buf = wp.array(a, dtype=dtype, device=self.device, requires_grad=requires_grad)
            self._bufs[name] = buf
        else:
            self._fill(buf, a)
        return buf

    # -- forward / backward ----------------------------------------------------------------
    def forward(
        self,
        R0,
        omega,
        t,
        views: ViewSet,
        inst_view=None,
        requires_grad: bool = True,
        fresh_output: bool = False,
    ) -> wp.array:
        """Soft silhouettes of all views, flat (views.n_pixels,), in [0, 1].

        R0 (B, 3, 3) rotation, omega (B, 3) radians, t (B, 3) metres (camera frame); views and
        inst_view (B,) as in the module docstring (default: every instance in view 0).
        The result is a buffer the next forward overwrites, unless ``fresh_output`` (a new
        array each call, as the torch bridge needs for the tensors it hands out).

        As a by-product ``self.cover`` (flat int32, same layout) is 1 at the pixels whose centre
        lies inside or on an active face of any instance of the view (the hard coverage rule
        of :func:`hard_rasterize`, so with one instance per view it equals that instance's
        hard mask; exact when ``skip_radius`` is 0, the default: the bound pass would skip
        pixels it saturates).
        """
        B = self.mesh.n_instances
        if not isinstance(views, ViewSet):
            raise ValueError("views must be a ViewSet")
        if omega is None:
            omega = np.zeros((B, 3))
        if not isinstance(omega, wp.array) and not isinstance(t, wp.array):
            R0, omega, t = _check_poses(B, R0, omega, t, self.s.dtype)
        else:
            R0 = _check_poses(B, R0, np.zeros((B, 3)), np.zeros((B, 3)))[0]
            for name, a in (("omega", omega), ("t", t)):
                if not isinstance(a, wp.array):
                    _finite(name, np.asarray(a, np.float64), self.s.dtype)
                elif not np.all(np.isfinite(a.numpy())):
                    raise ValueError(f"{name} holds a non-finite value (NaN or inf)")
        iv = _check_inst_view(B, inst_view, views)
        self._ensure_pixels(views)
        # the output: a new array (the torch bridge hands it out), else the shared buffer
        self.A = (
            wp.zeros(views.n_pixels, dtype=self.scalar, device=self.device, requires_grad=True)
            if fresh_output
            else self._A_view
        )
        self._upload_views(views, iv)
        d, kp, ks, s = self.device, self.kp, self.ks, self.s
        sc = self.scalar
        self.R0 = self._buffer("R0", R0, kp.mat33)
        self.omega = self._pose_array(omega, kp.vec3, "omega", requires_grad)
        self.t = self._pose_array(t, kp.vec3, "t", requires_grad)
        self._generation += 1  # lets a backward tell whether its forward is current
        self._has_grad = bool(requires_grad)
        self.call = ForwardCall(self._generation, self.s, self._has_grad)

        with wp.ScopedDevice(d):
            L = self._launch
            self.tape_proj = wp.Tape()
            rot_in, rot_out = [self.R0, self.omega], [self.R]
            nv = len(self.mesh.vertices)
            shared_uv = self._shared_uv
            dim_p = (1 if shared_uv else self.nb, nv)
            proj_in = [self.verts, self.vert_inst, self.inst_view, self.R, self.t, self.K]
            proj_out = [self.uv, self.depth]
            L("rotations", kp.rotations, B, rot_in, rot_out)
            L("project", kp.project, dim_p, proj_in, proj_out)

            def proj_back() -> None:
                if shared_uv and self.nb > 1:
                    L("uv'", kp.sum_shares, nv, [], [self.uv.grad])
                # in reverse order (as the tape runs them): the projection's adjoint (summed
                # per run of vertices, held equal to Warp's generated one by the tests), then
                # Warp's generated adjoint of the rotations
                L("project'", kp.project_grad, (dim_p[0], -(-nv // self._proj_chunk)),
                  proj_in + [self._proj_chunk], [self.uv.grad, self.R.grad, self.t.grad])
                L.adjoint("rotations'", kp.rotations, B, rot_in, rot_out)

            self.tape_proj.record_func(proj_back, arrays=[self.R, self.uv])
            r2 = sc(s.r2)
            n_share = (len(self.mesh.faces) + self.nb - 1) // self.nb  # faces per thread
            scatter_args = self.scatter_inputs

            # use_skip is an array so the backward can switch the summed-area face skip on
            # after the launch was recorded (the tape replays the recorded arguments)
            if self._sat_dirty:
                self.use_skip.zero_()
                self.sat.zero_()
                self._sat_dirty = False
            if s.interior_skip and s.skip_radius > 0:
                # Bound pass (forward only): the same scatter with the radius cut to
                # skip_radius sums a subset of logsum's terms, all <= 0, so it bounds logsum
                # from above; pixels whose bound is below ln(eps) are saturated.
                self.insum_parts.zero_()

                def bound(k: int) -> None:
                    wp.launch(
                        ks.scatter["generated"],
                        dim=n_share,
                        inputs=scatter_args(k, sc(s.skip_radius**2), self.no_skip),
                        outputs=[self.insum_parts[k], self.cover],
                        record_tape=False,
                    )
                    wp.synchronize_device(d)

                run_bands(self.nb, bound)
                if self.nb > 1:
                    self.insum.zero_()
                    wp.launch(
                        ks.combine,
                        dim=(self.nb, views.n_pixels),
                        inputs=[self.insum_parts],
                        outputs=[self.insum],
                        record_tape=False,
                    )
                self._mark_saturated(self.insum)
                self.use_skip.fill_(1)
            self.tapes_band = [wp.Tape() for _ in range(self.nb)]
            if s.kernel == "custom":
                self._scatter_custom(r2, n_share, store=requires_grad)
            else:
                self.logsum_parts.zero_()
                self.logsum.zero_()
                self.cover.zero_()
                scatter_kernel = ks.scatter[s.kernel]

                def scatter(k: int) -> None:
                    record(
                        self.tapes_band[k],
                        scatter_kernel,
                        n_share,
                        scatter_args(k, r2, self.use_skip),
                        [self.logsum_parts[k], self.cover],
                        d,
                    )
                    wp.synchronize_device(d)

                run_bands(self.nb, scatter)
            self.tape_alpha = wp.Tape()
            if s.kernel == "custom":
                # the shares' sum, A and dA/dlogsum in one pass; its adjoint (A.grad * dA per
                # pixel) is taken by the scatter's adjoint as it reads each record, so
                # tape_alpha stays empty on this path
                L("alpha", ks.alpha_log if self.accumulate == "logsum" else ks.alpha_rec,
                  views.n_pixels,
                  [self.trans_parts, sc(self.eps_sat)], [self.trans, self.A, self.dA])
            else:
                if self.nb > 1:
                    record(
                        self.tape_alpha,
                        ks.combine,
                        (self.nb, views.n_pixels),
                        [self.logsum_parts],
                        [self.logsum],
                        d,
                    )
                record(
                    self.tape_alpha,
                    ks.alpha,
                    views.n_pixels,
                    [self.logsum, self.sat, sc(self.log_eps)],
                    [self.A],
                    d,
                )
        return self.A

    def _scatter_custom(self, r2, n_share: int, store: bool) -> None:
        """The default forward (``scatter_rec``), one launch per thread's share of the faces,
        and its adjoint on each band's tape (``scatter_rec_grad`` over the pair records the
        forward stored; without ``store`` there is no gradient and nothing is stored). When the
        records do not fit, the buffers grow to what was needed and the scatter runs again
        (the first call, or larger views)."""
        d, ks, nb = self.device, self.ks, self.nb
        logs = self.accumulate == "logsum"
        if self._rec_shrink:  # the last call needed under a quarter of the records held
            self._grow_records(self._rec_shrink)
        while True:
            one = 0.0 if logs else 1.0  # the empty log-sum, or the empty product
            if self._sat_dirty:  # a bound pass marked pixels: they start saturated
                wp.launch(ks.trans_start, dim=(nb, self.views.n_pixels),
                          inputs=[self.sat, self.scalar(one), self.scalar(-1e30 if logs else 0)],
                          outputs=[self.trans_parts], device=d, record_tape=False)
            else:
                self.trans_parts.fill_(one)
            self.cover.zero_()
            self.rec_count.zero_()
            rec_k = self.rec_k
            cmds = [self._launch.prepare(
                ("scatter", k), ks.scatter_rec[self.accumulate], n_share,
                self.scatter_inputs(k, r2, self.use_skip, custom=True) + [int(store)],
                [self.parts_k[k], self.cover, rec_k[k][0], rec_k[k][1], self.face_rec,
                 self.rec_count_k[k]]) for k in range(nb)]

            def scatter(k: int, cmds=cmds) -> None:
                cmds[k]()
                wp.synchronize_device(d)

            run_bands(nb, scatter)
            if not store:
                return
            need = int(self.rec_count.numpy().max())
            if need <= self.rec.shape[1]:
                break
            cap = need + need // 4
            # checked before allocating: a view of long thin faces may reserve billions
            self._check_memory(self._pixel_bytes(self._pix_cap, self._sat_cap)
                               + self._record_bytes(cap), f"{need} pair records a share")
            self._grow_records(cap)
        cap = self.rec.shape[1]
        self._rec_shrink = (max(need + need // 4, self._rec_base_cap)
                            if cap > max(_SHRINK_MIN, self._rec_base_cap) and 4 * need < cap
                            else 0)
        A = self.A  # (a fresh output array per call for the torch bridge)
        for k in range(nb):
            # prepared here, on the calling thread: the band thread that runs the tape only
            # launches it
            grad = self._launch.prepare(
                ("scatter'", k), ks.scatter_rec_grad, n_share,
                [self.uv_k[0], self.faces, self.face_rec, rec_k[k][0], rec_k[k][1], k, nb,
                 A.grad, self.dA], [self.uv_grad_k[k]])
            self.tapes_band[k].record_func(grad, arrays=[A, self.uv_k[0]])

    def _grow_records(self, cap: int) -> None:
        """Per-thread pair-record buffers (``kernels.soft.scatter_rec``) with room for ``cap``
        records each (16 bytes a record in float32)."""
        d = self.device
        if cap > _INT32_MAX:  # the kernels index records with int32
            raise RasterMemoryError(f"{cap} pair records a share overflow the kernels' int32 "
                                    "record index: render fewer or smaller views per call")
        self._rec_cap, self._rec_shrink = cap, 0
        self.rec = wp.empty((self.nb, cap), dtype=self.kp.vec3, device=d)
        self.rec_pix = wp.empty((self.nb, cap), dtype=wp.int32, device=d)
        self.rec_k = [(self.rec[k], self.rec_pix[k]) for k in range(self.nb)]

    def scatter_inputs(self, share: int, kernel_r2, skip: wp.array, inv_sigma=None,
                       custom: bool = False) -> list:
        """The soft scatter kernel's inputs for one thread's share of the faces, from the
        current forward's buffers (kernel_r2: cut-off radius^2 px^2; skip: the 1-element
        use-skip flag; inv_sigma: 1 / sigma by default). ``custom``: for ``scatter_rec``
        (the saturation level as a transmittance; no g table), else for the
        generated scatter (as a log-sum)."""
        sc, s = self.scalar, self.s
        uv = self.uv_k[0 if self._shared_uv else share]
        front = [uv, self.depth, self.faces, self.face_view, self.view_w, self.view_h,
                 self.view_off, self.sat]
        rest = [self.satsum, self.sat_off, skip,
                sc(1.0 / s.sigma) if inv_sigma is None else sc(inv_sigma), kernel_r2,
                sc(self.eps_sat if custom else self.log_eps), sc(s.znear), sc(s.area_eps),
                share, self.nb]
        return front + rest if custom else front + rest + [self.gtab]

    def _mark_saturated(self, logsum_bound: wp.array) -> None:
        """sat |= (logsum_bound < ln eps), then the summed-area table of unsaturated pixels."""
        ks, views, sc = self.ks, self.views, self.scalar
        self._sat_dirty = True
        wp.launch(
            ks.mark_saturated,
            dim=views.n_pixels,
            inputs=[logsum_bound, sc(math.log(self.s.eps))],
            outputs=[self.sat],
            record_tape=False,
        )
        self.satsum.zero_()
        wp.launch(
            ks.sat_rows,
            dim=(len(views), int(views.h.max())),
            inputs=[self.sat, self.view_w, self.view_h, self.view_off, self.sat_off],
            outputs=[self.satsum],
            record_tape=False,
        )
        wp.launch(
            ks.sat_cols,
            dim=(len(views), int(views.w.max())),
            inputs=[self.view_w, self.view_h, self.sat_off],
            outputs=[self.satsum],
            record_tape=False,
        )

    def backward(self, grad_A=None, call: ForwardCall | None = None) -> tuple[wp.array, wp.array]:
        """Back-propagate dL/dA (flat (n_pixels,), numpy or Warp; None: use ``self.A.grad``
        as already filled) through the tapes. Returns (t.grad, omega.grad), (B,) vec3 arrays:
        dL/dt per metre and dL/domega per radian. The tapes and buffers are the latest
        forward's: given ``call`` (what that forward set as ``self.call``) a backward whose
        forward a later one replaced is a RuntimeError, not the later forward's gradient."""
        if not hasattr(self, "tape_alpha"):
            raise RuntimeError("backward() needs a forward() first")
        if call is not None and call.generation != self._generation:
            raise RuntimeError(
                f"backward(call=...): this rasteriser ran forward #{self._generation} after "
                f"that call's forward #{call.generation}, so its tapes and buffers hold the "
                "later one: run that forward again first (the torch bridge does)"
            )
        if grad_A is not None:
            warp_in = isinstance(grad_A, wp.array)
            g = grad_A if warp_in else np.asarray(grad_A, dtype=self.np_dtype)
            if g.shape != self.A.shape:
                raise ValueError(f"grad_A must have shape {self.A.shape}, got {g.shape}")
            if warp_in:
                wp.copy(self.A.grad, g)
            else:
                self._fill(self.A.grad, g)  # numpy straight into the buffer, no array per call
        if not self._has_grad:
            raise RuntimeError("backward() needs a forward() with requires_grad=True")
        if self.s.kernel != "custom":
            # (the custom path's adjoint reads A.grad and dA, not these)
            self.logsum_parts.grad.zero_()
            if self.nb > 1:
                self.logsum.grad.zero_()
        self.uv.grad.zero_()
        self.t.grad.zero_()
        self.omega.grad.zero_()
        self.R.grad.zero_()
        with wp.ScopedDevice(self.device):
            if self.s.interior_skip and self.s.kernel != "custom":
                # Now the exact logsum is known: pixels with 1 - A < eps carry a gradient of
                # the cut-off's order, so the replayed kernels (which read sat / satsum) skip
                # them too. A was already computed exactly there.
                self._mark_saturated(self.logsum)
                self.use_skip.fill_(1)
            self.tape_alpha.backward()

            def back(k: int) -> None:
                self.tapes_band[k].backward()
                wp.synchronize_device(self.device)

            run_bands(self.nb, back)
            self.tape_proj.backward()
        return self.t.grad, self.omega.grad

    # -- soft IoU --------------------------------------------------------------------------
    def iou_forward(self, mask, weight=None) -> wp.array:
        """Soft IoU per view between the last forward's A and ``mask`` (flat (n_pixels,),
        values in [0, 1]); ``weight`` (flat, default ones) leaves pixels out with 0. Returns
        (nv,): a buffer the next call overwrites (copy it to keep it)."""
        if not hasattr(self, "A"):
            raise RuntimeError("iou_forward() needs a forward() first (it compares that "
                               "forward's silhouette with the mask)")
        n = self.views.n_pixels
        M = self._flat(mask, "mask", n, self._mask)
        W = self._flat(np.ones(n) if weight is None else weight, "weight", n, self._weight)
        d = self.device
        nv = len(self.views)
        if self.iou is None or self.iou.shape != (nv,):
            self.inter = wp.zeros(nv, dtype=self.scalar, device=d, requires_grad=True)
            self.union = wp.zeros(nv, dtype=self.scalar, device=d, requires_grad=True)
            self.iou = wp.zeros(nv, dtype=self.scalar, device=d, requires_grad=True)
        else:
            self.inter.zero_()
            self.union.zero_()
        self.tape_iou = wp.Tape()
        L, ki = self._launch, self.ki
        dim_s = (nv, int(self.views.h.max()))
        sums_in = [self.A, M, W, self.view_w, self.view_h, self.view_off]
        sums_out = [self.inter, self.union]
        L("sums", ki.sums, dim_s, sums_in, sums_out)
        L("ratio", ki.ratio, nv, sums_out, [self.iou])

        def back() -> None:
            # Warp's generated adjoints, in reverse order (as the tape runs them)
            L.adjoint("ratio'", ki.ratio, nv, sums_out, [self.iou])
            L.adjoint("sums'", ki.sums, dim_s, sums_in, sums_out)

        self.tape_iou.record_func(back, arrays=[self.A, self.inter, self.union, self.iou])
        return self.iou

    def iou_backward(self, grad_iou) -> tuple[wp.array, wp.array]:
        """dL/dIoU per view (nv,) -> back through the IoU and the silhouette; returns
        (t.grad, omega.grad) as :meth:`backward`."""
        if getattr(self, "tape_iou", None) is None:
            raise RuntimeError("iou_backward() needs an iou_forward() first")
        g = np.asarray(grad_iou, dtype=self.np_dtype).reshape(-1)
        if g.shape != self.iou.shape:
            raise ValueError(f"grad_iou: need one per view ({self.iou.shape[0]}), got {g.size}")
        self.A.grad.zero_()
        self.inter.grad.zero_()
        self.union.grad.zero_()
        self._fill(self.iou.grad, g)
        with wp.ScopedDevice(self.device):
            self.tape_iou.backward()
        return self.backward(None)

    def _flat(self, a, name: str, n: int, buf: wp.array) -> wp.array:
        """``a`` as a flat (n,) array of the rasteriser's dtype: a Warp array as it is, numpy
        copied into ``buf``, validated first (:func:`mask_values`: a mask in [0, 1], bool or
        0/255 integers converted; a weight >= 0; a Warp array on the CPU is read in place)."""
        if isinstance(a, wp.array):
            if a.shape != (n,) or a.dtype != self.scalar:
                raise ValueError(f"{name}: need a flat ({n},) {self.s.dtype} array, got {a.shape}")
            if a.device.is_cpu:  # (a view: no copy)
                mask_values(name, a.numpy(), weight=name == "weight")
            return a
        a = np.asarray(a)
        if a.size != n:
            raise ValueError(f"{name}: need {n} pixels, got {a.size}")
        a = mask_values(name, a.reshape(-1), weight=name == "weight")
        self._fill(buf, a.astype(self.np_dtype, copy=False))
        return buf

    def _fill(self, buf: wp.array, a: np.ndarray) -> None:
        """Copy numpy ``a`` into the Warp buffer ``buf`` (on the CPU through a shared view,
        made once per buffer: ``numpy()`` costs microseconds per call)."""
        if self.device.is_cpu:
            view = self._np_views.get(id(buf))
            if view is None or view[0] is not buf:
                if len(self._np_views) > 64:  # views of buffers since replaced
                    self._np_views.clear()
                view = self._np_views[id(buf)] = (buf, buf.numpy())
            view[1][...] = a.reshape(view[1].shape)
        else:
            buf.assign(wp.array(a, dtype=buf.dtype, device="cpu"))

    def loss_and_grad(self, R0, omega, t, views: ViewSet, mask, weight=None, inst_view=None):
        """Loss = -sum over views of soft IoU. Returns (iou (nv,), dL/dt (B, 3), dL/domega
        (B, 3)) as numpy; poses as in :meth:`forward`."""
        self.forward(R0, omega, t, views, inst_view)
        iou = self.iou_forward(mask, weight).numpy().copy()
        gt, go = self.iou_backward(-np.ones(len(views)))
        return iou, gt.numpy().astype(np.float64), go.numpy().astype(np.float64)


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
        _finite(name, a)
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


def soft_silhouette(
    vertices, faces, R, t, K: Intrinsics, settings: RasterSettings | None = None, omega=None
) -> np.ndarray:
    """Convenience: soft silhouette (K.height, K.width) of one mesh at pose (R, t).

    vertices (N, 3) metres in the pose frame, faces (M, 3), R (3, 3), t (3,) metres camera frame,
    omega (3,) radians (left increment, default 0)."""
    rast = SoftRasterizer(MeshBatch.pack([(vertices, faces)]), settings)
    views = ViewSet([K])
    A = rast.forward([R], None if omega is None else [omega], [t], views, requires_grad=False)
    return views.split(A.numpy())[0].astype(np.float64)


@dataclass
class HardRaster:
    """Hard z-buffer output per view: depth (h, w) metres (inf where empty), face (h, w) int32
    (global face index into the MeshBatch, -1 empty), instance (h, w) int32 (-1 empty)."""

    depth: list[np.ndarray]
    face: list[np.ndarray]
    instance: list[np.ndarray]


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
    kernels.init()
    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    if not (math.isfinite(znear) and znear > 0):
        raise ValueError(f"znear must be positive (metres), got {znear!r}")
    B = mesh.n_instances
    _finite("meshes vertices", mesh.vertices, dtype)
    R, _, t = _check_poses(B, R, None, t, dtype, rname="R")
    iv = _check_inst_view(B, inst_view, views)
    sc, npd = _DTYPES[dtype], _NP[dtype]
    kp, kh = kproject.kernels(sc), khard.kernels(sc)
    d = wp.get_device(device)
    nb = int(threads)
    kernels.load(d)  # before any thread launches (see kernels.load)
    with wp.ScopedDevice(d):
        dev = mesh.device_arrays(d, npd, kp.vec3)
        verts = dev.verts
        uv = wp.zeros((nb, len(mesh.vertices)), dtype=kp.vec2)
        depth = wp.zeros(len(mesh.vertices), dtype=sc)
        wp.launch(
            kp.project,
            dim=(nb, len(mesh.vertices)),
            inputs=[
                verts,
                dev.vert_inst,
                wp.array(iv, dtype=wp.int32),
                wp.array(R.astype(npd), dtype=kp.mat33),
                wp.array(t.astype(npd), dtype=kp.vec3),
                wp.array(views.K.astype(npd), dtype=kp.vec4),
            ],
            outputs=[uv, depth],
            record_tape=False,
        )
        geo = [
            dev.faces,
            wp.array(iv[mesh.face_inst], dtype=wp.int32),
            wp.array(views.w, dtype=wp.int32),
            wp.array(views.h, dtype=wp.int32),
            wp.array(views.off, dtype=wp.int32),
        ]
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
