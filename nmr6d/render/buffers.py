"""The rasteriser's per-call buffers: per-pixel buffers and the production forward's pair
records, each grown on demand (with slack) and shrunk back after a large call."""

from __future__ import annotations

import numpy as np
import warp as wp

from .settings import RasterMemoryError

_INT32_MAX = (1 << 31) - 1
# per-pixel buffers larger than this (elements) shrink back when a call needs under a quarter
_SHRINK_MIN = 1 << 20  # (smaller ones are a few MB: not worth reallocating)


class Pixels:
    """Per-pixel buffers: views of the first n_pixels of buffers that only grow (a quarter
    beyond the need), or shrink back when a call needs under a quarter of what is held, so a
    refiner whose windows change size by a pixel a step does not reallocate every step.

    trans [n]: the production scatter's accumulator, one for all thread bands (a
    transmittance with the "product" accumulation; a log-sum with "logsum", which the
    per-pixel pass turns into the transmittance in place); alpha [n]: the shared output;
    dA [cap]: dA/dlogsum; sat [n] int32: saturation marks (a bound pass's, variants only);
    satsum [n_sat] int32: summed-area tables of the unsaturated pixels; cover [n] int32;
    mask, weight [n]: the IoU targets."""

    def __init__(self, device, scalar, np_dtype, nb: int):
        self.device, self.scalar, self.nb = device, scalar, nb
        self.itemsize = np.dtype(np_dtype).itemsize
        self.cap = self.sat_cap = 0
        self.n = self.n_sat = -1

    def nbytes(self, cap: int, sat_cap: int) -> int:
        """Bytes of the buffers for ``cap`` pixels and ``sat_cap`` summed-area entries (a
        fresh output per call counted too, and a bound pass's share buffers)."""
        per_pixel = self.itemsize * (2 * self.nb + 8) + 4 * 2
        return cap * per_pixel + 4 * sat_cap

    def needs(self, n: int, ns: int) -> tuple[bool, bool]:
        """(the pixel buffers, the summed-area tables) must be reallocated for this size."""
        def change(need: int, cap: int) -> bool:
            return need > cap or (cap > _SHRINK_MIN and 4 * need < cap)

        return change(n, self.cap), change(ns, self.sat_cap)

    def ensure(self, n: int, ns: int) -> None:
        d, sc = self.device, self.scalar
        grow, grow_sat = self.needs(n, ns)
        if grow:
            cap = n + n // 4
            self._trans = wp.zeros(cap, dtype=sc, device=d, requires_grad=True)
            self._alpha = wp.zeros(cap, dtype=sc, device=d, requires_grad=True)
            self._base = {name: wp.zeros(cap, dtype=dt, device=d)
                          for name, dt in (("dA", sc), ("sat", wp.int32), ("cover", wp.int32),
                                           ("mask", sc), ("weight", sc))}
            self.cap = cap
        if grow_sat:
            self._satsum = wp.zeros(ns + ns // 4, dtype=wp.int32, device=d)
            self.sat_cap = ns + ns // 4
        self.trans = self._trans[:n]
        self.alpha = self._alpha[:n]
        self.dA = self._base["dA"]  # (the kernels index below n)
        self.sat = self._base["sat"][:n]
        self.cover = self._base["cover"][:n]
        self.mask, self.weight = self._base["mask"][:n], self._base["weight"][:n]
        self.satsum = self._satsum[:ns]
        self.sat.zero_()
        self.n, self.n_sat = n, ns


class Records:
    """The production forward's pair records (``kernels.soft.scatter_rec``), one buffer row per
    thread's band: rec [bands, cap] vec3 and pix [bands, cap] int32, face [bands, F] vec2i (each
    face's first slot and count in the band), count: one int64 counter per band, each on a cache
    line of its own (8 int64 = 64 bytes apart: counters sharing a line would bounce it between
    the cores). Each face reserves its grown box's pixels; 128 a face covers a car's faces in a
    256 px window. Allocated uninitialised: the system commits only the pages written."""

    def __init__(self, device, vec3, n_faces: int, nb: int):
        self.device, self.vec3, self.nb = device, vec3, nb
        self.face = wp.zeros((nb, n_faces), dtype=wp.vec2i, device=device)
        self.face_k = [self.face[k] for k in range(nb)]
        self.count = wp.zeros(nb * 8, dtype=wp.int64, device=device)
        self.count_k = [self.count[8 * k : 8 * k + 1] for k in range(nb)]
        self.base_cap = 128 * (n_faces // nb + 1)
        self.cap = 0
        self.shrink = 0  # a smaller capacity to take at the next forward
        self.grow(self.base_cap)

    def nbytes(self, cap: int, np_dtype) -> int:
        """Bytes of the records for ``cap`` records per share."""
        return self.nb * cap * (3 * np.dtype(np_dtype).itemsize + 4)

    def grow(self, cap: int) -> None:
        """Room for ``cap`` records a share (16 bytes a record in float32)."""
        if cap > _INT32_MAX:  # the kernels index records with int32
            raise RasterMemoryError(f"{cap} pair records a share overflow the kernels' int32 "
                                    "record index: render fewer or smaller views per call")
        self.cap, self.shrink = cap, 0
        self.rec = wp.empty((self.nb, cap), dtype=self.vec3, device=self.device)
        self.pix = wp.empty((self.nb, cap), dtype=wp.int32, device=self.device)
        self.k = [(self.rec[k], self.pix[k]) for k in range(self.nb)]

    def after(self, need: int) -> None:
        """Plan to shrink at the next forward when this call needed under a quarter."""
        self.shrink = (max(need + need // 4, self.base_cap)
                       if self.cap > max(_SHRINK_MIN, self.base_cap) and 4 * need < self.cap
                       else 0)
