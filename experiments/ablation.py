"""The paper's ablation (Tables 3 and 4) on detector output, and the refiner's settings chosen by
data.

    python experiments/ablation.py            # detectors: python experiments/make_demo_detector.py
                                              # and --fixed-weights / --seed 1 / --seed 2 (below)
    python experiments/ablation.py --partner NAME=CKPT --partner NAME2=CKPT2   # other partners

Data (quarter-scale synthetic, seeds used for nothing else): a validation set
(``--val-images``, seed ``VAL_SEED``) on which every choice is made, and a held-out set
(``--images``, seed ``HELD_OUT_SEED``) that is only reported. Detectors: DHBM (Bayesian
weighting, seed 0: the one shipped for the demo), DHBM w/o BWL (``--fixed-weights``), and GWME's
partners (``--partner NAME=PATH``, repeatable; default: two more DHBM seeds, ``DHBM seed 1`` =
``--ckpts``/ckpt_s1 and ``DHBM seed 2`` = ckpt_s2, those that exist); the ablation's own
detectors trained the same way (``experiments/train_detector.py`` with
``make_demo_detector.TRAIN_ARGS``; checkpoints outside the repository under ``--ckpts``).

Sections of ``experiments/results/ablation.md`` (+ ``.json``, plots):
1. The refiner's settings on the validation set, on detector masks (DHBM + GSI output) and on
   ground-truth masks (the labelled cars' instance masks, translation perturbed 7 % in depth and
   0.1 m sideways): paper SGD; NMR w. R; rprop with sigma annealing; + occlusion weights; + the
   translation prior; + depth search. The default is the best A3DP-Rel on detector masks that
   does not lose to rprop with annealing on exact masks by more than 10 % (error shrink).
2. Which mesh, on the validation set: the predicted model; the best of the top-k (k = 3, 5) by
   refined mesh-mask IoU; the ground-truth model (an oracle, for reference only).
2b. GWME, on the validation set: each member's (DHBM and every partner) predictions, + GSI and
   + the default NMR (the DHBM row's settings and mesh); every member alone and, over all
   members, N_v = 1..N_m votes with GWME's IoU weights or the plain mean; the best validation
   A3DP-Rel is chosen (ties: higher A3DP-Abs, fewer models, fewer votes, GWME before the mean).
3. Table 4 / Table 3 rows on the held-out set with the chosen settings, the paper's numbers
   beside ours; every member's single-model rows and section 2b's chosen variant only (its
   seconds per image the sum of every member's predict, GSI and NMR and the ensemble's own);
   the confidence-threshold observation (0.1 vs 0.9); seconds per image per stage.
4. Figures: translation-error distributions before / after per row, Fig. 5-style overlays.

The runs are :mod:`nmr6d.study.ablation`'s, the report :mod:`nmr6d.study.ablation_report`'s.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
from pathlib import Path
from typing import Any

from nmr6d.demo import DEMO_CHECKPOINT
from nmr6d.errors import UsageError
from nmr6d.refine.settings import DEFAULT_PRESET, PRESETS
from nmr6d.study.ablation import (
    ensure_fusion,
    fusion_file,
    gwme_section,
    held_out,
    held_out_settings,
    mesh_section,
    save,
    settings_section,
    validation_start,
)
from nmr6d.study.ablation_report import ablation_markdown
from nmr6d.study.gwme_choice import MAIN, check_choice, parse_partners

RESULTS = Path(__file__).resolve().parent / "results"
SECTIONS = ("1", "2", "2b", "3")


def _fail(msg: str) -> int:
    print(f"ablation.py: error: {msg}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=300, help="held-out images")
    ap.add_argument("--val-images", type=int, default=100, help="validation images")
    ap.add_argument("--work", default="/tmp/nmr6d_ablation")
    ap.add_argument("--ckpts", default="/tmp/nmr6d_det",
                    help="folder of ckpt_fixed/ (DHBM w/o BWL) and of the default partners "
                         "ckpt_s1/, ckpt_s2/ (DHBM seed 0: the shipped demo detector)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(RESULTS / "ablation"))
    ap.add_argument("--partner", action="append", metavar="NAME=PATH",
                    help="a checkpoint GWME merges with DHBM (repeatable; default: "
                         "'DHBM seed 1'=CKPTS/ckpt_s1 and 'DHBM seed 2'=CKPTS/ckpt_s2, those "
                         "that exist)")
    ap.add_argument("--sections", default="1,2,2b,3",
                    help=f"which sections to run, of {','.join(SECTIONS)}")
    args = ap.parse_args(argv)
    work, ck = Path(args.work), Path(args.ckpts)
    sections = {x.strip() for x in args.sections.split(",") if x.strip()}
    if sections - set(SECTIONS) or not sections:
        return _fail(f"--sections {args.sections!r}: each must be one of {', '.join(SECTIONS)}")
    try:
        partners = parse_partners(args.partner, {"DHBM seed 1": ck / "ckpt_s1",
                                                 "DHBM seed 2": ck / "ckpt_s2"})
    except UsageError as e:
        return _fail(str(e))
    members = {MAIN: Path(DEMO_CHECKPOINT).resolve(), **partners}
    ckpts = {MAIN: DEMO_CHECKPOINT, "DHBM w/o BWL": ck / "ckpt_fixed"}
    report: dict[str, Any] = {"commands": shlex.join(["python", *sys.argv]), "sections": {}}
    out_json = Path(args.out).with_suffix(".json")
    if out_json.is_file():  # sections run separately accumulate in one report
        report["sections"] = json.loads(out_json.read_text()).get("sections", {})
    if "3" in sections and "2b" not in sections:
        try:  # section 3 never chooses: section 2b's choice, over these members, or nothing
            check_choice(report["sections"].get("2b"), members)
        except UsageError as e:
            return _fail(str(e))
    W = args.workers
    vdata, vds, vsc, vgsi = validation_start(work, args.val_images, DEMO_CHECKPOINT, W)
    if "1" in sections:
        report["sections"]["1"] = settings_section(vdata, vds, vsc, vgsi, work, W)
        save(report, out_json)
        # the default settings' fusion weights (nmr6d refine --fusion), beside the report
        cal = fusion_file(work, PRESETS[DEFAULT_PRESET])
        shutil.copyfile(cal, Path(args.out).parent / "fusion_default.json")
    if "2" in sections:
        base = report["sections"].get("1", {}).get("chosen", {}).get("settings", {})
        report["sections"]["2"] = mesh_section(vdata, vds, vsc, work, base, W)
        save(report, out_json)
    if "2b" in sections:
        report["sections"]["2b"] = gwme_section(vdata, vds, vsc, work, members, W)
        save(report, out_json)
    if "3" in sections:
        chosen = check_choice(report["sections"].get("2b"), members)
        for st in held_out_settings():  # its fusion rows read section 1's calibrations
            ensure_fusion(vdata, vds, vgsi, work, st, W)
        report["sections"]["3"] = held_out(args.images, Path(args.out).parent, work, ckpts, W,
                                           partners, chosen)
        save(report, out_json)
    Path(args.out).with_suffix(".md").write_text(ablation_markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
