"""ROI windows and targets: where each car is rendered, what it is compared with, and the
hard mesh-mask IoU at the masks' native resolution (the refiner's keep-best and final check,
GSI's and the depth search's criterion).

A window is whole image pixels (px, corner origin) around the union of a car's mask box, its
given box and its projected mesh, grown by a margin, clipped to the image and rendered at
``s = min(s_max, max_px / long side)`` window pixels per image pixel. ``s_max`` =
:func:`max_window_scale`: 1 (never upsampled) for frames up to quarter scale, and the
quarter-scale equivalent for finer ones (0.25 for full-resolution 3384 x 2710 frames), so a
car costs the same and is judged on the same pixels whatever the frame's resolution; the
"native" checks run at that resolution too. The refine stage goes further and moves a finer
image's cars into the image shrunk by a whole factor (:func:`working_factor`,
:func:`shrink_car`: 4 x 4 blocks of a full-resolution frame averaged once), so per step nothing
is resampled from full-resolution masks. Targets are area-resampled (``cv2.INTER_AREA``:
each window pixel holds the fraction of its footprint the mask covers). Poses:
``v_cam = R @ v + t``, t metres, OpenCV camera frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from nmr6d.geometry import KAGGLE_FX, Intrinsics
from nmr6d.render import HardCover, MeshBatch, ViewSet

from .types import CarInput

#: The finest the refiner looks, in window px per full-resolution camera px (the camera's
#: focal length over the Kaggle camera's, :func:`nmr6d.data.frame_scale`): quarter scale,
#: the resolution of nmr6d synth's frames and the shipped detector's.
MAX_CAMERA_SCALE = 0.25


def max_window_scale(K: Intrinsics) -> float:
    """Window px per image px at most for images of intrinsics ``K``: 1 up to quarter scale
    (never upsampled), ``MAX_CAMERA_SCALE / frame_scale`` above (0.25 at full resolution)."""
    s = MAX_CAMERA_SCALE * KAGGLE_FX / float(K.fx)
    return 1.0 if s >= 1.0 - 1e-9 else s


def working_factor(K: Intrinsics) -> int:
    """Image px per refiner px, a whole number: 1 up to quarter scale, the largest k with
    1 / k >= :func:`max_window_scale` above (4 for full-resolution frames)."""
    return max(1, int(math.floor(1.0 / max_window_scale(K) + 1e-9)))


def working_intrinsics(K: Intrinsics, k: int) -> Intrinsics:
    """``K`` (px) of the image shrunk by the whole factor ``k``: fx, fy, cx, cy / k exactly
    (corner-origin pixels), size rounded up (a partial block at the edge is a pixel)."""
    if k == 1:
        return K
    return Intrinsics(K.fx / k, K.fy / k, K.cx / k, K.cy / k, -(-int(K.width) // k),
                      -(-int(K.height) // k))


def shrink_mask(mask: np.ndarray, origin: tuple[int, int],
                k: int) -> tuple[np.ndarray, tuple[int, int]]:
    """A mask (h, w) at ``origin`` (u, v) image px in the image shrunk by ``k``: each k x k
    block of image pixels becomes the mean of its values (float32 in [0, 1]; pixels beyond the
    mask count 0), blocks aligned to the image's, i.e. its new origin is (u // k, v // k)."""
    m = np.asarray(mask, np.float32)
    if k == 1:
        return m, (int(origin[0]), int(origin[1]))
    u, v = int(origin[0]), int(origin[1])
    lu, lv = u % k, v % k
    h, w = m.shape
    H, W = -(-(h + lv) // k), -(-(w + lu) // k)
    pad = np.zeros((H * k, W * k), np.float32)
    pad[lv:lv + h, lu:lu + w] = m
    return pad.reshape(H, k, W, k).mean(axis=(1, 3)), (u // k, v // k)


def shrink_car(car: CarInput, k: int) -> CarInput:
    """``car`` (mask, origin and box in image px) in the image shrunk by ``k``
    (:func:`shrink_mask`); the pose is the camera frame's and stays."""
    if k == 1:
        return car
    m, origin = shrink_mask(car.mask, car.mask_origin, k)
    box = None if car.box is None else tuple(b / k for b in car.box)
    return CarInput(car.vertices, car.faces, car.R, car.t, m, box, car.model_id, origin)


@dataclass(frozen=True)
class Window:
    """An ROI window: image pixels [u0, u1) x [v0, v1) (whole pixels, corner origin) rendered at
    out_w x out_h window pixels; K its intrinsics (``K_image.roi``)."""

    u0: int
    v0: int
    u1: int
    v1: int
    out_w: int
    out_h: int
    K: Intrinsics

    @property
    def native(self) -> bool:
        """True when the window is a plain crop (one window pixel per image pixel)."""
        return self.out_w == self.u1 - self.u0 and self.out_h == self.v1 - self.v0


def mask_box(mask: np.ndarray,
             origin: tuple[int, int] = (0, 0)) -> tuple[int, int, int, int] | None:
    """Bounding box (u0, v0, u1, v1) image px (whole pixels, u1/v1 exclusive) of mask > 0.5;
    None when empty."""
    m = np.asarray(mask) > 0.5
    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    if rows.size == 0:
        return None
    return (int(cols[0]) + origin[0], int(rows[0]) + origin[1],
            int(cols[-1]) + 1 + origin[0], int(rows[-1]) + 1 + origin[1])


def projected_box(vertices: np.ndarray, R: np.ndarray, t: np.ndarray, K: Intrinsics,
                  znear: float = 0.1) -> tuple[float, float, float, float] | None:
    """Image box (u0, v0, u1, v1) px of the vertices R @ v + t in front of znear (metres);
    None when none is."""
    return projected_boxes(vertices, R, np.asarray(t, np.float64)[None], K, znear)[0]


def projected_boxes(vertices: np.ndarray, R: np.ndarray, ts: np.ndarray, K: Intrinsics,
                    znear: float = 0.1) -> list[tuple[float, float, float, float] | None]:
    """:func:`projected_box` of one rotation R (3, 3) at each translation ts (S, 3) m, camera
    frame (the depth search's poses): R @ v once for all S, the same bits as S calls."""
    rv = np.dot(np.asarray(vertices, np.float64), np.ascontiguousarray(np.asarray(R).T))
    # coordinates as rows (x, y, z): the adds and divisions below run on contiguous arrays
    # (a broadcast add to an (N, 3) array costs 3x the product); elementwise, the same bits
    rv = np.ascontiguousarray(rv.T)
    out = []
    for t in np.asarray(ts, np.float64).reshape(-1, 3):
        pc = rv + t[:, None]
        z = pc[2]
        if not z.min() > znear:
            pc = pc[:, z > znear]
            if pc.shape[1] == 0:
                out.append(None)
                continue
            z = pc[2]
        # geometry.project's expressions, in its order (the same bits), without its (N, 2)
        # stack; the principal point is added to the extremes only: rounding is monotone, so
        # min(fl(a_i + cx)) = fl(min(a_i) + cx), bit for bit
        u = K.fx * pc[0] / z
        v = K.fy * pc[1] / z
        box = (float(u.min() + K.cx), float(v.min() + K.cy), float(u.max() + K.cx),
               float(v.max() + K.cy))
        out.append(box if all(math.isfinite(b) for b in box) else None)
    return out


def make_window(boxes: list[tuple[float, float, float, float] | None], K: Intrinsics,
                max_px: int | None, margin: float = 0.1, margin_px: float = 4.0,
                scale: float = 1.0) -> Window:
    """Window around the union of ``boxes`` (image px; None entries ignored), grown by
    ``max(margin_px, margin * long side)``, rounded out to whole pixels, clipped to the image,
    at ``s = scale * min(s_max, max_px / long side)`` (``max_px=None``: s = scale * s_max;
    s_max = :func:`max_window_scale`, 1 up to quarter-scale frames; ``scale`` < 1: a coarse
    step's window, the same image pixels at fewer window pixels). With no box at all (or an empty
    clip) a 1 x 1 window at the image's top-left pixel is returned."""
    bs = [b for b in boxes if b is not None]
    if bs:
        a = np.array(bs, dtype=np.float64)
        a0, b0 = a[:, 0].min(), a[:, 1].min()
        a1, b1 = a[:, 2].max(), a[:, 3].max()
        m = max(margin_px, margin * max(a1 - a0, b1 - b0))
        # Clip in float first: projected boxes of a car near the camera can be huge.
        u0 = int(math.floor(min(max(a0 - m, 0.0), K.width)))
        v0 = int(math.floor(min(max(b0 - m, 0.0), K.height)))
        u1 = int(math.ceil(min(max(a1 + m, 0.0), K.width)))
        v1 = int(math.ceil(min(max(b1 + m, 0.0), K.height)))
    else:
        u0 = v0 = u1 = v1 = 0
    if u1 <= u0 or v1 <= v0:
        u0, v0 = min(u0, K.width - 1), min(v0, K.height - 1)
        u1, v1 = u0 + 1, v0 + 1
    bw, bh = u1 - u0, v1 - v0
    s_max = max_window_scale(K)
    s = s_max if max_px is None else min(s_max, max_px / max(bw, bh))
    if scale != 1.0:
        s *= scale
    out_w, out_h = max(1, int(round(bw * s))), max(1, int(round(bh * s)))
    return Window(u0, v0, u1, v1, out_w, out_h, K.roi((u0, v0, u1, v1), out_w, out_h))


def resample_to_window(mask: np.ndarray, win: Window,
                       origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The mask (values in [0, 1]; pixel (j, i) is image pixel (i + origin[0], j + origin[1]))
    in the window, (out_h, out_w) float32: the exact crop of image pixels [u0, u1) x [v0, v1)
    (zero where the array does not reach), area-resampled (``cv2.INTER_AREA``: the fraction of
    each window pixel's footprint that the mask covers) when the window is not native."""
    crop = np.zeros((win.v1 - win.v0, win.u1 - win.u0), np.float32)
    h, w = mask.shape
    i0, j0 = win.u0 - origin[0], win.v0 - origin[1]
    ia, ja = max(i0, 0), max(j0, 0)
    ib, jb = min(i0 + crop.shape[1], w), min(j0 + crop.shape[0], h)
    if ib > ia and jb > ja:
        crop[ja - j0:jb - j0, ia - i0:ib - i0] = mask[ja:jb, ia:ib]
    if win.native:
        return crop
    out = cv2.resize(crop, (win.out_w, win.out_h), interpolation=cv2.INTER_AREA)
    return np.clip(out, 0.0, 1.0, out=out)  # INTER_AREA may round to 1 + 1e-7


def boxes_overlap(w: Window, b: tuple[float, float, float, float] | None) -> bool:
    """Whether box ``b`` (image px; None: no box) overlaps window ``w``."""
    return b is not None and b[0] < w.u1 and b[2] > w.u0 and b[1] < w.v1 and b[3] > w.v0


def group_leaders(groups: np.ndarray | None, B: int) -> tuple[np.ndarray, np.ndarray]:
    """(group (B,), leader (B,) bool) of B cars: ``groups[i]`` says which physical car entry i
    is (entries of one group are candidate meshes of one detection, with one mask); the
    leader is a group's first entry. None: every entry is a car of its own."""
    g = np.arange(B) if groups is None else np.asarray(groups).reshape(-1)
    if len(g) != B:
        raise ValueError(f"groups: need one per car ({B}), got {len(g)}")
    lead = np.zeros(B, bool)
    lead[np.unique(g, return_index=True)[1]] = True
    return g, lead


def targets(cars: list[CarInput], wins: list[Window], z: np.ndarray, occlusion: bool,
            mboxes: list, groups: np.ndarray | None = None,
            cache: dict | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per car: the target mask (its given mask resampled into its window) and the weight
    (with ``occlusion``: 1 - the coverage of the given masks of the cars nearer by ``z``, each
    other car counted once however many candidate entries it has: ``groups``). ``cache``: a
    dict kept by the caller between calls with the same cars, z and settings (the steps of one
    image): a car whose window did not change gets the arrays it got last time (the same
    objects: do not write into them)."""
    g, lead = group_leaders(groups, len(cars))
    masks, weights = [], []
    for i, (car, win) in enumerate(zip(cars, wins, strict=True)):
        hit = None if cache is None else cache.get(i)
        if hit is not None and hit[0] == win:
            masks.append(hit[1])
            weights.append(hit[2])
            continue
        masks.append(resample_to_window(car.mask, win, car.mask_origin))
        wgt = np.ones((win.out_h, win.out_w), np.float32)
        if occlusion:
            cover = np.zeros_like(wgt)
            for j, other in enumerate(cars):
                if (g[j] != g[i] and lead[j] and z[j] < z[i]
                        and boxes_overlap(win, mboxes[j])):
                    cover += resample_to_window(other.mask, win, other.mask_origin)
            wgt = 1.0 - np.minimum(cover, 1.0)
        weights.append(wgt)
        if cache is not None:
            cache[i] = (win, masks[-1], wgt)
    return masks, weights


class IouTarget:
    """A target m with weights w (flat (n_pixels,), views starting at ``off``, each view
    non-empty) made ready for the weighted hard IoUs of many silhouettes
    (:meth:`ious`): the per-pixel terms of :func:`hard_ious` for h = 0 and h = 1, computed
    once (the depth search scores 13 poses against one target)."""

    def __init__(self, m: np.ndarray, w: np.ndarray, off: np.ndarray):
        m, w = (np.asarray(a, np.float64) for a in (m, w))
        self.off = off
        # hard_ious' expressions at h = 1 and h = 0 (w * h * m, w * (h + m - h * m)), in its
        # order, so that picking per pixel gives its bits
        self.wm = w * m
        self.wu = w * ((1.0 + m) - m)

    def ious(self, h: np.ndarray) -> np.ndarray:
        """Weighted IoU per view of the hard silhouette h (0/1, flat)."""
        on = np.asarray(h, np.float64)
        # a select by arithmetic (x * 1 = x, x * 0 + y = y: exact), not np.where, whose
        # branch on a random mask costs 10x a multiply
        inter = np.add.reduceat(self.wm * on, self.off)
        union = np.add.reduceat(self.wm * (1.0 - on) + self.wu * on, self.off)
        return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def hard_ious(h: np.ndarray, m: np.ndarray, w: np.ndarray, off: np.ndarray) -> np.ndarray:
    """Weighted IoU per view of a hard silhouette h (0/1) and the target m with weights w, all
    flat (n_pixels,) in views starting at ``off`` (each view non-empty):
    sum(w h m) / sum(w (h + m - h m)) per view (0 where the union is empty)."""
    return IouTarget(m, w, off).ious(h)


class CoverCache:
    """Hard coverages already rendered, per car: the final check and the stage's
    binarised-mask IoUs render the same poses of the same meshes, often into the same windows.
    A car's coverage in its view is a function of its mesh (vertices and faces), pose (R, t
    float64, bit for bit), window (:class:`Window`, its intrinsics included) and znear alone:
    each car renders alone into its own view, the coverage rule writes the same 1 whatever the
    face order or thread bands, and the mask or weights only enter the IoU after it. So a
    reused coverage gives the same IoU bits as a new render. Meshes are matched by identity
    (the cache holds them, so their ids stay theirs): keep one cache for one image's calls and
    do not write into the arrays it has seen. ``hits`` / ``renders``: coverages reused / made
    (per car)."""

    def __init__(self) -> None:
        self._d: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.hits = 0
        self.renders = 0

    @staticmethod
    def _key(car: CarInput, R: np.ndarray, t: np.ndarray, win: Window, znear: float) -> tuple:
        return (id(car.vertices), id(car.faces), np.asarray(R, np.float64).tobytes(),
                np.asarray(t, np.float64).tobytes(), win, float(znear))

    def get(self, cars: list[CarInput], R: np.ndarray, t: np.ndarray, wins: list[Window],
            znear: float) -> np.ndarray | None:
        """The flat coverage of every car i at (R[i], t[i]) in window wins[i] (views packed in
        order, as :class:`ViewSet` packs them) when all were rendered before, else None."""
        parts = []
        for i, c in enumerate(cars):
            hit = self._d.get(self._key(c, R[i], t[i], wins[i], znear))
            if hit is None or hit[0] is not c.vertices or hit[1] is not c.faces:
                return None
            parts.append(hit[2])
        self.hits += len(cars)
        return np.concatenate(parts) if parts else np.zeros(0, np.int32)

    def put(self, cars: list[CarInput], R: np.ndarray, t: np.ndarray, wins: list[Window],
            znear: float, cover: np.ndarray, off: np.ndarray) -> None:
        """Keep the flat coverage ``cover`` of one render (view i from ``off[i]``; views of
        it are kept: do not write into it)."""
        ends = list(off[1:]) + [len(cover)]
        for i, c in enumerate(cars):
            self._d[self._key(c, R[i], t[i], wins[i], znear)] = (
                c.vertices, c.faces, cover[off[i]:ends[i]])
        self.renders += len(cars)


def native_ious(cars: list[CarInput], K: Intrinsics, R: np.ndarray, t: np.ndarray,
                mesh: MeshBatch | None = None, occlusion: bool = False,
                z_order: np.ndarray | None = None, znear: float = 0.1, threads: int = 1,
                device: str = "cpu", mboxes: list | None = None,
                groups: np.ndarray | None = None,
                renders: CoverCache | None = None) -> np.ndarray:
    """Hard mesh-mask IoU of every car at pose (R (B, 3, 3), t (B, 3) m) at the masks' native
    resolution (up to quarter scale; finer frames at their quarter-scale equivalent,
    :func:`max_window_scale`), in windows holding each mask and projection (then equal to the
    full-frame IoU).
    ``t`` may also be (S, B, 3) (and ``R`` (S, B, 3, 3) or shared), S candidate poses per car:
    the result is then (S, B), with one window and one target per car for all S (as the depth
    search and the final check need).
    Each car is rendered alone (other cars do not occlude it); with ``occlusion`` the pixels
    covered by the given masks of cars nearer by ``z_order`` (default the (first) t_z) are left
    out. ``mboxes``: the cars' union mask boxes when the caller has them (default: computed);
    ``groups``: which entries are candidates of one car (:func:`group_leaders`).
    ``renders``: a :class:`CoverCache` of this image's calls: a pose whose coverage of every
    car (same mesh, pose and window) is there is not rendered again (the same IoUs).
    """
    B = len(cars)
    t = np.asarray(t, np.float64)
    T = t.reshape(-1, B, 3)
    RS = np.broadcast_to(np.asarray(R, np.float64).reshape(-1, B, 3, 3), (len(T), B, 3, 3))
    mesh = mesh or MeshBatch.pack([(c.vertices, c.faces) for c in cars])
    mboxes = mboxes if mboxes is not None else [union_mask_box(c) for c in cars]
    wins = []
    for i, c in enumerate(cars):
        if all(np.array_equal(Rs[i], RS[0, i]) for Rs in RS[1:]):  # one rotation, S places
            pboxes = projected_boxes(c.vertices, RS[0, i], T[:, i], K, znear)
        else:
            pboxes = [projected_box(c.vertices, Rs[i], ts[i], K, znear)
                      for Rs, ts in zip(RS, T, strict=True)]
        wins.append(make_window([mboxes[i]] + pboxes, K, None, 0.0, 2.0))
    z = T[0, :, 2] if z_order is None else np.asarray(z_order)
    masks, weights = targets(cars, wins, z, occlusion, mboxes, groups)
    views = ViewSet([w.K for w in wins])
    target = IouTarget(views.pack(masks, "masks"), views.pack(weights, "weights"), views.off)
    out = []
    cover = None
    for Rs, ts in zip(RS, T, strict=True):
        cov = None if renders is None else renders.get(cars, Rs, ts, wins, znear)
        if cov is None:
            if cover is None:
                cover = HardCover(mesh, znear=znear, threads=threads, device=device)
            # car i renders alone into view i: its hard mask is view i's coverage (no z-buffer)
            cov = cover(Rs, ts, views, np.arange(B))
            if renders is not None:
                renders.put(cars, Rs, ts, wins, znear, cov, views.off)
        out.append(target.ious(cov))
    return np.stack(out) if t.ndim == 3 else out[0]


def compact(car: CarInput) -> CarInput:
    """The car with its mask cut to the float32 box of its non-zero pixels (same values, origin
    moved): each step resamples the masks, and a full-frame mask per car is large."""
    m = np.asarray(car.mask)
    rows, cols = np.flatnonzero((m > 0).any(1)), np.flatnonzero((m > 0).any(0))
    if rows.size == 0:
        crop, origin = np.zeros((1, 1), np.float32), car.mask_origin
    else:
        crop = m[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1].astype(np.float32)
        origin = (car.mask_origin[0] + int(cols[0]), car.mask_origin[1] + int(rows[0]))
    return CarInput(car.vertices, car.faces, car.R, car.t, crop, car.box, car.model_id, origin)


def long_side(b: tuple[float, float, float, float] | None) -> float:
    """A box's long side in px (at least 1; 1 for no box)."""
    return max(b[2] - b[0], b[3] - b[1], 1.0) if b is not None else 1.0


def image_sizes(cars: list[CarInput], K: Intrinsics, mboxes: list | None = None,
                znear: float = 0.1) -> np.ndarray:
    """(B,) each car's size on the image, px: the long side of its mesh's box projected at its
    pose (a partly hidden car's mask box understates it), or of its union mask box
    ``mboxes[i]`` (default: :func:`union_mask_box`) when that is larger."""
    mboxes = [union_mask_box(c) for c in cars] if mboxes is None else mboxes
    return np.array([max(long_side(mboxes[i]),
                         long_side(projected_box(c.vertices, c.R, c.t, K, znear)))
                     for i, c in enumerate(cars)])


def union_mask_box(car: CarInput) -> tuple[float, float, float, float] | None:
    """The union of the car's mask box and its given box (image px; None when neither)."""
    mb = mask_box(car.mask, car.mask_origin)
    if car.box is None:
        return mb
    if mb is None:
        return car.box
    return (min(mb[0], car.box[0]), min(mb[1], car.box[1]), max(mb[2], car.box[2]),
            max(mb[3], car.box[3]))
