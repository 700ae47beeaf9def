"""The ``nmr6d refine`` command line: its options (shared with ``nmr6d run``), the
:class:`~nmr6d.refine.settings.StageConfig` they make, and the sub-command (the stage itself:
:mod:`nmr6d.refine.stage`).
"""

from __future__ import annotations

import argparse

from nmr6d.cliargs import add_parallel_arguments, add_progress, int_in, nonneg_int, probability
from nmr6d.detections import S_REFINED, TOP_MODELS, outputs_line
from nmr6d.errors import DefaultsHelpFormatter
from nmr6d.refine import stage
from nmr6d.refine.settings import (
    DEFAULT_PRESET,
    GSI_MODES,
    MASK_TARGETS,
    MESH_CHOICES,
    MESH_SIZES,
    PRESET_MESH,
    PRESETS,
    STOP_RULES,
    StageConfig,
)


def config_from_args(args: argparse.Namespace) -> StageConfig:
    """The :class:`StageConfig` of parsed ``refine`` (or ``run``) arguments."""
    preset = "paper" if args.paper else DEFAULT_PRESET
    kw = dict(PRESETS[preset])
    if args.optimizer is not None:  # an optimiser with its own settings replaces the preset's
        from nmr6d.refine.types import ours_settings

        kw = {"optimizer": args.optimizer, **ours_settings(args.optimizer)}
    if args.rotation is not None:
        kw["rotation"] = args.rotation
    if args.iterations is not None:
        kw["iterations"] = args.iterations
    if args.occlusion is not None:
        kw["occlusion"] = args.occlusion
    if args.early_stop:
        kw.update(STOP_RULES)
    elif args.early_stop is False:  # --no-early-stop: every step, also for the default
        kw = {k: v for k, v in kw.items() if k not in STOP_RULES}
    if args.coarse_steps:  # 0 / unset: the preset's (off), the settings' key unchanged
        kw["coarse_steps"] = args.coarse_steps
    mesh = dict(PRESET_MESH[preset])
    if args.top_k is not None:
        mesh["top_k"] = args.top_k
    if args.mesh_choice is not None:
        mesh["mesh_choice"] = args.mesh_choice
    if args.mesh_size is not None:
        mesh["mesh_size"] = args.mesh_size
    return StageConfig(gsi=args.gsi or "paper", nmr=kw.get("iterations", 1) != 0, refine=kw,
                       min_score=args.min_score, mask_target=args.mask_target,
                       prior_calibration=args.prior_calibration, fusion=args.fusion, **mesh)


def add_refine_arguments(p: argparse.ArgumentParser) -> None:
    """The refiner's options (shared by ``refine`` and ``run``)."""
    p.add_argument("--gsi", choices=GSI_MODES, default=None,
                   help="GSI rule: the paper's (default), the released code's, or off")
    p.add_argument("--optimizer", choices=("sgd", "rprop", "adam"), default=None,
                   help="NMR optimiser with its own settings instead of the preset's (default: "
                        "the default preset, rprop with annealing, occlusion weights, prior and "
                        "depth search; --paper: sgd)")
    p.add_argument("--rotation", action=argparse.BooleanOptionalAction, default=None,
                   help="also refine the rotation (NMR w. R; default on, --paper: off)")
    p.add_argument("--iterations", type=nonneg_int, default=None,
                   help="NMR iterations (default 20; 0: GSI only)")
    p.add_argument("--occlusion", action=argparse.BooleanOptionalAction, default=None,
                   help="leave out target pixels that nearer cars' masks cover (default on, "
                        "--paper: off)")
    p.add_argument("--early-stop", action=argparse.BooleanOptionalAction, default=None,
                   help="stop a car once it has converged (no keep-best gain for 3 steps after "
                        "the annealing, or rprop's steps below a quarter of the first): about "
                        "a quarter fewer steps per car at answers within 1 %% on the validation "
                        "split (default: the preset's, on for the default, off for --paper)")
    p.add_argument("--coarse-steps", type=nonneg_int, default=0, metavar="N",
                   help="coarse to fine: NMR's first N steps render their windows at half the "
                        "window scale, the rest at the normal one (0: off, the default; at "
                        "most --iterations)")
    p.add_argument("--top-k", type=int_in(1, TOP_MODELS), default=None,
                   help=f"sub-class meshes tried per car: its k most probable, 1 to "
                        f"{TOP_MODELS} (the sub-classes a detection records; default 1)")
    p.add_argument("--mesh-choice", choices=MESH_CHOICES, default=None,
                   help="with --top-k > 1: 'refined' (default) refines every candidate and "
                        "keeps the best refined IoU (k times the work), 'screened' refines the "
                        "candidate of the best hard IoU at the start pose, 'expected' refines "
                        "every candidate and takes the mean of their translations weighted by "
                        "the sub-class probabilities (k times the work; needs --top-k 2 or "
                        "more)")
    p.add_argument("--mesh-size", choices=MESH_SIZES, default=None,
                   help="each car's mesh at its model's size ('model'), or scaled per axis to "
                        "the width, height and length the detector's dimensions head predicts "
                        "('dims'; detections without them keep the model's size; default: the "
                        "preset's)")
    p.add_argument("--mask-target", choices=MASK_TARGETS, default="auto",
                   help="what NMR fits: the mask head's probabilities where a detection has "
                        "them (mask_probs, written by nmr6d predict), else the binarised mask "
                        "('auto'); always the binarised mask; always the probabilities "
                        "('soft': detections without them are skipped)")
    p.add_argument("--prior-calibration", default=None, metavar="FILE",
                   help="per-size translation prior sigmas measured on a validation split "
                        "(experiments/calibrate_prior.py; default: the preset's prior_sigma)")
    p.add_argument("--fusion", default=None, metavar="FILE",
                   help="fuse each refined translation with its start by the weights measured "
                        "on a validation split for these refiner settings "
                        "(experiments/calibrate_fusion.py; default: no fusion)")
    p.add_argument("--min-score", type=probability, default=0.0,
                   help="keep detections below this score unrefined (default 0; the released "
                        "code refined only > 0.8)")
    p.add_argument("--paper", action="store_true",
                   help="the paper's settings: GSI (paper rule), SGD lr 0.05, 20 iterations, "
                        "stop at IoU 0.95, rotation fixed")


def _run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    res = stage.refine(args.data, args.detections, args.out, cfg, workers=args.workers,
                 ray=args.ray, progress=args.progress)
    moved = sum(d.refine.status == S_REFINED for r in res.values() for d in r.detections)
    print(f"{outputs_line(res, args.out)} ({moved} refined)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``refine`` sub-command (sets ``func``)."""
    p = subparsers.add_parser(
        "refine", help="GSI + NMR: refine the detections' translations against their masks",
        description=(stage.__doc__ or "").split("\n\n")[1],
        formatter_class=DefaultsHelpFormatter)
    p.add_argument("--data", required=True, help="data folder (its car_models_json meshes)")
    p.add_argument("--detections", required=True,
                   help="detections.json (or a stage's output folder) to refine")
    p.add_argument("--out", required=True, help="output folder (a rerun resumes it)")
    add_refine_arguments(p)
    add_parallel_arguments(p)
    add_progress(p)
    p.set_defaults(func=_run)
    return p


__all__ = ["add_refine_arguments", "config_from_args", "register"]
