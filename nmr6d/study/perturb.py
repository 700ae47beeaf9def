"""Start poses and masks the way a detector's heads err, seeded per image and car.

* :func:`perturb_pose`: a regressor-like start pose: depth z (1 + e), e = +-``z_error`` x
  U(0.5, 1.5) with a random sign; lateral x + N(0, (``lateral`` z)^2), y + N(0, (``lateral``
  z / 2)^2) metres; rotation exp([omega]) R, omega about a random axis with |omega| =
  ``rot_deg`` x U(0.5, 1.5) degrees.
* :func:`degrade_mask`: an instance-mask head's mask: the signed distance to the boundary
  shifted by +-``offset_frac`` x the box's long side plus smooth boundary noise, thresholded,
  then resampled to the detector's 28 x 28 box-frame mask and pasted back bilinearly.
* :func:`given_mask`: the degraded mask a study hands the refiner (the GT mask when the
  degraded one comes out empty).

Every draw comes from :func:`car_rng` (seed, image, car, salt), so the start poses and masks
do not depend on which pipelines or conditions run. Protocol: ``docs/experiments.md``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from nmr6d.geometry import so3_exp
from nmr6d.refine import mask_box

SALT_POSE, SALT_MASK = 0x504F5345, 0x4D41534B  # "POSE", "MASK"
DETECTOR_MASK_PX = 28  # the detector's box-frame mask resolution (nmr6d.detector)


def car_rng(seed: int, image_index: int, car_index: int, salt: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(image_index), int(car_index), int(salt)])


def perturb_pose(R: np.ndarray, t: np.ndarray, rng: np.random.Generator, z_error: float,
                 lateral: float, rot_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Regressor-like start pose (see the module docstring): R (3, 3), t (3,) metres -> (R0, t0)."""
    z = float(t[2])
    sign = 1.0 if rng.random() < 0.5 else -1.0
    e = sign * z_error * rng.uniform(0.5, 1.5)
    t0 = np.array([t[0] + rng.normal(0.0, lateral * z), t[1] + rng.normal(0.0, 0.5 * lateral * z),
                   z * (1.0 + e)])
    axis = rng.normal(size=3)
    axis /= max(np.linalg.norm(axis), 1e-12)
    ang = math.radians(rot_deg) * rng.uniform(0.5, 1.5)
    return so3_exp(axis * ang) @ R, t0


def degrade_mask(mask: np.ndarray, rng: np.random.Generator, offset_frac: float = 0.04,
                 noise_frac: float = 0.04) -> np.ndarray:
    """Detector-like degradation of a bool (H, W) mask (see the module docstring); bool (H, W)."""
    box = mask_box(mask)
    if box is None:
        return mask.copy()
    H, W = mask.shape
    size = max(box[2] - box[0], box[3] - box[1])
    pad = int(math.ceil(4 + 0.25 * size))
    u0, v0 = max(box[0] - pad, 0), max(box[1] - pad, 0)
    u1, v1 = min(box[2] + pad, W), min(box[3] + pad, H)
    crop = mask[v0:v1, u0:u1].astype(np.uint8)
    inside = cv2.distanceTransform(crop, cv2.DIST_L2, 5)
    outside = cv2.distanceTransform(1 - crop, cv2.DIST_L2, 5)
    sdf = np.where(crop > 0, inside - 0.5, -(outside - 0.5)).astype(np.float32)
    off = rng.uniform(-1.0, 1.0) * max(0.75, offset_frac * size)
    amp = max(0.75, noise_frac * size)
    cell = max(3.0, 0.15 * size)
    gh, gw = int(math.ceil(crop.shape[0] / cell)) + 2, int(math.ceil(crop.shape[1] / cell)) + 2
    noise = cv2.resize(rng.normal(size=(gh, gw)).astype(np.float32),
                       (crop.shape[1], crop.shape[0]), interpolation=cv2.INTER_CUBIC)
    noise *= amp / max(float(noise.std()), 1e-6)
    deg = (sdf + off + noise) > 0
    out = np.zeros_like(mask, dtype=bool)
    b2 = mask_box(deg)
    if b2 is None:
        return out
    # the detector's 28 x 28 box-frame mask, pasted back bilinearly (threshold 0.5)
    a0, c0, a1, c1 = b2
    sub = deg[c0:c1, a0:a1].astype(np.float32)
    small = cv2.resize(sub, (DETECTOR_MASK_PX, DETECTOR_MASK_PX), interpolation=cv2.INTER_AREA)
    back = cv2.resize(small, (a1 - a0, c1 - c0), interpolation=cv2.INTER_LINEAR) > 0.5
    out[v0 + c0:v0 + c1, u0 + a0:u0 + a1] = back
    return out


def given_mask(gt: np.ndarray, seed: int, image_index: int, car_index: int,
               offset_frac: float, noise_frac: float) -> tuple[np.ndarray, bool]:
    """The degraded mask of car ``car_index`` of image ``image_index`` (bool (H, W)) and whether
    it fell back to the GT mask ``gt`` (the degraded one came out empty)."""
    d = degrade_mask(gt, car_rng(seed, image_index, car_index, SALT_MASK), offset_frac,
                     noise_frac)
    if not d.any():
        return gt, True
    return d, False
