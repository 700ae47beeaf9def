"""``--mesh-choice expected``: a car's translation as the mean of its candidate meshes' refined
translations, weighted by the detector's sub-class probabilities and / or the refined IoUs.

With ``--top-k K`` each car is refined once per candidate mesh (its K most probable
sub-classes). The shipped sub-class head is nearly uniform (right for about 8 % of cars), so
no single candidate is much more likely than the next; each candidate's refined translation is
then an estimate of the car's, and their weighted mean has a smaller error than any one of
them (experiments/results/identity_diagnosis.md section 4). An :class:`ExpectedRule` says

* ``weights``: w_k = p_k (the detector's probability of candidate k, 0 when it has none),
  IoU_k (the hard mesh-mask IoU of candidate k at its refined pose, against the binarised
  mask) or p_k IoU_k; normalised over the candidates;
* ``space``: the mean taken in metres (camera frame) or in image-aligned coordinates
  (x / z, y / z, ln z), the ray through the car's centre and its log-depth (what the refiner
  steps and fusion averages in; an affine map of the projected centre, so intrinsics-free);
* ``pose``: where the rotation, model id and class probability come from: the candidate of
  the best refined IoU (``best``: the IoU NMR fitted, as ``--mesh-choice refined`` picks) or
  the first candidate (``top-1``).

:data:`CHOSEN` is the rule the refine stage uses, chosen on the validation split by
``experiments/mesh_expected.py`` among :data:`RULES` (docs/pipeline.md "Which settings").
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

WEIGHTINGS = ("p", "iou", "p*iou")
SPACES = ("metres", "image")
POSES = ("best", "top-1")


@dataclass(frozen=True)
class ExpectedRule:
    """How the candidates' refined translations are averaged (see the module docs)."""

    weights: str = "p"
    space: str = "image"
    pose: str = "best"

    def __post_init__(self) -> None:
        for name, value, allowed in (("weights", self.weights, WEIGHTINGS),
                                     ("space", self.space, SPACES),
                                     ("pose", self.pose, POSES)):
            if value not in allowed:
                raise ValueError(f"ExpectedRule.{name} must be one of {', '.join(allowed)}, "
                                 f"got {value!r}")

    @property
    def name(self) -> str:
        return f"weights {self.weights}, mean in {self.space}, pose of {self.pose}"


#: The fixed set the validation split chooses from.
RULES: tuple[ExpectedRule, ...] = tuple(
    ExpectedRule(w, s, p) for w, s, p in itertools.product(WEIGHTINGS, SPACES, POSES))

#: The rule ``--mesh-choice expected`` uses: the best A3DP-Rel on the validation split among
#: :data:`RULES` (experiments/results/mesh_expected.md: top-5 0.1392 against top-1's 0.1327;
#: the pose of the best refined IoU gave 0.1387 with a better A3DP-Abs, 0.1162 against 0.1130,
#: but the settings are chosen by A3DP-Rel).
CHOSEN = ExpectedRule("p", "image", "top-1")


def candidate_weights(probs: Sequence[float], ious: Sequence[float], weights: str
                      ) -> np.ndarray:
    """(K,) non-negative weights (not normalised) of K candidates of detector probabilities
    ``probs`` and refined IoUs ``ious`` (in [0, 1]) by ``weights`` (:data:`WEIGHTINGS`)."""
    p = np.clip(np.asarray(probs, np.float64), 0.0, None)
    iou = np.clip(np.asarray(ious, np.float64), 0.0, None)
    w = {"p": p, "iou": iou, "p*iou": p * iou}[weights]
    return np.where(np.isfinite(w), w, 0.0)


def mean_translation(ts: np.ndarray, w: np.ndarray, space: str) -> np.ndarray:
    """(3,) metres: the ``w``-weighted mean of the translations ``ts`` (K, 3) m (camera frame,
    z > 0) in ``space`` (:data:`SPACES`); ``w`` (K,) >= 0 with a positive sum."""
    ts = np.asarray(ts, np.float64)
    w = np.asarray(w, np.float64)
    if ts.ndim != 2 or ts.shape[1] != 3 or w.shape != (len(ts),) or not w.sum() > 0:
        raise ValueError(f"mean_translation: need (K, 3) translations and K weights with a "
                         f"positive sum, got {ts.shape} and {w.shape} (sum {w.sum()})")
    w = w / w.sum()
    if space == "metres":
        return w @ ts
    if space != "image":
        raise ValueError(f"mean_translation: space must be one of {', '.join(SPACES)}, "
                         f"got {space!r}")
    if not (ts[:, 2] > 0).all():
        raise ValueError("mean_translation: a translation at or behind the camera (z <= 0)")
    z = np.exp(w @ np.log(ts[:, 2]))
    ray = w @ (ts[:, :2] / ts[:, 2:3])
    return np.array([ray[0] * z, ray[1] * z, z])


def expected_translation(ts: np.ndarray, probs: Sequence[float], ious: Sequence[float],
                         rule: ExpectedRule, fallback: int) -> np.ndarray:
    """(3,) metres: the candidates' translations ``ts`` (K, 3) m averaged by ``rule``; the
    candidate ``fallback``'s own when every weight is 0 (e.g. no candidate has a
    probability) or all candidates agree (exactly, in any space)."""
    ts = np.asarray(ts, np.float64)
    w = candidate_weights(probs, ious, rule.weights)
    if not w.sum() > 0 or (ts == ts[fallback]).all():
        return np.asarray(ts[fallback], np.float64).copy()
    return mean_translation(ts, w, rule.space)


__all__ = ["CHOSEN", "POSES", "RULES", "SPACES", "WEIGHTINGS", "ExpectedRule",
           "candidate_weights", "expected_translation", "mean_translation"]
