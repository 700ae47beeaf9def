"""Dual Heads Base Model: shapes, RoIAlign, losses, Bayesian weights, training (determinism,
resume, DDP), checkpoints, prediction files and the zero-copy Warp hand-over."""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from nmr6d import formats
from nmr6d.cli import main as cli_main
from nmr6d.corpus import builtin_corpus, write_corpus
from nmr6d.data import load_kaggle, write_camera_file
from nmr6d.detections import quat_to_label_euler, read_detections, rle_decode, rle_encode
from nmr6d.detector import (
    DetectorConfig,
    DetectorLoss,
    DualHeadsDetector,
    Targets,
    TrainModule,
    UncertaintyWeights,
    decode_rotation,
    decode_translation,
    encode_rotation,
    encode_translation,
    grow_boxes,
    mask_boxes,
    paste_mask,
    quat_mul,
    roi_align,
)
from nmr6d.formats import CarPose
from nmr6d.geometry import Intrinsics, euler_to_matrix, euler_to_quat, quat_to_matrix
from nmr6d.predict import DetectionBatch, detections_to_warp
from nmr6d.predict_cli import register as register_predict
from nmr6d.train import (
    CheckpointError,
    TrainConfig,
    load_checkpoint,
    load_detector,
    train,
)
from nmr6d.train import register as register_train
from nmr6d.train.loop import _lr_at

torch.set_num_threads(1)
TINY = DetectorConfig.tiny(crop_top_frac=0.0)

# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _bilinear(f: np.ndarray, y: float, x: float) -> np.ndarray:
    """torchvision's RoIAlign bilinear_interpolate, written out."""
    C, H, W = f.shape
    if y < -1.0 or y > H or x < -1.0 or x > W:
        return np.zeros(C)
    y, x = max(y, 0.0), max(x, 0.0)
    yl, xl = int(y), int(x)
    if yl >= H - 1:
        yl = yh = H - 1
        y = float(yl)
    else:
        yh = yl + 1
    if xl >= W - 1:
        xl = xh = W - 1
        x = float(xl)
    else:
        xh = xl + 1
    ly, lx = y - yl, x - xl
    return ((1 - ly) * (1 - lx) * f[:, yl, xl] + (1 - ly) * lx * f[:, yl, xh]
            + ly * (1 - lx) * f[:, yh, xl] + ly * lx * f[:, yh, xh])


def _roi_align_ref(f, roi, ph, pw, scale, s, aligned):
    off = 0.5 if aligned else 0.0
    x1, y1 = roi[1] * scale - off, roi[2] * scale - off
    rw, rh = roi[3] * scale - off - x1, roi[4] * scale - off - y1
    if not aligned:
        rw, rh = max(rw, 1.0), max(rh, 1.0)
    out = np.zeros((f.shape[1], ph, pw))
    for i in range(ph):
        for j in range(pw):
            acc = np.zeros(f.shape[1])
            for iy in range(s):
                for ix in range(s):
                    y = y1 + i * rh / ph + (iy + 0.5) * rh / ph / s
                    x = x1 + j * rw / pw + (ix + 0.5) * rw / pw / s
                    acc += _bilinear(f[int(roi[0])], y, x)
            out[:, i, j] = acc / (s * s)
    return out


