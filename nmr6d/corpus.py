"""The 79 car models: the id/name/category table, the Kaggle JSON loader and writer, and a
deterministic parametric generator of plausible stand-in meshes (docs/conventions.md,
"Car meshes").

Frames and units
----------------
* All vertices are in metres, in the Kaggle STORED frame: x lateral, y DOWN (the roof is at
  negative y, the ground / wheels' bottoms at positive y), z along the length with the front at
  +z. Generated models are centred at the origin (bounding-box centre).
* The pose labels assume the stored frame turned by pi about z: use
  :meth:`CarModel.pose_vertices` (``geometry.stored_to_pose_frame``) before applying a pose.
* In memory, faces are ZERO-based int32 (M, 3); Kaggle JSON files hold ONE-based faces.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import trimesh

from nmr6d import geometry
from nmr6d.fsutil import atomic_write_text

# --------------------------------------------------------------------------------------------
# Model table
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelInfo:
    """One row of the model table: id 0-78, Kaggle file stem, category "2x" / "3x" / "SUV"."""

    model_id: int
    name: str
    category: str


_NAMES: tuple[str, ...] = (
    # 0-14: "2x" (two-box)
    "baojun-310-2017", "biaozhi-3008", "biaozhi-liangxiang", "bieke-yinglang-XT",
    "biyadi-2x-F0", "changanbenben", "dongfeng-DS5", "feiyate", "fengtian-liangxiang",
    "fengtian-MPV", "jilixiongmao-2015", "lingmu-aotuo-2009", "lingmu-swift", "lingmu-SX4-2012",
    "sikeda-jingrui",
    # 15-44: "3x" (three-box sedan)
    "fengtian-weichi-2006", "037-CAR02", "aodi-a6", "baoma-330", "baoma-530", "baoshijie-paoche",
    "bentian-fengfan", "biaozhi-408", "biaozhi-508", "bieke-kaiyue", "fute", "haima-3",
    "kaidilake-CTS", "leikesasi", "mazida-6-2015", "MG-GT-2015", "oubao", "qiya", "rongwei-750",
    "supai-2016", "xiandai-suonata", "yiqi-benteng-b50", "bieke", "biyadi-F3", "biyadi-qin",
    "dazhong", "dazhongmaiteng", "dihao-EV", "dongfeng-xuetielong-C6", "dongnan-V3-lingyue-2011",
    # 45-78: "SUV"
    "dongfeng-yulong-naruijie", "019-SUV", "036-CAR01", "aodi-Q7-SUV", "baojun-510", "baoma-X5",
    "baoshijie-kayan", "beiqi-huansu-H3", "benchi-GLK-300", "benchi-ML500", "fengtian-puladuo-06",
    "fengtian-SUV-gai", "guangqi-chuanqi-GS4-2015", "jianghuai-ruifeng-S3", "jili-boyue", "jipu-3",
    "linken-SUV", "lufeng-X8", "qirui-ruihu", "rongwei-RX5", "sanling-oulande", "sikeda-SUV",
    "Skoda_Fabia-2011", "xiandai-i25-2016", "yingfeinidi-qx80", "yingfeinidi-SUV", "benchi-SUR",
    "biyadi-tang", "changan-CS35-2012", "changan-cs5", "changcheng-H6-2016", "dazhong-SUV",
    "dongfeng-fengguang-S560", "dongfeng-fengxing-SX6",
)


def _category_of(model_id: int) -> str:
    return "2x" if model_id <= 14 else ("3x" if model_id <= 44 else "SUV")


MODEL_TABLE: tuple[ModelInfo, ...] = tuple(
    ModelInfo(i, n, _category_of(i)) for i, n in enumerate(_NAMES)
)
NUM_MODELS = len(MODEL_TABLE)
CATEGORIES: tuple[str, ...] = ("2x", "3x", "SUV")

#: The 34 model ids that occur in the Kaggle PKU/Baidu training labels.
KAGGLE_TRAIN_IDS: tuple[int, ...] = (
    2, 6, 7, 8, 9, 12, 14, 16, 18, 19, 20, 23, 25, 27, 28, 31, 32, 35, 37, 40, 43, 46, 47, 48, 50,
    51, 54, 56, 60, 61, 66, 70, 71, 76,
)

_BY_NAME = {m.name: m.model_id for m in MODEL_TABLE}
_BY_LOWER = {m.name.lower(): m.model_id for m in MODEL_TABLE}


def model_info(model_id: int) -> ModelInfo:
    """Table row of ``model_id`` (0-78); ValueError naming the id when it is out of range."""
    if isinstance(model_id, bool) or not isinstance(model_id, int | np.integer):
        raise ValueError(f"model id must be an integer in 0..{NUM_MODELS - 1}, got {model_id!r}")
    if not 0 <= int(model_id) < NUM_MODELS:
        raise ValueError(f"model id {model_id} is out of range 0..{NUM_MODELS - 1}")
    return MODEL_TABLE[int(model_id)]


def model_id_by_name(name: str) -> int:
    """Model id of a Kaggle model name (file stem, e.g. "baojun-310-2017").

    Exact match first, then case-insensitive; ValueError naming ``name`` when unknown.
    """
    if name in _BY_NAME:
        return _BY_NAME[name]
    key = str(name).lower()
    if key in _BY_LOWER:
        return _BY_LOWER[key]
    raise ValueError(f"unknown car model name {name!r} (not one of the 79 Kaggle models)")


# --------------------------------------------------------------------------------------------
# CarModel
# --------------------------------------------------------------------------------------------


@dataclass(eq=False)
class CarModel:
    """A car mesh in the Kaggle STORED frame (metres; roof at -y, front at +z, x lateral).

    ``vertices`` (N, 3) float64 metres; ``faces`` (M, 3) int32, ZERO-based. Meshes may be open and
    may hold degenerate triangles (real ones do). ``eq=False``: compare arrays explicitly.
    """

    model_id: int
    name: str
    category: str
    vertices: np.ndarray  # (N, 3) float64, metres, Kaggle STORED frame (roof at -y, front at +z)
    faces: np.ndarray  # (M, 3) int32, ZERO-based

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int32)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"CarModel {self.name!r}: vertices must be (N, 3), "
                             f"got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"CarModel {self.name!r}: faces must be (M, 3), "
                             f"got {self.faces.shape}")

    @property
    def info(self) -> ModelInfo:
        return ModelInfo(self.model_id, self.name, self.category)

    def pose_vertices(self) -> np.ndarray:
        """Vertices (N, 3) m in the frame the pose labels apply to (stored, x and y flipped)."""
        return geometry.stored_to_pose_frame(self.vertices)

    def to_trimesh(self) -> trimesh.Trimesh:
        """The mesh as a ``trimesh.Trimesh`` (stored frame, ``process=False``: nothing merged)."""
        return trimesh.Trimesh(vertices=self.vertices.copy(), faces=self.faces.copy(),
                               process=False)

    def dimensions(self) -> np.ndarray:
        """Bounding-box extent (width along x, height along y, length along z) in metres."""
        return np.ptp(self.vertices, axis=0)

    def scaled_to(self, dims: Sequence[float] | np.ndarray, model_id: int | None = None,
                  ) -> CarModel:
        """This mesh scaled per axis about its bounding box's centre so that its extents are
        ``dims`` (width x, height y, length z; metres, stored frame), as a model of id
        ``model_id`` (default: this one's). ValueError unless dims are 3 positive finite
        numbers."""
        d = np.asarray(dims, np.float64).reshape(-1)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or not np.all(d > 0):
            raise ValueError(f"car dimensions must be 3 positive finite numbers (width, height, "
                             f"length in metres), got {list(np.asarray(dims).ravel())}")
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        v = (lo + hi) / 2 + (self.vertices - (lo + hi) / 2) * (d / np.maximum(hi - lo, 1e-9))
        mid = self.model_id if model_id is None else int(model_id)
        return CarModel(mid, f"{self.name}~dims", self.category, v, self.faces)


# --------------------------------------------------------------------------------------------
# Kaggle JSON loading and writing
# --------------------------------------------------------------------------------------------

_KEYS = ("car_type", "vertices", "faces")


def load_kaggle_model(path: str | os.PathLike[str]) -> CarModel:
    """Load one Kaggle ``car_models_json/<name>.json`` file (stored frame, metres).

    The file holds ``car_type``, ``vertices`` (N x 3 floats) and ``faces`` (M x 3, ONE-based).
    The mesh goes through ``trimesh.Trimesh(vertices, faces - 1, process=False)``, so nothing is
    merged or reordered and degenerate faces are kept. The file stem gives the model id; the
    category comes from the table (``car_type`` is read but not trusted).

    Raises ValueError naming the file (and the key / row) for bad JSON, missing keys, wrong
    shapes, non-finite vertices, face indices outside 1..N, zero faces or an unknown name.
    """
    path = Path(path)
    where = str(path)
    try:
        mid = model_id_by_name(path.stem)
    except ValueError:
        raise ValueError(f"{where}: file name {path.stem!r} is not one of the 79 Kaggle car "
                         "models") from None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{where}: invalid JSON: {e}") from e
    if not isinstance(data, dict):
        raise ValueError(f"{where}: top level must be a JSON object with keys {_KEYS}, "
                         f"got {type(data).__name__}")
    missing = [k for k in _KEYS if k not in data]
    if missing:
        raise ValueError(f"{where}: missing key(s) {missing} (need {list(_KEYS)})")

    try:
        v = np.asarray(data["vertices"], dtype=np.float64)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{where}: key 'vertices' must be an N x 3 array of numbers: {e}") from e
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise ValueError(f"{where}: key 'vertices' must have shape (N, 3) with N >= 1, "
                         f"got {v.shape}")
    bad = ~np.all(np.isfinite(v), axis=1)
    if np.any(bad):
        row = int(np.argmax(bad))
        raise ValueError(f"{where}: key 'vertices' row {row} is not finite: {v[row].tolist()}")

    try:
        f_raw = np.asarray(data["faces"], dtype=np.float64)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{where}: key 'faces' must be an M x 3 array of integers: {e}") from e
    if f_raw.size == 0:
        raise ValueError(f"{where}: key 'faces' holds zero faces")
    if f_raw.ndim != 2 or f_raw.shape[1] != 3:
        raise ValueError(f"{where}: key 'faces' must have shape (M, 3), got {f_raw.shape}")
    n = v.shape[0]
    notint = ~np.all(np.isfinite(f_raw) & (f_raw == np.round(f_raw)), axis=1)
    if np.any(notint):
        row = int(np.argmax(notint))
        raise ValueError(f"{where}: key 'faces' row {row} holds non-integer indices "
                         f"{f_raw[row].tolist()}")
    out = np.any((f_raw < 1) | (f_raw > n), axis=1)
    if np.any(out):
        row = int(np.argmax(out))
        vals = f_raw[row]
        val = vals[(vals < 1) | (vals > n)][0]
        raise ValueError(f"{where}: key 'faces' row {row} has index {int(val)} outside 1..{n} "
                         f"(faces are one-based): {f_raw[row].astype(np.int64).tolist()}")

    mesh = trimesh.Trimesh(vertices=v, faces=f_raw.astype(np.int64) - 1, process=False)
    info = MODEL_TABLE[mid]
    return CarModel(info.model_id, info.name, info.category,
                    np.array(mesh.vertices, dtype=np.float64), np.array(mesh.faces, dtype=np.int32))


def load_corpus(folder: str | os.PathLike[str]) -> dict[int, CarModel]:
    """Load every ``*.json`` in ``folder`` (e.g. Kaggle ``car_models_json/``): {model id: model}.

    FileNotFoundError when ``folder`` is not a directory, ValueError when it holds no JSON file
    or a file fails to load (message names the file).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"car model folder {str(folder)!r} does not exist")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".json" and p.is_file())
    if not files:
        raise ValueError(f"car model folder {str(folder)!r} holds no .json files")
    models: dict[int, CarModel] = {}
    for p in files:
        m = load_kaggle_model(p)
        if m.model_id in models:
            raise ValueError(f"{p}: model {m.name!r} (id {m.model_id}) appears twice in {folder}")
        models[m.model_id] = m
    return dict(sorted(models.items()))


