"""The detections format (nmr6d.detections) on hand-built records, field by field: every field
survives the file exactly (an ensembled detection's source 0 included), and a mask window is
placed in the whole image exactly, clipped at every edge."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nmr6d.detections import (
    DetectionRecord,
    ImageDetections,
    RefineInfo,
    image_from_json,
    image_to_json,
)
from nmr6d.geometry import Intrinsics

K = Intrinsics(100.0, 110.0, 5.0, 10.0, 10, 20)


def rec(*, source: int | None = None, origin=(8, 1), window=None) -> DetectionRecord:
    win = np.array([[1, 0, 1, 1], [0, 1, 1, 0], [1, 1, 0, 1]], bool) if window is None else window
    probs = np.arange(16, dtype=np.float64).reshape(4, 4) / 15.0
    return DetectionRecord((7.5, 0.25, 12.0, 4.5), 0.875, 12, 0.625,
                           np.array([0.5, 0.5, -0.5, 0.5]), np.array([0.1, -0.2, 3.0, 1.5, 0.25,
                                                                      12.0]),
                           win, origin, [(12, 0.625), (40, 0.25)], 123.0,
                           RefineInfo(0.5, 0.75, 7, "ensembled", "gwme"), source, probs)


def _round_trip(d: DetectionRecord) -> DetectionRecord:
    im = ImageDetections(K.width, K.height, K, [d])
    return image_from_json(json.loads(json.dumps(image_to_json(im))), "test").detections[0]


@pytest.mark.parametrize("source", [None, 0, 2])
def test_every_field_survives_the_file(source) -> None:
    d = rec(source=source)
    b = _round_trip(d)
    assert b.source == source
    assert (b.box, b.score, b.model_id, b.class_prob, b.mask_origin, b.top_models, b.area) == (
        d.box, d.score, d.model_id, d.class_prob, d.mask_origin, d.top_models, d.area)
    assert b.refine == d.refine
    np.testing.assert_array_equal(b.quat, d.quat)
    np.testing.assert_array_equal(b.pose, d.pose)
    np.testing.assert_array_equal(b.mask_window, d.mask_window)
    # probabilities to the nearest 1/255 (k / 15 is a multiple of 17 / 255: exact)
    np.testing.assert_array_equal(b.mask_probs, d.mask_probs.astype(np.float32))
    assert ("source" in image_to_json(ImageDetections(10, 20, K, [d]))["detections"][0]) == (
        source is not None)


def test_mask_probs_round_to_the_nearest_level() -> None:
    d = rec()
    d.mask_probs = np.full((2, 2), 0.4 / 255)  # 0.4 of a level: rounds down, 0.6 up
    d.mask_probs[1, 1] = 0.6 / 255
    np.testing.assert_array_equal(_round_trip(d).mask_probs,
                                  np.array([[0, 0], [0, 1 / 255]], np.float32))


def test_full_mask_places_and_clips_the_window() -> None:
    d = rec()  # a 3 x 4 window at (u, v) = (8, 1) in a 10 x 20 image: its 2 right columns off
    want = np.zeros((20, 10), bool)
    want[1:4, 8:10] = d.mask_window[:, :2]
    np.testing.assert_array_equal(d.full_mask(10, 20), want)
    # off the bottom (rows 18, 19 of 20 in), and wholly inside
    low = rec(origin=(2, 18))
    want = np.zeros((20, 10), bool)
    want[18:20, 2:6] = low.mask_window[:2]
    np.testing.assert_array_equal(low.full_mask(10, 20), want)
    inside = rec(origin=(0, 0))
    assert inside.full_mask(10, 20)[:3, :4].tolist() == inside.mask_window.tolist()
    assert inside.full_mask(10, 20).sum() == inside.mask_window.sum()
