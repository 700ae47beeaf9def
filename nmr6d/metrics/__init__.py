"""A3DP-Abs (ApolloScape 3D car instance) and A3DP-Rel (Kaggle PKU/Baidu) metrics.

Both follow docs/metrics.md ("A3DP-Abs", "A3DP-Rel") rule for rule; the matching loops are
vectorised over images, area ranges and criteria, so 2,000 images of 12 cars evaluate in well
under a second per metric on one core (``experiments/bench_metrics.py``).

Poses are ``a b c x y z`` (radians, metres, OpenCV camera frame; R = Rz(c) Ry(b) Rx(a)).

Modules (one job each; everything public is importable from ``nmr6d.metrics``):
``common`` (thresholds, image order, batching), ``distances`` (pose distances of both
metrics), ``simmat`` (the shape similarity matrix: validation, ``sim_mat.txt`` files),
``a3dp_abs`` (matching, COCO accumulation, :class:`AbsResult`), ``a3dp_rel`` (matching,
average precision, :class:`RelResult`), ``area`` (:func:`mesh_area`).

A3DP-Abs
--------
* Pair distances: shape similarity ``sim_mat[pred_id, gt_id]``; translation ``|t_p - t_g|`` in
  metres; rotation ``2 acos(|q_p . q_g|)`` in degrees. The acos argument is clipped to [0, 1] by
  default. ``official_acos=True`` uses the official expression ``|1 - |q_p - q_g|^2 / 2|``
  (its quaternion formula, no clip): the argument can exceed 1 by rounding and give NaN, and a
  NaN distance never matches (every comparison with NaN is false, as in the official code). In
  float64 this happens for many pairs of identical rotations written with an angle of +pi vs -pi.
  ``official_float32=True`` also casts the poses to float32 first, as the official code does
  (``np.array(..., dtype=np.float32)``); with that cast the +pi / -pi pairs come out about
  1e-5 degrees apart instead of NaN, and distances within ~1e-6 of a threshold may flip.
* 10 joint criteria c_i: shape >= 0.50 + 0.05 i, translation <= 2.8 - 0.3 i m, rotation
  <= 50 - 5 i deg (inclusive; the values are the official ``np.linspace`` ones).
* Per image and criterion: predictions by score descending (stable), at most 100; for each, the
  best so far is the criterion; walk the unmatched GTs (ignored ones last, stable); a GT replaces
  the best when all three of its distances are at least as good; once the best is an unignored GT
  the walk stops at the first ignored one; the last winner is matched.
  (The released dataset-api code resets the best so far per criterion only, carrying it from one
  prediction to the next; ``official_carryover=True`` reproduces that.)
* COCO accumulation over images sorted by ``ImageId + ".json"`` (the official ``sorted(listdir)``
  order, which decides the order of equal scores across images), 101 recall points, area ranges
  all / small [0, 64^2] / medium [64^2, 192^2] / large [192^2, 1e10] px (bounds inclusive on both
  sides, as the official test ``area < lo or area > hi``), maxDets 1 / 10 / 100.
  Undefined values (no unignored GT in a range, or no image at all) are -1, as the official code.
  Precision is ``TP / (TP + FP + eps)`` as in the official code, so a perfect set of one or two
  cars scores 1 - 1e-16 rather than exactly 1.

A3DP-Rel
--------
* Relative translation ``|t_p - t_g| / |t_g|``; rotation: the angle of q_p^-1 q_g,
  ``2 acos(clip(w))`` degrees folded to ``360 - angle`` above 180.
* 10 pairs: translation < 0.10 - 0.01 i and rotation < 50 - 5 i (strict).
* Per pair and image: predictions by confidence descending (stable); each takes the nearest
  remaining GT by relative translation alone (ties: the first in GT order); TP when both distances
  are under the thresholds (the GT is removed), else FP (the GT stays); no remaining GT -> FP.
* AP_i = :func:`average_precision` (sklearn's ``average_precision_score``) * n_TP / n_GT, 0 when
  no TP; mAP = mean of the 10.

Images present only in the predictions count as images without ground truth (their predictions
are false positives); images only in the ground truth count as all missed.
"""

from __future__ import annotations

from nmr6d.metrics.a3dp_abs import AbsResult, abs_match_image, evaluate_abs
from nmr6d.metrics.a3dp_rel import RelResult, average_precision, evaluate_rel, rel_match_image
from nmr6d.metrics.area import mesh_area
from nmr6d.metrics.common import (
    ABS_ROT_THRS,
    ABS_SHAPE_THRS,
    ABS_TRANS_THRS,
    AREA_RANGES,
    MAX_DETS,
    N_CRITERIA,
    REC_THRS,
    REL_ROT_THRS,
    REL_TRANS_THRS,
)
from nmr6d.metrics.distances import abs_pair_distances, abs_rotation_distance, rel_pair_distances
from nmr6d.metrics.simmat import check_sim_mat

#: Distance entries per padded batch of images (~4M: 32 MB per float64 array). Read by
#: ``common._size_groups`` at call time, so setting it here takes effect.
_BATCH_ELEMENTS = 1 << 22

__all__ = [
    "ABS_ROT_THRS", "ABS_SHAPE_THRS", "ABS_TRANS_THRS", "AREA_RANGES", "MAX_DETS", "N_CRITERIA",
    "REC_THRS", "REL_ROT_THRS", "REL_TRANS_THRS", "AbsResult", "RelResult", "abs_match_image",
    "abs_pair_distances", "abs_rotation_distance", "average_precision", "check_sim_mat",
    "evaluate_abs", "evaluate_rel", "mesh_area", "rel_match_image", "rel_pair_distances",
]