class LazyCorpus(Mapping[int, CarModel]):
    """A Kaggle car-model folder whose meshes load on first use, {model id: model} like
    :func:`load_corpus` (an image's refiner needs a few of the 79; loading all takes seconds).
    FileNotFoundError when ``folder`` is not a directory; a file that fails to load raises
    ValueError naming it when first used."""

    def __init__(self, folder: str | os.PathLike[str]):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"car model folder {str(self.folder)!r} does not exist")
        self._files: dict[int, Path] = {}
        for p in sorted(self.folder.iterdir()):
            if p.suffix.lower() == ".json" and p.is_file() and p.stem.lower() in _BY_LOWER:
                self._files[model_id_by_name(p.stem)] = p
        self._loaded: dict[int, CarModel] = {}

    def __getitem__(self, model_id: int) -> CarModel:
        m = self._loaded.get(model_id)
        if m is None:
            m = self._loaded[model_id] = load_kaggle_model(self._files[model_id])
        return m

    def __iter__(self) -> Iterator[int]:
        return iter(self._files)

    def __len__(self) -> int:
        return len(self._files)

    def __contains__(self, model_id: object) -> bool:
        return model_id in self._files


def write_kaggle_json(model: CarModel, path: str | os.PathLike[str]) -> None:
    """Write ``model`` in the Kaggle JSON format (car_type = category, ONE-based faces).

    Atomic: a temporary file in the same folder is written, then ``os.replace``-d. Floats are
    written with full precision (exact round trip). The loader takes the model id from the file
    stem, so name the file ``<model.name>.json`` to read it back as the same model.
    """
    doc = {
        "car_type": model.category,
        "vertices": np.asarray(model.vertices, dtype=np.float64).tolist(),
        "faces": (np.asarray(model.faces, dtype=np.int64) + 1).tolist(),
    }
    atomic_write_text(path, json.dumps(doc, separators=(",", ":")))


