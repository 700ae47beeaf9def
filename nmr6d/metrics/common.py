"""What both A3DP metrics share: thresholds, image order, batching and table formatting.

The criteria are the official values (``np.linspace`` as ApolloScape's evaluator, the Kaggle
community metric's tuples); images are batched by padded size so the matching loops stay
vectorised within bounded memory (``nmr6d.metrics._BATCH_ELEMENTS``, read at call time so a
caller -- or a test -- can lower it on the package).
"""

from __future__ import annotations

import numpy as np

ABS_SHAPE_THRS = np.linspace(0.5, 0.95, 10)
ABS_ROT_THRS = np.linspace(50.0, 5.0, 10)
ABS_TRANS_THRS = np.linspace(2.8, 0.1, 10)
N_CRITERIA = 10
REC_THRS = np.linspace(0.0, 1.0, 101)
MAX_DETS = (1, 10, 100)
AREA_RANGES: tuple[tuple[str, tuple[float, float]], ...] = (
    ("all", (0.0, 1e5 ** 2)),
    ("small", (0.0, 64.0 ** 2)),
    ("medium", (64.0 ** 2, 192.0 ** 2)),
    ("large", (192.0 ** 2, 1e5 ** 2)),
)
REL_TRANS_THRS = (0.1, 0.09, 0.08, 0.07, 0.06, 0.05, 0.04, 0.03, 0.02, 0.01)
REL_ROT_THRS = (50.0, 45.0, 40.0, 35.0, 30.0, 25.0, 20.0, 15.0, 10.0, 5.0)
REL_MAX_VAL = 1e10  # the community code's "no GT found" distance (strict <)


def image_order_key(image_id: str) -> str:
    return image_id + ".json"  # the official evaluator walks sorted(os.listdir(gt_dir))


def counts_text(n_images: int, n_gt: int, n_pred: int) -> str:
    def plural(n: int, word: str) -> str:
        return f"{n} {word}{'' if n == 1 else 's'}"

    return f"{plural(n_images, 'image')}, {n_gt} GT, {plural(n_pred, 'prediction')}"


def fmt_value(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def bucket(k: int) -> int:
    return 0 if k == 0 else 1 << (int(k) - 1).bit_length()


def size_groups(n_p: np.ndarray, n_g: np.ndarray, per_image: int) -> list[np.ndarray]:
    """Image indices grouped by padded (predictions, GTs) size, in chunks of bounded memory."""
    groups: dict[tuple[int, int], list[int]] = {}
    for i in range(len(n_p)):
        groups.setdefault((bucket(n_p[i]), bucket(n_g[i])), []).append(i)
    from nmr6d import metrics  # the package holds the knob (set there, read here at call time)

    limit = int(metrics._BATCH_ELEMENTS)
    out = []
    for (bd, bg), members in groups.items():
        step = max(1, limit // max(1, per_image * bd * bg))
        out.extend(np.array(members[k:k + step]) for k in range(0, len(members), step))
    return out


def mean_defined(x: np.ndarray) -> float:
    x = np.asarray(x)
    ok = x[x > -1]
    return float(np.mean(ok)) if ok.size else -1.0
