"""Every Warp kernel of ``kernels/`` compiles for CUDA, on a machine without a GPU.

Warp ships NVRTC, so ``wp.compile_aot_module`` turns a module into PTX with no GPU or driver
present. The CPU tests run the kernels; this catches code that the CPU compiler accepts but
CUDA does not, before the kernels first meet a GPU (``experiments/check_device.py`` then runs
them there). sm_75 is the oldest architecture Warp supports; its PTX also runs on newer GPUs.
"""

from __future__ import annotations

import importlib
import pkgutil
import re

import warp as wp

import kernels

MODULES = sorted(f"kernels.{m.name}" for m in pkgutil.iter_modules(kernels.__path__))


def test_every_kernel_module_is_listed():
    assert {"kernels.project", "kernels.soft", "kernels.hard", "kernels.iou"} <= set(MODULES)


def test_every_kernel_compiles_for_cuda(tmp_path):
    kernels.init()
    for name in MODULES:
        importlib.import_module(name)
    compiled = 0
    for name in MODULES:
        module = wp.get_module(name)
        if not module.kernels:  # functions only (kernels.common)
            continue
        out = wp.compile_aot_module(name, arch=75, module_dir=tmp_path / name, use_ptx=True)
        ptx = "\n".join(p.read_text(errors="replace") for p in out if p.suffix == ".ptx")
        assert ptx, f"{name}: no PTX written ({out})"
        for key, kernel in module.kernels.items():
            for pass_ in ("forward", "backward"):
                if pass_ == "backward" and kernel.options.get("enable_backward") is False:
                    continue
                entry = rf"\.entry {re.escape(key)}_[0-9a-f]+_cuda_kernel_{pass_}\b"
                assert re.search(entry, ptx), f"{name}: no CUDA {pass_} entry for {key}"
            compiled += 1
    assert compiled >= 10  # the soft, hard, projection and IoU kernels, at least