def write_corpus(folder: str | os.PathLike[str],
                 models: Mapping[int, CarModel] | Iterable[CarModel]) -> list[Path]:
    """Write ``<folder>/<name>.json`` for each model (atomically); returns the paths written."""
    folder = Path(folder)
    items = models.values() if isinstance(models, Mapping) else models
    paths = []
    for m in items:
        p = folder / f"{m.name}.json"
        write_kaggle_json(m, p)
        paths.append(p)
    return paths


# --------------------------------------------------------------------------------------------
# Parametric generator
# --------------------------------------------------------------------------------------------
# Built in a (x lateral, h up from the ground, z forward) frame, then mapped to the stored
# frame (y = -h) and centred. Parts, each with its own vertices (like exported low-poly models
# with split creases): the body loft (sections of 4 panels: bottom, right side, roof / hood,
# left side; split again along z at the windscreen base and the roof's rear edge), front and
# rear end caps, 4 wheels (tyre of 7 strips, dished rim with a hub, inner closing disc) and 2
# mirrors. With K stations, P = 26 section segments and S wheel segments:
#   faces    = 2 K P + 80 S + 24
#   vertices = (K + 2)(P + 4) + 2 (P + 1) + 4 (19 S + 2) + 16
# K and S are drawn per model so that the face count lands in 4,900-5,100.

