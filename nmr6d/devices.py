"""The devices a command can be told to use, checked before any work: ``--device cuda`` where
torch sees no GPU is one line (exit 2), not a traceback in the middle of a run."""

from __future__ import annotations

from nmr6d.errors import UsageError


def check_torch_device(device: str, world_size: int = 1) -> None:
    """UsageError unless torch can run on ``device`` ("cpu", "cuda") with ``world_size``
    processes (one GPU each)."""
    if device == "cpu":
        return
    if device != "cuda":
        raise UsageError(f"--device must be cpu or cuda, got {device!r}")
    import torch

    if not torch.cuda.is_available():
        build = "a CPU-only build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}"
        raise UsageError(f"--device cuda: torch {torch.__version__} ({build}) sees no CUDA "
                         "device; use --device cpu")
    n = torch.cuda.device_count()
    if world_size > n:
        raise UsageError(f"--world-size {world_size} with --device cuda needs {world_size} "
                         f"GPUs, torch sees {n}")


__all__ = ["check_torch_device"]
