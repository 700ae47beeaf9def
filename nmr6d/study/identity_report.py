"""The identity diagnosis's report, ``identity_diagnosis.md`` (experiments/identity_diagnosis.py):
its tables, and the findings in words, each read off the numbers it names (:func:`findings`).
"""

from __future__ import annotations

import math
from typing import Any

from nmr6d.corpus import model_info

#: A head that names the model for at least this share of the largest cars is starved for
#: pixels on the others (the issue's held-out top-1 target).
STARVED_TOP1 = 0.20
#: A head whose training-set top-1 is within this many points of its validation top-1 has
#: not fitted its training images (it generalises what little it learnt).
FIT_GAP = 0.05


def _p(v: float | None) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f} %"


def _se(r: dict[str, Any]) -> float | None:
    """The binomial standard error of a bin's top-1 share."""
    p, n = r.get("top1"), r.get("n", 0)
    return None if p is None or not n else math.sqrt(p * (1 - p) / n)


def _f(v: float | None, d: int = 4) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{d}f}"


MEASURES = [("top-1", "top1", _p), ("top-3", "top3", _p), ("top-5", "top5", _p),
            ("predicted among the true model's 5 most similar", "in_5_most_similar", _p),
            ("mean similarity predicted / true", "mean_sim", lambda v: _f(v, 3)),
            ("right category (2x / 3x / SUV)", "category", _p),
            ("mean top-1 probability", "mean_top1_prob", lambda v: _f(v, 3))]


def _accuracy_table(s: dict[str, Any]) -> list[str]:
    ch = s["chance"]
    L = [f"| measure | shipped detector | uniform guess over the {ch['models']} models | "
         "independent guess (the predicted-id histogram) |", "|---|---|---|---|"]
    for name, k, fmt in MEASURES:
        L.append(f"| {name} | {fmt(s['accuracy'].get(k))} | {fmt(ch['uniform'].get(k))} | "
                 f"{fmt(ch['independent'].get(k))} |")
    return L