_RING_ARCS = (4, 8, 6, 8)  # segments of the bottom, right side, top, left side panels
_P = sum(_RING_ARCS)

# Per-category ranges (metres unless noted): overall length / width (mirrors included) / height,
# ground clearance, wheel radius, tyre width, front / rear overhang (axle to bumper), bumper-top
# height, belt line (fraction of H), hood length (fraction of L), windscreen run, tail (trunk
# length as a fraction of L for "3x", hatch run in metres otherwise), roof / belt width ratio.
_CAT_PARAMS: dict[str, dict[str, tuple[float, float]]] = {
    "2x": dict(L=(3.65, 4.35), W=(1.64, 1.86), H=(1.44, 1.62), clear=(0.13, 0.17),
               r=(0.29, 0.32), tw=(0.17, 0.20), fo=(0.72, 0.86), ro=(0.50, 0.66),
               nose=(0.70, 0.80), belt=(0.60, 0.65), hood=(0.19, 0.23), ws=(0.72, 0.88),
               tail=(0.22, 0.42), roof_w=(0.74, 0.82)),
    "3x": dict(L=(4.35, 5.20), W=(1.74, 1.98), H=(1.41, 1.54), clear=(0.12, 0.16),
               r=(0.31, 0.34), tw=(0.20, 0.24), fo=(0.85, 1.00), ro=(0.88, 1.08),
               nose=(0.68, 0.76), belt=(0.60, 0.65), hood=(0.23, 0.27), ws=(0.78, 0.95),
               tail=(0.10, 0.14), roof_w=(0.72, 0.80)),
    "SUV": dict(L=(4.20, 5.25), W=(1.82, 2.08), H=(1.62, 1.88), clear=(0.19, 0.24),
                r=(0.35, 0.39), tw=(0.22, 0.26), fo=(0.85, 1.00), ro=(0.85, 1.05),
                nose=(0.86, 0.98), belt=(0.59, 0.64), hood=(0.19, 0.23), ws=(0.62, 0.80),
                tail=(0.12, 0.28), roof_w=(0.80, 0.88)),
}

