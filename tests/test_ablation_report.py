"""The ablation report's words follow its numbers (nmr6d.study.ablation_report)."""

from __future__ import annotations

import json
import re
from pathlib import Path

from nmr6d.study.ablation_report import (
    PAPER_TABLE4,
    ablation_markdown,
    agreement_lines,
    mesh_lines,
    rotation_order_lines,
    step_verdict,
)

RESULTS = Path(__file__).resolve().parents[1] / "experiments" / "results"


def _row(rel: float, ap: float = 0.1, iou: float | None = 0.7, moved: float = 0.5) -> dict:
    return {"rel": rel, "abs": {"AP": ap}, "iou": {"mean_after": iou}, "moved": moved,
            "median_rel_t_error": 0.05}


def _rows(**rel: float) -> dict:
    names = {"bwl": "DHBM w/o BWL", "dhbm": "DHBM", "gsi": "+ GSI", "nmr_r": "+ GSI + NMR (w. R)",
             "nmr": "+ GSI + NMR", "gwme": "+ GSI + NMR + GWME"}
    return {names[k]: _row(v) for k, v in rel.items()}


def _line(lines: list[str], row: str) -> str:
    (line,) = [x for x in lines if x.startswith(f"- `{row}` vs")]
    return line


def test_verdict_agrees_only_on_matching_sign_and_states_both_magnitudes() -> None:
    v = step_verdict(0.02, 0.10, 0.005, 0.125)
    assert v.startswith("agrees in sign")
    assert "+0.0200" in v and "+20.0 %" in v  # ours, absolute and relative
    assert "+0.005" in v and "+4.0 %" in v  # the paper's
    assert "5.0x the paper's relative change" in v
    # both negative: the same sign
    assert step_verdict(-0.01, 0.1, -0.002, 0.1).startswith("agrees in sign")
    for ours, paper in ((-0.0003, 0.01), (0.01, -0.003), (0.0, 0.01), (0.0, -0.01),
                        (-0.01, 0.0)):
        v = step_verdict(ours, 0.13, paper, 0.12)
        assert v.startswith("**disagrees**") and "agrees in sign" not in v, (ours, paper)
        assert f"{ours:+.4f}" in v and f"{paper:+.3f}" in v
    assert step_verdict(0.01, 0.1, None, None).startswith("no paper row")


def test_agreement_lines_follow_the_sign_of_each_step() -> None:
    lines = agreement_lines(_rows(bwl=0.10, dhbm=0.12, gsi=0.119, nmr_r=0.14, nmr=0.13,
                                  gwme=0.15))
    assert "agrees in sign" in _line(lines, "DHBM")  # +0.02, paper +0.004
    assert "**disagrees**" in _line(lines, "+ GSI")  # -0.001, paper +0.010
    assert "agrees in sign" in _line(lines, "+ GSI + NMR (w. R)")
    # the same rows with GSI helping: the verdict follows
    lines = agreement_lines(_rows(dhbm=0.12, gsi=0.125))
    assert "agrees in sign" in _line(lines, "+ GSI") and "+0.0050" in _line(lines, "+ GSI")


def test_moved_share_only_for_a_stage_on_the_same_detections() -> None:
    lines = agreement_lines(_rows(bwl=0.10, dhbm=0.12, gsi=0.121, nmr_r=0.14, gwme=0.15))
    assert "moved" not in _line(lines, "DHBM")  # two detectors: nothing was moved
    assert "IoU" not in _line(lines, "DHBM")
    assert "50 % of the detections moved" in _line(lines, "+ GSI")
    gwme = _line(lines, "+ GSI + NMR + GWME")
    assert "moved" not in gwme and "of the detections it keeps" in gwme


def _sec1(det_rot_helps: bool) -> dict:
    a, b = (0.11, 0.13) if det_rot_helps else (0.13, 0.11)
    return {"detector masks": {"paper SGD": _row(a), "NMR w. R (SGD)": _row(b),
                               "+ depth search": _row(a), "+ depth search, w. R": _row(b)},
            "ground-truth masks": {"paper SGD": _row(0.33), "NMR w. R (SGD)": _row(0.32),
                                   "+ depth search": _row(0.59),
                                   "+ depth search, w. R": _row(0.55)}}


def test_rotation_order_is_called_reversed_only_when_it_is() -> None:
    assert PAPER_TABLE4["+ GSI + NMR"] > PAPER_TABLE4["+ GSI + NMR (w. R)"]
    rev = rotation_order_lines(_rows(nmr=0.138, nmr_r=0.152), _sec1(True))
    assert "**reversed**" in rev[0] and "-0.0140" in rev[0]
    assert "pays only where the start rotation is the detector's" in rev[-1]
    same = rotation_order_lines(_rows(nmr=0.152, nmr_r=0.138), _sec1(False))
    assert "as in the paper" in same[0] and "reversed" not in " ".join(same)
    assert "pays only" not in " ".join(same)  # section 1 does not show it: no such claim


def test_mesh_lines_name_the_choices_above_top1_on_both_metrics() -> None:
    sec2 = {"top-1": _row(0.1327, 0.1110), "top-3, every candidate refined": _row(0.1323, 0.1138),
            "top-3, screened at the start pose": _row(0.1328, 0.1153),
            "top-1 scaled to the true size (an oracle)": _row(0.16, 0.13),
            "oracle (ground-truth model)": _row(0.17, 0.14)}
    (line,) = mesh_lines(sec2)
    assert "top-3, screened at the start pose: A3DP-Rel +0.0001" in line
    assert "every candidate" not in line and "oracle" not in line
    sec2["top-3, screened at the start pose"] = _row(0.1320, 0.1153)
    assert mesh_lines(sec2)[0].startswith("No choice")


def test_committed_report_is_rendered_from_the_committed_json() -> None:
    report = json.loads((RESULTS / "ablation.json").read_text())
    md = (RESULTS / "ablation.md").read_text()
    assert ablation_markdown(report) == md
    # every step line with a paper row says agrees / disagrees and gives both magnitudes
    steps = [x for x in md.splitlines() if x.startswith("- `") and "(paper: vs" in x]
    assert steps
    for x in steps:
        if "no paper row" in x:
            continue
        assert re.search(r"(agrees in sign|\*\*disagrees\*\*): ours [+-]\d\.\d{4} \([+-]", x)
        assert re.search(r"the paper's [+-]\d\.\d{3} \([+-]", x)
