"""Background and shading: sky, skyline, asphalt, lane markings and sidewalks; soft shadows under
cars; per-face car colours (paint, glass, rubber) with ambient + two-sided Lambert shading.
Image frame px, corner origin; scene geometry in metres, camera frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from nmr6d.geometry import Intrinsics, euler_to_matrix, project

from .layout import Car, Road, footprint
from .render import noise

# Car paint colours (RGB) and how common they are.
_PAINTS = np.array([[235, 235, 232], [20, 20, 22], [170, 172, 176], [100, 102, 106],
                    [160, 25, 25], [30, 60, 140], [20, 30, 70], [150, 130, 100],
                    [210, 170, 30], [40, 90, 50]], dtype=np.float64)
_PAINT_P = np.array([0.30, 0.15, 0.15, 0.12, 0.08, 0.08, 0.04, 0.04, 0.02, 0.02])
_GLASS = np.array([38.0, 44.0, 52.0])
_RUBBER = np.array([24.0, 24.0, 26.0])


def background(rng: np.random.Generator, K: Intrinsics,
                road: Road) -> tuple[np.ndarray, np.ndarray]:
    """Sky, skyline, road and sidewalks: (float32 (H, W, 3) RGB 0..255, haze colour (3,))."""
    H, W = K.height, K.width
    dy = ((np.arange(H) + 0.5 - K.cy) / K.fy).astype(np.float64)
    dx = ((np.arange(W) + 0.5 - K.cx) / K.fx).astype(np.float64)
    v_h = K.cy + K.fy * road.slope  # horizon row (px)
    img = np.empty((H, W, 3), np.float32)
    # sky: gradient + clouds
    top = np.array([120, 155, 200]) + rng.uniform(-15, 15, 3)
    hor = np.array([205, 212, 220]) + rng.uniform(-10, 10, 3)
    g = np.clip(np.arange(H) / max(v_h, 1.0), 0, 1)[:, None, None]
    img[:] = (top * (1 - g) + hor * g).astype(np.float32)
    clouds = np.clip(noise(rng, H, W, W / 6) + 0.5 * noise(rng, H, W, W / 20), 0, None)
    img += (18 * clouds)[..., None]
    # skyline of building blocks with windows
    sky_h = max(v_h, 1.0)
    x = 0
    cols = np.arange(W)
    rows = np.arange(H)[:, None]
    while x < W:
        bw = int(rng.uniform(0.04, 0.16) * W) + 1
        if rng.random() < 0.85:
            bh = rng.uniform(0.05, 0.55) * sky_h
            y0 = int(max(0, v_h - bh))
            y1 = int(min(H, math.ceil(v_h) + 2))
            col = np.array([rng.uniform(90, 190)] * 3) * rng.uniform(0.85, 1.1, 3)
            blk = img[y0:y1, x:x + bw]
            blk[:] = col.astype(np.float32)
            pw, ph = int(rng.integers(5, 12)), int(rng.integers(6, 14))
            cc = cols[x:x + bw] - x
            win = ((cc % pw) < 0.55 * pw)[None, :] & (((rows[y0:y1] - y0) % ph) < 0.5 * ph)
            blk[win] *= float(rng.uniform(0.55, 0.8))
        x += bw
    # ground: road, markings, sidewalks, verge
    below = np.nonzero(dy > road.slope + 1e-4)[0]
    if len(below):
        th = road.theta
        tt = road.h0 / (dy[below] - road.slope)  # ray length so that the point is on the plane
        Z = tt[:, None] * np.ones((1, W))
        U = tt[:, None] * dx[None, :]
        Wf = tt[:, None] * (dy[below, None] * math.sin(th) + math.cos(th))
        hb = len(below)
        fine = noise(rng, hb, W, 1.5) * 7 + noise(rng, hb, W, 6) * 5 + noise(rng, hb, W, 40) * 6
        asphalt = float(rng.uniform(85, 120))
        ground = np.full((hb, W, 3), asphalt, np.float32) + fine[..., None]
        ground *= np.array([1.0, 1.0, 1.02], np.float32)
        on_road = (U >= road.left_edge) & (U <= road.right_edge)
        side = (~on_road) & (U >= road.left_edge - 4.0) & (U <= road.right_edge + 4.0)
        pav = float(rng.uniform(140, 175))
        ground[side] = (pav + 1.3 * fine[side])[:, None] * np.array([1.0, 0.98, 0.94])
        verge = ~(on_road | side)
        vcol = np.array([90, 105, 80]) if rng.random() < 0.5 else np.array([120, 115, 110])
        ground[verge] = (vcol + 2.0 * fine[verge][:, None]).astype(np.float32)
        # lane markings: dashed between lanes, solid at the edges, yellow between directions
        lw = 0.075 + 0.02 * np.maximum(Z - 40, 0) / 40  # widen far lines a little (aliasing)
        dashed = np.mod(Wf, 9.0) < 3.0
        for k in range(1, len(road.lanes)):
            ub = 0.5 * (road.lanes[k - 1][0] + road.lanes[k][0])
            line = np.abs(U - ub) < lw
            if road.lanes[k - 1][1] != road.lanes[k][1]:
                ground[line] = np.array([215, 185, 60], np.float32)
            else:
                ground[line & dashed] = np.array([220, 220, 215], np.float32)
        for ub in (road.left_edge + 0.3, road.right_edge - 0.3):
            ground[np.abs(U - ub) < lw] = np.array([220, 220, 215], np.float32)
        haze = (1 - np.exp(-Z / 250.0))[..., None].astype(np.float32)
        ground = ground * (1 - haze) + hor.astype(np.float32) * haze
        img[below] = ground
    return img, hor.astype(np.float64)


def shadows(img: np.ndarray, cars: Sequence[Car], road: Road, K: Intrinsics) -> None:
    """Darken the road under each car (soft footprint shadow), in place."""
    sh = np.zeros(img.shape[:2], np.float32)
    for car in cars:
        foot = footprint(car.u, car.w + 0.15, car.psi, car.md.length * 1.05, car.md.width * 1.1)
        p = road.to_cam(foot[:, 0], foot[:, 1])
        uv, _ = project(p, K)
        cv2.fillConvexPoly(sh, np.round(uv * 4).astype(np.int32), 1.0, lineType=cv2.LINE_AA,
                           shift=2)
    k = max(3, int(round(K.width / 300)) | 1)
    sh = cv2.GaussianBlur(sh, (k, k), 0)
    img *= (1.0 - 0.5 * np.clip(sh, 0, 1))[..., None]


def face_colours(rng: np.random.Generator, cars: Sequence[Car], hor: np.ndarray) -> np.ndarray:
    """Shaded colour (F_total, 3) of every face of the packed cars, RGB 0..255."""
    L = np.array([rng.uniform(-0.6, 0.6), -1.0, rng.uniform(-0.6, 0.1)])
    L /= np.linalg.norm(L)
    amb, dif = float(rng.uniform(0.38, 0.5)), float(rng.uniform(0.5, 0.65))
    out = []
    for car in cars:
        md = car.md
        R = euler_to_matrix(car.pose[:3])
        v = md.verts @ R.T + car.pose[3:]
        f = md.faces
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        nn = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(nn > 0, n / np.where(nn > 0, nn, 1), 0)
        shade = amb + dif * np.abs(n @ L)
        paint = _PAINTS[int(rng.choice(len(_PAINTS), p=_PAINT_P))] * rng.uniform(0.9, 1.08)
        base = np.stack([np.clip(paint, 0, 255), _GLASS * rng.uniform(0.8, 1.3), _RUBBER])
        col = base[md.material] * shade[:, None]
        glass = md.material == 1  # a little sky reflection on the glass
        col[glass] += 40 * np.abs(n[glass, 1:2])
        hz = 1 - math.exp(-car.pose[5] / 350.0)
        out.append(col * (1 - hz) + hor * hz)
    return np.concatenate(out).astype(np.float32)