#: Bounding-box ranges every generated model satisfies (width x, height y, length z), metres.
GENERATED_DIM_RANGES = {"width": (1.6, 2.1), "height": (1.4, 1.9), "length": (3.6, 5.3)}


def _grid_faces(rows: int, cols: int, offset: int, wrap: bool) -> np.ndarray:
    """Triangles of a rows x cols vertex grid (index offset + r * cols + c); wrap closes cols."""
    r = np.arange(rows - 1)[:, None]
    c = np.arange(cols if wrap else cols - 1)[None, :]
    c1 = (c + 1) % cols
    a, b = r * cols + c, (r + 1) * cols + c
    d, e = (r + 1) * cols + c1, r * cols + c1
    tri = np.stack([np.stack([a, b, d], -1), np.stack([a, d, e], -1)], -2)
    return (tri.reshape(-1, 3) + offset).astype(np.int64)


def _fan_faces(n: int, offset: int) -> np.ndarray:
    """Triangles of a closed fan: ring vertices offset..offset+n-1, centre offset+n."""
    k = np.arange(n)
    return np.stack([np.full(n, offset + n), offset + k, offset + (k + 1) % n], 1)


class _Builder:
    """Accumulates parts (vertices in the x, h, z frame), each with its own vertex range."""

    def __init__(self) -> None:
        self.v: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.n = 0

    def grid(self, pts: np.ndarray, wrap: bool, flip: bool = False) -> None:
        """pts (rows, cols, 3): a quad grid, triangulated; ``wrap`` closes the columns."""
        rows, cols = pts.shape[:2]
        self._add(pts.reshape(-1, 3), _grid_faces(rows, cols, self.n, wrap), flip)

    def fan(self, ring: np.ndarray, centre: np.ndarray, flip: bool = False) -> None:
        """ring (n, 3), a closed loop, and its centre (3,): a triangle fan."""
        self._add(np.vstack([ring, centre[None]]), _fan_faces(len(ring), self.n), flip)

    def mesh(self, pts: np.ndarray, faces: np.ndarray, flip: bool = False) -> None:
        self._add(pts, faces + self.n, flip)

    def _add(self, pts: np.ndarray, faces: np.ndarray, flip: bool) -> None:
        self.v.append(np.asarray(pts, dtype=np.float64))
        self.f.append(faces[:, ::-1] if flip else faces)
        self.n += len(pts)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        return np.vstack(self.v), np.vstack(self.f)


