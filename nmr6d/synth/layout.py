"""Scene sampling: the road plane, lanes, parked rows, cross streets and cars placed by rejection
sampling so that no two footprints overlap. Distances in metres, camera frame (OpenCV);
headings in radians on the road.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nmr6d.geometry import Intrinsics, euler_to_matrix, project, so3_exp

from .common import ModelData, canonical_euler

FOOTPRINT_MARGIN = 0.3  # metres added around each car's footprint rectangle
Z_RANGE = (5.0, 120.0)  # metres, car centre depth


@dataclass
class Road:
    h0: float  # camera height above the road plane along y, metres
    slope: float  # dy/dz of the plane in the camera frame
    lane_w: float
    lanes: list[tuple[float, float]]  # (lateral centre u m, direction psi rad)
    left_edge: float
    right_edge: float

    @property
    def theta(self) -> float:
        return math.atan(self.slope)

    def to_cam(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Road coordinates (lateral u, forward w along the plane) metres -> camera (.., 3)."""
        u, w = np.asarray(u, float), np.asarray(w, float)
        th = self.theta
        return np.stack([u, self.h0 + w * math.sin(th), w * math.cos(th)], -1)

    def w_of_z(self, z: float) -> float:
        return z / math.cos(self.theta)


@dataclass
class Car:
    md: ModelData
    model_id: int
    u: float
    w: float
    psi: float
    pose: np.ndarray  # (6,) a b c x y z
    group: str


def footprint(u: float, w: float, psi: float, length: float, width: float) -> np.ndarray:
    """Corners (4, 2) in road coords (u, w) of a footprint rectangle with heading psi."""
    f = np.array([-math.sin(psi), math.cos(psi)])  # forward in (u, w)
    lat = np.array([math.cos(psi), math.sin(psi)])
    c = np.array([u, w])
    hl, hw = length / 2, width / 2
    return np.stack([c + f * hl + lat * hw, c + f * hl - lat * hw, c - f * hl - lat * hw,
                     c - f * hl + lat * hw])


def _overlap(p: np.ndarray, q: np.ndarray) -> bool:
    """Separating-axis test of two convex quads (4, 2)."""
    for poly in (p, q):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            ax = np.array([-e[1], e[0]])
            a, b = p @ ax, q @ ax
            if a.max() < b.min() or b.max() < a.min():
                return False
    return True


def sample_road(rng: np.random.Generator) -> Road:
    slope = float(np.clip(0.17 + rng.normal(0, 0.012), 0.13, 0.21))
    h0 = float(np.clip(1.5 + rng.normal(0, 0.06), 1.3, 1.7))
    n = int(rng.integers(2, 6))
    lane_w = float(rng.uniform(3.2, 3.8))
    ego = int(rng.integers(0, n))
    n_opp = int(rng.integers(1, ego + 1)) if (ego > 0 and rng.random() < 0.5) else 0
    lanes = [((k - ego) * lane_w, math.pi if k < n_opp else 0.0) for k in range(n)]
    return Road(h0, slope, lane_w, lanes, (-ego - 0.5) * lane_w, (n - 1 - ego + 0.5) * lane_w)


def _sample_z(rng: np.random.Generator) -> float:
    lo, hi = Z_RANGE
    return lo + (hi - lo) * float(rng.random()) ** 1.4


def sample_groups(rng: np.random.Generator, road: Road) -> list[tuple[str, float, dict]]:
    """Where cars go: moving lanes, parked rows, a cross street, anywhere (name, weight, args)."""
    groups: list[tuple[str, float, dict[str, Any]]] = [("lane", 0.55, {})]
    for side in (-1.0, 1.0):
        if rng.random() < (0.5 if side < 0 else 0.6):
            perp = rng.random() < 0.35
            edge = road.left_edge if side < 0 else road.right_edge
            groups.append(("parked", 0.3, dict(
                side=side, perp=perp, edge=edge, w0=float(rng.uniform(0, 6)),
                psi=(float(side * math.pi / 2 + rng.uniform(-0.4, 0.4)) if perp else
                     (0.0 if rng.random() < 0.7 else math.pi)),
                spacing=float(rng.uniform(2.6, 3.2) if perp else rng.uniform(5.4, 6.6)))))
    if rng.random() < 0.25:
        groups.append(("cross", 0.12, dict(w=float(rng.uniform(25, 70)))))
    groups.append(("any", 0.05, {}))
    return groups


