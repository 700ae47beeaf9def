"""The refiner study's settings (:class:`StudyConfig`, the command line's flags) and where its
synthetic data set goes by default."""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

from nmr6d.study.pipelines import PRIOR_WEIGHT


@dataclass(frozen=True)
class StudyConfig:
    """Settings of one study (the command line's flags, same names and defaults).

    Data: ``images`` validation images of the synthetic set ``data`` (None: generated into
    :func:`default_data_dir`) with seed ``data_seed`` at ``scale``. Start poses and masks:
    ``seed``, ``z_error`` (relative), ``lateral`` (sd as a fraction of z), ``rot_deg``
    (degrees), ``mask_offset`` / ``mask_noise`` (fractions of the box's long side). Refiners:
    ``iterations``, ``stop_iou``, ``prior_weight``, ``threads``; ``pipelines`` / ``conditions``:
    comma lists ("" = every pipeline). ``tag`` names the outputs. Benchmarks (unless
    ``no_bench``): ``bench_cars``, ``bench_images``, ``bench_iterations``, ``bench_reps``;
    ``overlay_cars`` cars in the overlay figure.
    """

    images: int = 20
    data: str | None = None
    data_seed: int = 1001
    scale: float = 0.25
    seed: int = 0
    z_error: float = 0.07
    lateral: float = 0.02
    rot_deg: float = 3.0
    mask_offset: float = 0.04
    mask_noise: float = 0.04
    iterations: int = 20
    stop_iou: float = 0.95
    prior_weight: float = PRIOR_WEIGHT
    pipelines: str = ""
    conditions: str = "gt,degraded"
    threads: int = 1
    tag: str = ""
    no_bench: bool = False
    bench_cars: int = 8
    bench_images: int = 5
    bench_iterations: int = 20
    bench_reps: int = 3
    overlay_cars: int = 5
    no_progress: bool = False

    def __post_init__(self) -> None:
        if self.tag and not all(ch.isalnum() or ch in "-_" for ch in self.tag):
            raise ValueError(f"--tag must be letters, digits, '-' or '_', got {self.tag!r}")


def default_data_dir(seed: int, scale: float) -> Path:
    """Where the synthetic set of ``seed`` at ``scale`` is generated when none is given."""
    return Path(tempfile.gettempdir()) / f"nmr6d_refine_synthetic_seed{seed}_scale{scale:g}"
