"""Full-resolution mask area of a posed mesh, for predictions (or ground truths) that carry
none: A3DP-Abs sorts cars into small / medium / large by it.
"""

from __future__ import annotations

import math

import numpy as np

from nmr6d.geometry import Intrinsics, project


def mesh_area(vertices_pose_frame: np.ndarray, faces: np.ndarray, R: np.ndarray, t: np.ndarray,
              K: Intrinsics) -> int:
    """Pixel area of a posed mesh's silhouette, for predictions that carry no mask area.

    Every triangle is projected (``v_cam = R @ v + t``, ``u = fx X / Z + cx``, corner-origin
    pixels) and filled with its own ``cv2.fillPoly`` call (one call per triangle: a single call
    with many polygons would XOR their overlaps) on a canvas cropped to the projected bounding
    box clipped to the ``K.width x K.height`` image; the filled pixels are counted. Triangles
    with a vertex at ``Z <= 0.1`` m are dropped; back faces are not culled. Vertices use 4
    fractional bits (``shift=4``); a pixel counts when OpenCV's rasteriser covers its centre
    (it also marks the edge pixels of degenerate triangles).

    Args:
        vertices_pose_frame: (N, 3) metres, in the frame the pose labels assume
            (:func:`nmr6d.geometry.stored_to_pose_frame` of the Kaggle stored vertices).
        faces: (M, 3) zero-based vertex indices.
        R, t: (3, 3) rotation and (3,) translation (metres) mapping the mesh into the camera.
        K: intrinsics of the image whose pixels are counted (full resolution for A3DP-Abs).

    Returns:
        Number of silhouette pixels (0 when nothing is in front of the camera or in the image).
    """
    import cv2

    v = np.asarray(vertices_pose_frame, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces index vertices 0..{len(v) - 1}, got {f.min()}..{f.max()}")
    cam = v @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64).reshape(3)
    f = f[np.all(cam[f, 2] > 0.1, axis=1)]
    if f.size == 0:
        return 0
    used = np.unique(f)
    uv = np.zeros((len(v), 2))
    uv[used] = project(cam[used], K)[0]
    # integer pixel columns/rows touched: pixel i spans [i, i + 1) in corner-origin coordinates
    u0 = max(0, int(math.floor(uv[used, 0].min())))
    v0 = max(0, int(math.floor(uv[used, 1].min())))
    u1 = min(int(K.width), int(math.floor(uv[used, 0].max())) + 1)
    v1 = min(int(K.height), int(math.floor(uv[used, 1].max())) + 1)
    if u1 <= u0 or v1 <= v0:
        return 0
    canvas = np.zeros((v1 - v0, u1 - u0), dtype=np.uint8)
    shift = 4
    # cv2's integer pixel x is the pixel centre: x_cv = u - 0.5 - u0
    pts = np.round((uv - np.array([u0 + 0.5, v0 + 0.5])) * (1 << shift))
    lim = float(2 ** 30)
    pts = np.clip(pts, -lim, lim).astype(np.int32)
    tri = pts[f]  # (M, 3, 2)
    for k in range(len(tri)):
        cv2.fillPoly(canvas, [tri[k]], 1, lineType=cv2.LINE_8, shift=shift)
    return int(np.count_nonzero(canvas))
