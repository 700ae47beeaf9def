"""Warp kernels of nmr6d (Warp only: this package never imports torch or nmr6d).

Modules
-------
``common``    the family factory, the argument bundles (``ViewLayout``, ``SatMarks``), and
              per-pixel triangle geometry.
``project``   transform model vertices by (R0, omega, t) and project with per-view intrinsics.
``soft``      the production soft silhouette: per-face scatter with pair records, its
              hand-written adjoint, the per-pixel pass.
``lanes``     the scatter's lane group: a face against a row of ``LANES`` pixels at once
              (``seg_lanes``, native SIMD or pure Warp) and the face's edge frames.
``variants``  the baseline scatters with Warp's generated adjoints (benchmarks and tests).
``sat``       saturated-pixel marks and summed-area tables (bound pass, variants).
``hard``      z-buffer rasteriser: depth, face id and instance id for many instances at once.
``iou``       soft IoU between soft silhouettes and target masks, per view.

Every kernel family exists for float32 (speed) and float64 (gradient checks): use
``project.kernels(wp.float32)`` etc. (``common.family``). Kernels are built once at import
time, never per call.
Call :func:`init` before the first launch to put Warp's kernel cache in a known folder, and
:func:`load` before launching from several threads.
"""

from __future__ import annotations

import os
import sys
import threading
import warnings
from pathlib import Path

import warp as wp

_DEFAULT_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "nmr6d" / "warp"


def cache_dir() -> Path:
    """The kernel cache folder: ``$NMR6D_WARP_CACHE``, else ``$WARP_CACHE_PATH``, else
    ``~/.cache/nmr6d/warp``."""
    env = os.environ.get("NMR6D_WARP_CACHE") or os.environ.get("WARP_CACHE_PATH")
    return Path(env) if env else _DEFAULT_CACHE


_initialised = False


def _warp_initialised() -> bool:
    """Whether ``wp.init()`` already ran (Warp keeps its runtime in a private module)."""
    ctx = getattr(getattr(wp, "_src", None), "context", None) or getattr(wp, "context", None)
    return getattr(ctx, "runtime", None) is not None


def _apply_cache_dir(path: Path) -> bool:
    """Point an initialised Warp's kernel cache at ``path`` (as ``wp.init()`` would have:
    Warp's own initialiser, which adds its version folder). False where this Warp has no
    such function."""
    build = getattr(getattr(wp, "_src", None), "build", None) or getattr(wp, "build", None)
    fn = getattr(build, "init_kernel_cache", None)
    if fn is None:
        return False
    fn(str(path))
    return True


def init(quiet: bool = True) -> None:
    """Initialise Warp once, with the kernel cache in :func:`cache_dir`.

    The cache folder is set before ``wp.init()``, so this is the one place nmr6d initialises
    Warp. When something else initialised Warp first (``import warp; wp.init()``), the
    folder is applied afterwards through Warp's cache initialiser (modules loaded from then on
    go there), or, where this Warp lacks one, a warning says the setting was not applied.
    Safe to call many times."""
    global _initialised
    if _initialised:
        return
    path = cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    if quiet:
        wp.config.log_level = wp.LOG_WARNING  # no banner or per-module compile lines
    if _warp_initialised():
        if not _apply_cache_dir(path):
            warnings.warn(
                f"Warp was initialised before kernels.init(): its kernel cache stays in "
                f"{wp.config.kernel_cache_dir}, not {path} (call kernels.init() first)",
                RuntimeWarning,
                stacklevel=2,
            )
    else:
        wp.config.kernel_cache_dir = str(path)
        _init_without_driver_warning()
    _initialised = True
    if os.environ.get("NMR6D_VERBOSE"):
        print(f"nmr6d: Warp {wp.config.version} runs on {wp.get_preferred_device()} "
              f"({wp.get_cuda_device_count()} CUDA device(s))", file=sys.stderr)


_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"


def _init_without_driver_warning() -> None:
    """``wp.init()``, dropping the native "no CUDA driver" line it prints to fd 2 on machines
    without a GPU (expected on the CPU; any other output is passed on)."""
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        text = tmp.read().decode("utf-8", "replace")
    rest = "".join(line for line in text.splitlines(True) if _NO_DRIVER not in line)
    if rest:
        sys.stderr.write(rest)


_loaded: set[str] = set()
_load_lock = threading.Lock()


def load(device: wp.Device | str | None) -> None:
    """Load every kernel module of this package on ``device`` (compiling what the cache
    lacks), once per device. Warp loads a module lazily at its first launch, and that load is
    not safe against a second thread launching from the same module at the same moment: two
    threads making a module's first ``wp.launch(..., record_cmd=True)`` together segfaulted
    here on every try (Warp 1.19; related: NVIDIA/warp#1705, concurrent CPU module loads). The
    rasterisers call this before they launch from several threads
    (tests/test_kernels.py::test_two_threads_first_launches_after_load)."""
    init()
    dev = wp.get_device(device)
    with _load_lock:
        if dev.alias in _loaded:
            return
        from . import hard, iou, project, sat, soft, variants

        for module in (project, soft, variants, sat, hard, iou):
            wp.load_module(module, device=dev)
        _loaded.add(dev.alias)
