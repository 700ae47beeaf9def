"""The refiner's optimisers, each a small class with ``step(t, omega, dL/dt, dL/domega,
active) -> (t, omega)`` that moves only the active cars (rows).

* :class:`SGD` (the paper): plain gradient steps in metres (and radians for omega).
* :class:`Rprop` (ours) and :class:`Adam` step in the image-aligned coordinates of
  :class:`ImageCoords`, q = (u_c / S, v_c / S, ln z), where a step of 0.02 is 2 % of the car's
  size sideways or 2 % of its depth for near and far cars alike.
* :class:`TranslationPrior`: the penalty that keeps a car near its given translation.

t (B, 3) metres, camera frame (OpenCV); omega (B, 3) rad, a left so(3) increment; the loss is
L = -IoU (+ the prior). docs/refiner.md, "Optimisers", says why.
"""

from __future__ import annotations

import numpy as np

from nmr6d.geometry import Intrinsics, project

from .types import RefineConfig


class ImageCoords:
    """q = (u_c / S, v_c / S, ln z) of translations t (B, 3) m: (u_c, v_c) the projection of t
    (px), S (B,) each car's long side on the image (px, at least 1), z the depth (m)."""

    def __init__(self, K: Intrinsics, sizes: np.ndarray):
        self.K, self.S = K, np.maximum(sizes, 1.0)

    def to_q(self, t: np.ndarray) -> np.ndarray:
        """(B, 3) q of t (B, 3) m; a row behind the camera is taken at z = 1 (never stepped)."""
        z = np.where(t[:, 2] > 0, t[:, 2], 1.0)
        uv, _ = project(np.stack([t[:, 0], t[:, 1], z], 1), self.K)
        return np.stack([uv[:, 0] / self.S, uv[:, 1] / self.S, np.log(z)], 1)

    def from_q(self, q: np.ndarray) -> np.ndarray:
        """(B, 3) t in metres of q (B, 3)."""
        K = self.K
        z = np.exp(q[:, 2])
        return np.stack([z * (q[:, 0] * self.S - K.cx) / K.fx,
                         z * (q[:, 1] * self.S - K.cy) / K.fy, z], 1)

    def grad_q(self, t: np.ndarray, gt: np.ndarray) -> np.ndarray:
        """dL/dq (B, 3) from dL/dt (B, 3, per metre): dt/du = (z / fx, 0, 0),
        dt/dv = (0, z / fy, 0), dt/dln z = t."""
        K, z = self.K, t[:, 2]
        return np.stack([gt[:, 0] * z / K.fx * self.S, gt[:, 1] * z / K.fy * self.S,
                         (gt * t).sum(1)], 1)


class TranslationPrior:
    """``weight / 2 * sum(((q - q0) / sigma)^2)`` per car: q the image-aligned coordinates of
    t, q0 those of the given translation t0 (B, 3) m, sigma (3,) or per car (B, 3) in q's
    units."""

    def __init__(self, coords: ImageCoords, t0: np.ndarray, weight: float,
                 sigma: tuple[float, float, float] | np.ndarray):
        self.coords, self.weight = coords, weight
        self.q0 = coords.to_q(t0)
        self.isig2 = 1.0 / np.asarray(sigma, np.float64) ** 2

    def penalty(self, t: np.ndarray) -> np.ndarray:
        """(B,) the penalty at t (B, 3) m."""
        dq = self.coords.to_q(t) - self.q0
        return 0.5 * self.weight * (dq**2 * self.isig2).sum(1)

    def grad_q(self, t: np.ndarray) -> np.ndarray:
        """(B, 3) the penalty's gradient in q."""
        return self.weight * (self.coords.to_q(t) - self.q0) * self.isig2


class SGD:
    """The paper's step: ``t -= lr * dL/dt`` (lr m^2 per unit IoU), and with ``rotation``
    ``omega -= lr_rot * dL/domega``."""

    def __init__(self, cfg: RefineConfig):
        self.lr, self.lr_rot, self.rotation = cfg.lr, cfg.lr_rot, cfg.rotation

    def step(self, t, omega, gt, go, active):
        t, omega = t.copy(), omega.copy()
        t[active] -= self.lr * gt[active]
        if self.rotation:
            omega[active] -= self.lr_rot * go[active]
        return t, omega


