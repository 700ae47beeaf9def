"""The detector prepared for inference (nmr6d.detector.inference, and the bit-equal shortcuts
of nmr6d.detector.network): the same detections as the trained model, to the stated float
rounding, on the shipped detector."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from nmr6d import synth
from nmr6d.checkpoint import load_detector
from nmr6d.data import load_kaggle
from nmr6d.demo import DEMO_CHECKPOINT, DEMO_SCALE
from nmr6d.detector import DetectorConfig, DualHeadsDetector, rois_from_boxes
from nmr6d.detector.inference import INFERENCE_TOLERANCES, fold_batch_norms, inference_model
from nmr6d.detector.network import BasicBlock, _add_upsampled
from nmr6d.predict import _cached_detector, predict_image
from nmr6d.resolution import image_intrinsics

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    data = synth.generate_dataset(tmp_path_factory.mktemp("inf") / "d", 3, 5151, DEMO_SCALE,
                                  progress=False)
    ds = load_kaggle(data)
    out = []
    for iid in ds.image_ids:
        img = ds.load_image(iid)
        out.append((img, image_intrinsics(ds, (img.shape[1], img.shape[0]),
                                          ds.image_path(iid))))
    return out


def _predict(model, images):
    # the checkpoint records network px per full-resolution px 0.25: these images are at it
    return [predict_image(model, img, K, None, 0.25 / DEMO_SCALE) for img, K in images]


def test_inference_model_keeps_the_detections(images):
    plain = load_detector(DEMO_CHECKPOINT)
    ref = _predict(plain, images)
    assert sum(len(r.detections) for r in ref) >= 5  # something to compare
    same = _predict(inference_model(plain, fold_bn=False, channels_last=False), images)
    fast = _predict(inference_model(plain), images)
    tol = INFERENCE_TOLERANCES
    for r, s, f in zip(ref, same, fast, strict=True):
        assert len(r.detections) == len(s.detections) == len(f.detections)
        for a, b, c in zip(r.detections, s.detections, f.detections, strict=True):
            # without folding / channels-last: bit-equal (the copy, inference_mode)
            assert a.box == b.box and a.score == b.score and np.array_equal(a.pose, b.pose)
            assert np.array_equal(a.mask_probs, b.mask_probs)
            # folded and channels-last: float rounding only
            W, H = r.width, r.height
            flips = np.count_nonzero(a.full_mask(W, H) != c.full_mask(W, H))
            assert flips <= tol["mask_pixels"]
            assert a.model_id == c.model_id
            assert [m for m, _ in a.top_models] == [m for m, _ in c.top_models]
            assert np.abs(np.subtract(a.box, c.box)).max() <= tol["box"]
            assert abs(a.score - c.score) <= tol["score"]
            assert abs(a.class_prob - c.class_prob) <= tol["class_prob"]
            assert np.abs(a.quat - c.quat).max() <= tol["quat"]
            assert np.abs(a.pose - c.pose).max() <= tol["pose"]
            qa, qc = (np.rint(np.asarray(d.mask_probs, np.float64) * 255) for d in (a, c))
            assert np.abs(qa - qc).max() <= tol["mask_probs_u8"]


def test_fold_batch_norms():
    torch.manual_seed(0)
    m = DualHeadsDetector(DetectorConfig.tiny(crop_top_frac=0.0))
    for mod in m.modules():  # non-trivial running statistics and affine parameters
        if isinstance(mod, nn.BatchNorm2d):
            with torch.no_grad():
                mod.running_mean.uniform_(-1, 1)
                mod.running_var.uniform_(0.5, 2)
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.uniform_(-0.5, 0.5)
    with pytest.raises(ValueError, match="eval mode"):
        fold_batch_norms(m)
    m.eval()
    before = {k: v.clone() for k, v in m.state_dict().items()}
    x = torch.rand(2, 3, 64, 96) * 255
    with torch.no_grad():
        ref = m(x)
        fast = inference_model(m)
        out = fast(x)
    assert not any(isinstance(mod, nn.BatchNorm2d) for mod in fast.modules())
    assert all(torch.equal(before[k], v) for k, v in m.state_dict().items())  # a copy
    for a, b in ((ref.heatmap, out.heatmap), (ref.size, out.size), (ref.p2, out.p2),
                 (ref.c1, out.c1)):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4)
    assert out.p2.is_contiguous(memory_format=torch.channels_last)
    blk = BasicBlock(8, 16, 2).eval()  # the strided shortcut's conv and BN too
    blk.short[1].running_mean.fill_(0.3)
    with torch.no_grad():
        y = torch.randn(1, 8, 12, 12)
        want = blk(y)
        fold_batch_norms(blk)
        assert isinstance(blk.short[1], nn.Identity)
        assert torch.allclose(blk(y), want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("fine_hw,coarse_hw", [((8, 12), (4, 6)), ((7, 12), (4, 6))])
def test_add_upsampled_equals_interpolate(fine_hw, coarse_hw):
    g = torch.Generator().manual_seed(1)
    fine = torch.randn(2, 3, *fine_hw, generator=g)
    coarse = torch.randn(2, 3, *coarse_hw, generator=g)
    want = fine + F.interpolate(coarse, size=fine_hw, mode="nearest")
    for fmt in (torch.contiguous_format, torch.channels_last):
        f = fine.contiguous(memory_format=fmt)
        with torch.no_grad():
            assert torch.equal(_add_upsampled(f.clone(), coarse.contiguous(memory_format=fmt)),
                               want)
    f = fine.clone().requires_grad_(True)
    out = _add_upsampled(f, coarse)  # with autograd: out of place
    assert torch.equal(out, want) and torch.equal(f.detach(), fine)


def test_mask_logits_equal_the_heads_forward():
    torch.manual_seed(2)
    m = DualHeadsDetector(DetectorConfig.tiny(crop_top_frac=0.0)).eval()
    with torch.no_grad():
        d = m(torch.rand(1, 3, 64, 96) * 255)
        rois = rois_from_boxes([torch.tensor([[3.0, 4.0, 40.0, 30.0], [50.0, 10.0, 90.0, 60.0]])])
        K = torch.tensor([[80.0, 80.0, 48.0, 32.0]]).expand(2, 4)
        assert torch.equal(m.roi_heads.mask_logits(d, rois), m.roi_heads(d, rois, K).mask_logits)


def test_predict_loads_the_inference_model():
    m = _cached_detector(str(DEMO_CHECKPOINT), "test")
    assert not any(isinstance(mod, nn.BatchNorm2d) for mod in m.modules())
    assert m.input_memory_format == torch.channels_last
