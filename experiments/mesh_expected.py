"""``--mesh-choice expected`` (the translation expected over the top-K candidate meshes):
its rule chosen on the validation split, then top-1 and the chosen row on held-out images.

    python experiments/mesh_expected.py                      # validation, then held-out
    python experiments/mesh_expected.py --sections val       # the choice alone

Validation: the ablation's set (seed VAL_SEED, ``--val-images`` quarter-scale synthetic
images), the shipped detector, its GSI output, the default refiner settings (NMR alone, as the
ablation's section 2): top-1, and per K = 3, 5 the candidates refined once with every choice
made from them (:mod:`nmr6d.study.mesh_expected`). The chosen row is the best A3DP-Rel among
the expected rows; the held-out section (seed HELD_OUT_SEED, the first ``--held-images``)
runs top-1 and ``--top-k K --mesh-choice expected`` with the refine stage, and refuses unless
``nmr6d.refine.expected.CHOSEN`` is that choice. Writes
``experiments/results/mesh_expected.{md,json}``; stage outputs under ``--work``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from nmr6d.demo import DEMO_CHECKPOINT
from nmr6d.refine.settings import DEFAULT_PRESET, PRESETS
from nmr6d.study.ablation import HELD_OUT_SEED, VAL_SEED, save, split_start
from nmr6d.study.mesh_expected import choose, held_out_rows, markdown, validation_rows

RESULTS = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--val-images", type=int, default=100)
    ap.add_argument("--held-images", type=int, default=100,
                    help="held-out images (the first ones of the seed)")
    ap.add_argument("--work", default="/tmp/nmr6d_mesh_expected")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--sections", default="val,held")
    ap.add_argument("--out", default=str(RESULTS / "mesh_expected"))
    args = ap.parse_args(argv)
    work, W = Path(args.work), args.workers
    sections = set(args.sections.split(","))
    out_json = Path(args.out).with_suffix(".json")
    rep: dict[str, Any] = {"commands": []}
    if out_json.is_file():  # sections run separately accumulate in one report
        rep = json.loads(out_json.read_text())
    cmd = " ".join(["python", *sys.argv])
    rep["commands"] = [c for c in rep.get("commands", []) if c != cmd] + [cmd]
    settings = PRESETS[DEFAULT_PRESET]
    rep["settings"] = settings
    if "val" in sections:
        data, ds, sc, _ = split_start(work, "val", args.val_images, VAL_SEED, DEMO_CHECKPOINT, W)
        rows = validation_rows(data, ds, sc, work / "val" / "gsi", work / "val", settings, W)
        rep["validation"] = {"seed": VAL_SEED, "images": args.val_images, "rows": rows,
                             "chosen": choose(rows)}
        rep.pop("held_out", None)  # a new choice: the old held-out rows no longer follow it
        save(rep, out_json)
    if "held" in sections:
        if "validation" not in rep:
            raise SystemExit("mesh_expected: run the validation section first (--sections val)")
        data, ds, sc, _ = split_start(work, "held", args.held_images, HELD_OUT_SEED,
                                      DEMO_CHECKPOINT, W)
        rows = held_out_rows(data, ds, sc, work / "held" / "gsi", work / "held", settings,
                             rep["validation"]["chosen"], W)
        rep["held_out"] = {"seed": HELD_OUT_SEED, "images": args.held_images, "rows": rows}
        save(rep, out_json)
    Path(args.out).with_suffix(".md").write_text(markdown(rep))
    print(Path(args.out).with_suffix(".md"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