def place_cars(rng: np.random.Generator, road: Road, groups: Sequence[tuple[str, float, dict]],
                mds: Sequence[ModelData], ids: Sequence[int], K: Intrinsics, cars: list[Car],
                n_add: int) -> None:
    """Add up to ``n_add`` cars to ``cars`` on ``road`` (rejection sampling; no footprint
    overlaps any other, old or new)."""
    gp = np.array([g[1] for g in groups])
    gp /= gp.sum()
    feet = [footprint(c.u, c.w, c.psi, c.md.length + 2 * FOOTPRINT_MARGIN,
                       c.md.width + 2 * FOOTPRINT_MARGIN) for c in cars]
    n_target = len(cars) + n_add
    th = road.theta
    m_tilt = np.array([[1, 0, 0], [0, math.cos(-th), -math.sin(-th)],
                       [0, math.sin(-th), math.cos(-th)]])
    flip = np.diag([-1.0, -1.0, 1.0])  # Rz(pi)
    for _ in range(n_add * 25):
        if len(cars) >= n_target:
            break
        gname, _, g = groups[int(rng.choice(len(groups), p=gp))]
        k = int(rng.integers(0, len(ids)))
        md = mds[k]
        if gname == "lane":
            uc, psi0 = road.lanes[int(rng.integers(0, len(road.lanes)))]
            u = uc + rng.normal(0, 0.25)
            psi = psi0 + rng.normal(0, 0.04) + (rng.normal(0, 0.15) if rng.random() < 0.15 else 0)
            w = road.w_of_z(_sample_z(rng))
        elif gname == "parked":
            side = g["side"]
            half = (md.length if g["perp"] else md.width) / 2
            u = g["edge"] + side * (0.4 + half + rng.uniform(0, 0.3))
            slot = int(rng.integers(0, 40))
            w = g["w0"] + 5.0 + slot * g["spacing"] + rng.normal(0, 0.15)
            psi = g["psi"] + rng.normal(0, 0.05)
        elif gname == "cross":
            u = float(rng.uniform(-25, 25))
            w = g["w"] + (rng.choice([-1.0, 1.0]) * rng.uniform(1.5, 2.0))
            psi = (math.pi / 2 if rng.random() < 0.5 else -math.pi / 2) + rng.normal(0, 0.08)
        else:
            u = float(rng.uniform(road.left_edge - 6, road.right_edge + 6))
            w = road.w_of_z(_sample_z(rng))
            psi = float(rng.uniform(-math.pi, math.pi))
        z = w * math.cos(th)
        if not (Z_RANGE[0] <= z <= Z_RANGE[1]):
            continue
        uc = project(np.array([[u, 0.0, z]]), K)[0][0, 0]  # must project near the frame
        if not (-0.05 * K.width <= uc <= 1.05 * K.width):
            continue
        foot = footprint(u, w, psi, md.length + 2 * FOOTPRINT_MARGIN,
                          md.width + 2 * FOOTPRINT_MARGIN)
        if any(_overlap(foot, q) for q in feet):
            continue
        dR = so3_exp(rng.normal(0, 0.012, 3))
        Ry = np.array([[math.cos(psi), 0, math.sin(psi)], [0, 1, 0],
                       [-math.sin(psi), 0, math.cos(psi)]])
        R = m_tilt @ flip @ Ry @ dR
        abc = canonical_euler(R)
        R = euler_to_matrix(abc)  # render exactly what the label says
        t = road.to_cam(u, w) - R @ np.array([0.0, md.y_min, 0.0])
        cars.append(Car(md, int(ids[k]), float(u), float(w), float(psi),
                         np.concatenate([abc, t]), gname))
        feet.append(foot)
