"""The refiner's change of variables: ``ImageCoords.grad_q`` (dL/dq from dL/dt, q = (u_c / S,
v_c / S, ln z)) against central finite differences of L(from_q(q)), in float64."""

from __future__ import annotations

import numpy as np

from nmr6d.geometry import Intrinsics
from nmr6d.refine.optim import ImageCoords


def test_grad_q_matches_finite_differences():
    K = Intrinsics(520.0, 480.0, 300.0, 210.0, 640, 420)
    rng = np.random.default_rng(0)
    B = 3
    t = np.stack([rng.uniform(-3, 3, B), rng.uniform(-1, 2, B), rng.uniform(6, 30, B)], 1)
    sizes = np.array([40.0, 120.0, 75.0])
    st = ImageCoords(K, sizes)
    # a smooth loss of t with a known gradient: L = a . t + 0.5 |M t|^2 per car
    a = rng.normal(size=(B, 3))
    M = rng.normal(size=(B, 3, 3))

    def loss(tt: np.ndarray) -> np.ndarray:
        mt = np.einsum("bij,bj->bi", M, tt)
        return (a * tt).sum(1) + 0.5 * (mt**2).sum(1)

    gt = a + np.einsum("bji,bj->bi", M, np.einsum("bij,bj->bi", M, t))
    q = st.to_q(t)
    np.testing.assert_allclose(st.from_q(q), t, rtol=1e-12)
    h = 1e-6
    fd = np.zeros_like(q)
    for i in range(3):
        e = np.zeros_like(q)
        e[:, i] = h
        fd[:, i] = (loss(st.from_q(q + e)) - loss(st.from_q(q - e))) / (2 * h)
    g = st.grad_q(t, gt)
    assert np.abs(fd).min() > 1e-3  # every component is exercised
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)
