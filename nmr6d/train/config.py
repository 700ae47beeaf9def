"""The settings of a training run (:class:`TrainConfig`, stored in the checkpoint), the model
presets and the names of the files training writes into the checkpoint folder.

Input: ``--input-scale`` (network px per data px) and ``--crop-top`` (fraction of the rows cut
at the top) override the model preset's (:meth:`TrainConfig.detector_config`); they are saved
in the checkpoint's model config, so ``predict`` uses what training used.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the detector (torch) loads where a config is built
    from nmr6d.detector import DetectorConfig

VAL_IDS_NAME = "val_ids.json"
VAL_METRICS_NAME = "val_metrics.json"
LOG_FIELDS = ("step", "epoch", "lr", "loss", "heatmap", "size", "offset", "mask", "dims", "shape",
              "rot", "trans", "w_shape", "w_rot", "w_trans", "n_rois", "step_s")


@dataclass
class TrainConfig:
    """Settings of one training run (stored in the checkpoint).

    data: Kaggle-format folder with instance masks; out: checkpoint folder; epochs: passes over
    the training images; seed: everything random; batch_size: images per process and step;
    lr / weight_decay / warmup (steps) / grad_clip: the optimiser; bayesian: learn the
    log-variances (False: fixed weights 1, 8, 2, "w/o BWL"); val_fraction: held-out split not
    trained on; min_pixels: smallest visible car (data px) trained on; max_steps: stop (and
    save) after this many steps in total (None: all epochs); save_every / log_every: steps
    between checkpoints / log writes; world_size: processes; threads: torch threads per process
    (None: leave torch's default); model: "base" or "tiny" (:meth:`DetectorConfig.tiny`);
    device: "cpu" or "cuda"; channels_last: NHWC memory format (about 8 % faster on the
    CPU); progress: tqdm bar; dump_rank_weights: every rank writes its final
    parameters to ``out/rank<r>_params.pt`` (a testing aid for the DDP check);
    input_scale / crop_top: override the preset's ``DetectorConfig.input_scale`` /
    ``crop_top_frac`` (None: keep); stop_after: stop (and save) after this many steps in
    total without changing the schedule (a run in parts; not a resume key); soft_labels: when
    set, the sub-class loss takes soft labels from the data folder's similarity matrix at this
    temperature (:func:`nmr6d.similarity.soft_labels`; None: one-hot labels); dims_head: train
    the car-dimensions head (targets: each labelled model's mesh extents from the data folder's
    ``car_models_json``); shape_weight: the sub-class loss's weight held fixed at this value
    while rotation and translation keep the Bayesian weighting (None: all three learned).
    """

    data: str
    out: str
    epochs: int = 1
    seed: int = 0
    batch_size: int = 4
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 50
    grad_clip: float = 10.0
    bayesian: bool = True
    val_fraction: float = 0.0
    min_pixels: int = 20
    max_steps: int | None = None
    save_every: int = 200
    log_every: int = 20
    world_size: int = 1
    threads: int | None = None
    model: str = "base"
    device: str = "cpu"
    channels_last: bool = True
    progress: bool = True
    dump_rank_weights: bool = False
    restart: bool = False
    input_scale: float | None = None
    crop_top: float | None = None
    stop_after: int | None = None
    soft_labels: float | None = None
    dims_head: bool = True
    shape_weight: float | None = None

    #: fields that must match when resuming (the schedule included)
    RESUME_KEYS = ("seed", "batch_size", "world_size", "epochs", "lr", "max_steps",
                   "weight_decay", "warmup", "bayesian", "val_fraction", "min_pixels",
                   "grad_clip", "soft_labels", "dims_head", "shape_weight")

    def detector_config(self) -> DetectorConfig:
        """The preset with this run's input scale / crop."""
        cfg = detector_config_for(self.model)
        if self.input_scale is not None:
            cfg = replace(cfg, input_scale=float(self.input_scale))
        if self.crop_top is not None:
            cfg = replace(cfg, crop_top_frac=float(self.crop_top))
        return replace(cfg, dims_head=bool(self.dims_head))


def detector_config_for(name: str) -> DetectorConfig:
    """The model preset ``name``: "base" (the default: ~1.7 M parameters, widths 16-128) or
    "tiny" (:meth:`DetectorConfig.tiny`: a few thousand parameters for tests and smoke runs;
    it learns little)."""
    from nmr6d.detector import DetectorConfig

    if name == "base":
        return DetectorConfig()
    if name == "tiny":
        return DetectorConfig.tiny()
    raise ValueError(f"unknown model preset {name!r} (expected 'base' or 'tiny')")
