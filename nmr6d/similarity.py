"""Shape similarity matrix of a car corpus, as ApolloScape's A3DP metric uses it.

``sim[i, j]`` = mean over 10 views of the silhouette IoU of models i and j, each rendered alone
with the same pose (see docs/metrics.md, "A3DP-Abs"). Views: t = (0, 0, 5.5) m (camera
frame, OpenCV), a = c = 0 and the heading b at ``np.linspace(0, pi, 10)`` radians, rotation
R = Rz(c) @ Ry(b) @ Rx(a) = Ry(b) applied to :meth:`CarModel.pose_vertices` (the stored frame
with x and y flipped, as every pose in nmr6d). With a = c = 0 the roof points to +y (image down):
the car is upside down compared with a labelled pose (c ~ pi). That is what ApolloScape's
similarity renderer does; it does not change any IoU: an upright render (c = pi) is the image
turned by 180 degrees about the principal point, which for the symmetric window below maps the
pixel grid onto itself, so both models' silhouettes turn together and every IoU is the same.

Render window: 256 x 256 pixels, fx = fy = 160 px, cx = cy = 128 px (corner-origin pixels):
the window spans +-0.8 in normalised image coordinates, enough for any car up to ~5.5 m long and
2.2 m wide at 5.5 m (the near end sits at ~2.9 m). A model whose silhouette touches the window
border raises a warning (its IoUs are then cropped). The hard z-buffer rasteriser
(:func:`nmr6d.render.hard_rasterize`) renders every model into its own view of a
:class:`~nmr6d.render.ViewSet` in one launch per heading.

A data folder's matrix (:func:`data_similarity`, what ``nmr6d eval --data`` and ``nmr6d run``
score with): ApolloScape's own ``DIR/sim_mat.txt`` when the folder holds one (validated by
:func:`nmr6d.metrics.simmat.read_sim_mat`; the official evaluator scores with that file; a
matrix computed from the 79 real meshes was reported up to 0.0082 away from it), else the
matrix of ``DIR/car_models_json`` computed here (:func:`folder_similarity`).

Caching: the matrix is stored as ``.npy`` with a ``.key`` text file beside it holding
:func:`corpus_hash` of the models (and the render settings); a later call with the same models
loads it. A cached file without a key (e.g. an official ``sim_mat.npy``) is trusted as is.
"""

from __future__ import annotations

import hashlib
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from nmr6d.corpus import NUM_MODELS, CarModel, load_corpus
from nmr6d.fsutil import atomic_save_npy, atomic_write_text
from nmr6d.geometry import Intrinsics, euler_to_matrix
from nmr6d.render import MeshBatch, ViewSet, hard_rasterize

#: Headings b (radians) of the 10 views.
SIM_HEADINGS = np.linspace(0.0, np.pi, 10)
#: Camera-frame translation (metres) of every car in the similarity views.
SIM_TRANSLATION = np.array([0.0, 0.0, 5.5])
#: The render window (pixels, corner-origin).
SIM_INTRINSICS = Intrinsics(160.0, 160.0, 128.0, 128.0, 256, 256)
SIM_FILE = "sim_mat.npy"
#: ApolloScape's matrix file, looked for at the top of a data folder.
APOLLO_SIM_FILE = "sim_mat.txt"
_SETTINGS_TAG = "nmr6d-sim-v1 t=(0,0,5.5) b=linspace(0,pi,10) a=c=0 K=256x256 f=160 hard"


