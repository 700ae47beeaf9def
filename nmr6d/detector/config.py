"""The Dual Heads Base Model's settings (:class:`DetectorConfig`): architecture sizes, the input
transform, the parameterisations, the losses' weights and the decoding thresholds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from nmr6d.geometry import KAGGLE_HEIGHT, KAGGLE_TOP_CROP

NUM_CLASSES = 79
#: The dimensions head's reference size (width x, height y, length z; metres, the car's stored
#: frame): about the mean bounding box of the 79 models; the head regresses log(dims / this).
DIMS_PRIOR = (1.95, 1.55, 4.6)


@dataclass(frozen=True)
class DetectorConfig:
    """Architecture and pre-processing of the detector (stored in every checkpoint).

    Attributes:
        widths: channels of the stem (stride 2) and the four stages (strides 4, 8, 16, 32).
        blocks: BasicBlocks per stage (strides 4 .. 32).
        fpn_channels: channels of the merged stride-4 map ``p2``.
        head_channels: channels of the shared centre-head conv.
        roi_size: RoIAlign output (roi_size x roi_size); the mask is ``2 * roi_size`` square.
        sampling_ratio: RoIAlign samples per bin along each axis (fixed, >= 1).
        mask_channels: channels of the mask head.
        pose_channels: channels of the pose head's convs; ``pose_fc``: its FC width.
        num_classes: sub-classes (car model ids 0..78).
        rotation_frame: "allocentric" (default) or "egocentric" (see module docs).
        trans_param: "ray_logz" (default) or "direct" (see module docs).
        prior_height: H0 in metres for "ray_logz".
        crop_top_frac: fraction of the image rows cut at the top (1480 / 2710 for Kaggle).
        input_scale: network pixels per data-image pixel.
        pad_multiple: network input padded to a multiple of this (the total stride).
        max_detections: peaks kept per image; ``score_threshold``: minimum score kept.
        box_refine: mask-box refinement passes at inference (0: the regressed boxes as they
            are); each pass runs the mask head on the box grown by ``box_refine_grow`` (about
            its centre) and replaces the box by the tight box of that mask (> 0.5), so a box
            regressed too small or too large (occluded cars) snaps to the car's visible pixels.
        dims_head: the car-dimensions head (the car's width, height and length in metres,
            regressed as log ratios to :data:`DIMS_PRIOR`); off in checkpoints made before it.
        identity_head: the sub-class logits come from the identity head
            (:class:`nmr6d.detector.identity.IdentityHead`: a ``mask_size`` RoI, the mask
            logits, the 6-DoF head's features), trained on its own on a frozen detector
            (:mod:`nmr6d.train.identity`); off: the 6-DoF head's ``cls`` layer.
        identity_channels / identity_fc / identity_dropout: the identity head's conv width,
            FC width and dropout (training only).
    """

    widths: tuple[int, ...] = (16, 32, 64, 96, 128)
    blocks: tuple[int, ...] = (1, 1, 1, 1)
    fpn_channels: int = 64
    head_channels: int = 48
    roi_size: int = 14
    sampling_ratio: int = 2
    mask_channels: int = 48
    pose_channels: int = 64
    pose_fc: int = 256
    num_classes: int = NUM_CLASSES
    rotation_frame: str = "allocentric"
    trans_param: str = "ray_logz"
    prior_height: float = 1.5
    crop_top_frac: float = KAGGLE_TOP_CROP / KAGGLE_HEIGHT
    input_scale: float = 1.0
    pad_multiple: int = 32
    max_detections: int = 100
    score_threshold: float = 0.3
    box_refine: int = 1
    box_refine_grow: float = 1.25
    dims_head: bool = False
    identity_head: bool = False
    identity_channels: int = 64
    identity_fc: int = 192
    identity_dropout: float = 0.2

    def __post_init__(self) -> None:
        if len(self.widths) != 5 or len(self.blocks) != 4:
            raise ValueError("widths needs 5 entries (stem + 4 stages), blocks 4")
        if self.rotation_frame not in ("allocentric", "egocentric"):
            raise ValueError(f"rotation_frame must be 'allocentric' or 'egocentric', "
                             f"got {self.rotation_frame!r}")
        if self.trans_param not in ("ray_logz", "direct"):
            raise ValueError(f"trans_param must be 'ray_logz' or 'direct', "
                             f"got {self.trans_param!r}")
        if self.sampling_ratio < 1:
            raise ValueError(f"sampling_ratio must be >= 1, got {self.sampling_ratio}")
        if not (0.0 <= self.crop_top_frac < 1.0) or not (self.input_scale > 0):
            raise ValueError("crop_top_frac must lie in [0, 1) and input_scale be > 0")
        if self.box_refine < 0 or not (self.box_refine_grow >= 1.0):
            raise ValueError(f"box_refine must be >= 0 and box_refine_grow >= 1, got "
                             f"{self.box_refine} and {self.box_refine_grow}")

    @property
    def mask_size(self) -> int:
        """Side of the predicted RoI masks (2 * roi_size)."""
        return 2 * self.roi_size

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> DetectorConfig:
        names = {f.name for f in fields(DetectorConfig)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown detector config keys {unknown}")
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
        return DetectorConfig(**kw)

    @staticmethod
    def tiny(**kw: Any) -> DetectorConfig:
        """A very small model for tests (seconds on a CPU)."""
        base = dict(widths=(8, 8, 16, 16, 16), blocks=(1, 1, 1, 1), fpn_channels=16,
                    head_channels=16, roi_size=7, mask_channels=16, pose_channels=16, pose_fc=32)
        base.update(kw)
        return DetectorConfig(**base)
