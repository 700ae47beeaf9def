"""The Warp front end: soft and hard rasterisers of packed meshes into packed views.

``batch`` (meshes, views, validation), ``settings`` (:class:`RasterSettings`), ``launch``
(recorded launches, thread shares), ``buffers`` (per-call buffers that grow and shrink),
``soft`` (the production silhouette and soft IoU), ``hard`` (z-buffer), ``variants``
(baselines for the benchmarks and tests), ``torch`` (the autograd bridge; imported on its own,
so this package does not import torch), ``bench`` (the rasteriser benchmark's scene). Imports
only :mod:`kernels`, Warp, numpy and :mod:`nmr6d.geometry`.
"""

from .batch import MeshBatch, ViewSet, mask_values
from .hard import HardCover, HardRaster, hard_cover, hard_rasterize
from .settings import RasterMemoryError, RasterSettings
from .soft import IouOutput, LossGrad, PoseGrad, SoftOutput, SoftRasterizer
from .variants import silhouette_image

__all__ = [
    "HardCover",
    "HardRaster",
    "IouOutput",
    "LossGrad",
    "MeshBatch",
    "PoseGrad",
    "RasterMemoryError",
    "RasterSettings",
    "SoftOutput",
    "SoftRasterizer",
    "ViewSet",
    "hard_cover",
    "hard_rasterize",
    "mask_values",
    "silhouette_image",
]
