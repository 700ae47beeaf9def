"""The refine stage's exact savings: hard coverages reused between the final check and the
binarised-mask IoUs (:class:`nmr6d.refine.windows.CoverCache`) give the IoUs a new render
gives, and never a stale one (another pose, mesh, window or znear).

The scene is test_refine's: corpus cars 20 and 50 in Intrinsics.kaggle(0.25).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from nmr6d import synth
from nmr6d.corpus import builtin_corpus
from nmr6d.data import load_kaggle
from nmr6d.geometry import Intrinsics, euler_to_matrix
from nmr6d.gt_detections import gt_image_detections
from nmr6d.refine import CarInput, native_ious
from nmr6d.refine import windows as W
from nmr6d.refine.settings import StageConfig
from nmr6d.refine.stage import load_models, refine_detections
from nmr6d.render import MeshBatch, ViewSet, hard_rasterize

K = Intrinsics.kaggle(0.25)
R1 = euler_to_matrix([0.15, 0.4, np.pi])
R2 = euler_to_matrix([0.17, -1.0, np.pi])
T1, T2 = np.array([-3.0, 1.6, 15.0]), np.array([4.0, 2.2, 20.0])


@pytest.fixture(scope="module")
def scene():
    """Two cars apart, their hard masks at (R1, T1) and (R2, T2)."""
    c = builtin_corpus()
    meshes = [(c[20].pose_vertices(), c[20].faces), (c[50].pose_vertices(), c[50].faces)]
    hr = hard_rasterize(MeshBatch.pack(meshes), [R1, R2], [T1, T2], ViewSet([K]))
    masks = [hr.instance[0] == i for i in range(2)]
    cars = [CarInput(*meshes[0], R1, T1, masks[0]), CarInput(*meshes[1], R2, T2, masks[1])]
    return cars


def _poses(d1: np.ndarray, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (2, 2, 3, 3), t (2, 2, 3)): the given poses, then each car moved by d1 / d2 m."""
    R = np.stack([np.stack([R1, R2])] * 2)
    return R, np.stack([np.stack([T1, T2]), np.stack([T1 + d1, T2 + d2])])


def test_cover_cache_gives_a_new_renders_ious(scene) -> None:
    """A second call with the same poses reuses every coverage (no render) and gives the same
    bits; a call with a changed translation, rotation, mesh, mask or znear gives what an
    uncached call gives. The cars' boxes span the frame, so every window is the same whatever
    the pose: what is reused is decided by the cache's key alone."""
    cars = [dataclasses.replace(c, box=(0.0, 0.0, 840.0, 670.0)) for c in scene]
    cache = W.CoverCache()
    R, t = _poses(np.array([0.2, 0.0, 0.5]), np.array([-0.1, 0.05, -0.4]))
    first = native_ious(cars, K, R, t, occlusion=True, renders=cache)
    np.testing.assert_array_equal(first, native_ious(cars, K, R, t, occlusion=True))
    assert cache.renders == 4 and cache.hits == 0
    again = native_ious(cars, K, R, t, occlusion=True, renders=cache)
    np.testing.assert_array_equal(again, first)
    assert cache.renders == 4 and cache.hits == 4
    # the pose moved after it was rendered: a translation, a rotation
    t_moved = t.copy()
    t_moved[1, 1, 0] += 0.05
    R_turned = R.copy()
    R_turned[1, 1] = euler_to_matrix([0.17, -0.9, np.pi])
    for Rc, tc in ((R, t_moved), (R_turned, t)):
        want = native_ious(cars, K, Rc, tc, occlusion=True)
        got = native_ious(cars, K, Rc, tc, occlusion=True, renders=cache)
        np.testing.assert_array_equal(got, want)
        assert got[1, 1] != first[1, 1]
    # another mesh at the same pose (car 1 given car 0's mesh)
    swapped = [cars[0], dataclasses.replace(cars[1], vertices=cars[0].vertices,
                                            faces=cars[0].faces)]
    want = native_ious(swapped, K, R, t)
    np.testing.assert_array_equal(native_ious(swapped, K, R, t, renders=cache), want)
    assert not np.array_equal(want[:, 1], native_ious(cars, K, R, t)[:, 1])
    # another mask: the coverage is reused, the IoU is the new mask's
    thin = cars[1].mask.copy()
    thin[:, ::2] = False
    holed = [cars[0], dataclasses.replace(cars[1], mask=thin)]
    hits = cache.hits
    got = native_ious(holed, K, R, t, renders=cache)
    np.testing.assert_array_equal(got, native_ious(holed, K, R, t))
    assert cache.hits > hits and not np.array_equal(got[:, 1], native_ious(cars, K, R, t)[:, 1])
    # another znear (near enough to cut the nearer car): rendered again
    renders = cache.renders
    near = np.stack([np.stack([T1, T2 * [1, 1, 0.1]])] * 2)
    np.testing.assert_array_equal(native_ious(cars, K, R, near, znear=1.5, renders=cache),
                                  native_ious(cars, K, R, near, znear=1.5))
    before = cache.renders
    got = native_ious(cars, K, R, near, znear=1.9, renders=cache)
    np.testing.assert_array_equal(got, native_ious(cars, K, R, near, znear=1.9))
    assert before > renders and cache.renders > before