def corpus_hash(models: Mapping[int, CarModel]) -> str:
    """SHA-256 hex digest of a corpus: ids, vertices (float64) and faces (int32), id order."""
    h = hashlib.sha256()
    for mid in sorted(models):
        m = models[mid]
        h.update(f"{int(mid)}:{m.vertices.shape}:{m.faces.shape};".encode())
        h.update(np.ascontiguousarray(m.vertices, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(m.faces, dtype=np.int32).tobytes())
    return h.hexdigest()


def default_cache_dir() -> Path:
    """``$NMR6D_CACHE`` if set, else ``~/.cache/nmr6d``."""
    env = os.environ.get("NMR6D_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "nmr6d"


def silhouettes(models: Mapping[int, CarModel], b: float, threads: int = 1) -> np.ndarray:
    """Silhouettes (n, 256, 256) bool of the models (id order) at heading ``b`` rad, a = c = 0,
    t = (0, 0, 5.5) m, one hard-rasteriser launch with every model in its own view."""
    ids = sorted(models)
    mesh = MeshBatch.pack([(models[i].pose_vertices(), models[i].faces) for i in ids])
    n = len(ids)
    R = np.repeat(euler_to_matrix(np.array([0.0, float(b), 0.0]))[None], n, 0)
    t = np.repeat(SIM_TRANSLATION[None], n, 0)
    hr = hard_rasterize(mesh, R, t, ViewSet([SIM_INTRINSICS] * n), np.arange(n),
                        threads=threads)
    return np.stack([inst >= 0 for inst in hr.instance])


def compute_similarity(models: Mapping[int, CarModel], threads: int = 1) -> np.ndarray:
    """The (NUM_MODELS, NUM_MODELS) matrix, no caching. Rows / columns are model ids; entries
    for ids absent from ``models`` are NaN. Symmetric, diagonal 1 for present models, values in
    [0, 1]."""
    if not models:
        raise ValueError("models: need at least one model")
    ids = sorted(models)
    for i in ids:
        if not 0 <= int(i) < NUM_MODELS:
            raise ValueError(f"model id {i} is out of range 0..{NUM_MODELS - 1}")
    n = len(ids)
    acc = np.zeros((n, n))
    for b in SIM_HEADINGS:
        sil = silhouettes(models, b, threads)
        border = sil[:, 0, :].any(1) | sil[:, -1, :].any(1) | sil[:, :, 0].any(1) \
            | sil[:, :, -1].any(1)
        if border.any():
            bad = [ids[k] for k in np.nonzero(border)[0]]
            warnings.warn(f"similarity: silhouettes of model(s) {bad} touch the render window "
                          f"border at b = {b:.3f} rad; their IoUs are cropped", stacklevel=2)
        X = sil.reshape(n, -1).astype(np.float32)
        inter = (X @ X.T).astype(np.float64)  # exact: integer counts < 2^24
        area = np.diag(inter).copy()
        union = area[:, None] + area[None, :] - inter
        with np.errstate(invalid="ignore", divide="ignore"):
            acc += np.where(union > 0, inter / union, 0.0)
    sim = acc / len(SIM_HEADINGS)
    sim = 0.5 * (sim + sim.T)
    np.fill_diagonal(sim, 1.0)
    full = np.full((NUM_MODELS, NUM_MODELS), np.nan)
    idx = np.asarray(ids, dtype=np.int64)
    full[np.ix_(idx, idx)] = np.clip(sim, 0.0, 1.0)
    return full


def soft_labels(sim: np.ndarray, ids: Sequence[int], tau: float) -> np.ndarray:
    """Sub-class training targets from the similarity matrix: row i (a model id in ``ids``) is
    ``softmax_j((sim[i, j] - 1) / tau)`` over the ids in ``ids`` (zero elsewhere), so a label
    keeps most of its mass and gives the rest to the models whose shapes are most like it.
    sim (79, 79) indexed by model id; tau > 0 (smaller: nearer one-hot). Returns (79, 79)
    float64 whose rows for ``ids`` sum to 1 (other rows one-hot)."""
    if not (math.isfinite(tau) and tau > 0):
        raise ValueError(f"tau must be positive, got {tau!r}")
    n = sim.shape[0]
    out = np.eye(n)
    idx = np.asarray(sorted({int(i) for i in ids}), dtype=np.int64)
    sub = np.asarray(sim, np.float64)[np.ix_(idx, idx)]
    if not np.all(np.isfinite(sub)):
        raise ValueError("similarity matrix: NaN between models that the labels use")
    logits = (sub - 1.0) / tau
    e = np.exp(logits - logits.max(1, keepdims=True))
    out[idx] = 0.0
    out[np.ix_(idx, idx)] = e / e.sum(1, keepdims=True)
    return out


def _key(models: Mapping[int, CarModel]) -> str:
    return f"{corpus_hash(models)} {_SETTINGS_TAG}"


def similarity_matrix(models: Mapping[int, CarModel],
                      cache_path: str | os.PathLike | None = None,
                      threads: int = 1) -> np.ndarray:
    """The shape similarity matrix of ``models`` (dict id -> CarModel), cached.

    Returns (79, 79) float64 indexed by model id (see :func:`compute_similarity`; NaN for ids
    not in ``models``). ``cache_path``: the ``.npy`` file to load / store (e.g.
    ``<corpus folder>/sim_mat.npy``, see :func:`corpus_similarity`); default
    ``default_cache_dir() / "sim_mat_<hash16>.npy"`` keyed by :func:`corpus_hash`. A cache
    whose ``.key`` file names other models or settings is recomputed and overwritten (atomic).
    """
    key = _key(models)
    path = Path(cache_path) if cache_path is not None else \
        default_cache_dir() / f"sim_mat_{corpus_hash(models)[:16]}.npy"
    key_path = path.with_name(path.name + ".key")
    if path.is_file():
        stored = key_path.read_text(encoding="utf-8").strip() if key_path.is_file() else None
        if stored is None or stored == key:
            sim = np.load(path)
            if sim.shape == (NUM_MODELS, NUM_MODELS):
                return sim
            warnings.warn(f"{path}: cached matrix has shape {sim.shape}, recomputing",
                          stacklevel=2)
        else:
            warnings.warn(f"{path}: cache was computed for another corpus or settings, "
                          "recomputing", stacklevel=2)
    sim = compute_similarity(models, threads)
    atomic_save_npy(path, sim)
    atomic_write_text(key_path, key + "\n")
    return sim


def corpus_similarity(folder: str | os.PathLike, threads: int = 1) -> np.ndarray:
    """Load the corpus in ``folder`` (Kaggle ``car_models_json/``) and return its matrix,
    cached as ``<folder>/sim_mat.npy``."""
    return similarity_matrix(load_corpus(folder), Path(folder) / SIM_FILE, threads)


def folder_similarity(data: str | os.PathLike) -> np.ndarray:
    """The similarity matrix of a data folder's meshes (``data/car_models_json``), cached; ids
    without a mesh there get similarity 0 to every other id (never a shape match), 1 to
    themselves."""
    models = load_corpus(Path(data) / "car_models_json")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # border notes of the 10 views are not the user's
        sim = similarity_matrix(models)
    # ids without a mesh in the folder: similarity 0 (never a shape match), except to itself
    sim = np.where(np.isfinite(sim), sim, 0.0)
    np.fill_diagonal(sim, 1.0)
    return sim


def data_similarity(data: str | os.PathLike) -> tuple[np.ndarray, dict[str, str]]:
    """The similarity matrix a data folder is scored with, and where it came from.

    ``DIR/sim_mat.txt`` (ApolloScape's file) when present, read and validated (79 x 79, or the
    size of ``DIR/car_models_json``; symmetric, diagonal 1, values in [0, 1]; a bad file is a
    ValueError naming it and the line), else :func:`folder_similarity` of the folder's meshes.
    Returns ((79, 79) float64 ``[pred_id, gt_id]``, ``{"source": "file" | "computed",
    "path": the file or the mesh folder}``).
    """
    from nmr6d.metrics.simmat import read_sim_mat

    root = Path(data)
    f = root / APOLLO_SIM_FILE
    if f.is_file():
        meshes = root / "car_models_json"
        n = len(list(meshes.glob("*.json"))) if meshes.is_dir() else None
        return read_sim_mat(f, size=n), {"source": "file", "path": os.fspath(f)}
    return folder_similarity(root), {"source": "computed",
                                     "path": os.fspath(root / "car_models_json")}


__all__ = [
    "APOLLO_SIM_FILE", "SIM_HEADINGS", "SIM_INTRINSICS", "SIM_TRANSLATION", "compute_similarity",
    "corpus_hash", "corpus_similarity", "data_similarity", "default_cache_dir",
    "folder_similarity", "silhouettes", "similarity_matrix",
]
