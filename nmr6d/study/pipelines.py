"""The study's pipelines (table rows) and mask conditions.

A pipeline is optional GSI followed optionally by the refiner with one
:class:`nmr6d.refine.RefineConfig`, in the paper's ablation order (regressed pose -> GSI ->
NMR): ``perturbed`` (the start), ``gsi``, the paper's SGD (``sgd``, ``sgd_R`` with rotation)
and ours (rprop / adam in image-aligned coordinates, sigma annealed; ``*_occ`` leave out the
pixels of nearer cars, ``*_ds`` search the depth first, ``*_p`` add the translation prior).
:data:`HEADLINE` is the recommended refiner, whose numbers the translation target is read
from. Each row's meaning: ``docs/experiments.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from nmr6d.refine import RECOMMENDED_PRIOR_WEIGHT, RefineConfig, ours_settings
from nmr6d.refine.gsi import GSIConfig
from nmr6d.render import RasterSettings

CONDITIONS = ("gt", "degraded")
CONDITION_LABEL = {"gt": "ground-truth masks", "degraded": "degraded (detector-like) masks"}


@dataclass(frozen=True)
class Pipeline:
    """One row of the tables: optional GSI, then optionally the refiner with ``config``."""

    name: str
    label: str
    gsi: GSIConfig | None
    config: RefineConfig | None
    colour: tuple[int, int, int] = (0, 0, 0)  # BGR, for the plots


DEPTH_SEARCH = 0.12  # +-12 % along the ray: covers the regressor's 3.5-10.5 % depth errors

PRIOR_WEIGHT = RECOMMENDED_PRIOR_WEIGHT  # the *_p pipelines' translation prior (refine docs)

HEADLINE = "rprop_occ_ds_p"  # the recommended refiner (images hold occluding cars): target verdict



def pipelines(iterations: int, threads: int = 1, stop_iou: float = 0.95,
              prior_weight: float = PRIOR_WEIGHT) -> dict[str, Pipeline]:
    """The pipelines in table order (``iterations`` and ``stop_iou`` for every refiner;
    ``prior_weight`` for the ``*_p`` ones)."""
    g, go = GSIConfig(), GSIConfig(occlusion=True)

    def cfg(**kw: Any) -> RefineConfig:
        return RefineConfig(iterations=iterations, raster=RasterSettings(threads=threads),
                            stop_iou=stop_iou, **kw)

    anneal = ours_settings("rprop")  # ours: sigma 0.5 -> 0.05 over 10 steps (refine docs)
    rows = [
        Pipeline("perturbed", "perturbed start (regressor-like)", None, None, (60, 60, 220)),
        Pipeline("gsi", "GSI", g, None, (200, 60, 200)),
        Pipeline("sgd", "GSI -> NMR (paper: SGD lr 0.05)", g, cfg(optimizer="sgd"),
                 (0, 170, 230)),
        Pipeline("sgd_R", "GSI -> NMR w. R (SGD)", g, cfg(optimizer="sgd", rotation=True),
                 (30, 100, 160)),
        Pipeline("rprop", "GSI -> rprop (ours), sigma annealed", g,
                 cfg(optimizer="rprop", **anneal), (40, 170, 40)),
        Pipeline("adam", "GSI -> adam, sigma annealed", g, cfg(optimizer="adam", **anneal),
                 (200, 120, 30)),
        Pipeline("rprop_occ", "GSI(occl.) -> rprop, occlusion=True, sigma annealed", go,
                 cfg(optimizer="rprop", occlusion=True, **anneal), (120, 120, 0)),
        Pipeline("rprop_occ_s05", "the same at a fixed sigma 0.5 (no annealing)", go,
                 cfg(optimizer="rprop", occlusion=True), (170, 170, 90)),
        Pipeline("rprop_occ_R", "rprop_occ that also refines the rotation (NMR w. R)", go,
                 cfg(optimizer="rprop", occlusion=True, rotation=True, **anneal),
                 (90, 60, 140)),
        Pipeline("rprop_occ_ds", "rprop_occ after a depth search along the ray (+-12 %)", go,
                 cfg(optimizer="rprop", occlusion=True, depth_search=DEPTH_SEARCH, **anneal),
                 (200, 40, 90)),
        Pipeline("rprop_occ_p", "rprop_occ with the translation prior", go,
                 cfg(optimizer="rprop", occlusion=True, prior_weight=prior_weight, **anneal),
                 (20, 120, 200)),
        Pipeline("rprop_occ_ds_p", "rprop_occ_ds with the translation prior", go,
                 cfg(optimizer="rprop", occlusion=True, depth_search=DEPTH_SEARCH,
                     prior_weight=prior_weight, **anneal), (120, 20, 200)),
        Pipeline("rprop_occ_ds_p20", "rprop_occ_ds_p with sigma annealed over all 20 steps",
                 go, cfg(optimizer="rprop", occlusion=True, depth_search=DEPTH_SEARCH,
                         prior_weight=prior_weight, **{**anneal, "sigma_steps": None}),
                 (60, 20, 120)),
        Pipeline("rprop_nogsi", "rprop without GSI, sigma annealed", None,
                 cfg(optimizer="rprop", **anneal), (150, 150, 150)),
    ]
    return {p.name: p for p in rows}


def select_pipelines(pipes: dict[str, Pipeline], names: str) -> dict[str, Pipeline]:
    """The rows named in the comma list ``names`` (all when empty), always with ``perturbed``;
    ValueError for an unknown name."""
    if not names:
        return pipes
    keep = [p.strip() for p in names.split(",") if p.strip()]
    bad = [p for p in keep if p not in pipes]
    if bad:
        raise ValueError(f"unknown pipelines {bad}; known: {list(pipes)}")
    return {k: v for k, v in pipes.items() if k in keep or k == "perturbed"}


def select_conditions(names: str) -> tuple[str, ...]:
    """The mask conditions named in the comma list ``names``, in :data:`CONDITIONS` order."""
    return tuple(c for c in CONDITIONS if c in names.split(","))
