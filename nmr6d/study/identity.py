"""Where the detector loses the car's model identity (experiments/identity_diagnosis.py):
the sub-class head's accuracy per matched car, by shape similarity, by car size in pixels, by
category, and how concentrated its predictions are.

A detection is matched to the labelled car whose visible (instance) mask its mask overlaps
best, when that mask IoU is >= 0.5 (:func:`nmr6d.gt_detections.match_ground_truth`, the
ablation's pairing). Per matched car (:class:`CarID`): the true and predicted model ids, the
detector's 5 most probable sub-classes, the box in data-image px (quarter scale for the
synthetic sets), and the similarity of the two shapes (the data folder's A3DP similarity
matrix, :func:`nmr6d.similarity.folder_similarity`).

Chance levels are given two ways: a uniform guess over the models the data draws its cars
from (``models``), and an *independent* guess that draws the prediction from the detector's
own histogram of predicted ids, independently of the truth (what a head that learnt the class
frequencies and nothing about the image would score).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nmr6d.corpus import model_info
from nmr6d.detections import ImageDetections
from nmr6d.gt_detections import match_ground_truth

#: Bins of the box height and length (px at the data resolution; the detector's RoIs sample
#: a 14 x 14 grid of its stride-4 features over the box, so a 28 px box spans 7 cells).
HEIGHT_BINS = (0, 16, 24, 36, 56, 10_000)
LENGTH_BINS = (0, 32, 56, 96, 160, 10_000)


@dataclass(frozen=True)
class CarID:
    """One matched car: ``image`` id, detection index ``det``, ``true`` / ``pred`` model ids,
    ``top`` the detector's most probable ids (best first, the predicted one first) and ``prob``
    their probabilities, box ``height`` / ``length`` (px, data-image frame), ``sim`` the
    similarity of the predicted and the true shapes, ``rank``: the predicted model's place in
    the true model's similarity order over ``models`` (0: the true model itself)."""

    image: str
    det: int
    true: int
    pred: int
    top: tuple[int, ...]
    prob: tuple[float, ...]
    height: float
    length: float
    sim: float
    rank: int


def similarity_order(sim: np.ndarray, models: Sequence[int]) -> dict[int, list[int]]:
    """Per model of ``models``, the models of ``models`` most similar first (itself first:
    similarity 1; ties by id)."""
    ms = sorted(int(m) for m in models)
    return {i: sorted(ms, key=lambda j: (-(2.0 if j == i else sim[i, j]), j)) for i in ms}


def car_ids(ds: Any, res: Mapping[str, ImageDetections], sim: np.ndarray,
            models: Sequence[int]) -> list[CarID]:
    """The :class:`CarID` of every detection of ``res`` matched to a labelled car of ``ds``
    (detection order within each image, images in ``res``'s order)."""
    order = similarity_order(sim, models)
    out = []
    for iid, im in res.items():
        cars = ds.labels[iid]
        for j, (d, k) in enumerate(zip(im.detections, match_ground_truth(ds, iid, im),
                                       strict=True)):
            if k is None:
                continue
            true, pred = int(cars[k].model_id), int(d.model_id)
            top = d.candidate_models(5)
            probs = dict(d.top_models)
            prob = tuple(float(probs.get(m, d.class_prob if m == pred else 0.0)) for m in top)
            rank = order[true].index(pred) if true in order and pred in order[true] else -1
            u0, v0, u1, v1 = d.box
            out.append(CarID(iid, j, true, pred, tuple(top), prob, float(v1 - v0),
                             float(u1 - u0), float(sim[true, pred]), rank))
    return out


def _share(x: Sequence[bool]) -> float | None:
    return float(np.mean(x)) if len(x) else None


def accuracy(cars: Sequence[CarID]) -> dict[str, Any]:
    """Top-1 and top-5 sub-class accuracy, the share whose predicted model is among the true
    one's 5 most similar shapes (itself included), the mean similarity of the predicted to
    the true shape, the share of the right category, the mean top-1 probability."""
    return {"n": len(cars),
            "top1": _share([c.pred == c.true for c in cars]),
            "top5": _share([c.true in c.top[:5] for c in cars]),
            "top3": _share([c.true in c.top[:3] for c in cars]),
            "in_5_most_similar": _share([0 <= c.rank < 5 for c in cars]),
            "mean_sim": float(np.mean([c.sim for c in cars])) if cars else None,
            "category": _share([model_info(c.pred).category == model_info(c.true).category
                                for c in cars]),
            "mean_top1_prob": float(np.mean([c.prob[0] for c in cars])) if cars else None}


