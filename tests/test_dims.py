"""The car-dimensions head and the meshes scaled to it: the head's decode and loss, the sizes in
detections.json, the scaled mesh, and the refine stage that puts a car scaled by s at s times
the depth (what the size buys: the depth a silhouette gives is proportional to the mesh's
size)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from nmr6d.corpus import builtin_corpus
from nmr6d.detections import (
    DetectionRecord,
    ImageDetections,
    RefineInfo,
    image_from_json,
    image_to_json,
    quat_to_label_euler,
)
from nmr6d.detector import DetectorConfig, DetectorLoss, DualHeadsDetector, Targets
from nmr6d.detector.config import DIMS_PRIOR
from nmr6d.detector.loss import UncertaintyWeights, _dims_loss
from nmr6d.detector.pose import decode_dims, encode_dims
from nmr6d.errors import UsageError
from nmr6d.geometry import Intrinsics, euler_to_matrix, euler_to_quat
from nmr6d.refine.records import car_input
from nmr6d.refine.settings import StageConfig, default_config
from nmr6d.refine.stage import refine_detections
from nmr6d.render import MeshBatch, ViewSet, hard_rasterize

K = Intrinsics.kaggle(0.25)
ANGLES = np.array([0.15, 0.4, np.pi])
T_TRUE = np.array([1.0, 1.6, 15.0])


def test_scaled_to_has_the_given_extents_about_the_same_centre():
    m = builtin_corpus()[20]
    d = m.dimensions() * np.array([1.1, 0.9, 1.2])
    s = m.scaled_to(d)
    np.testing.assert_allclose(s.dimensions(), d, rtol=1e-12)
    centre = (m.vertices.min(0) + m.vertices.max(0)) / 2
    np.testing.assert_allclose((s.vertices.min(0) + s.vertices.max(0)) / 2, centre, atol=1e-12)
    assert s.model_id == m.model_id and np.array_equal(s.faces, m.faces)
    for bad in ([1.0, 2.0], [1.0, -1.0, 4.0], [1.0, np.nan, 4.0]):
        with pytest.raises(ValueError, match="3 positive finite"):
            m.scaled_to(bad)


def test_dims_encode_decode_and_the_untrained_head_starts_at_the_prior():
    d = torch.tensor([[1.8, 1.4, 4.2], [2.1, 1.7, 5.0]], dtype=torch.float64)
    torch.testing.assert_close(decode_dims(encode_dims(d)), d)
    cfg = DetectorConfig.tiny(dims_head=True)
    net = DualHeadsDetector(cfg).eval()
    with torch.no_grad():
        det = net.detect(torch.zeros(1, 3, 64, 128, dtype=torch.uint8),
                         torch.tensor([[100.0, 100.0, 64.0, 32.0]]), score_threshold=0.0,
                         max_detections=2)[0]
    assert det.dims is not None and det.dims.shape == (len(det), 3)
    torch.testing.assert_close(det.dims, torch.tensor(DIMS_PRIOR).expand(len(det), 3),
                               atol=0.05, rtol=0.0)
    without = DualHeadsDetector(DetectorConfig.tiny()).eval()
    assert without.roi_heads.dims is None  # checkpoints made before the head load as they were


def test_dims_loss_is_the_l1_of_log_ratios_and_trains_the_head():
    log_dims = torch.tensor([[0.1, -0.2, 0.0]], requires_grad=True)
    t = Targets(torch.zeros(1, 4), torch.zeros(1, dtype=torch.long), torch.zeros(1, 4),
                torch.zeros(1, 3), torch.zeros(1, 8, 8, dtype=torch.bool),
                torch.zeros(8, 8, dtype=torch.bool), torch.ones(4),
                dims=torch.tensor([[1.95 * np.exp(0.3), 1.55, 4.6]], dtype=torch.float32))
    loss = _dims_loss(log_dims, [t], torch.zeros(()))
    want = (abs(0.1 - 0.3) + 0.2 + 0.0) / 3
    assert float(loss.detach()) == pytest.approx(want, rel=1e-5)
    loss.backward()
    np.testing.assert_allclose(log_dims.grad.numpy(), [[-1 / 3, -1 / 3, 0.0]], atol=1e-6)
    # no sizes known: no loss, and no error
    assert float(_dims_loss(log_dims.detach(), [dataclasses.replace(t, dims=None)],
                            torch.zeros(()))) == 0


def test_a_fixed_shape_weight_stays_while_the_others_learn():
    w = UncertaintyWeights((1.0, 8.0, 2.0), fixed=(True, False, False))
    opt = torch.optim.SGD(w.parameters(), lr=0.5)
    for _ in range(5):
        opt.zero_grad()
        w(torch.tensor([3.0, 0.1, 0.1])).backward()
        opt.step()
    ws = w.weights()
    assert float(ws[0]) == pytest.approx(1.0)
    assert abs(float(ws[1]) - 8.0) > 0.1  # rotation's weight moved
    loss = DetectorLoss(DetectorConfig.tiny(), shape_weight=2.5)
    assert float(loss.inst.weights()[0]) == pytest.approx(2.5)


def _detection(dims: np.ndarray | None, t: np.ndarray, mask: np.ndarray, box) -> DetectionRecord:
    q = euler_to_quat(ANGLES)
    pose = np.concatenate([quat_to_label_euler(q), t])
    u0, v0 = int(box[0]), int(box[1])
    win = mask[v0:int(np.ceil(box[3])), u0:int(np.ceil(box[2]))]
    return DetectionRecord(tuple(float(x) for x in box), 0.9, 20, 0.5, q, pose, win, (u0, v0),
                           [(20, 0.5)], float(win.sum()), RefineInfo(), dims=dims)


def test_detections_json_keeps_the_sizes_and_names_bad_ones():
    mask = np.zeros((K.height, K.width), bool)
    mask[200:230, 300:340] = True
    d = _detection(np.array([1.9, 1.5, 4.4]), T_TRUE, mask, (300, 200, 340, 230))
    im = ImageDetections(K.width, K.height, K, [d, dataclasses.replace(d, dims=None)])
    back = image_from_json(image_to_json(im), "x.json, image a")
    np.testing.assert_allclose(back.detections[0].dims, [1.9, 1.5, 4.4])
    assert back.detections[1].dims is None
    doc = image_to_json(im)
    doc["detections"][0]["dims"] = [1.9, 0.0, 4.4]
    with pytest.raises(ValueError, match="detection 0.*field dims|field dims"):
        image_from_json(doc, "x.json, image a")


def test_car_input_scales_the_mesh_only_when_asked():
    m = builtin_corpus()[20]
    mask = np.zeros((40, 40), bool)
    mask[10:30, 5:35] = True
    d = _detection(m.dimensions() * 1.2, T_TRUE, mask, (5, 10, 35, 30))
    sized = car_input(d, m, sized=True)
    np.testing.assert_allclose(np.ptp(sized.vertices, 0), m.dimensions() * 1.2, rtol=1e-12)
    np.testing.assert_array_equal(car_input(d, m).vertices, m.pose_vertices())
    np.testing.assert_array_equal(car_input(dataclasses.replace(d, dims=None), m,
                                            sized=True).vertices, m.pose_vertices())


def test_stage_config_mesh_size_is_checked_and_is_a_resume_key():
    with pytest.raises(UsageError, match="--mesh-size"):
        StageConfig(mesh_size="box")
    assert "mesh_size" not in StageConfig().to_json()  # earlier stages resume as they were
    sized = StageConfig(mesh_size="dims")
    assert sized.to_json()["mesh_size"] == "dims"
    assert StageConfig.from_json(sized.to_json()) == sized


def test_the_stage_puts_a_mesh_scaled_by_s_at_about_s_times_the_depth():
    """The true car (model 20) rendered at 15 m; the detection says the car is 1.15 times the
    model's size: refined with mesh_size "dims", the bigger mesh must sit further away, at
    about 1.15 x the depth the model's own mesh gets (a silhouette fixes size / depth)."""
    m = builtin_corpus()[20]
    hr = hard_rasterize(MeshBatch.pack([(m.pose_vertices(), m.faces)]),
                        [euler_to_matrix(ANGLES)], [T_TRUE], ViewSet([K]))
    mask = hr.instance[0] == 0
    ys, xs = np.nonzero(mask)
    box = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    start = T_TRUE * np.array([1.0, 1.0, 1.04])
    d = _detection(m.dimensions() * 1.15, start, mask, box)
    im = ImageDetections(K.width, K.height, K, [d])
    # no translation prior (it holds a car near its start, whatever the mesh)
    cfg = dataclasses.replace(default_config(), gsi="off",
                              refine={**default_config().refine, "prior_weight": 0.0})
    z = {}
    for size in ("model", "dims"):
        res, _ = refine_detections(im, builtin_corpus(), dataclasses.replace(cfg, mesh_size=size))
        z[size] = float(res.detections[0].pose[5])
        assert res.detections[0].dims is not None  # the size travels with the detection
    assert z["model"] == pytest.approx(T_TRUE[2], rel=0.03)
    assert z["dims"] / z["model"] == pytest.approx(1.15, rel=0.03)


def test_overlays_draw_the_mesh_at_the_size_the_stage_used():
    from nmr6d.overlay import _silhouettes

    m = builtin_corpus()[20]
    mask = np.zeros((K.height, K.width), bool)
    mask[200:230, 300:340] = True
    d = _detection(m.dimensions() * 1.3, T_TRUE, mask, (300, 200, 340, 230))
    im = ImageDetections(K.width, K.height, K, [d])
    plain = _silhouettes(im, builtin_corpus())[0].sum()
    sized = _silhouettes(im, builtin_corpus(), sized=True)[0].sum()
    assert sized / plain == pytest.approx(1.3 ** 2, rel=0.1)