def _smooth(y: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Gaussian smoothing of a 1-D profile with edge padding."""
    half = int(np.ceil(3 * sigma_samples))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_samples) ** 2)
    k /= k.sum()
    return np.convolve(np.pad(y, half, mode="edge"), k, mode="valid")


def _model_rng(model_id: int) -> np.random.Generator:
    return np.random.default_rng([int(model_id), 0x6E6D7236])  # fixed salt ("nmr6")


def generate_model(model_id: int) -> CarModel:
    """A plausible stand-in car for ``model_id`` (0-78), deterministic from the id alone.

    Category shapes: "2x" hatchback (short, roof to the tail, sloped hatch), "3x" three-box sedan
    (hood, windscreen, cabin, rear window, trunk), "SUV" (tall, boxy, near-vertical hatch). The
    body is a loft of rounded sections along z (front at +z): flat bottom, slightly bulged sides,
    a narrower greenhouse above the belt line, crowned roof / hood; the bottom and both ends are
    closed so every silhouette is solid. 4 wheels (tyre, dished rim) sit partly tucked under the
    body; 2 mirrors. Stored frame (roof at -y, wheels' bottoms at +y), metres, bounding-box
    centre at the origin; 3,900-4,300 vertices and 4,900-5,100 faces.
    """
    info = model_info(model_id)
    rng = _model_rng(info.model_id)
    cp = _CAT_PARAMS[info.category]

    def u(key: str) -> float:
        lo, hi = cp[key]
        return float(rng.uniform(lo, hi))

    def uu(lo: float, hi: float) -> float:
        return float(rng.uniform(lo, hi))

    L, W, H = u("L"), u("W"), u("H")
    clear, r_w, tw = u("clear"), u("r"), u("tw")
    fo, ro = u("fo"), u("ro")
    h_nose, belt0 = u("nose"), H * u("belt")
    roof_ratio = u("roof_w")
    mirror_p = uu(0.10, 0.16)  # mirror reach beyond the body side
    w = W / 2 - mirror_p  # body half-width
    wedge = uu(0.0, 0.06)  # belt line rise towards the rear
    crown = uu(0.015, 0.035)  # roof crown along z
    crown_x = uu(0.025, 0.05)  # roof / hood crown across x
    bulge = uu(0.01, 0.035)  # side bulge (fraction of the half-width)
    glass_step = uu(0.955, 0.985)  # greenhouse base width / body width
    rt0, rb0 = uu(0.07, 0.12), uu(0.05, 0.09)  # roof-edge and sill rounding radii
    taper_f, taper_r = uu(0.08, 0.16), uu(0.04, 0.10)  # plan-view taper at the ends
    zF, zR = L / 2, -L / 2

    def belt(z: np.ndarray | float) -> np.ndarray:
        return belt0 + wedge * (zF - np.asarray(z, dtype=np.float64)) / L

    # ---- side profile: control points (z, top height), front to rear ----
    z_c = zF - L * u("hood")  # windscreen base (cowl)
    z_rf = z_c - u("ws")  # windscreen top / roof front
    top_roof = H - crown
    ctrl = [(zF, h_nose - 0.10), (zF - 0.08, h_nose - 0.01), (zF - 0.22, h_nose + 0.03),
            (z_c, float(belt(z_c)) - 0.01), (z_rf, top_roof)]
    if info.category == "3x":
        z_te = zR + L * u("tail")  # trunk deck front, by trunk length
        rw = uu(0.55, 0.80)  # rear window run
        z_rr = min(z_rf - 0.9, z_te + rw)  # roof rear edge (roof at least 0.9 m long)
        z_d = z_rr - rw  # rear window base
        h_deck = float(belt(z_d)) + uu(0.03, 0.08)
        ctrl += [(z_rr, top_roof), (z_d, h_deck), (zR + 0.10, h_deck - 0.02),
                 (zR, h_deck - 0.12)]
    elif info.category == "2x":
        z_rr = zR + u("tail")
        ctrl += [(z_rr, top_roof), (zR + 0.05, float(belt(zR)) + 0.03),
                 (zR, float(belt(zR)) - 0.10)]
    else:
        z_rr = zR + u("tail")
        ctrl += [(z_rr, top_roof), (zR + 0.04, float(belt(zR)) + 0.02),
                 (zR, float(belt(zR)) - 0.14)]
    cz, ch = np.array(ctrl).T
    order = np.argsort(cz)
    nf = 720
    zf = np.linspace(zR, zF, nf)
    dz = zf[1] - zf[0]
    top = _smooth(np.interp(zf, cz[order], ch[order]), 0.05 / dz)
    zm, half = 0.5 * (z_rf + z_rr), 0.5 * (z_rf - z_rr)
    top += crown * np.clip(1 - ((zf - zm) / half) ** 2, 0, None)
    # bottom: ground clearance between the axles, swept up towards the bumpers
    z_fa, z_ra = zF - fo, zR + ro
    bot = clear + 0.20 * np.clip((zf - (zF - 0.45)) / 0.45, 0, 1) ** 1.5 \
        + 0.22 * np.clip(((zR + 0.5) - zf) / 0.5, 0, 1) ** 1.5
    bot = _smooth(bot, 0.04 / dz)

    # ---- stations along z: denser where the top profile is steep or bends ----
    slope = np.gradient(top, dz)
    dens = 1.0 + 2.5 * np.abs(slope) + 0.08 * np.abs(np.gradient(slope, dz))
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * dz)])
    S = int(rng.integers(36, 41))  # wheel segments
    K = int(round((uu(4925.0, 5075.0) - 80 * S - 24) / (2 * _P)))  # body stations
    zs = np.interp(np.linspace(0, cdf[-1], K), cdf, zf)
    zs[0], zs[-1] = zR, zF
    ht, hb = np.interp(zs, zf, top), np.interp(zs, zf, bot)
    half_w = w * (1 - taper_f * np.clip((zs - (zF - 0.7)) / 0.7, 0, 1) ** 2
                  - taper_r * np.clip(((zR + 0.6) - zs) / 0.6, 0, 1) ** 2)

    # ---- body sections (K, P + 4, 3) ----
    span = ht - hb
    rt, rb = np.minimum(rt0, 0.3 * span), np.minimum(rb0, 0.3 * span)
    cx = np.minimum(crown_x, 0.15 * span)
    hc = ht - cx  # height of the roof / hood edge (the top panel crowns up to ht)
    bz = belt(zs)

    def side_x(h: np.ndarray) -> np.ndarray:
        """Half-width (m) of the body at heights h (K, n) above the ground, per station."""
        hb_, bz_, hw_ = hb[:, None], bz[:, None], half_w[:, None]
        rb_, rt_, hc_ = rb[:, None], rt[:, None], hc[:, None]
        t = np.clip((h - hb_) / (bz_ - hb_), 0, 1)
        lower = hw_ * (1 - bulge * (2 * t - 1) ** 2)  # slightly bulged lower side
        s = np.clip((h - bz_) / 0.05, 0, 1)
        step = s * s * (3 - 2 * s)  # small inward step at the belt line
        g = np.clip((h - bz_) / (H - bz_), 0, 1)  # greenhouse tumblehome
        x = lower - (lower - glass_step * hw_) * step - glass_step * hw_ * (1 - roof_ratio) * g
        eb = np.clip((hb_ + rb_ - h) / rb_, 0, 1)  # sill rounding
        et = np.clip((h - (hc_ - rt_)) / rt_, 0, 1)  # roof-edge rounding
        return x - 1.2 * rb_ * (1 - np.sqrt(1 - eb**2)) - 1.5 * rt_ * (1 - np.sqrt(1 - et**2))

    hs = np.minimum(bz, hb + 0.6 * (hc - rt - hb))  # top of the lower side
    side_h = np.stack([hb, hb + 0.35 * rb, hb + rb, 0.5 * (hb + rb + hs), hs,
                       0.5 * (hs + hc - rt), hc - rt, hc - 0.4 * rt, hc], 1)  # (K, 9)
    side_xs = side_x(side_h)
    xb, xt = side_xs[:, :1], side_xs[:, -1:]
    fb = np.linspace(-1, 1, _RING_ARCS[0] + 1)[None, :]
    ft = np.linspace(1, -1, _RING_ARCS[2] + 1)[None, :]
    sec_x = np.concatenate([fb * xb, side_xs, ft * xt, -side_xs[:, ::-1]], 1)
    sec_h = np.concatenate([hb[:, None] + 0 * fb, side_h, ht[:, None] - cx[:, None] * ft**2,
                            side_h[:, ::-1]], 1)
    body = np.stack([sec_x, sec_h, np.broadcast_to(zs[:, None], sec_x.shape)], -1)

    bld = _Builder()
    cuts = sorted({int(np.clip(np.argmin(np.abs(zs - z_rr)), 2, K - 3)),
                   int(np.clip(np.argmin(np.abs(zs - z_c)), 2, K - 3))})
    bounds = [0, *cuts, K - 1]
    col0 = np.concatenate([[0], np.cumsum(np.array(_RING_ARCS) + 1)])
    for i0, i1 in zip(bounds[:-1], bounds[1:], strict=True):
        for a in range(len(_RING_ARCS)):
            bld.grid(body[i0:i1 + 1, col0[a]:col0[a + 1]], wrap=False)
    for idx, flip in ((K - 1, True), (0, False)):  # front and rear caps (own vertices)
        ring = np.concatenate([body[idx, col0[a]:col0[a + 1] - 1] for a in range(4)])
        bld.fan(ring, ring.mean(0), flip=flip)

    # ---- wheels ----
    rim_r = r_w * uu(0.58, 0.70)
    hw = tw / 2
    inset = uu(0.02, 0.06)  # outer tyre face inside the body side
    dr = r_w - rim_r
    tyre = np.array([(0.90 * hw, rim_r), (hw, rim_r + 0.35 * dr), (0.98 * hw, r_w - 0.22 * dr),
                     (0.86 * hw, r_w), (-0.86 * hw, r_w), (-0.98 * hw, r_w - 0.22 * dr),
                     (-hw, rim_r + 0.35 * dr), (-0.90 * hw, rim_r)])
    dish = uu(0.10, 0.30) * hw
    rim = np.array([(0.88 * hw, 0.97 * rim_r), (0.80 * hw - dish, 0.55 * rim_r),
                    (0.84 * hw - dish, 0.20 * rim_r)])
    th = 2 * np.pi * np.arange(S) / S
    ct, st = np.cos(th), np.sin(th)

    def revolve(prof: np.ndarray, xc: float, zc: float, side: float) -> np.ndarray:
        """prof (Q, 2) (x offset outward, radius) -> (Q, S, 3) points around the axle."""
        x = side * (xc + prof[:, :1]) * np.ones_like(th)
        return np.stack([x, r_w + prof[:, 1:] * ct, zc + prof[:, 1:] * st], -1)

    for zc in (z_fa, z_ra):
        xc = float(np.interp(zc, zs, half_w)) - inset - hw
        for side in (1.0, -1.0):
            flip = side < 0
            pts = revolve(tyre, xc, zc, side)
            for q in range(len(tyre) - 1):
                bld.grid(pts[q:q + 2], wrap=True, flip=not flip)
            rp = revolve(rim, xc, zc, side)
            bld.grid(rp, wrap=True, flip=flip)
            bld.fan(rp[-1], np.array([side * (xc + 0.86 * hw - dish), r_w, zc]), flip=not flip)
            inner = revolve(tyre[-1:], xc, zc, side)[0]
            bld.fan(inner, np.array([side * (xc - 0.6 * hw), r_w, zc]), flip=flip)

    # ---- mirrors: boxes at the front of the side windows, on the belt line ----
    z_m = float(zf[np.nonzero((zf < z_c) & (top > belt(zf) + 0.25))[0][-1]]) - 0.05
    h_m = float(belt(z_m)) + 0.02
    mh = uu(0.10, 0.14)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
    box_f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    lo = np.array([w - 0.10, h_m, z_m - 0.05])
    hi = np.array([w + mirror_p, h_m + mh, z_m + 0.07])
    box = lo + corners * (hi - lo)
    for side in (1.0, -1.0):
        bld.mesh(box * np.array([side, 1.0, 1.0]), box_f, flip=side > 0)

    v, f = bld.result()
    v = v * np.array([1.0, -1.0, 1.0])  # (x, h, z) -> stored frame (x, y down, z)
    v -= 0.5 * (v.min(0) + v.max(0))
    return CarModel(info.model_id, info.name, info.category, v, f.astype(np.int32))


@lru_cache(maxsize=1)
def _builtin_models() -> tuple[CarModel, ...]:
    models = tuple(generate_model(i) for i in range(NUM_MODELS))
    for m in models:
        m.vertices.setflags(write=False)
        m.faces.setflags(write=False)
    return models


def builtin_corpus() -> dict[int, CarModel]:
    """All 79 generated models {id: model}, built once per process (cached).

    The dict is new on each call but the models are shared: their arrays are read-only.
    """
    return {m.model_id: m for m in _builtin_models()}