def test_cover_cache_follows_windows(scene) -> None:
    """A pose repeated in one call is rendered once; the same pose in another window (a wider
    mask box) is rendered again, not cut from the cached one: the window's intrinsics change
    the coverage's rounding."""
    cars = scene
    cache = W.CoverCache()
    R, t = _poses(np.zeros(3), np.zeros(3))
    native_ious(cars, K, R, t, renders=cache)
    assert cache.renders == 2 and cache.hits == 2
    wide = [dataclasses.replace(c, box=(0.0, 0.0, 800.0, 600.0)) for c in cars]
    renders = cache.renders
    got = native_ious(wide, K, R, t, renders=cache)
    np.testing.assert_array_equal(got, native_ious(wide, K, R, t))
    assert cache.renders == renders + 2


@pytest.fixture(scope="module")
def image(tmp_path_factory):
    """One synthetic image's ground-truth detections with mask probabilities (so the stage
    fits them and measures its IoUs against the binarised masks), and its meshes."""
    full = builtin_corpus()
    ids = [2, 20]
    data = synth.generate_dataset(tmp_path_factory.mktemp("reuse") / "data", 2, 11, 0.2,
                                  models={i: full[i] for i in ids}, model_ids=ids,
                                  progress=False)
    ds = load_kaggle(data)
    rng = np.random.default_rng(4)
    ims = [gt_image_detections(ds, i, rng, 0.06, 0.15, min_pixels=40) for i in ds.image_ids]
    im = max(ims, key=lambda m: len(m.detections))
    dets = []
    for d in im.detections:
        h, w = d.mask_window.shape
        u, v = d.mask_origin
        probs = 0.9 * cv2.resize(d.mask_window.astype(np.float32), (28, 28),
                                 interpolation=cv2.INTER_AREA) + 0.05
        dets.append(dataclasses.replace(d, box=(u, v, u + w, v + h), mask_probs=probs))
    return im.replace_detections(dets), load_models(str(data))


@pytest.mark.parametrize("rotation", [False, True])
def test_stage_reuses_the_final_checks_renders(image, monkeypatch, rotation) -> None:
    """The refine stage with the coverages reused gives bit for bit what it gives with every
    IoU rendered anew (poses, IoUs before and after, statuses), and does reuse some."""
    im, models = image
    assert len(im.detections) >= 2
    cfg = StageConfig(refine={"optimizer": "rprop", "iterations": 4, "occlusion": True,
                              "rotation": rotation, "depth_search": 0.12})
    caches: list[W.CoverCache] = []
    init = W.CoverCache.__init__

    def spy(self) -> None:
        init(self)
        caches.append(self)

    monkeypatch.setattr(W.CoverCache, "__init__", spy)
    reused, _ = refine_detections(im, models, cfg)
    assert len(caches) == 1 and caches[0].hits > 0
    monkeypatch.setattr(W.CoverCache, "get", lambda self, *a: None)  # never reuse
    fresh, _ = refine_detections(im, models, cfg)
    assert any(d.refine.status == "refined" for d in fresh.detections)
    for a, b in zip(reused.detections, fresh.detections, strict=True):
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.quat, b.quat)
        assert a.refine == b.refine
