"""The translation prior's scale, measured: how far a detector's translations are off, per car
size, in the refiner's image-aligned coordinates q = (u_c / S, v_c / S, ln z).

A :class:`PriorCalibration` is fitted on a validation split (the detections after GSI against
the labels, :func:`fit_calibration`), saved as JSON, and handed to the refiner
(``nmr6d refine --prior-calibration FILE``): each car's prior sigma is then its size bin's
measured one instead of ``RefineConfig.prior_sigma``. S is the car's size on the image in px
(:func:`nmr6d.refine.windows.image_sizes`); t in metres, camera frame.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from nmr6d.fsutil import atomic_write_text
from nmr6d.geometry import Intrinsics

from .optim import ImageCoords
from .types import RefineConfig

T = TypeVar("T")

# a robust standard deviation: 1.4826 median absolute deviations (exact for a Gaussian)
_MAD_TO_SIGMA = 1.4826
_MIN_SIGMA = 1e-3  # q units: a bin with (nearly) no spread still gives a finite prior


@dataclass(frozen=True)
class PriorCalibration:
    """Per size bin the prior sigma (3,) in q's units and the cars it was measured on: bin k
    holds the sizes up to ``edges[k]`` px (and above ``edges[k - 1]``), the last bin those
    above ``edges[-1]``; so there is one sigma more than edges."""

    edges: tuple[float, ...]
    sigma: tuple[tuple[float, float, float], ...]
    counts: tuple[int, ...]

    def __post_init__(self) -> None:
        check_bins("PriorCalibration", self.edges, self.sigma, self.counts, "sigma")
        if not all(len(s) == 3 and all(math.isfinite(x) and x > 0 for x in s)
                   for s in self.sigma):
            raise ValueError(f"PriorCalibration: sigmas must be 3 positive numbers each, got "
                             f"{self.sigma}")

    def sigma_for(self, sizes: np.ndarray) -> np.ndarray:
        """(B, 3) the prior sigma of cars of sizes (B,) px."""
        return np.asarray(self.sigma, np.float64)[size_bin(self.edges, sizes)]

    def to_json(self) -> dict:
        return {"format": "nmr6d-prior-calibration", "edges_px": list(self.edges),
                "sigma_q": [list(s) for s in self.sigma], "counts": list(self.counts)}

    def save(self, path: str | os.PathLike) -> Path:
        return atomic_write_text(path, json.dumps(self.to_json(), indent=1) + "\n")

    @staticmethod
    def load(path: str | os.PathLike) -> PriorCalibration:
        """Read a saved calibration; ValueError naming the file and what is wrong."""
        return read_calibration(path, "nmr6d-prior-calibration", "prior calibration",
                                lambda d: PriorCalibration(
                                    tuple(float(e) for e in d["edges_px"]),
                                    tuple(tuple(float(x) for x in s) for s in d["sigma_q"]),
                                    tuple(int(c) for c in d["counts"])))


def read_calibration(path: str | os.PathLike, fmt: str, what: str,
                     build: Callable[[dict[str, Any]], T]) -> T:
    """``build`` of the JSON file ``path`` whose ``format`` field is ``fmt``; ValueError naming
    the file and what is wrong (``what``: the kind of file, for the message)."""
    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
        if not isinstance(d, dict) or d.get("format") != fmt:
            raise ValueError(f"not a {what} (format field)")
        return build(d)
    except (OSError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: cannot read the {what} ({e})") from None


def q_residuals(K: Intrinsics, sizes: np.ndarray, t_est: np.ndarray,
                t_true: np.ndarray) -> np.ndarray:
    """(N, 3) q(t_est) - q(t_true) of N cars of sizes (N,) px, t (N, 3) metres."""
    coords = ImageCoords(K, sizes)
    return coords.to_q(np.asarray(t_est, np.float64)) - coords.to_q(np.asarray(t_true,
                                                                               np.float64))


def quantile_edges(sizes: np.ndarray, bins: int) -> np.ndarray:
    """The inner edges (px) of ``bins`` size bins of about equal counts (quantiles of
    ``sizes``); repeated sizes can merge two quantiles into one edge, giving fewer bins."""
    return np.unique(np.quantile(np.asarray(sizes, np.float64),
                                 np.linspace(0, 1, bins + 1)[1:-1]))


def check_bins(kind: str, edges: Sequence[float], per_bin: Sequence[Any],
               counts: Sequence[int], what: str) -> None:
    """ValueError (naming ``kind``) unless there is one ``what`` and one count per size bin,
    one edge fewer, and the edges increase."""
    if not (len(edges) + 1 == len(per_bin) == len(counts)):
        raise ValueError(f"{kind}: need one {what} and count per bin, one edge fewer")
    if any(b <= a for a, b in zip(edges, edges[1:], strict=False)):
        raise ValueError(f"{kind}: edges must increase, got {edges}")


def size_bin(edges: Sequence[float] | np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """The bin of each size (px): bin k holds the sizes up to ``edges[k]`` (and above
    ``edges[k - 1]``), the last bin those above ``edges[-1]``."""
    return np.searchsorted(np.asarray(edges, np.float64), np.asarray(sizes, np.float64), "left")


def fit_calibration(residuals: np.ndarray, sizes: np.ndarray, bins: int = 4) -> PriorCalibration:
    """Size bins of about equal counts (quantiles of ``sizes`` px), each with the robust
    sigma (1.4826 x the median absolute residual, per coordinate) of its cars' q residuals
    (N, 3)."""
    r = np.asarray(residuals, np.float64)
    s = np.asarray(sizes, np.float64)
    if r.ndim != 2 or r.shape[1] != 3 or len(r) != len(s) or len(r) < bins:
        raise ValueError(f"fit_calibration: need (N, 3) residuals and N sizes, N >= {bins}; "
                         f"got {r.shape} and {s.shape}")
    edges = quantile_edges(s, bins)
    k = size_bin(edges, s)
    sig, counts = [], []
    for b in range(len(edges) + 1):
        rb = r[k == b]
        if len(rb):
            med = np.median(np.abs(rb), 0)
            sig.append(tuple(float(max(_MIN_SIGMA, _MAD_TO_SIGMA * m)) for m in med))
        else:  # an empty bin keeps the refiner's default scale
            sig.append(tuple(float(x) for x in RefineConfig().prior_sigma))
        counts.append(int(len(rb)))
    return PriorCalibration(tuple(float(e) for e in edges), tuple(sig), tuple(counts))
