"""The Dual Heads Base Model (paper Sec. "Dual Heads Base Model"), in plain torch.

Architecture (see ``docs/detector.md`` for why)
------------------------------------------------
* Backbone: a small ResNet-like network (random init; BasicBlocks) with strides 2, 4, 8, 16, 32
  and an FPN-style top-down path merged at stride 4 (``p2``). The stride-2 stem output (``c1``)
  is kept for the RoI heads.
* 2-D detector: CenterNet-style, anchor-free. At stride 4: a centre heatmap (one class, "car"),
  the log box size and the sub-cell centre offset. Peaks of the heatmap (3x3 max-pool NMS) are
  the detections; their heatmap value is the score.
* RoIAlign (:func:`roi_align`), written with ``torch.nn.functional.grid_sample``, torchvision's
  ``aligned=True`` semantics, fixed ``sampling_ratio``. Each RoI samples ``p2`` (stride 4) and
  ``c1`` (stride 2) at ``roi_size x roi_size`` (14 x 14).
* Instance-segmentation head: box + score (from the detector) and a ``mask_size x mask_size``
  (28 x 28) mask per car, in the box's own frame (Mask R-CNN style).
* 6-DoF head: (i) from the RoI feature alone, the sub-class (car model id, 79 logits) and a unit
  quaternion; (ii) from the RoI feature concatenated with the box in world units
  ``((u - cx) / fx, (v - cy) / fy, w / fx, h / fy)`` (plus the logs of the last two), the
  translation (as 6D-VNet and the paper do).

Frames, units, parameterisations
--------------------------------
* Pixels are corner-origin (pixel (col i, row j) has its centre at (i + 0.5, j + 0.5)), as in
  :mod:`nmr6d.geometry`. Boxes are ``(u0, v0, u1, v1)`` px. The network sees the data image with
  the top ``crop_top_frac`` of its rows removed (no cars there; the paper crops them too),
  resized by ``input_scale`` and zero-padded right / bottom to a multiple of 32
  (:class:`InputTransform`); intrinsics follow (:func:`net_intrinsics`).
* Rotation: unit quaternions (w, x, y, z), scalar first, of R = Rz(c) Ry(b) Rx(a) (camera frame,
  OpenCV). With ``rotation_frame="allocentric"`` (default) the head predicts the rotation
  relative to the viewing ray through the RoI box centre, ``R_allo = R_ray^T R`` with ``R_ray``
  the smallest rotation taking the optical axis (0, 0, 1) to that ray: a crop looks the same for
  the same allocentric rotation wherever it is in the image. Outputs are converted back
  (``R = R_ray R_allo``). ``"egocentric"`` regresses R directly (6D-VNet).
  The loss is sign-invariant: ``min(|q - q*|_1, |q + q*|_1)``.
* Translation t = (x, y, z) metres, camera frame. ``trans_param="ray_logz"`` (default) regresses
  ``((x/z - uc) / bw, (y/z - vc) / bh, log z - log(H0 / bh))`` with (uc, vc, bw, bh) the box in
  world units and ``H0 = 1.5`` m a prior car height; ``"direct"`` regresses ``t / 10``.
  :func:`decode_translation` inverts either.

Losses (:class:`DetectorLoss`)
------------------------------
``L = L_det + L_inst``. ``L_det``: the CenterNet penalty-reduced focal loss on the heatmap
(normalised by the number of cars), L1 on the log size and on the offset, binary cross-entropy on
the 28 x 28 masks. ``L_inst = sum_k (exp(-s_k) L_k + s_k)``, k in (shape, rot, trans), s_k =
log sigma_k^2 learned (:class:`UncertaintyWeights`), initialised so the weights exp(-s_k) start
at 1, 8, 2 (the paper); ``learn=False`` keeps them fixed at those values ("w/o BWL").
L_shape: cross-entropy over the 79 ids; L_rot: the sign-invariant L1 above; L_trans: smooth L1
on the translation parameters. During training the RoI heads run on the ground-truth boxes,
randomly jittered (so they see boxes like the detector's); at inference on the detections.

Modules, one job each, in the order they build on each other: :mod:`.config`
(:class:`DetectorConfig`), :mod:`.inputs` (pre-processing), :mod:`.roi` (RoIAlign),
:mod:`.pose` (rotation / translation parameterisations), :mod:`.network` (backbone, heads,
decoding), :mod:`.loss` (targets, losses, the training module).
"""

from __future__ import annotations

from .config import NUM_CLASSES, DetectorConfig
from .inputs import InputTransform, input_transform, net_intrinsics, prepare_array, prepare_image
from .loss import (
    INST_NAMES,
    LOG_VAR_RANGE,
    PAPER_INIT_WEIGHTS,
    DetectorLoss,
    LossOutput,
    Targets,
    TrainModule,
    UncertaintyWeights,
    focal_loss,
    heatmap_targets,
    jitter_boxes,
)
from .network import (
    TOP_K_CLASSES,
    Backbone,
    BasicBlock,
    DenseOutput,
    Detections,
    DualHeadsDetector,
    RoIHeads,
    RoIOutput,
    decode_centers,
    grow_boxes,
    mask_boxes,
    paste_mask,
)
from .pose import (
    box_features,
    box_world,
    canonical_quat,
    decode_rotation,
    decode_translation,
    encode_rotation,
    encode_translation,
    quat_conj,
    quat_mul,
    ray_quat,
)
from .roi import roi_align, rois_from_boxes

__all__ = [
    "Backbone", "BasicBlock", "DenseOutput", "Detections", "DetectorConfig", "DetectorLoss",
    "DualHeadsDetector", "INST_NAMES", "InputTransform", "LOG_VAR_RANGE", "LossOutput",
    "NUM_CLASSES", "PAPER_INIT_WEIGHTS", "RoIHeads", "RoIOutput", "TOP_K_CLASSES", "Targets",
    "TrainModule", "UncertaintyWeights", "box_features", "box_world", "canonical_quat",
    "decode_centers", "decode_rotation", "decode_translation", "encode_rotation",
    "encode_translation", "focal_loss", "grow_boxes", "heatmap_targets", "input_transform",
    "jitter_boxes", "mask_boxes", "net_intrinsics", "paste_mask", "prepare_array",
    "prepare_image", "quat_conj", "quat_mul", "ray_quat", "roi_align", "rois_from_boxes",
]
