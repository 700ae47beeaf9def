"""The rasteriser's one settings object (:class:`RasterSettings`), validated when made."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from kernels.soft import ACCUMULATE

DTYPES = {"float32": wp.float32, "float64": wp.float64}
NP_DTYPES = {"float32": np.float32, "float64": np.float64}
KERNELS = ("custom", "generated", "plain")


class RasterMemoryError(MemoryError, ValueError):
    """A call needs more buffer memory than ``RasterSettings.max_buffer_mb`` allows."""


@dataclass(frozen=True)
class RasterSettings:
    """Soft-rasteriser settings.

    sigma: sharpness in px^2 (D = sigmoid(+-d^2 / sigma)); eps: cut-off, outside pairs with
    D < eps are dropped and pixels with 1 - A < eps are saturated; znear: metres, faces with a
    vertex at depth <= znear are dropped; area_eps: px^2, faces with a smaller doubled screen
    area are dropped; threads: shares of the faces rasterised concurrently; interior_skip: the
    deep-interior skip (saturated pixels get A = 1 and no gradient, and the forward stops
    adding to a pixel once its partial product shows it saturated); accumulate: how the
    production kernel gathers a pixel's factors, "product" (exact in a serial launch: the
    CPU's), "logsum" (an atomic add of log(1 - D): a parallel launch's) or "auto" (product on
    the CPU, logsum elsewhere); dtype: "float32" or "float64"; device: Warp device ("cpu",
    "cuda"); max_buffer_mb: the most memory (MiB) one rasteriser's per-call buffers may take
    (beyond it a call raises :class:`RasterMemoryError` before it allocates).

    For the baselines of :mod:`nmr6d.render.variants` only (the production
    :class:`~nmr6d.render.soft.SoftRasterizer` refuses other values): kernel, "custom" (the
    production kernel), "generated" (row spans one pixel at a time, Warp's generated adjoint)
    or "plain" (every pixel of each face's grown box, generated adjoint); skip_radius (px),
    when > 0 a forward-only bound pass that finds saturated pixels before the soft pass.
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
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        # the kernels take sigma, 1 / sigma and r2 in their dtype: none may round to 0 or inf
        npd = NP_DTYPES[self.dtype]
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
        if self.kernel not in KERNELS:
            raise ValueError(
                f"kernel must be 'custom', 'generated' or 'plain', got {self.kernel!r}"
            )
        if self.accumulate not in ("auto", *ACCUMULATE):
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
        """The accumulation the production kernel uses on this device ("auto" resolved)."""
        if self.accumulate != "auto":
            return self.accumulate
        return "product" if str(self.device).startswith("cpu") else "logsum"

    @property
    def r2(self) -> float:
        """Squared cut-off radius (px^2): an outside pair beyond it has D < eps."""
        return self.sigma * math.log((1.0 - self.eps) / self.eps)

    @property
    def is_production(self) -> bool:
        """Whether these are settings of the production path (no baseline kernel, no bound
        pass): what :class:`~nmr6d.render.soft.SoftRasterizer` runs."""
        return self.kernel == "custom" and self.skip_radius == 0