def chance(cars: Sequence[CarID], sim: np.ndarray, models: Sequence[int]) -> dict[str, Any]:
    """The same measures for a uniform guess over ``models`` and for an independent guess
    drawn from the predicted-id histogram (see the module docs)."""
    ms = sorted(int(m) for m in models)
    order = similarity_order(sim, ms)
    n = max(1, len(cars))
    f_true = Counter(c.true for c in cars)
    f_pred = Counter(c.pred for c in cars)
    cat = {m: model_info(m).category for m in set(ms) | set(f_pred)}

    def guess(p: Mapping[int, float]) -> dict[str, float]:
        t1 = s5 = ms_ = ct = 0.0
        for t, nt in f_true.items():
            w = nt / n
            near = set(order.get(t, [t])[:5])
            for g, pg in p.items():
                t1 += w * pg * (g == t)
                s5 += w * pg * (g in near)
                ms_ += w * pg * sim[t, g]
                ct += w * pg * (cat[g] == cat[t])
        return {"top1": t1, "in_5_most_similar": s5, "mean_sim": ms_, "category": ct}

    uniform = guess({m: 1.0 / len(ms) for m in ms})
    uniform["top5"] = min(1.0, 5 / len(ms))
    indep = guess({g: k / n for g, k in f_pred.items()})
    return {"uniform": uniform, "independent": indep, "models": len(ms)}


def by_bins(cars: Sequence[CarID], key: str, edges: Sequence[float]) -> list[dict[str, Any]]:
    """:func:`accuracy` per bin ``[edges[i], edges[i+1])`` of the field ``key`` (``height`` or
    ``length``, px)."""
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sub = [c for c in cars if lo <= getattr(c, key) < hi]
        out.append({"bin": [lo, hi], **accuracy(sub)})
    return out


def by_category(cars: Sequence[CarID]) -> dict[str, dict[str, Any]]:
    """:func:`accuracy` per category of the true model (2x / 3x / SUV), and what share of the
    cars the head gives each predicted category."""
    out = {}
    for cat in ("2x", "3x", "SUV"):
        sub = [c for c in cars if model_info(c.true).category == cat]
        pred_cat = Counter(model_info(c.pred).category for c in sub)
        out[cat] = {**accuracy(sub),
                    "predicted_as": {k: v / max(1, len(sub)) for k, v in sorted(pred_cat.items())}}
    return out


def _perplexity(counts: Counter) -> float:
    p = np.array(list(counts.values()), float)
    p = p / p.sum()
    return float(np.exp(-(p * np.log(p)).sum()))


def concentration(cars: Sequence[CarID], top: int = 8) -> dict[str, Any]:
    """How the predictions spread over the models: distinct ids and perplexity (exp of the
    entropy) of the predicted and of the true ids, the most predicted ids with their share of
    the predictions, how often each is right, and the most frequent (true, predicted) pairs."""
    n = max(1, len(cars))
    fp, ft = Counter(c.pred for c in cars), Counter(c.true for c in cars)
    most = []
    for m, k in fp.most_common(top):
        hit = sum(c.pred == m and c.true == m for c in cars)
        most.append({"model": m, "category": model_info(m).category, "share": k / n,
                     "true_share": ft.get(m, 0) / n, "precision": hit / k})
    pairs = Counter((c.true, c.pred) for c in cars if c.true != c.pred).most_common(top)
    return {"distinct_pred": len(fp), "distinct_true": len(ft),
            "perplexity_pred": _perplexity(fp) if fp else None,
            "perplexity_true": _perplexity(ft) if ft else None,
            "top3_share": sum(k for _, k in fp.most_common(3)) / n,
            "most_predicted": most,
            "never_predicted": sorted(set(ft) - set(fp)),
            "confusions": [{"true": t, "pred": p, "n": k} for (t, p), k in pairs],
            "histogram_pred": {int(m): int(k) for m, k in sorted(fp.items())},
            "histogram_true": {int(m): int(k) for m, k in sorted(ft.items())}}


