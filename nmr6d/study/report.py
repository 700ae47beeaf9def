"""The study's report: markdown tables, PASS / MISS target lines, output names and JSON form.

:func:`tables` writes the markdown (per mask condition: errors and timing, errors by visible
fraction, A3DP-Abs / A3DP-Rel; then the benchmarks, the target lines and the machine);
:func:`targets` the target lines (N/A when run at other settings than the targets');
:func:`result_json` the JSON file (indented, one line per car record).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from nmr6d.study.pipelines import CONDITION_LABEL, HEADLINE
from nmr6d.study.summary import VIS_BUCKETS


def _f(x: float | None, nd: int = 3) -> str:
    if x is None or not np.isfinite(x):
        return "n/a"
    return f"{x:.{nd}f}"


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}x" if np.isfinite(a) and np.isfinite(b) and b > 0 else "n/a"


def output_names(tag: str) -> dict[str, str]:
    """File names of the outputs; a ``tag`` names them all ``refine_synthetic_<tag>*``."""
    if not tag:
        return {"md": "refine_synthetic.md", "json": "refine_synthetic.json",
                "curves": "refine_iou_curves.png", "overlays": "refine_overlays.png"}
    b = f"refine_synthetic_{tag}"
    return {"md": f"{b}.md", "json": f"{b}.json", "curves": f"{b}_iou_curves.png",
            "overlays": f"{b}_overlays.png"}


def _header(result: dict[str, Any]) -> list[str]:
    cfg = result["config"]
    lines = [f"# Refiner and GSI on synthetic data ({result['data']['n_images']} images, "
             f"{result['data']['n_cars']} cars)", ""]
    lines.append(
        f"Start poses: z error +-{100 * cfg['z_error']:.0f}% x U(0.5, 1.5), lateral sd "
        f"{cfg['lateral']:g} z (x) / {cfg['lateral'] / 2:g} z (y) m, rotation "
        f"{cfg['rot_deg']:g} deg x U(0.5, 1.5); seed {cfg['seed']}, data seed "
        f"{cfg['data_seed']}, scale {cfg['scale']:g}. Pipeline order: perturbed -> GSI -> "
        f"refiner ({cfg['iterations']} iterations, stop at IoU > {cfg['stop_iou']:g}, keep best, "
        "128 px ROI).")
    lines.append("")
    return lines


def _error_table(rows: dict[str, Any]) -> list[str]:
    """Errors, IoUs, timing and convergence: one line per pipeline."""
    lines = ["| pipeline | med abs t err (m) | mean abs (m) | med rel | mean rel | "
          "med rel z | med rot (deg) | IoU given | IoU GT | GSI repl. | ms/car | "
          "CPU ms/car | s/image | iters | it->95% IoU | it->95% gain |",
          "|---|" + "---|" * 15]
    for name, row in rows.items():
        if not row.get("n_cars"):
            lines.append(f"| {name} | (no cars) |" + " |" * 14)
            continue
        cv = row.get("convergence", {})
        lines.append("| " + " | ".join([
            f"{name}", _f(row["trans_abs_median_m"]), _f(row["trans_abs_mean_m"]),
            _f(row["trans_rel_median"], 4), _f(row["trans_rel_mean"], 4),
            _f(row["z_rel_median"], 4), _f(row["rot_median_deg"], 2),
            _f(row["iou_given_mean"]), _f(row["iou_gt_mean"]),
            _f(row["gsi_replaced_fraction"], 2), _f(row.get("time_per_car_ms"), 1),
            _f(row.get("cpu_per_car_ms"), 1),
            _f(row.get("time_per_image_mean_s"), 3),
            _f(cv.get("iterations_mean"), 1), _f(cv.get("it95_iou_median"), 1),
            _f(cv.get("it95_gain_median"), 1)]) + " |")
    return lines


def _visibility_table(rows: dict[str, Any]) -> list[str]:
    """Median relative translation error by visible fraction and mask size, and how many
    times smaller than the perturbed start's."""
    lines = ["", "Median relative translation error by visible fraction (visible / "
              "unoccluded pixels) and mask size (px in the data's images); x: how "
              "many times smaller than the perturbed start's:",
              "", "| pipeline | all | " + " | ".join(
                  f"{b} (n={rows['perturbed']['by_visibility'][b]['n']})"
                  for b in VIS_BUCKETS) + " |", "|---|" + "---|" * (1 + len(VIS_BUCKETS))]
    base = rows["perturbed"]
    for name, row in rows.items():
        if not row.get("n_cars"):
            continue
        v, v0 = row["trans_rel_median"], base["trans_rel_median"]
        cells = [f"{_f(v, 4)} ({_ratio(v0, v)})"]
        for b in VIS_BUCKETS:
            v, v0 = row["by_visibility"][b]["trans_rel_median"], \
                base["by_visibility"][b]["trans_rel_median"]
            cells.append(f"{_f(v, 4)} ({_ratio(v0, v)})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _a3dp_table(rows: dict[str, Any]) -> list[str]:
    """A3DP-Abs (mAP, criteria 0 / 5 / 9, by size) and A3DP-Rel (mAP, pairs 0 / 5 / 9)."""
    lines = ["", "| pipeline | Abs mAP | Abs c0 | Abs c5 | Abs c9 | AP^S | AP^M | AP^L | "
              "Rel mAP | Rel 0.1/50 | Rel 0.05/25 | Rel 0.01/5 |", "|---|" + "---|" * 11]
    for name, row in rows.items():
        a, r = row.get("a3dp_abs"), row.get("a3dp_rel")
        if not a or not r:
            lines.append(f"| {name} | n/a |" + " |" * 10)
            continue
        pc, pr = a["AP_per_criterion"], r["AP_per_pair"]
        lines.append("| " + " | ".join([
            name, _f(a["AP"]), _f(pc[0]), _f(pc[5]), _f(pc[9]), _f(a["AP_small"]),
            _f(a["AP_medium"]), _f(a["AP_large"]), _f(r["mAP"]), _f(pr[0]), _f(pr[5]),
            _f(pr[9])]) + " |")
    return lines


def _bench_tables(result: dict[str, Any]) -> list[str]:
    """The single-car and the image benchmark tables (empty when not run)."""
    lines: list[str] = []
    b1 = result.get("bench_single_car", {})
    if b1.get("n_cars"):
        lines += [f"One car, {b1['iterations']} forced iterations, start window "
                  f"{b1['roi_px']} px long side ({b1['n_cars']} cars, median of "
                  f"{b1['repeats']} runs each):", "",
                  "| optimiser | wall ms (median) | CPU ms (median) |", "|---|---|---|"]
        for opt in ("sgd", "rprop", "adam"):
            if opt in b1:
                lines.append(f"| {opt} | {_f(b1[opt]['wall_ms_median'], 1)} | "
                             f"{_f(b1[opt]['cpu_ms_median'], 1)} |")
        lines.append("")
    b2 = result.get("bench_image", {})
    if b2.get("n_images"):
        lines += [f"refine_image, {b2['cars_per_image']} cars of one image "
                  f"({b2['n_images']} images{', cars pooled over images' if b2['pooled'] else ''}"
                  f", {b2['iterations']} iterations):", "",
                  "| optimiser | wall s (stop rule) | CPU s | wall s (all steps) | CPU s |",
                  "|---|---|---|---|---|"]
        for opt in ("sgd", "rprop"):
            if opt in b2:
                a, f_ = b2[opt], b2.get(f"{opt}_forced", {})
                lines.append(f"| {opt} | {_f(a['wall_s_median'])} | {_f(a['cpu_s_median'])} | "
                             f"{_f(f_.get('wall_s_median'))} | {_f(f_.get('cpu_s_median'))} |")
        lines.append("")
    return lines


def _footer(result: dict[str, Any]) -> list[str]:
    """The machine, the errors, the degraded masks' quality and the plots' names."""
    lines: list[str] = []
    m = result["machine"]
    lines.append(f"Machine: {m['cpu_count']} cores, load average {m['load_start']} at start and "
                 f"{m['load_end']} at the end (other jobs share the cores: wall times include "
                 f"waiting; CPU times do not), Python {m['python']}, numpy {m['numpy']}. "
                 f"Total run {result['wall_s']:.0f} s.")
    if result["errors"]:
        lines += ["", f"Errors ({len(result['errors'])}, first 20):", ""]
        lines += [f"- {e}" for e in result["errors"][:20]]
    deg = result["data"].get("degraded_fallbacks", 0)
    names = output_names(result["config"].get("tag", ""))
    lines += ["", f"Degraded masks: mean IoU with the GT mask "
                  f"{_f(result['data']['degraded_vs_gt_iou_mean'])}; {deg} came out empty and "
                  "fell back to the GT mask.",
              f"Plots: `{names['curves']}`, `{names['overlays']}`."]
    return lines


def tables(result: dict[str, Any]) -> str:
    """The markdown report of a study result (what ``refine_synthetic.md`` holds)."""
    s = result["summary"]
    lines = _header(result)
    for cond in result["config"]["conditions"]:
        lines += [f"## {CONDITION_LABEL[cond]}", ""]
        lines += _error_table(s[cond]) + _visibility_table(s[cond]) + _a3dp_table(s[cond])
        lines.append("")
    lines.append("IoU given: hard IoU with the mask the refiner was given (for `rprop_occ` "
                 "occlusion-weighted, as that refiner sees it); IoU GT: with the GT instance "
                 "mask (visible pixels), unweighted. ms/car and s/image: GSI + refiner, wall "
                 "clock in the main loop.")
    lines.append("")
    lines.append("Pipelines: " + "; ".join(f"`{n}` = {p}" for n, p in
                                           result["pipelines"].items()) + ".")
    lines += ["", "## Benchmarks and targets", ""]
    lines += _bench_tables(result)
    lines += ["```"] + result["targets_text"] + ["```", ""]
    lines += _footer(result)
    return "\n".join(lines) + "\n"


def _verdict(ok: bool, applies: bool) -> str:
    return ("PASS" if ok else "MISS") if applies else "N/A "


def _single_car_target(result: dict[str, Any]) -> list[str]:
    """Target 1: one car, 20 iterations at a 128^2 ROI within 100 ms (stretch 60 ms)."""
    out = []
    b1 = result.get("bench_single_car", {})
    if b1.get("n_cars") and "rprop" in b1:
        v = b1["rprop"]["wall_ms_median"]
        vals = ", ".join(f"{o} {b1[o]['wall_ms_median']:.0f} ms (CPU "
                         f"{b1[o]['cpu_ms_median']:.0f})" for o in ("sgd", "rprop", "adam")
                         if o in b1)
        ap = b1["iterations"] == 20
        out.append(f"{_verdict(v <= 100, ap)}  one car, {b1['iterations']} iterations, "
                   f"{b1['roi_px']}^2 ROI: median {v:.1f} ms (target <= 100 ms) [{vals}]")
        out.append(f"{_verdict(v <= 60, ap)}  stretch: same <= 60 ms: {v:.1f} ms")
    elif "bench_single_car" not in result:
        out.append("N/A   one car at 128^2 ROI: benchmarks not run (--no-bench)")
    else:
        out.append("MISS  one car at 128^2 ROI: no car with a 128 px window in the data")
    return out


def _image_target(result: dict[str, Any]) -> list[str]:
    """Target 2: an image of 10 cars (rprop, stop rule) within 0.5 s."""
    out = []
    b2 = result.get("bench_image", {})
    if b2.get("n_images") and "rprop" in b2:
        v = b2["rprop"]["wall_s_median"]
        vf = b2.get("rprop_forced", {}).get("wall_s_median", float("nan"))
        vs = b2.get("sgd", {}).get("wall_s_median", float("nan"))
        ap = b2["iterations"] == 20 and b2["cars_per_image"] == 10
        out.append(f"{_verdict(v <= 0.5, ap)}  image of {b2['cars_per_image']} cars "
                   f"(rprop, stop rule): median {v:.3f} s (target <= 0.5 s) [all "
                   f"{b2['iterations']} steps {vf:.3f} s; paper SGD {vs:.3f} s; "
                   f"CPU {b2['rprop']['cpu_s_median']:.3f} s]")
    elif "bench_image" not in result:
        out.append("N/A   image of 10 cars: benchmarks not run (--no-bench)")
    else:
        out.append("MISS  image of 10 cars: no image to time")
    return out


def _translation_target(result: dict[str, Any]) -> list[str]:
    """Target 3: with GT masks the recommended refiner cuts the median relative translation
    error of the perturbed start at least 2x; and the same on well visible cars (info)."""
    out = []
    g = result["summary"].get("gt", {})
    h = HEADLINE if g.get(HEADLINE, {}).get("n_cars") else "rprop"
    if g.get("perturbed", {}).get("n_cars") and g.get(h, {}).get("n_cars"):
        r0 = g["perturbed"]["trans_rel_median"]
        parts = [f"{n} {r0 / v['trans_rel_median']:.2f}x" for n, v in g.items()
                 if n != "perturbed" and v.get("n_cars")]
        ratio = r0 / g[h]["trans_rel_median"]
        ap = abs(result["config"]["z_error"] - 0.07) < 1e-9 and \
            result["config"]["iterations"] == 20
        out.append(f"{_verdict(ratio >= 2, ap)}  GT masks, "
                   f"{100 * result['config']['z_error']:.0f}% z perturbation: median relative "
                   f"translation error {r0:.4f} -> {g[h]['trans_rel_median']:.4f} ({h}), "
                   f"falls {ratio:.2f}x (target >= 2x; stop at IoU > "
                   f"{result['config']['stop_iou']:g}) [{', '.join(parts)}]")
        b = "vis>=0.9"
        r0v = g["perturbed"]["by_visibility"][b]["trans_rel_median"]
        parts = [f"{n} {_ratio(r0v, g[n]['by_visibility'][b]['trans_rel_median'])}"
                 for n in ("sgd", "rprop", "adam", "rprop_occ", "rprop_occ_s05", "rprop_occ_ds",
                           "rprop_occ_p", "rprop_occ_ds_p")
                 if g.get(n, {}).get("n_cars")]
        out.append(f"info  the same on the {g['perturbed']['by_visibility'][b]['n']} cars with "
                   f"visible fraction >= 0.9: {', '.join(parts)}")
    else:
        out.append("MISS  relative translation error: no GT-mask results")
    return out


def targets(result: dict[str, Any]) -> list[str]:
    """PASS / MISS lines of the targets (N/A when run at other settings than the targets':
    20 iterations; a 7 % z error for the translation target)."""
    return _single_car_target(result) + _image_target(result) + _translation_target(result)


def _jsonable(o: Any) -> Any:
    """Plain JSON types; floats rounded to 6 decimals, non-finite ones None."""
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, np.integer | np.bool_):
        return o.item()
    if isinstance(o, float | np.floating):
        v = float(o)
        return round(v, 6) if math.isfinite(v) else None
    return o


def result_json(result: dict[str, Any]) -> str:
    """The result as JSON: indented, but one line per car record (keeps the file small)."""
    head = _jsonable({k: v for k, v in result.items() if k not in ("cars", "markdown")})
    cars = [json.dumps(_jsonable(c), separators=(",", ":")) for c in result.get("cars", [])]
    text = json.dumps(head, indent=1)
    return text[:-2] + ',\n "cars": [\n  ' + ",\n  ".join(cars) + "\n ]\n}\n"
