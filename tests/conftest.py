"""Fixtures the refiner's tests share (the scene of `tests/scene.py`)."""

from __future__ import annotations

import pytest
from scene import R_TRUE, T_TRUE, car_mesh, render_masks


@pytest.fixture(scope="module")
def car():
    """Model 20's mesh (vertices in the pose frame, faces)."""
    return car_mesh()


@pytest.fixture(scope="module")
def mask(car):
    """The car's hard mask at (R_TRUE, T_TRUE) in the quarter-scale frame."""
    return render_masks([car], [R_TRUE], [T_TRUE])[0]