def _scene(rng: np.random.Generator, W: int = 128, H: int = 64, n: int = 2):
    """An image with n coloured 'cars' (rectangles with a notch) and their labels."""
    img = np.full((H, W, 3), 90, np.uint8)
    img[:] += rng.integers(0, 20, (H, W, 1), dtype=np.uint8)
    inst = np.zeros((H, W), np.uint16)
    cars = []
    for k in range(1, n + 1):
        for _ in range(50):
            w, h = int(rng.integers(16, 36)), int(rng.integers(10, 20))
            u, v = int(rng.integers(0, W - w)), int(rng.integers(int(0.56 * H), H - h))
            if not inst[v:v + h, u:u + w].any():
                break
        col = rng.integers(0, 256, 3)
        img[v:v + h, u:u + w] = col
        inst[v:v + h, u:u + w] = k
        inst[v:v + h // 3, u:u + w // 4] = 0
        img[v:v + h // 3, u:u + w // 4] = 90
        b = float(rng.uniform(-math.pi, math.pi))
        z = float(60.0 / h * 10)
        x = z * (u + w / 2 - W / 2) / 100.0
        y = z * (v + h / 2 - H / 2) / 100.0
        cars.append(CarPose(int(rng.integers(0, 79)), np.array([0.17, b, math.pi, x, y, z])))
    return img, inst, cars


def _targets(img, inst, cars, K: Intrinsics) -> tuple[torch.Tensor, Targets]:
    H, W = inst.shape
    boxes, masks = [], []
    for k in range(1, len(cars) + 1):
        ys, xs = np.nonzero(inst == k)
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
        masks.append(inst == k)
    tg = Targets(torch.tensor(boxes, dtype=torch.float32),
                 torch.tensor([c.model_id for c in cars]),
                 torch.tensor(np.array([euler_to_quat(c.angles) for c in cars]),
                              dtype=torch.float32),
                 torch.tensor(np.array([c.translation for c in cars]), dtype=torch.float32),
                 torch.from_numpy(np.array(masks)), torch.zeros((H, W), dtype=torch.bool),
                 torch.tensor([K.fx, K.fy, K.cx, K.cy], dtype=torch.float32))
    return torch.from_numpy(img.transpose(2, 0, 1).copy()), tg


def _make_folder(root: Path, n: int = 4, seed: int = 0) -> Path:
    """A tiny Kaggle-format folder (train.csv, train_images, train_instances, camera)."""
    rng = np.random.default_rng(seed)
    (root / "train_images").mkdir(parents=True)
    (root / "train_instances").mkdir()
    W, H = 128, 64
    write_camera_file(root / "camera" / "camera_intrinsic.txt",
                      Intrinsics(100.0, 100.0, W / 2, H / 2, W, H))
    rows = {}
    for i in range(n):
        img, inst, cars = _scene(rng, W, H, 2)
        iid = f"ID_test{i:03d}"
        bgr = np.ascontiguousarray(img[:, :, ::-1])
        cv2.imwrite(str(root / "train_images" / f"{iid}.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(root / "train_instances" / f"{iid}.png"), inst)
        rows[iid] = cars
    formats.write_train_csv(root / "train.csv", rows)
    # the labelled models' meshes: the dimensions head's targets
    corpus = builtin_corpus()
    write_corpus(root / "car_models_json",
                 [corpus[m] for m in sorted({c.model_id for cs in rows.values() for c in cs})])
    return root


def _cfg(data: Path, out: Path, **kw) -> TrainConfig:
    base = dict(data=str(data), out=str(out), epochs=1, seed=3, batch_size=2, model="tiny",
                progress=False, warmup=2, save_every=1000, log_every=1)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return _make_folder(tmp_path_factory.mktemp("kaggle"), n=4)


@pytest.fixture(scope="module")
def trained(folder, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ckpt")
    train(_cfg(folder, out, epochs=2))
    return out


def _params(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path)["model"]


# --------------------------------------------------------------------------------------------
# model pieces
# --------------------------------------------------------------------------------------------


def test_output_shapes():
    torch.manual_seed(0)
    m = DualHeadsDetector(TINY).eval()
    x = torch.randint(0, 255, (2, 3, 64, 128), dtype=torch.uint8)
    d = m(x)
    assert d.heatmap.shape == (2, 1, 16, 32) and d.size.shape == (2, 2, 16, 32)
    assert d.offset.shape == (2, 2, 16, 32) and d.p2.shape[-2:] == (16, 32)
    assert d.c1.shape[-2:] == (32, 64)
    rois = torch.tensor([[0, 4.0, 5.0, 40.0, 30.0], [1, 0.0, 0.0, 10.0, 8.0],
                         [1, 60.0, 20.0, 127.0, 63.0]])
    K = torch.tensor([[100.0, 100.0, 64.0, 32.0]]).expand(3, 4)
    o = m.roi_heads(d, rois, K)
    M = TINY.mask_size
    assert o.cls_logits.shape == (3, 79) and o.quat.shape == (3, 4) and o.trans.shape == (3, 3)
    assert o.mask_logits.shape == (3, M, M) and o.box_world.shape == (3, 4)
    dets = m.detect(x, K[:2], score_threshold=0.0, max_detections=7)
    assert len(dets) == 2
    for det in dets:
        n = len(det)
        assert 0 < n <= 7
        assert det.boxes.shape == (n, 4) and det.quats.shape == (n, 4) and det.t.shape == (n, 3)
        assert det.masks.shape == (n, M, M) and det.model_ids.shape == (n,)
        assert torch.allclose(det.quats.norm(dim=-1), torch.ones(n), atol=1e-5)
        assert torch.all(det.quats[:, 0] >= 0) and torch.all(det.t[:, 2] > 0)
        assert torch.all(det.scores[:-1] >= det.scores[1:])


def test_mask_boxes_and_grow():
    boxes = torch.tensor([[10.0, 20.0, 18.0, 28.0], [0.0, 0.0, 4.0, 4.0]])
    masks = torch.zeros((2, 4, 4), dtype=torch.bool)
    masks[0, 1:3, 0:2] = True  # rows 1-2, columns 0-1 of a 4 x 4 grid on an 8 x 8 px box
    tight = mask_boxes(masks, boxes)
    assert torch.allclose(tight[0], torch.tensor([10.0, 22.0, 14.0, 26.0]))
    assert torch.equal(tight[1], boxes[1])  # empty mask: the box itself
    g = grow_boxes(boxes, 1.5, (100, 25))
    assert torch.allclose(g[0], torch.tensor([8.0, 18.0, 20.0, 25.0]))  # v1 clipped at 25
    assert torch.allclose(g[1], torch.tensor([0.0, 0.0, 5.0, 5.0]))  # u0, v0 clipped at 0
    with pytest.raises(ValueError, match="box_refine"):
        DetectorConfig.tiny(box_refine=-1)
    with pytest.raises(ValueError, match="box_refine"):
        DetectorConfig.tiny(box_refine_grow=0.9)


def test_box_refine_snaps_boxes_to_the_mask():
    torch.manual_seed(0)
    m = DualHeadsDetector(DetectorConfig.tiny(box_refine=0)).eval()
    with torch.no_grad():  # masks of some structure (untrained, they are all below 0.5)
        torch.nn.init.normal_(m.roi_heads.mask[-1].weight, std=3.0)
        m.roi_heads.mask[-1].bias.fill_(0.0)
    x = torch.randint(0, 255, (1, 3, 64, 128), dtype=torch.uint8)
    K = torch.tensor([[100.0, 100.0, 64.0, 32.0]])
    raw = m.detect(x, K, score_threshold=0.0, max_detections=5)[0]
    m.cfg = DetectorConfig.tiny(box_refine=1, box_refine_grow=1.3)
    ref = m.detect(x, K, score_threshold=0.0, max_detections=5)[0]
    grown = grow_boxes(raw.boxes, 1.3, (128, 64))
    d = m(x)
    from nmr6d.detector import rois_from_boxes

    masks = m.roi_heads(d, rois_from_boxes([grown]), K.expand(len(grown), 4)).mask_logits > 0
    want = torch.where(masks.flatten(1).any(1)[:, None], mask_boxes(masks, grown), raw.boxes)
    assert torch.allclose(ref.boxes, want, atol=1e-5)
    assert not torch.allclose(ref.boxes, raw.boxes)  # some box did move
    assert torch.equal(ref.scores, raw.scores)  # the same peaks, only the boxes move


@pytest.mark.parametrize("sampling_ratio", [1, 2, 3])
@pytest.mark.parametrize("aligned", [True, False])
def test_roi_align_matches_bruteforce(sampling_ratio, aligned):
    g = torch.Generator().manual_seed(1)
    f = torch.randn((2, 3, 9, 11), generator=g, dtype=torch.float64)
    rois = torch.tensor([[0, -3.0, -2.0, 20.0, 15.0], [1, 5.0, 6.0, 30.0, 40.0],
                         [0, 1.0, 1.0, 3.0, 2.0], [1, -10.0, 30.0, 50.0, 60.0],
                         [1, 40.0, 33.0, 47.5, 39.0]], dtype=torch.float64)
    out = roi_align(f, rois, (4, 5), 0.25, sampling_ratio, aligned).numpy()
    ref = np.stack([_roi_align_ref(f.numpy(), r, 4, 5, 0.25, sampling_ratio, aligned)
                    for r in rois.numpy()])
    np.testing.assert_allclose(out, ref, atol=1e-12)


def test_roi_align_fast_paths_give_the_general_paths_bits():
    """One image, its RoIs inside the map, sampling 2 (the detector's case): roi_align skips
    the reorder and the validity product and pools by four strided sums; the bits are those
    of avg_pool2d over the same samples, in float32 and float64, for RoIs in any order and
    with one off the map (which takes the validity product; test_roi_align_matches_bruteforce
    holds that product)."""
    import torch.nn.functional as F

    def general(f, rois, M, scale):
        # roi_align's grid with its samples pooled by avg_pool2d, every RoI through the
        # validity product
        s = 2
        out = roi_align(f, rois, M * s, scale, 1)  # the same samples, unpooled
        return F.avg_pool2d(out, s)

    g = torch.Generator().manual_seed(2)
    for dtype in (torch.float32, torch.float64):
        f = torch.randn((1, 8, 40, 52), generator=g, dtype=dtype)
        inside = torch.tensor([[0, 20.0, 16.0, 90.0, 60.0], [0, 100.0, 40.0, 180.0, 120.0],
                               [0, 4.0, 4.0, 30.0, 20.0]], dtype=dtype)
        for rois in (inside, inside[[2, 0, 1]],
                     torch.cat([inside, torch.tensor([[0, -40.0, -9.0, 60.0, 50.0]],
                                                     dtype=dtype)])):
            got = roi_align(f, rois, 7, 0.25, 2)
            assert torch.equal(got, general(f, rois, 7, 0.25))
            assert got.is_contiguous()


def test_roi_align_gradient_and_empty():
    f = torch.randn((1, 2, 5, 6), dtype=torch.float64, requires_grad=True)
    rois = torch.tensor([[0, 1.0, 2.0, 15.0, 13.0]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda t: roi_align(t, rois, 3, 0.5, 2), (f,))
    empty = roi_align(f, torch.zeros((0, 5), dtype=torch.float64), 3, 0.5)
    assert empty.shape == (0, 2, 3, 3)


def test_rotation_and_translation_parameterisations():
    abc = np.array([[0.2, 1.0, 3.0], [-0.3, 0.4, 0.1], [0.17, -2.5, -3.1]])
    q = torch.tensor(euler_to_quat(abc))
    ab = quat_mul(q[0], q[1]).numpy()
    want = euler_to_matrix(abc[0]) @ euler_to_matrix(abc[1])
    np.testing.assert_allclose(quat_to_matrix(ab), want, atol=1e-12)
    boxes = torch.tensor([[10.0, 20.0, 50.0, 40.0], [100.0, 5.0, 120.0, 30.0],
                          [0.0, 0.0, 30.0, 90.0]], dtype=torch.float64)
    fx, fy, cx, cy = 100.0, 110.0, 60.0, 40.0
    bw = torch.stack([((boxes[:, 0] + boxes[:, 2]) / 2 - cx) / fx,
                      ((boxes[:, 1] + boxes[:, 3]) / 2 - cy) / fy,
                      (boxes[:, 2] - boxes[:, 0]) / fx, (boxes[:, 3] - boxes[:, 1]) / fy], -1)
    t = torch.tensor([[1.0, 2.0, 10.0], [-3.0, 0.5, 40.0], [0.2, 8.0, 5.0]], dtype=torch.float64)
    for frame in ("allocentric", "egocentric"):
        cfg = DetectorConfig(rotation_frame=frame)
        back = decode_rotation(encode_rotation(q, bw, cfg), bw, cfg)
        np.testing.assert_allclose(quat_to_matrix(back.numpy()), quat_to_matrix(q.numpy()),
                                   atol=1e-9)
    for param in ("ray_logz", "direct"):
        cfg = DetectorConfig(trans_param=param)
        np.testing.assert_allclose(decode_translation(encode_translation(t, bw, cfg), bw, cfg),
                                   t, rtol=1e-9)
    # the allocentric frame of a car straight ahead of the camera is its egocentric one
    centre = torch.zeros((1, 4), dtype=torch.float64)
    centre[:, 2:] = 0.1
    allo = encode_rotation(q[:1], centre, DetectorConfig())
    np.testing.assert_allclose(quat_to_matrix(allo.numpy()), quat_to_matrix(q[:1].numpy()),
                               atol=1e-12)


def test_uncertainty_weights_positive_finite_and_fixed():
    uw = UncertaintyWeights()
    np.testing.assert_allclose(uw.weights().numpy(), [1.0, 8.0, 2.0], rtol=1e-6)
    L = torch.tensor([2.0, 0.5, 1.0])
    np.testing.assert_allclose(float(uw(L).detach()), float((uw.weights() * L).sum()
                                                    - torch.log(uw.weights()).sum()), rtol=1e-6)
    opt = torch.optim.Adam(uw.parameters(), lr=0.5)
    for k in range(200):  # zero, tiny and huge losses push s far both ways
        losses = torch.tensor([0.0, 1e-8, 1e8]) if k % 2 else torch.tensor([1e6, 0.0, 1e-3])
        opt.zero_grad()
        uw(losses).backward()
        opt.step()
        w = uw.weights()
        assert torch.all(w > 0) and torch.all(torch.isfinite(w))
        assert torch.isfinite(uw(losses))
    fixed = UncertaintyWeights(learn=False)
    assert not list(fixed.parameters())
    np.testing.assert_allclose(float(fixed(L)), 2.0 + 8 * 0.5 + 2 * 1.0, rtol=1e-6)
    with pytest.raises(ValueError):
        UncertaintyWeights((1.0, 0.0, 2.0))


def test_loss_falls_when_overfitting():
    rng = np.random.default_rng(0)
    K = Intrinsics(100.0, 100.0, 64.0, 32.0, 128, 64)
    data = [_targets(*_scene(rng), K) for _ in range(2)]
    images = torch.stack([d[0] for d in data])
    targets = [d[1] for d in data]
    torch.manual_seed(0)
    cfg = TINY
    mod = TrainModule(DualHeadsDetector(cfg), DetectorLoss(cfg))
    opt = torch.optim.Adam(mod.parameters(), lr=3e-3)
    first = None
    for step in range(60):
        res = mod(images, targets, torch.Generator().manual_seed(step))
        opt.zero_grad()
        res.total.backward()
        opt.step()
        if first is None:
            first = res.parts
    last = mod(images, targets, torch.Generator().manual_seed(0), jitter=False).parts
    assert last["loss"] < 0.5 * first["loss"]
    for k in ("heatmap", "mask", "rot", "trans"):
        assert last[k] < first[k], k
    # no cars at all: a finite loss that still reaches every parameter
    empty = Targets(torch.zeros((0, 4)), torch.zeros(0, dtype=torch.long), torch.zeros((0, 4)),
                    torch.zeros((0, 3)), torch.zeros((0, 64, 128), dtype=torch.bool),
                    torch.zeros((64, 128), dtype=torch.bool), targets[0].K)
    res = mod(images[:1], [empty], torch.Generator())
    opt.zero_grad()
    res.total.backward()
    assert math.isfinite(res.parts["loss"])
    assert all(p.grad is not None for p in mod.parameters())


def test_soft_sub_class_labels():
    """Soft labels from the similarity matrix: each used row a distribution over the used
    models, most mass on the true one, the rest by similarity; one-hot soft labels give the
    plain cross entropy, and soft ones another loss."""
    from nmr6d.similarity import soft_labels

    rng = np.random.default_rng(1)
    sim = rng.uniform(0.6, 0.95, (79, 79))
    sim = (sim + sim.T) / 2
    np.fill_diagonal(sim, 1.0)
    used = [3, 7, 11, 40]
    Q = soft_labels(sim, used, 0.02)
    np.testing.assert_allclose(Q[used].sum(1), 1.0)
    assert np.all(Q[used][:, [i for i in range(79) if i not in used]] == 0)
    assert all(Q[i].argmax() == i for i in used)
    j = max((k for k in used if k != 3), key=lambda k: sim[3, k])  # most similar to 3
    assert Q[3, j] == max(Q[3, k] for k in used if k != 3) and Q[3, j] > 0
    np.testing.assert_array_equal(Q[5], np.eye(79)[5])  # an unused row stays one-hot
    with pytest.raises(ValueError):
        soft_labels(sim, used, 0.0)
    from nmr6d.train import TrainConfig, train

    with pytest.raises(ValueError, match="soft_labels"):  # before any data is read
        train(TrainConfig(data="/nonexistent", out="/nonexistent/ckpt", soft_labels=-1.0))
    rng = np.random.default_rng(0)
    K = Intrinsics(100.0, 100.0, 64.0, 32.0, 128, 64)
    images, targets = _targets(*_scene(rng), K)
    Qs = soft_labels(sim, used + targets.model_ids.tolist(), 0.2)
    parts = {}
    for name, Qm in (("hard", None), ("onehot", torch.eye(79)),
                     ("soft", torch.from_numpy(Qs).float())):
        torch.manual_seed(0)
        net = DualHeadsDetector(TINY)
        with torch.no_grad():  # confident logits (an untrained head's are nearly uniform)
            net.roi_heads.cls.bias.copy_(torch.linspace(-4.0, 4.0, 79))
        mod = TrainModule(net, DetectorLoss(TINY, shape_targets=Qm))
        parts[name] = mod(images[None], [targets], torch.Generator().manual_seed(0),
                          jitter=False).parts
    assert parts["onehot"]["shape"] == pytest.approx(parts["hard"]["shape"], rel=1e-6)
    assert abs(parts["soft"]["shape"] - parts["hard"]["shape"]) > 0.05


def test_paste_mask_and_rle():
    m = torch.zeros((28, 28))
    m[:, 14:] = 1.0
    win, (u0, v0) = paste_mask(m, (10.0, 5.0, 30.0, 15.0), 64, 32)
    assert (u0, v0) == (10, 5) and win.shape == (10, 20)
    assert win[:, 11:].all() and not win[:, :9].any()
    for mask in (win.numpy(), np.ones((3, 4), bool), np.zeros((2, 2), bool)):
        np.testing.assert_array_equal(rle_decode(rle_encode(mask), *mask.shape), mask)
    with pytest.raises(ValueError):
        rle_decode([1, 2], 2, 2)


def test_label_euler_branch():
    abc = np.array([0.17, 2.8, -3.1])
    back = quat_to_label_euler(euler_to_quat(abc))
    assert abs(back[0]) <= math.pi / 2
    np.testing.assert_allclose(euler_to_matrix(back), euler_to_matrix(abc), atol=1e-9)


# --------------------------------------------------------------------------------------------
# training, checkpoints, DDP
# --------------------------------------------------------------------------------------------


def test_train_logs_weights(trained):
    ck = load_checkpoint(trained)
    assert ck["step"] == 4 and ck["epoch"] == 2
    rows = (trained / "weights.csv").read_text().splitlines()
    assert rows[0].startswith("step,epoch,lr") and len(rows) == 1 + 4
    assert (trained / "weights.png").stat().st_size > 0
    img = cv2.imread(str(trained / "weights.png"))
    assert img is not None and img.shape[2] == 3
    w = [ck["history"][i]["w_rot"] for i in range(4)]
    assert w[0] != w[-1] and all(v > 0 for v in w)


def test_same_seed_same_weights_and_resume(folder, trained, tmp_path):
    # same seed, same weights
    again = tmp_path / "again"
    train(_cfg(folder, again, epochs=2))
    a, b = _params(trained), _params(again)
    assert all(torch.equal(a[k], b[k]) for k in a)
    # interrupted after 3 of 4 steps, then resumed: the same weights
    part = tmp_path / "part"
    train(_cfg(folder, part, epochs=2, stop_after=3))
    assert load_checkpoint(part)["step"] == 3
    res = train(_cfg(folder, part, epochs=2))
    assert res["steps_run"] == 1
    c = _params(part)
    assert all(torch.equal(a[k], c[k]) for k in a)
    assert len(load_checkpoint(part)["history"]) == 4
    # a changed setting refuses to resume, the schedule included, naming what differs
    with pytest.raises(ValueError, match="cannot resume"):
        train(_cfg(folder, part, epochs=2, seed=4))
    for kw, name in ((dict(epochs=3), "epochs 2 -> 3"), (dict(epochs=2, lr=2e-3), "lr"),
                     (dict(epochs=2, max_steps=3), "max_steps None -> 3"),
                     (dict(epochs=2, input_scale=0.5), "input scale")):
        with pytest.raises(ValueError, match=f"cannot resume.*{name}"):
            train(_cfg(folder, part, **kw))


def test_max_steps_shortens_the_schedule(folder, tmp_path):
    out = tmp_path / "short"
    cfg = _cfg(folder, out, epochs=2, max_steps=3, warmup=1)  # 4 steps in 2 epochs, cut to 3
    train(cfg)
    lrs = [r["lr"] for r in load_checkpoint(out)["history"]]
    assert lrs == [_lr_at(k, 3, cfg) for k in range(3)]  # the cosine over 3 steps, not 4
    assert lrs[2] == pytest.approx(1e-3 * (0.02 + 0.98 * 0.5))


def test_val_split_scored_and_predicted(folder, tmp_path):
    out = tmp_path / "val"
    res = train(_cfg(folder, out, epochs=1, batch_size=1, val_fraction=0.25, input_scale=0.5,
                     crop_top=0.1))
    val = json.loads((out / "val_metrics.json").read_text())
    assert val == res["val"] and val["images"] == 1
    assert set(val) >= {"box_recall", "median_mask_iou", "median_rot_err_deg", "a3dp_rel"}
    held = json.loads((out / "val_ids.json").read_text())
    assert held == load_kaggle(folder).split(0.25, 3)[1].image_ids
    cfg = load_detector(out).cfg  # the input options travel with the checkpoint
    assert (cfg.input_scale, cfg.crop_top_frac) == (0.5, 0.1)
    pred = tmp_path / "pv"
    assert cli_main(["predict", "--data", str(folder), "--ckpt", str(out), "--out", str(pred),
                     "--split", "val", "--score-threshold", "0", "--no-progress"]) == 0
    assert sorted(read_detections(pred / "detections.json")) == sorted(held)


def test_checkpoint_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope" / "last.pt"
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        load_checkpoint(missing)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage, not a zip nor a pickle" * 10)
    with pytest.raises(CheckpointError, match=re.escape(str(bad))):
        load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"some": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match=re.escape(str(other))):
        load_detector(other)
    truncated = tmp_path / "trunc.pt"
    torch.save({"format": "nmr6d-detector"}, truncated)
    raw = truncated.read_bytes()
    truncated.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match=re.escape(str(truncated))):
        load_checkpoint(truncated)


def test_ddp_two_processes_average_gradients(folder, tmp_path):
    out = tmp_path / "ddp"
    res = train(_cfg(folder, out, batch_size=1, world_size=2, threads=1, dump_rank_weights=True))
    assert res["steps"] == 2
    r0 = torch.load(out / "rank0_params.pt")
    r1 = torch.load(out / "rank1_params.pt")
    assert r0.keys() == r1.keys()
    assert all(torch.equal(r0[k], r1[k]) for k in r0)
    torch.manual_seed(3)
    init = dict(TrainModule(DualHeadsDetector(DetectorConfig.tiny()),
                            DetectorLoss(DetectorConfig.tiny())).named_parameters())
    assert not torch.equal(init["model.center.2.weight"], r0["model.center.2.weight"])
    assert load_checkpoint(out)["step"] == 2


# --------------------------------------------------------------------------------------------
# prediction
# --------------------------------------------------------------------------------------------


def test_cli_register():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    register_train(sub)
    register_predict(sub)
    a = parser.parse_args(["train", "--data", "d", "--out", "o", "--epochs", "2", "--seed", "5"])
    assert a.func is not None and a.epochs == 2 and a.seed == 5


def test_predict_writes_csv_and_detections(folder, trained, tmp_path):
    parser = argparse.ArgumentParser()
    register_predict(parser.add_subparsers(dest="command"))
    out = tmp_path / "pred"
    args = parser.parse_args(["predict", "--data", str(folder), "--ckpt", str(trained), "--out",
                              str(out), "--score-threshold", "0.0", "--no-progress"])
    assert args.func(args) == 0
    table = formats.read_submission_csv(out / "submission.csv")
    ids = sorted(p.stem for p in (folder / "train_images").iterdir())
    assert sorted(table) == ids
    dets = read_detections(out / "detections.json")
    assert sorted(dets) == ids
    n_csv = sum(len(v) for v in table.values())
    assert n_csv == sum(len(v.detections) for v in dets.values()) > 0
    first = dets[ids[0]]
    for rec, car in zip(first.detections, table[ids[0]], strict=True):
        np.testing.assert_allclose(rec.pose, car.pose)
        assert car.score == pytest.approx(rec.score)
        u, v = rec.mask_origin
        h, w = rec.mask_window.shape
        assert u >= 0 and v >= 0 and u + w <= first.width and v + h <= first.height
    # zero-copy hand-over of a batch of detections to Warp
    batch = DetectionBatch.from_records([dets[i] for i in ids])
    wa = detections_to_warp(batch)
    assert wa["t"].ptr == batch.t.data_ptr() and wa["t"].shape == (len(batch),)
    assert wa["masks"].ptr == batch.masks.data_ptr()
    assert wa["masks"].shape == (len(batch), first.height, first.width)
    assert wa["quats"].ptr == batch.quats.data_ptr() and wa["boxes"].ptr == batch.boxes.data_ptr()
    batch.t[0, 2] = 123.0
    assert wa["t"].numpy()[0, 2] == np.float32(123.0)
