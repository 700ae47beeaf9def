"""The Fig. 5 overlays carry their legend: a swatch of every colour they paint, in the top-left
corner, labelled or not as the image has labels."""

from __future__ import annotations

import numpy as np

from nmr6d.detections import ImageDetections
from nmr6d.geometry import Intrinsics
from nmr6d.overlay import draw_overlay, legend_items


def _colours(img: np.ndarray) -> set[tuple[int, int, int]]:
    return {tuple(int(c) for c in p) for p in img.reshape(-1, 3)}


def test_overlay_draws_a_legend_of_its_colours():
    K = Intrinsics.kaggle(0.25)
    W, H = int(K.width), int(K.height)
    rgb = np.full((H, W, 3), 200, np.uint8)
    empty = ImageDetections(W, H, K, [])
    plain = draw_overlay(rgb, empty, empty, {}, None, with_legend=False)
    assert np.all(plain == int(0.55 * 200))  # nothing but the dimmed image
    for gt in (None, []):
        img = draw_overlay(rgb, empty, empty, {}, gt)
        corner = img[: H // 6, : W // 4]
        for colour, _ in legend_items(gt is not None):
            assert colour in _colours(corner), colour
        np.testing.assert_array_equal(img[H // 6:], plain[H // 6:])  # the legend stays there
    labelled = {c for c, _ in legend_items(True)} - {c for c, _ in legend_items(False)}
    unlabelled = draw_overlay(rgb, empty, empty, {}, None)[: H // 6, : W // 4]
    assert not labelled & _colours(unlabelled)
