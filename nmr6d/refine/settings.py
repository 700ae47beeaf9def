"""What the ``nmr6d refine`` stage does: :class:`StageConfig` (GSI's rule, the refiner's
settings, the mesh choice, the mask target, the calibration files), the named presets
("paper", "default": what won on detector output, docs/pipeline.md "Which settings") and the
calibration files' cached readers. Imports nothing heavy, so ``nmr6d refine --help`` stays
fast.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from nmr6d.errors import UsageError
from nmr6d.runner import file_digest

GSI_MODES = ("paper", "code", "off")  # "code": the released code's rule (refine.gsi "release")
# With top_k > 1: refine every candidate mesh and keep the best refined IoU ("refined", k times
# the work), or refine only the candidate of the best IoU at the given pose ("screened"), or
# refine every candidate and average their translations ("expected": nmr6d.refine.expected).
MESH_CHOICES = ("refined", "screened", "expected")

# The refiner's target: the mask head's probabilities where a detection has them, else the
# binarised mask ("auto"); always the binarised mask; always the probabilities ("soft": a
# detection without them is skipped, K_NO_PROBS).
MASK_TARGETS = ("auto", "binary", "soft")

# The mesh's size: the model's own ("model"), or scaled per axis to the size the detector's
# dimensions head predicts for the car ("dims"; a detection without one keeps the model's).
MESH_SIZES = ("model", "dims")


@dataclass(frozen=True)
class StageConfig:
    """What ``nmr6d refine`` does: gsi "paper" | "code" | "off"; nmr: run the refiner (off:
    GSI alone); refine: the refiner's settings as :class:`nmr6d.refine.RefineConfig` keywords
    (its defaults: the paper's); min_score: detections below it are kept as they are; top_k:
    sub-class meshes tried per car (1: the predicted one); mesh_choice: how (``MESH_CHOICES``;
    "expected" needs top_k >= 2);
    mask_target: what NMR fits, the binarised mask or the mask head's probabilities
    (``MASK_TARGETS``; GSI and the checks use the binarised mask); prior_calibration: a
    :class:`nmr6d.refine.prior.PriorCalibration` file whose per-size sigmas replace the
    translation prior's ``prior_sigma`` (None: the config's for every car); fusion: a
    :class:`nmr6d.refine.fusion.FusionCalibration` file measured with these refiner settings
    (None: the refined translations as they are); mesh_size: the candidate meshes at their
    model's size or scaled to the detection's predicted ``dims`` (``MESH_SIZES``)."""

    gsi: str = "paper"
    nmr: bool = True
    refine: Mapping[str, Any] = field(default_factory=dict)
    min_score: float = 0.0
    top_k: int = 1
    mesh_choice: str = "refined"
    mask_target: str = "auto"
    prior_calibration: str | None = None
    fusion: str | None = None
    mesh_size: str = "model"

    def __post_init__(self) -> None:
        if self.gsi not in GSI_MODES:
            raise UsageError(f"--gsi must be one of {', '.join(GSI_MODES)}, got {self.gsi!r}")
        if self.top_k < 1:
            raise UsageError(f"--top-k must be >= 1, got {self.top_k}")
        if self.mesh_choice not in MESH_CHOICES:
            raise UsageError(f"--mesh-choice must be one of {', '.join(MESH_CHOICES)}, got "
                             f"{self.mesh_choice!r}")
        if self.mesh_choice == "expected" and self.top_k < 2:
            raise UsageError(f"--mesh-choice expected averages over the candidate meshes: it "
                             f"needs --top-k 2 or more, got --top-k {self.top_k}")
        if self.mesh_size not in MESH_SIZES:
            raise UsageError(f"--mesh-size must be one of {', '.join(MESH_SIZES)}, got "
                             f"{self.mesh_size!r}")
        if self.mask_target not in MASK_TARGETS:
            raise UsageError(f"--mask-target must be one of {', '.join(MASK_TARGETS)}, got "
                             f"{self.mask_target!r}")
        if not math.isfinite(self.min_score):
            raise UsageError(f"--min-score must be finite, got {self.min_score!r}")
        self.refine_config()  # validate the refiner's settings now, not in every image
        if self.prior_calibration is not None:
            try:
                prior_calibration(self.prior_calibration)
            except ValueError as e:
                raise UsageError(f"--prior-calibration: {e}") from None
        if self.fusion is not None:
            try:
                cal = fusion_calibration(self.fusion)
            except ValueError as e:
                raise UsageError(f"--fusion: {e}") from None
            if not cal.holds_for(self.refine_config()):
                raise UsageError(f"--fusion: {self.fusion} was measured with the refiner "
                                 f"settings {dict(cal.refine)}, not these ({dict(self.refine)})")

    def refine_config(self) -> Any:
        from nmr6d.refine.types import RefineConfig

        try:
            return RefineConfig(**dict(self.refine))
        except (TypeError, ValueError) as e:
            raise UsageError(f"refiner settings: {e}") from None

    def to_json(self) -> dict[str, Any]:
        from nmr6d.refine.types import refine_to_json

        d = dataclasses.asdict(self)
        d["refine"] = refine_to_json(self.refine)
        if self.mesh_size == "model":  # stages run before the setting existed keep their key
            del d["mesh_size"]
        for name in _FILES:  # their content, so a changed file is not resumed
            if d[name] is not None:
                d[f"{name}_digest"] = file_digest(d[name])
        if self.mesh_choice == "expected":  # the rule is code: a changed rule is not resumed
            from nmr6d.refine.expected import CHOSEN

            d["expected_rule"] = CHOSEN.name
        return d

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> StageConfig:
        """Inverse of :meth:`to_json` (the calibrations' digests and the expected rule's name
        are resume keys only)."""
        from nmr6d.refine.types import refine_from_json

        c = {k: v for k, v in d.items()
             if k not in {f"{n}_digest" for n in _FILES} | {"expected_rule"}}
        c["refine"] = refine_from_json(c["refine"])
        return StageConfig(**c)


# The refiner settings by name. "paper": the paper's (SGD, lr 0.05, 20 iterations, stop at IoU
# 0.95, keep best, rotation fixed). "default": what won on detector output on the validation set
# (experiments/ablation.py, docs/pipeline.md "Which settings"): rprop with sigma annealing,
# occlusion weights, the translation prior and the depth search, refining the rotation too.
# STOP_RULES: the early stop (a car stops 3 steps after its last keep-best gain, counted from
# the end of the annealing, or once rprop's steps all shrank below a quarter of the first),
# chosen on the validation split for speed at unchanged answers
# (experiments/results/bench_refine.md, docs/refiner.md "Speed"); part of the default, whose
# ablation rows are measured with it (the ablation's reference row runs every step).
STOP_RULES: dict[str, Any] = {"stop_patience": 3, "stop_step": 0.25}
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "default": {"optimizer": "rprop", "sigma_final": 0.05, "sigma_steps": 10,
                "occlusion": True, "prior_weight": 0.04, "depth_search": 0.12,
                "rotation": True, **STOP_RULES},
}
DEFAULT_PRESET = "default"


# The mesh each preset refines. "default": the predicted sub-class (the identity head's top-1)
# at its own size: on the validation set (ablation section 2, the shipped detector) the best
# A3DP-Rel of the top-1 rows, 0.2721 against 0.2603 scaled to the dimensions head's size
# (which is +2.2 % on A3DP-Abs); the one row above it, top-5 every candidate refined, is
# 0.2724 at about 3.7x the refiner's time. --top-k / --mesh-choice / --mesh-size are the
# options ("dims" was the default with the base detector's weaker sub-class: docs/pipeline.md).
PRESET_MESH: dict[str, dict[str, Any]] = {
    "paper": {"top_k": 1, "mesh_choice": "refined", "mesh_size": "model"},
    "default": {"top_k": 1, "mesh_choice": "refined", "mesh_size": "model"},
}


def preset_config(name: str) -> StageConfig:
    """The stage settings of a preset (``PRESETS`` / ``PRESET_MESH``), GSI with the paper's
    rule."""
    return StageConfig(gsi="paper", refine=PRESETS[name], **PRESET_MESH[name])


def paper_config() -> StageConfig:
    """The paper's GSI and NMR settings."""
    return preset_config("paper")


def default_config() -> StageConfig:
    """Our default (``DEFAULT_PRESET``)."""
    return preset_config(DEFAULT_PRESET)


# StageConfig fields that name a file whose content the stage's results depend on
_FILES = ("prior_calibration", "fusion")


def prior_calibration(path: str) -> Any:
    """The :class:`nmr6d.refine.prior.PriorCalibration` of a file (parsed once per process
    per content: a file rewritten in place is read again, also in a reused worker)."""
    return _calibration("prior", path, _digest_or_none(path))


def fusion_calibration(path: str) -> Any:
    """The :class:`nmr6d.refine.fusion.FusionCalibration` of a file (parsed once per process
    per content, as :func:`prior_calibration`)."""
    return _calibration("fusion", path, _digest_or_none(path))


def _digest_or_none(path: str) -> str | None:
    try:
        return file_digest(path)
    except OSError:
        return None  # the loader names the missing file


@functools.lru_cache(maxsize=8)
def _calibration(kind: str, path: str, digest: str | None) -> Any:
    if kind == "prior":
        from nmr6d.refine.prior import PriorCalibration

        return PriorCalibration.load(path)
    from nmr6d.refine.fusion import FusionCalibration

    return FusionCalibration.load(path)
