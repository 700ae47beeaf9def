"""Promises the code makes that a small plausible bug would break without any other test
noticing, one test each: the refiner's final check, the soft kernel's record-reservation bound,
the top-k mesh choice, the ablation's choice of defaults and its cross-fit, a failed image in
the refine stage's record, and the size bins' edges."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from scene import R_TRUE, T_TRUE, K

from nmr6d.corpus import builtin_corpus
from nmr6d.detections import (
    S_REFINED,
    S_SKIPPED,
    DetectionRecord,
    ImageDetections,
    RefineInfo,
    quat_to_label_euler,
    read_detections_doc,
    write_stage_outputs,
)
from nmr6d.geometry import Intrinsics, euler_to_matrix, euler_to_quat
from nmr6d.refine import (
    R_NO_GAIN,
    REFINED,
    UNCHANGED,
    CarInput,
    RefineConfig,
    core,
    refine_car,
    stage,
)
from nmr6d.refine.fusion import FusionCalibration
from nmr6d.refine.prior import PriorCalibration, size_bin
from nmr6d.refine.settings import StageConfig
from nmr6d.render import MeshBatch, RasterSettings, SoftRasterizer, ViewSet, hard_rasterize

# --- the refiner returns a pose only when it beats the start ---------------------------------


def test_final_check_keeps_the_start_unless_the_chosen_pose_beats_it(car, monkeypatch):
    """From an offset start the steps find a better pose and it is returned; when the native
    check (the same run, with every moved pose made to look worse at native resolution) says
    the chosen pose does not beat the start, the start comes back exactly, unchanged."""
    v, f = car
    mask = hard_rasterize(MeshBatch.pack([(v, f)]), [R_TRUE], [T_TRUE],
                          ViewSet([K])).instance[0] == 0
    start = CarInput(v, f, R_TRUE, T_TRUE + [0.2, 0.0, 0.8], mask)
    cfg = RefineConfig(optimizer="rprop", iterations=6, stop_iou=1.0)
    moved = refine_car(start, K, cfg)
    assert moved.status == REFINED and moved.iou_best > moved.iou_start
    assert not np.array_equal(moved.t, start.t)

    real = core._Image.native_ious

    def worse_when_moved(self, R, t):
        ious = real(self, R, t)
        at_start = np.all(np.asarray(t) == self.t0, axis=-1)
        return np.where(at_start, ious, 0.5 * ious)

    monkeypatch.setattr(core._Image, "native_ious", worse_when_moved)
    kept = refine_car(start, K, cfg)
    assert kept.iterations == moved.iterations  # the same steps were taken
    assert kept.status == UNCHANGED and kept.reason == R_NO_GAIN
    np.testing.assert_array_equal(kept.t, start.t)
    np.testing.assert_array_equal(kept.R, start.R)
    np.testing.assert_array_equal(kept.omega, np.zeros(3))
    assert kept.iou_best == kept.iou_start == pytest.approx(moved.iou_start, abs=1e-12)
    assert kept.best_iteration == 0

    # a moved pose that only ties the start at native resolution is not "better": the start
    def tie_when_moved(self, R, t):
        ious = np.array(real(self, R, t))
        if ious.ndim == 2:  # (start, chosen) in one call: the chosen pose scores the start's
            ious[1] = ious[0]
        return ious

    monkeypatch.setattr(core._Image, "native_ious", tie_when_moved)
    tied = refine_car(start, K, cfg)
    assert tied.status == UNCHANGED and tied.reason == R_NO_GAIN
    np.testing.assert_array_equal(tied.t, start.t)
    assert tied.iou_best == tied.iou_start


# --- the soft kernel's record reservation -----------------------------------------------------


def test_record_reservation_never_writes_past_the_buffer(car):
    """Each face reserves its box's record slots and stores only when all of them fit: with a
    record buffer too small for the scene (a view of a larger array whose tail holds a
    sentinel) and the reservation count started at 0 or just below the buffer's end (the first
    face's slots then straddle it), no record lands past the end, each storing face's slots
    lie inside it, and the records written are exactly the slots the faces report."""
    v, f = car
    views = ViewSet([Intrinsics(230.0, 230.0, 24.0, 16.0, 48, 32)])
    rast = SoftRasterizer(MeshBatch.pack([(v, f)]), RasterSettings(threads=1))
    R, t = euler_to_matrix([0.15, 0.5, np.pi]), np.array([0.1, 0.3, 9.0])
    rast.forward([R], None, [t], views)
    cap, pad = 997, 1 << 16
    for first in (0, cap - 1, cap - 3):
        pix_all = wp.full(cap + pad, -1, dtype=wp.int32)
        rec_all = wp.zeros(cap + pad, dtype=rast.kp.vec3)
        count = wp.array(np.array([first], np.int64), dtype=wp.int64)
        rast.records.face.fill_(wp.vec2i(-7, -7))
        rast.px.trans.fill_(1.0)
        outs = rast.scatter_outputs(0)
        outs[2], outs[3], outs[5] = rec_all[:cap], pix_all[:cap], count
        wp.launch(rast.ks.scatter_rec["product"], dim=len(f),
                  inputs=rast.scatter_inputs(0, store=True), outputs=outs)
        pix = pix_all.numpy()
        assert int(count.numpy()[0]) > first + 10 * cap  # far more wanted than there is
        assert (pix[cap:] == -1).all(), f"a record was written past the buffer ({first=})"
        fr = rast.records.face.numpy()[0]
        stored = fr[fr[:, 1] > 0]
        assert (stored[:, 0] >= first).all() and (stored.sum(1) <= cap).all()
        assert len(stored) > 3 if first == 0 else True
        claimed = np.zeros(cap, bool)
        for base, n in stored:
            claimed[base:base + n] = True
        np.testing.assert_array_equal(pix[:cap] != -1, claimed)


# --- the top-k mesh choice ---------------------------------------------------------------------


def _detection(model_id: int, top: list[tuple[int, float]], box=(300.0, 200.0, 340.0, 230.0)
               ) -> DetectionRecord:
    q = euler_to_quat(np.array([0.15, 0.4, np.pi]))
    pose = np.concatenate([quat_to_label_euler(q), T_TRUE])
    mask = np.ones((int(box[3] - box[1]), int(box[2] - box[0])), bool)
    return DetectionRecord(box, 0.9, model_id, top[0][1], q, pose, mask,
                           (int(box[0]), int(box[1])), top, float(mask.sum()),
                           RefineInfo(iou_before=0.4, iou_after=0.4, iterations=0,
                                      status="unchanged"))


@pytest.mark.parametrize("ious,want", [({20: 0.6, 5: 0.9, 60: 0.7}, 5),
                                       ({20: 0.5, 5: 0.6, 60: 0.8}, 60),
                                       ({20: 0.8, 5: 0.8, 60: 0.1}, 20)])
def test_top_k_keeps_the_candidate_of_the_best_refined_iou(monkeypatch, ious, want):
    """With --top-k 3 each candidate mesh is refined and the car keeps the one of the highest
    refined IoU (the first, i.e. the predicted mesh, on a tie), with that candidate's pose,
    IoU and class probability."""
    corpus = builtin_corpus()
    models = {m: corpus[m] for m in (20, 5, 60)}
    top = [(20, 0.5), (5, 0.3), (60, 0.2)]
    im = ImageDetections(K.width, K.height, K, [_detection(20, top)])

    def fake(cars, K_, cfg, rc, timing, groups, soft=None, renders=None):
        return [stage._Outcome(c.t, c.t + [0.01 * c.model_id, 0.0, 0.0], c.R, 0.4,
                               ious[c.model_id], 3, True, "stop_iou") for c in cars]

    monkeypatch.setattr(stage, "_refine_cars", fake)
    out, _ = stage.refine_detections(im, models, StageConfig(gsi="off", top_k=3))
    d = out.detections[0]
    assert d.model_id == want
    assert d.refine.iou_after == ious[want] and d.refine.status == S_REFINED
    assert d.class_prob == dict(top)[want]
    np.testing.assert_allclose(d.t, T_TRUE + [0.01 * want, 0.0, 0.0], atol=1e-12)


# --- the refine stage keeps a failed image in its record --------------------------------------


def test_refine_stage_keeps_a_failed_image_in_its_record(tmp_path, monkeypatch):
    """An exception on one image does not stop the stage, and that image stays in the
    returned detections and in the written record, every car as it came, skipped, with the
    error as its reason, and listed under "failed"."""
    data = tmp_path / "data"
    (data / "car_models_json").mkdir(parents=True)
    ims = {f"i{k}": ImageDetections(K.width, K.height, K, [
        _detection(20, [(20, 0.9)], (300.0 + k, 200.0, 340.0 + k, 230.0)),
        _detection(5, [(5, 0.8)], (400.0, 210.0, 430.0, 240.0))]) for k in range(3)}
    write_stage_outputs(tmp_path / "start", ims, {"stage": "gt"})
    real = stage.refine_detections

    def fails_on_i1(im, models, config=None):
        if im.detections[0].box == ims["i1"].detections[0].box:
            raise RuntimeError("boom on this image")
        return real(im, models, config)

    monkeypatch.setattr(stage, "refine_detections", fails_on_i1)
    cfg = StageConfig(gsi="off", nmr=False)
    res = stage.refine(data, tmp_path / "start", tmp_path / "out", cfg, progress=False)
    got, meta = read_detections_doc(tmp_path / "out")
    assert list(res) == list(got) == ["i0", "i1", "i2"]
    assert list(meta["failed"]) == ["i1"] and "boom on this image" in meta["failed"]["i1"]
    for src in (res, got):
        failed = src["i1"].detections
        assert len(failed) == 2
        for d, d0 in zip(failed, ims["i1"].detections, strict=True):
            np.testing.assert_array_equal(d.pose, d0.pose)
            assert d.refine.status == S_SKIPPED and "boom on this image" in d.refine.reason
        assert all("boom" not in d.refine.reason for i in ("i0", "i2")
                   for d in src[i].detections)


# --- size bins: a size equal to an edge ---------------------------------------------------------


def test_a_size_on_a_bin_edge_belongs_to_the_lower_bin():
    """Bin k holds the sizes up to edges[k] inclusive: the prior's and fusion's bins alike."""
    edges = (40.0, 80.0)
    sizes = np.array([0.0, 39.999, 40.0, 40.001, 80.0, 80.001, 500.0])
    np.testing.assert_array_equal(size_bin(edges, sizes), [0, 0, 0, 1, 1, 2, 2])
    w = ((0.1, 0.1, 0.1), (0.5, 0.5, 0.5), (0.9, 0.9, 0.9))
    fus = FusionCalibration(edges, w, (1, 1, 1))
    np.testing.assert_array_equal(fus.weight_for(np.array([40.0, 80.0, 80.5]))[:, 0],
                                  [0.1, 0.5, 0.9])
    pri = PriorCalibration(edges, w, (1, 1, 1))
    np.testing.assert_array_equal(pri.sigma_for(np.array([40.0, 80.0, 80.5]))[:, 0],
                                  [0.1, 0.5, 0.9])


# --- the ablation's choice of defaults and its cross-fit ------------------------------------------


def _sec1(errs: dict[str, float], rel: dict[str, float], fused: dict | None = None) -> dict:
    gt = {"start": {"median_rel_t_error": 0.10},
          **{n: {"median_rel_t_error": e} for n, e in errs.items()}}
    det = {n: {"rel": r, "abs": {"AP": r / 2}} for n, r in rel.items()}
    return {"ground-truth masks": gt, "detector masks": det, "fused": fused or {}}


def test_ablation_choose_takes_the_best_eligible_setting():
    """The default is the best A3DP-Rel on detector masks among the settings whose error
    shrink on exact masks reaches 90 % of rprop + annealing's (x5 here, so >= x4.5): not the
    best overall (ineligible), not the worst; fusion joins it only when its cross-fitted row
    wins both metrics."""
    from nmr6d.study.ablation import SETTINGS, choose

    errs = {"paper SGD": 0.05, "NMR w. R (SGD)": 0.05, "rprop + annealing": 0.02,
            "+ occlusion": 0.021, "+ prior": 0.019, "+ depth search": 0.02,
            "+ depth search, w. R": 0.03}
    rel = {"paper SGD": 0.9, "NMR w. R (SGD)": 0.1, "rprop + annealing": 0.30,
           "+ occlusion": 0.40, "+ prior": 0.35, "+ depth search": 0.10,
           "+ depth search, w. R": 0.5}
    assert set(errs) == set(SETTINGS)
    c = choose(_sec1(errs, rel))
    assert c["name"] == "+ occlusion" and c["settings"] == SETTINGS["+ occlusion"]
    assert set(c["eligible"]) == {"rprop + annealing", "+ occlusion", "+ prior",
                                  "+ depth search"}
    assert c["fusion"] is False  # no fused row
    both = {"+ occlusion": {"rel": 0.41, "abs": {"AP": 0.21}}}
    assert choose(_sec1(errs, rel, both))["fusion"] is True
    for f in ({"rel": 0.41, "abs": {"AP": 0.19}}, {"rel": 0.40, "abs": {"AP": 0.25}},
              {"rel": 0.39, "abs": {"AP": 0.25}}):
        assert choose(_sec1(errs, rel, {"+ occlusion": f}))["fusion"] is False
    # a better fused row of another setting does not count
    assert choose(_sec1(errs, rel, {"+ prior": {"rel": 0.9, "abs": {"AP": 0.9}}}))[
        "fusion"] is False


def test_cross_fit_scores_each_half_with_the_other_halfs_weights(monkeypatch):
    """Every image is fused with weights measured on the other half of the images only (and
    that half is all the other images of the alternate split)."""
    from nmr6d.study import fusion as sf

    ids = [f"im{k}" for k in range(7)]
    refined = {i: f"refined {i}" for i in reversed(ids)}  # (order: sorted inside)
    fitted_on: list[frozenset] = []

    def calibrate(ds, start, refd, refine, on=None, bins=3):
        fitted_on.append(frozenset(on))
        return frozenset(on)

    def fuse(start, refd, cal, models, on=None):
        return {i: ("fused", i, cal) for i in on}

    monkeypatch.setattr(sf, "calibrate", calibrate)
    monkeypatch.setattr(sf, "fuse", fuse)
    out = sf.cross_fitted(None, {}, refined, {"optimizer": "rprop"}, {})
    assert list(out) == list(refined) and len(fitted_on) == 2
    halves = (frozenset(ids[0::2]), frozenset(ids[1::2]))
    assert set(fitted_on) == set(halves)
    for i, (tag, j, cal) in out.items():
        assert tag == "fused" and j == i
        assert i not in cal  # never fused with weights it helped fit
        own = halves[0] if i in halves[0] else halves[1]
        assert cal == frozenset(ids) - own

