"""GSI and the Neural 6-DoF Mesh Refiner (NMR), one module a job:

* :mod:`.types`: CarInput, RefineConfig, RefineResult and the status codes;
* :mod:`.windows`: ROI windows, targets and the native hard mesh-mask IoU;
* :mod:`.optim`: the optimisers (the paper's SGD; rprop and Adam in image-aligned coordinates)
  and the translation prior;
* :mod:`.gsi`: Geometric State Initialisation (the box-centre ray);
* :mod:`.core`: :func:`refine_image`, the refiner itself;
* :mod:`.prior`: the translation prior's scale measured per car size;
* :mod:`.records`: detection records as the refiner's inputs (checks, reasons, CarInput);
* :mod:`.fusion`: the refined translation fused with the start by measured weights;
* :mod:`.settings`: what the stage does (StageConfig) and the presets;
* :mod:`.stage`: the ``nmr6d refine`` stage on a ``detections.json``;
* :mod:`.cli`: its command line.

The names below are importable from here (loaded on first use, so that ``nmr6d refine --help``
does not import Warp).
"""

from __future__ import annotations

from nmr6d.lazy import lazy_exports

_EXPORTS = {
    "types": ("CarInput", "RefineConfig", "RefineResult", "as_mask", "ours_settings",
              "OPTIMIZERS", "REFINED", "UNCHANGED", "SKIPPED", "R_STOP_IOU", "R_MAX_ITER",
              "R_INVALID", "R_NO_GAIN", "R_SMALL_MASK", "R_BEHIND", "R_CONVERGED",
              "RECOMMENDED_SIGMA_FINAL", "RECOMMENDED_SIGMA_STEPS", "RECOMMENDED_PRIOR_WEIGHT"),
    "windows": ("Window", "make_window", "mask_box", "native_ious", "projected_box",
                "resample_to_window"),
    "optim": ("ImageCoords", "TranslationPrior", "make_optimizer"),
    "gsi": ("GSIConfig", "GSIResult", "geometric_state_init", "box_centre_translation",
            "gsi_accept"),
    "core": ("refine_image", "refine_car"),
}
_WHERE = {name: f".{mod}" for mod, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


__getattr__, __dir__ = lazy_exports(__name__, _WHERE)