def dimension_errors(cars: Sequence[CarID], dims: Mapping[int, np.ndarray]) -> dict[str, Any]:
    """Median relative error |d - d_true| / d_true of the bounding-box width, height, length
    (``dims[id]``: (width x, height y, length z) metres,
    :meth:`nmr6d.corpus.CarModel.dimensions`) over the matched cars: of the predicted mesh
    (``predicted``), and of the extents expected over the detector's most probable
    sub-classes weighted by their probabilities (``expected over the top-5``)."""
    if not cars:
        return {}
    axes = ("width", "height", "length")

    def expected(c: CarID) -> np.ndarray:
        ids = [m for m in c.top[:5] if m in dims]
        w = np.array([p for m, p in zip(c.top[:5], c.prob[:5], strict=True) if m in dims])
        return np.average(np.stack([dims[m] for m in ids]), axis=0, weights=w) \
            if w.sum() > 0 else dims[c.pred]

    out = {}
    for name, get in (("predicted", lambda c: dims[c.pred]), ("expected over the top-5",
                                                               expected)):
        e = np.array([np.abs(get(c) - dims[c.true]) / dims[c.true] for c in cars])
        out[name] = {a: float(np.median(e[:, k])) for k, a in enumerate(axes)}
    return out


def diagnose(cars: Sequence[CarID], sim: np.ndarray, models: Sequence[int],
             dims: Mapping[int, np.ndarray]) -> dict[str, Any]:
    """All of the above for one set of matched cars."""
    return {"accuracy": accuracy(cars), "chance": chance(cars, sim, models),
            "by_height": by_bins(cars, "height", HEIGHT_BINS),
            "by_length": by_bins(cars, "length", LENGTH_BINS),
            "by_category": by_category(cars), "concentration": concentration(cars),
            "dimension_errors": dimension_errors(cars, dims)}


def cars_to_json(cars: Sequence[CarID]) -> list[dict[str, Any]]:
    return [asdict(c) for c in cars]


def split_of(n_images: int, data_seed: int, val_fraction: float, seed: int
             ) -> tuple[set[str], set[str]]:
    """The (trained-on, held-out) image ids of a training run on the ``n_images``-image
    synthetic set of ``data_seed`` with ``val_fraction`` and ``seed``: the split
    :meth:`nmr6d.data.KaggleDataset.split` makes, computed from the ids alone (image k of a set
    depends on (seed, k) only, so a set's first images can be regenerated without the rest)."""
    from types import SimpleNamespace

    from nmr6d.data import KaggleDataset
    from nmr6d.synth.image import image_id_for

    ids = [image_id_for(data_seed, k) for k in range(int(n_images))]
    train, val = KaggleDataset.split(SimpleNamespace(image_ids=ids, subset=list),
                                     val_fraction, seed)
    return set(train), set(val)



def training_log(path: str | Path, models: int) -> dict[str, Any]:
    """The sub-class loss in a training log (``weights.csv`` of ``nmr6d train``: per step the
    ``shape`` cross-entropy, nats, and its learnt weight ``w_shape``): the mean of each tenth
    of the run with the weight at its end, the first and last tenths' means, the drop over
    the last fifth, and ln(``models``), a uniform guess's cross-entropy."""
    import csv

    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no training steps")
    shape = np.array([float(r["shape"]) for r in rows])
    w = np.array([float(r["w_shape"]) for r in rows])
    parts = np.array_split(np.arange(len(rows)), 10)
    tenths = [{"steps": [int(p[0]) + 1, int(p[-1]) + 1], "shape": float(shape[p].mean()),
               "w_shape": float(w[p[-1]])} for p in parts if len(p)]
    fifth = len(rows) // 5
    return {"steps": len(rows), "tenths": tenths, "shape_first": tenths[0]["shape"],
            "shape_last": tenths[-1]["shape"],
            "shape_drop_last_fifth": float(shape[-2 * fifth:-fifth].mean()
                                           - shape[-fifth:].mean()) if fifth else None,
            "w_shape_first": float(w[0]), "w_shape_last": float(w[-1]),
            "uniform_nats": float(np.log(models)), "models": int(models)}


__all__ = ["HEIGHT_BINS", "LENGTH_BINS", "CarID", "accuracy", "by_bins", "by_category",
           "car_ids", "cars_to_json", "chance", "concentration", "diagnose",
           "dimension_errors", "similarity_order", "split_of",
           "training_log"]