class _ImageAligned:
    """A step in q (and omega): the subclass's ``direction`` maps the gradient (B, n) in
    (q, omega) to the step d (B, n), zero in inactive rows."""

    def __init__(self, cfg: RefineConfig, coords: ImageCoords, prior: TranslationPrior | None,
                 B: int):
        self.coords, self.prior, self.rotation = coords, prior, cfg.rotation
        n = 6 if cfg.rotation else 3
        base = [cfg.adaptive_step] * 3 + [cfg.adaptive_step_rot] * 3
        self.delta = np.tile(np.array(base[:n]), (B, 1))

    def direction(self, g: np.ndarray, active: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def step(self, t, omega, gt, go, active):
        t, omega = t.copy(), omega.copy()
        g = self.coords.grad_q(t, gt)
        if self.prior is not None:  # L = -IoU + prior: its gradient in q
            g = g + self.prior.grad_q(t)
        if self.rotation:
            g = np.concatenate([g, go], 1)
        d = self.direction(g, active)
        q = self.coords.to_q(t) - d[:, :3]
        t[active] = self.coords.from_q(q)[active]
        if self.rotation:
            omega[active] -= d[active, 3:]
        return t, omega


class Rprop(_ImageAligned):
    """iRprop-: a per-coordinate step size, x 1.2 while the gradient's sign holds, x 0.5 and no
    step on a sign change, kept in [1e-4, 5] x the initial step."""

    def __init__(self, cfg: RefineConfig, coords: ImageCoords, prior: TranslationPrior | None,
                 B: int):
        super().__init__(cfg, coords, prior, B)
        self.prev_g = np.zeros_like(self.delta)
        self.delta0 = self.delta.copy()
        self.dmax = 5.0 * self.delta
        self.dmin = 1e-4 * self.delta

    def converged(self, tol: float) -> np.ndarray:
        """(B,) True where every step size is below ``tol`` times its initial one."""
        return np.all(self.delta < tol * self.delta0, axis=1)

    def direction(self, g: np.ndarray, active: np.ndarray) -> np.ndarray:
        a = active
        prod = g * self.prev_g
        grow, shrink = prod > 0, prod < 0
        dl = self.delta.copy()
        dl[grow] = np.minimum(dl[grow] * 1.2, self.dmax[grow])
        dl[shrink] = np.maximum(dl[shrink] * 0.5, self.dmin[shrink])
        g = np.where(shrink, 0.0, g)
        self.delta[a], self.prev_g[a] = dl[a], g[a]
        d = np.zeros_like(g)
        d[a] = np.sign(g[a]) * dl[a]
        return d


class Adam(_ImageAligned):
    """Adam (beta 0.9 / 0.999), lr the initial step."""

    def __init__(self, cfg: RefineConfig, coords: ImageCoords, prior: TranslationPrior | None,
                 B: int):
        super().__init__(cfg, coords, prior, B)
        self.k = 0
        self.m = np.zeros_like(self.delta)
        self.v = np.zeros_like(self.delta)

    def direction(self, g: np.ndarray, active: np.ndarray) -> np.ndarray:
        a = active
        self.k += 1
        b1, b2 = 0.9, 0.999
        self.m[a] = b1 * self.m[a] + (1 - b1) * g[a]
        self.v[a] = b2 * self.v[a] + (1 - b2) * g[a] ** 2
        mh = self.m[a] / (1 - b1 ** self.k)
        vh = self.v[a] / (1 - b2 ** self.k)
        d = np.zeros_like(g)
        d[a] = self.delta[a] * mh / (np.sqrt(vh) + 1e-12)
        return d


def make_optimizer(cfg: RefineConfig, K: Intrinsics, sizes: np.ndarray, t0: np.ndarray,
                   prior_sigma: np.ndarray | None = None
                   ) -> tuple[SGD | Rprop | Adam, TranslationPrior | None]:
    """The optimiser ``cfg.optimizer`` for B = len(t0) cars of sizes (B,) px on the image, and
    the translation prior about t0 (B, 3) m (None when ``cfg.prior_weight`` is 0) with
    ``prior_sigma`` (B, 3) per car in q's units (default: ``cfg.prior_sigma`` for all)."""
    coords = ImageCoords(K, sizes)
    sigma = cfg.prior_sigma if prior_sigma is None else np.asarray(prior_sigma, np.float64)
    prior = (TranslationPrior(coords, t0, cfg.prior_weight, sigma)
             if cfg.prior_weight > 0 else None)
    if cfg.optimizer == "sgd":
        return SGD(cfg), prior
    cls = Rprop if cfg.optimizer == "rprop" else Adam
    return cls(cfg, coords, prior, len(t0)), prior
