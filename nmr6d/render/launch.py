"""How the rasterisers launch Warp kernels: recorded launches replayed from their packed
parameters (:class:`Launches`), one thread per share of the faces (:func:`run_bands`, whose
threads flush denormals), launches recorded on per-thread tapes (:func:`record`), and numpy
copied into kept Warp buffers (:class:`Uploads`)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait

import numpy as np
import warp as wp


class _Pool:
    """Threads that each launch one share of the work; each flushes denormals to zero."""

    _lock = threading.Lock()
    _pools: dict[int, ThreadPoolExecutor] = {}

    @classmethod
    def get(cls, n: int) -> ThreadPoolExecutor:
        with cls._lock:
            if n not in cls._pools:
                cls._pools[n] = ThreadPoolExecutor(
                    n, thread_name_prefix="nmr6d-band", initializer=flush_denormals
                )
            return cls._pools[n]


def flush_denormals() -> None:
    try:
        import torch

        torch.set_flush_denormal(True)
    except Exception:  # noqa: BLE001 - an optimisation only
        pass


class Launches:
    """Warp launches replayed from their packed parameters (``wp.launch(record_cmd=True)``).

    A refiner step makes a dozen launches whose arrays are mostly the same objects as the step
    before; packing every argument again costs more Python time than some of the kernels
    take. A launch site (``key``) keeps its recorded command while its kernel, dimensions and
    array arguments are the same objects (the entry holds them, so their ids stay theirs), and
    sets changed scalar arguments and ``wp.struct`` bundles (compared by identity) in place.
    ``adjoint=True`` launches Warp's generated adjoint (as ``wp.Tape.backward`` does for a
    recorded launch)."""

    def __init__(self, device):
        self.device = device
        self.cmds: dict = {}
        # per-site wall times in seconds while profiling (SoftRasterizer.launch_times)
        self.timing: dict[str, list[float]] | None = None
        # profiling the Python side: launches are prepared as usual but not run
        self.skip = False
        self._null: dict[type, object] = {}  # empty struct adjoints (_adjoints)

    def __call__(self, key, kernel, dim, inputs: list, outputs: list, adj_inputs=None,
                 adj_outputs=None) -> None:
        self.prepare(key, kernel, dim, inputs, outputs, adj_inputs, adj_outputs)()

    def adjoint(self, key, kernel, dim, inputs: list, outputs: list) -> None:
        """Launch Warp's generated adjoint of a launch, with each array argument's gradient
        as its adjoint argument (as ``wp.Tape.backward`` does for a recorded launch)."""
        self(key, kernel, dim, inputs, outputs, self._adjoints(inputs), self._adjoints(outputs))

    def _adjoints(self, args: list) -> list:
        """The adjoint arguments ``wp.Tape.backward`` passes for ``args``: each array's
        gradient (None without one), an empty struct of its kind for a ``wp.struct`` (the
        bundles hold int arrays, which have no gradient; one per kind, so that the recorded
        adjoint launch is reused), None for the rest."""
        out = []
        for a in args:
            if isinstance(a, wp.array):
                out.append(a.grad)
            elif wp.types.is_struct(a):
                out.append(self._null.setdefault(type(a), type(a)()))
            else:
                out.append(None)
        return out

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
                # (a wp.struct compares by identity: a new bundle is set in place too)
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


class Uploads:
    """Numpy data in Warp buffers kept between calls: a refiner step refills the same pose,
    intrinsics, mask and weight arrays in place instead of making new ones (on the CPU
    through a numpy view of each buffer, made once: ``numpy()`` costs microseconds a call)."""

    def __init__(self, device, np_dtype):
        self.device = device
        self.np_dtype = np_dtype
        self.bufs: dict[str, wp.array] = {}
        self._views: dict[int, tuple[wp.array, np.ndarray]] = {}

    def buffer(self, name: str, a, dtype, requires_grad: bool = False,
               np_dtype=None) -> wp.array:
        """``a`` (numpy) in the Warp buffer kept under ``name`` for the next call of the
        same shape: filled in place, or a new one when the shape changed."""
        a = np.asarray(a, dtype=self.np_dtype if np_dtype is None else np_dtype)
        n = len(a)
        buf = self.bufs.get(name)
        if buf is None or buf.shape != (n,) or (requires_grad and buf.grad is None):
            buf = wp.array(a, dtype=dtype, device=self.device, requires_grad=requires_grad)
            self.bufs[name] = buf
        else:
            self.fill(buf, a)
        return buf

    def fill(self, buf: wp.array, a: np.ndarray) -> None:
        """Copy numpy ``a`` into the Warp buffer ``buf``."""
        if self.device.is_cpu:
            view = self._views.get(id(buf))
            if view is None or view[0] is not buf:
                if len(self._views) > 64:  # views of buffers since replaced
                    self._views.clear()
                view = self._views[id(buf)] = (buf, buf.numpy())
            view[1][...] = a.reshape(view[1].shape)
        else:
            buf.assign(wp.array(a, dtype=buf.dtype, device="cpu"))
