"""Detection records (:mod:`nmr6d.detections`) as the refiner's inputs: which detections the
``nmr6d refine`` stage refines and why it leaves the others (the reason codes), and each one's
:class:`~nmr6d.refine.types.CarInput` (mesh, rotation, translation in metres in the OpenCV
camera frame, binarised mask in the image frame, px).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from nmr6d.detections import DetectionRecord, ImageDetections

# Reasons a detection is not refined.
K_EMPTY_MASK = "empty_mask"
K_OUTSIDE = "mask_outside_frame"
K_UNKNOWN_MODEL = "unknown_model"
K_BAD_POSE = "invalid_pose"
K_LOW_SCORE = "below_min_score"
K_BAD_MASK = "invalid_mask"
K_NO_PROBS = "no_mask_probs"  # --mask-target soft, but the detection has no probabilities


def check_detection(d: DetectionRecord, im: ImageDetections, models: Mapping[int, Any],
                    min_score: float) -> str:
    """Why ``d`` cannot (or should not) be refined, or "" when it can."""
    if d.score < min_score:
        return K_LOW_SCORE
    if not (np.all(np.isfinite(d.pose)) and np.all(np.isfinite(d.quat))):
        return K_BAD_POSE
    if int(d.model_id) not in models:
        return K_UNKNOWN_MODEL
    if d.mask_window.size == 0 or not d.mask_window.any():
        return K_EMPTY_MASK
    u, v = d.mask_origin
    h, w = d.mask_window.shape
    if u >= im.width or v >= im.height or u + w <= 0 or v + h <= 0 or u < 0 or v < 0:
        return K_OUTSIDE
    return ""


def refinable_cars(im: ImageDetections, models: Mapping[int, Any],
                   min_score: float = 0.0, sized: bool = False) -> tuple[list[int], list[Any]]:
    """The detections of ``im`` that the stage would refine (:func:`check_detection` passes
    and the mask is valid) with their predicted model's mesh (``sized``: scaled to their
    predicted size, :func:`car_input`): (their indices, their :class:`CarInput`)."""
    idx, cars = [], []
    for j, d in enumerate(im.detections):
        if check_detection(d, im, models, min_score):
            continue
        try:
            cars.append(car_input(d, models[d.model_id], sized))
        except ValueError:  # the stage keeps it with the reason K_BAD_MASK
            continue
        idx.append(j)
    return idx, cars


def car_input(d: DetectionRecord, model: Any, sized: bool = False) -> Any:
    """The refiner's input for detection ``d`` with ``model``'s mesh and its binarised mask;
    ``sized``: the mesh scaled per axis to the detection's predicted size ``d.dims`` when it
    has one (:meth:`nmr6d.corpus.CarModel.scaled_to`; the stage's ``mesh_size="dims"``)."""
    from nmr6d.geometry import quat_to_matrix
    from nmr6d.refine.types import CarInput

    if sized and d.dims is not None:
        model = model.scaled_to(d.dims)
    return CarInput(model.pose_vertices(), model.faces, quat_to_matrix(d.quat), d.t,
                    d.mask_window, d.box, int(model.model_id), d.mask_origin)