def _bins_table(rows: list[dict[str, Any]], what: str) -> list[str]:
    L = [f"| box {what} (px) | stride-4 cells | cars | top-1 (+- s.e.) | top-5 | "
         "among 5 most similar | mean similarity | right category | mean top-1 prob. |",
         "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["bin"]
        rng = f"{lo}-{hi}" if hi < 10_000 else f">= {lo}"
        cells = f"{lo / 4:g}-{hi / 4:g}" if hi < 10_000 else f">= {lo / 4:g}"
        L.append(f"| {rng} | {cells} | {r['n']} | {_p(r['top1'])} +- {_p(_se(r))} | "
                 f"{_p(r['top5'])} | "
                 f"{_p(r['in_5_most_similar'])} | {_f(r['mean_sim'], 3)} | "
                 f"{_p(r['category'])} | {_f(r['mean_top1_prob'], 3)} |")
    return L


def _category_table(cat: dict[str, Any]) -> list[str]:
    L = ["| true category | cars | top-1 | top-5 | right category | predicted as 2x / 3x / SUV |",
         "|---|---|---|---|---|---|"]
    for c, r in cat.items():
        pa = " / ".join(_p(r["predicted_as"].get(k, 0.0)) for k in ("2x", "3x", "SUV"))
        L.append(f"| {c} | {r['n']} | {_p(r['top1'])} | {_p(r['top5'])} | "
                 f"{_p(r['category'])} | {pa} |")
    return L


def _concentration_lines(c: dict[str, Any]) -> list[str]:
    L = [f"{c['distinct_pred']} of the {c['distinct_true']} models present are ever predicted; "
         f"the predictions' perplexity (exp of their entropy) is "
         f"{_f(c['perplexity_pred'], 1)} against {_f(c['perplexity_true'], 1)} for the true "
         f"ids; the 3 most predicted models take {_p(c['top3_share'])} of the predictions. "
         f"Never predicted: {', '.join(map(str, c['never_predicted'])) or 'none'}.", "",
         "| most predicted model | category | share of the predictions | share of the cars | "
         "precision |", "|---|---|---|---|---|"]
    for m in c["most_predicted"]:
        L.append(f"| {m['model']} ({model_info(m['model']).name}) | {m['category']} | "
                 f"{_p(m['share'])} | {_p(m['true_share'])} | {_p(m['precision'])} |")
    L += ["", "Most frequent confusions (true -> predicted, cars): " + ", ".join(
        f"{x['true']} -> {x['pred']} ({x['n']})" for x in c["confusions"]) + "."]
    return L


def _sets_table(s1: dict[str, Any], s2: dict[str, Any]) -> list[str]:
    L = ["| set | images | matched cars | top-1 | top-5 | among 5 most similar | "
         "right category | mean top-1 prob. |", "|---|---|---|---|---|---|---|---|"]
    sets = [(f"trained on (of the first {s2['images']} of its training set)", s2["trained on"]),
            ("its own held-out (same first images)", s2["its own held-out"]),
            ("the ablation's validation set", s1)]
    for name, s in sets:
        a = s["accuracy"]
        L.append(f"| {name} | {s.get('images', '-')} | {a['n']} | {_p(a['top1'])} | "
                 f"{_p(a['top5'])} | {_p(a['in_5_most_similar'])} | {_p(a['category'])} | "
                 f"{_f(a['mean_top1_prob'], 3)} |")
    return L


def _pipeline_table(rows: dict[str, Any]) -> list[str]:
    # no seconds: measured while other jobs shared the cores, they say nothing here
    L = ["| mesh refined | A3DP-Rel | A3DP-Abs | Abs c0 | Abs c5 | median rel. t error | "
         "mean mesh-mask IoU |", "|---|---|---|---|---|---|---|"]
    for n, r in rows.items():
        a = r["abs"]
        L.append(f"| {n} | {_f(r['rel'])} | {_f(a['AP'])} | {_f(a.get('AP_c0'))} | "
                 f"{_f(a.get('AP_c5'))} | {_f(r.get('median_rel_t_error'))} | "
                 f"{_f(r['iou'].get('mean_after'), 3)} |")
    return L


def gap_split(rows: dict[str, Any], metric: str) -> dict[str, float]:
    """The oracle gap (true mesh - predicted mesh) of ``metric`` ("rel" or "abs", the true
    mesh scored with the predicted id) and its size and shape parts, both ways round the
    2 x 2 of {predicted, true} shape x {predicted, true} size."""
    def v(n: str) -> float:
        r = rows[n]
        return r["rel"] if metric == "rel" else r["abs"]["AP"]

    a, b = v("predicted"), v("predicted shape, true size")
    b2, c = v("true shape, predicted size"), v("true")
    return {"gap": c - a, "size (shape predicted)": b - a, "shape (size true)": c - b,
            "shape (size predicted)": b2 - a, "size (shape true)": c - b2}


def findings(report: dict[str, Any]) -> list[str]:
    """The findings in words, each with the numbers it rests on."""
    sec = report["sections"]
    out: list[str] = []
    s1 = sec.get("1")
    if s1:
        a, ch = s1["accuracy"], s1["chance"]
        out.append(
            f"- **The head names the model for {_p(a['top1'])} of the matched cars** "
            f"({a['n']} cars; uniform guess {_p(ch['uniform']['top1'])}), the true model is "
            f"among its 5 most probable for {_p(a['top5'])} (guess "
            f"{_p(ch['uniform']['top5'])}), and its top-1 probability averages "
            f"{_f(a['mean_top1_prob'], 3)}: it is close to uniform and knows it.")
        big = max(s1["by_length"], key=lambda r: r["bin"][0])
        small = min(s1["by_length"], key=lambda r: r["bin"][0])
        # starved: given the pixels (the largest boxes), the head would name the model
        starved = big["top1"] is not None and big["top1"] >= STARVED_TOP1
        head = ("Starved for pixels" if starved else
                "Pixels help, but are not where most of it is lost")
        out.append(
            f"- **{head}**: "
            f"top-1 is {_p(small['top1'])} +- {_p(_se(small))} on boxes under "
            f"{small['bin'][1]} px long ({small['n']} cars) and {_p(big['top1'])} +- "
            f"{_p(_se(big))} on boxes of {big['bin'][0]} px and more ({big['n']} cars; "
            f">= {big['bin'][0] // 4} stride-4 cells, more than the RoI's 14 bins); the "
            f"category follows the size more clearly ({_p(small['category'])} -> "
            f"{_p(big['category'])}). Even where the RoI has all the pixels it can use, the "
            f"sub-class is {'right' if starved else 'wrong'} for most cars.")
        out.append(
            f"- **Confused between similar shapes, partly**: the predicted model is among the "
            f"true one's 5 most similar shapes for {_p(a['in_5_most_similar'])} (chance "
            f"{_p(ch['uniform']['in_5_most_similar'])}); the mean similarity of the "
            f"predicted to the true shape is {_f(a['mean_sim'], 3)} against "
            f"{_f(ch['uniform']['mean_sim'], 3)} for a guess; the category is right for "
            f"{_p(a['category'])} (guess {_p(ch['uniform']['category'])}). The corpus's "
            f"shapes are alike, but most of the misses are not to a nearest neighbour.")
        c = s1["concentration"]
        out.append(
            f"- **Partial collapse**: {c['distinct_pred']} of {c['distinct_true']} models are "
            f"ever predicted, perplexity {_f(c['perplexity_pred'], 1)} against "
            f"{_f(c['perplexity_true'], 1)}; the 3 most predicted take "
            f"{_p(c['top3_share'])} of the predictions (model "
            f"{c['most_predicted'][0]['model']}: {_p(c['most_predicted'][0]['share'])} of the "
            f"predictions, {_p(c['most_predicted'][0]['true_share'])} of the cars, precision "
            f"{_p(c['most_predicted'][0]['precision'])}).")
    s2 = sec.get("2")
    if s1 and s2:
        tr, va = s2["trained on"]["accuracy"], s1["accuracy"]
        under = tr["top1"] - va["top1"] < FIT_GAP
        log = s2.get("training_log", {})
        txt = (f"- **{'Undertrained' if under else 'Overfitted'}**: on images it was trained on "
               f"the head's top-1 is {_p(tr['top1'])} (top-5 {_p(tr['top5'])}, "
               f"{tr['n']} cars) against {_p(va['top1'])} (top-5 {_p(va['top5'])}) on the "
               "validation set")
        ilog = s2.get("identity_log") or []
        if ilog:
            txt += (f"; it is an identity head trained alone on the frozen detector (`nmr6d "
                    f"train-identity`), whose training loss fell from {_f(ilog[0]['loss'], 2)} "
                    f"to {_f(ilog[-1]['loss'], 2)} nats over its {len(ilog)} epochs (training "
                    f"top-1 {_p(ilog[0]['train_top1'])} -> {_p(ilog[-1]['train_top1'])}, on "
                    "jittered boxes)")
        if log:
            txt += (f"; its training loss fell from {_f(log['shape_first'], 2)} to "
                    f"{_f(log['shape_last'], 2)} nats over the run (a uniform guess over the "
                    f"{log['models']} models: {_f(log['uniform_nats'], 2)}), still falling by "
                    f"{_f(log['shape_drop_last_fifth'], 2)} over its last fifth as the "
                    "learning rate decayed, and the Bayesian weighting cut the shape loss's "
                    f"weight from {_f(log['w_shape_first'], 2)} to "
                    f"{_f(log['w_shape_last'], 2)} (the learnt weight tends to 1 / loss, so "
                    "a loss that stays high is weighted down)")
        out.append(txt + ".")
    s3 = sec.get("3")
    if s3:
        r = s3["size / shape"]
        g, ga = gap_split(r, "rel"), gap_split(r, "abs")
        if g["gap"] > 0:
            size = (g["size (shape predicted)"] + g["size (shape true)"]) / 2 / g["gap"]
            out.append(
                f"- **The oracle gap** ({s3['images']} validation images): A3DP-Rel "
                f"{_f(r['predicted']['rel'])} with the predicted mesh, {_f(r['true']['rel'])} "
                f"with the true one ({g['gap']:+.4f}). The predicted mesh at the true size: "
                f"{_f(r['predicted shape, true size']['rel'])} "
                f"({g['size (shape predicted)']:+.4f}); the true mesh at the predicted size: "
                f"{_f(r['true shape, predicted size']['rel'])} "
                f"({g['shape (size predicted)']:+.4f}). The size is "
                f"{100 * size:.0f} % of the gap (the mean of the two orders), the shape the "
                f"rest; A3DP-Abs: gap {ga['gap']:+.4f}, size {ga['size (shape predicted)']:+.4f}"
                f" / {ga['size (shape true)']:+.4f}, shape {ga['shape (size true)']:+.4f} / "
                f"{ga['shape (size predicted)']:+.4f}.")
        cand = s3["candidates"]
        top1 = cand["top-1"]
        best = max((n for n in cand if n != "top-1"), key=lambda n: cand[n]["rel"])
        exp = next((n for n in r if n.startswith("predicted shape, size expected")), None)
        etxt = "" if exp is None else (
            f"; the predicted mesh scaled to the size expected over the top-{s3['K']} "
            f"sub-classes (no new head) gives {_f(r[exp]['rel'])} / "
            f"{_f(r[exp]['abs']['AP'])} ({r[exp]['rel'] - top1['rel']:+.4f} / "
            f"{r[exp]['abs']['AP'] - top1['abs']['AP']:+.4f})")
        out.append(
            f"- **Inference-only remedies**: the best here is `{best}`: "
            f"A3DP-Rel {_f(cand[best]['rel'])} / A3DP-Abs {_f(cand[best]['abs']['AP'])} "
            f"against top-1's {_f(top1['rel'])} / {_f(top1['abs']['AP'])} "
            f"({cand[best]['rel'] - top1['rel']:+.4f} / "
            f"{cand[best]['abs']['AP'] - top1['abs']['AP']:+.4f}), at {s3['K']} refiner runs "
            f"per image{etxt}; the true mesh gives {_f(r['true']['rel'])}.")
        if g["gap"] > 0:
            heads = report.get("detector", {})
            out.append(_size_left(r, g, size, sec.get("1")) if heads.get("dims_head")
                       and size >= 0.5 else _first_remedy(s3, r, g, size, exp, sec.get("1")))
    return out


def _box_error_text(s1: dict[str, Any] | None) -> str:
    """" (the predicted mesh's box is off by ...)" from section 1's median box errors, or ""."""
    de = (s1 or {}).get("dimension_errors", {}).get("predicted", {})
    return "" if not de else (
        f" (the predicted mesh's box is off by a median {_p(de.get('width'))} in width, "
        f"{_p(de.get('height'))} in height, {_p(de.get('length'))} in length)")


def _size_left(r: dict[str, Any], g: dict[str, float], size: float,
               s1: dict[str, Any] | None) -> str:
    """What is left of the gap when the detector already reads the car's size (a dimensions
    head) and the size still carries most of it."""
    true_size = r["predicted shape, true size"]["rel"]
    dtxt = _box_error_text(s1)
    return (f"- **What is left is mostly the size.** It carries {100 * size:.0f} % of the "
            f"oracle gap{dtxt}: the predicted mesh at the true size reaches {_f(true_size)}, "
            f"{100 * true_size / r['true']['rel']:.0f} % of the true mesh's "
            f"{_f(r['true']['rel'])}, the true shape at the predicted size adds "
            f"{g['shape (size predicted)']:+.4f}. The detector already has a dimensions head; "
            "a size read more closely than the predicted mesh's own is what would close it "
            "(whether scaling to the head's size pays: the ablation's section 2).")


def _first_remedy(s3: dict[str, Any], r: dict[str, Any], g: dict[str, float], size: float,
                  exp: str | None, s1: dict[str, Any] | None) -> str:
    """Which remedy of issue 29's item 2 to try first, and why, from the size / shape split."""
    true_size = r["predicted shape, true size"]["rel"]
    frac = true_size / r["true"]["rel"]
    dtxt = _box_error_text(s1)
    if size >= 0.5:
        why = (f"- **Try first: a car-dimensions head whose output rescales the chosen mesh "
               f"before NMR.** The size carries {100 * size:.0f} % of the oracle gap"
               f"{dtxt}: the predicted mesh at the true size reaches {_f(true_size)}, "
               f"{100 * frac:.0f} % of the true mesh's {_f(r['true']['rel'])}, while the true "
               f"shape at the predicted size adds {g['shape (size predicted)']:+.4f}. A size "
               "is three continuous numbers per car, an L1 target that does not need the "
               "34-way identity right, which the pipeline now gets only through the identity")
        if exp is not None:
            ex = (s1 or {}).get("dimension_errors", {}).get("expected over the top-5", {})
            etxt = "" if not ex else (
                f" (box error {_p(ex.get('width'))} / {_p(ex.get('height'))} / "
                f"{_p(ex.get('length'))})")
            why += (f"; it has to be read from the image, and to within a few per cent: the "
                    f"size averaged over the sub-class guesses{etxt} gives {_f(r[exp]['rel'])}")
        return why + (". Then the sub-class head's training (it has not fitted its own "
                      "training images), which a better shape only partly pays for.")
    return (f"- **Try first: the sub-class head itself.** The shape carries "
            f"{100 * (1 - size):.0f} % of the oracle gap; the true size alone reaches "
            f"{_f(true_size)} against the true mesh's {_f(r['true']['rel'])}.")


def identity_markdown(report: dict[str, Any]) -> str:
    """The report as markdown."""
    sec = report["sections"]
    L = ["# Where the model identity is lost (the shipped detector)", "",
         "Commands (sections run separately accumulate in one report): " + "; ".join(
             f"`{c}`" for c in report.get("commands", [])) + ".", "",
         "The shipped detector (`nmr6d/assets/detector_demo.pt`) on the ablation's validation "
         "set (quarter-scale synthetic, seed 18017; the held-out seed is not used). A "
         "detection counts for the car whose visible mask its mask overlaps best (IoU >= "
         "0.5). Similarity: the data folder's A3DP shape similarity matrix; \"5 most "
         "similar\" of a model: itself and its 4 nearest shapes among the models the data "
         "draws its cars from. Box sizes in px at the data resolution (quarter scale).", "",
         "## Findings", ""] + findings(report) + [""]
    s1 = sec.get("1")
    if s1:
        L += [f"## 1. The sub-class head (validation, {s1['images']} images)", ""]
        L += _accuracy_table(s1) + [""]
        L += ["By box length (width in the image):", ""] + _bins_table(s1["by_length"],
                                                                        "length") + [""]
        L += ["By box height:", ""] + _bins_table(s1["by_height"], "height") + [""]
        L += ["By the true model's category:", ""] + _category_table(s1["by_category"]) + [""]
        L += ["Concentration:", ""] + _concentration_lines(s1["concentration"]) + [""]
        de = s1.get("dimension_errors", {})
        if de:
            L += ["Median relative error of the bounding box against the true mesh's: " +
                  "; ".join(f"{n}: " + ", ".join(f"{k} {_p(v)}" for k, v in d.items())
                            for n, d in de.items()) + ".", ""]
    s2 = sec.get("2")
    if s1 and s2:
        L += ["## 2. Trained-on images against held-out ones", "",
              f"The first {s2['images']} images of the detector's training set (data seed "
              f"{s2['data_seed']}, {s2['images']} of its {s2['images_total']} images, "
              "regenerated); which of them it trained on is its run's split (val fraction "
              f"{s2['val_fraction']}, seed {s2['split_seed']}).", ""] + _sets_table(s1, s2)
        log = s2.get("training_log")
        ilog = s2.get("identity_log") or []
        if ilog:
            L += ["", "The sub-class is the identity head's (trained alone on the frozen "
                  "detector, `nmr6d train-identity`); its log per epoch (the checkpoint's "
                  "`identity_train` record):", "", "| epoch | loss (nats) | training top-1 |",
                  "|---|---|---|"]
            L += [f"| {r['epoch']} | {_f(r['loss'], 3)} | {_p(r['train_top1'])} |"
                  for r in ilog]
        if log:
            L += ["", "Its training log (`nmr6d/assets/detector_demo_log.csv`), the sub-class "
                  "cross-entropy (nats, mean over each tenth of the run) and its learnt "
                  "weight at the end of each tenth:", "",
                  "| tenth | " + " | ".join(str(k + 1) for k in range(len(log["tenths"]))) +
                  " |", "|---|" + "---|" * len(log["tenths"]),
                  "| shape loss | " + " | ".join(_f(t["shape"], 2) for t in log["tenths"]) +
                  " |",
                  "| weight 1/sigma^2 | " + " | ".join(_f(t["w_shape"], 2)
                                                      for t in log["tenths"]) + " |"]
        L += [""]
    s3 = sec.get("3")
    if s3:
        L += [f"## 3. The oracle gap: size and shape ({s3['images']} validation images)", "",
              "The default GSI + NMR (`nmr6d refine` defaults) from the GSI output, each matched "
              "car refined with the mesh named in the row; the refined detections keep the "
              "predicted model id (so A3DP-Abs's shape term is the same in every row), except "
              "the last row, the ablation's oracle, which carries the true id.", ""]
        L += _pipeline_table(s3["size / shape"]) + [""]
        g, ga = gap_split(s3["size / shape"], "rel"), gap_split(s3["size / shape"], "abs")
        L += ["| part of the gap | A3DP-Rel | A3DP-Abs |", "|---|---|---|"]
        L += [f"| {k} | {g[k]:+.4f} | {ga[k]:+.4f} |" for k in g] + [""]
        L += [f"## 4. Over the top-{s3['K']} candidates (same images)", "",
              "Each car refined once per candidate mesh (its k-th most probable sub-class, "
              "every car of an image together); the translation expected over its first k "
              "refined translations, weighted by p (the detector's probabilities), IoU (the "
              "refined mesh-mask IoU against the binarised mask) or p IoU; rotation and model "
              "id stay the top-1 run's. \"best refined IoU\": the candidate of the highest "
              "refined IoU, whole pose and id. Seconds: the candidate runs' sum.", ""]
        L += _pipeline_table(s3["candidates"]) + [""]
    return "\n".join(L) + "\n"


__all__ = ["FIT_GAP", "STARVED_TOP1", "findings", "gap_split", "identity_markdown"]
