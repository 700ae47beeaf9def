"""The trained detector prepared for inference: batch norms folded into their convolutions and
the weights in the channels-last memory format (:func:`inference_model`).

Both change only the order of float operations, not the maps: the folded convolution computes
``bn(conv(x))`` as one convolution with scaled weights and a bias, and channels-last runs the
same convolutions on NHWC data (oneDNN's kernels without the NCHW <-> blocked reorders around
each call). The detections move by float rounding only; what that is, measured on the shipped
detector, is stated and tested in tests/test_detector_inference.py
(:data:`INFERENCE_TOLERANCES`), and ``experiments/bench_predict.py`` times it.
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .network import BasicBlock, DualHeadsDetector

# The largest change of predict's outputs (data-image px, [0, 1] scores and probabilities,
# quaternion components, radians / metres, u8 mask-probability steps, pasted mask pixels per
# car) that inference_model may bring, held by tests/test_detector_inference.py on the shipped
# detector. Measured on 40 synthetic images (experiments/results/bench_predict.md): boxes
# 2e-4 px, scores 3e-7, poses 8e-5, mask probabilities 1 step in 255, every pasted mask the
# same pixels (one of 248 in a window one pixel wider: its box edge moved 2e-4 px across a
# pixel boundary). The bounds are a few times those, far below what the refiner or the
# metrics resolve.
INFERENCE_TOLERANCES = {"box": 2e-3, "score": 5e-6, "class_prob": 5e-6, "quat": 1e-4,
                        "pose": 5e-4, "mask_probs_u8": 1, "mask_pixels": 2}


def _fold_sequential(seq: nn.Sequential) -> None:
    """Conv2d followed by BatchNorm2d inside ``seq``: the conv folded, the BN an Identity (the
    indices, and so the module names, stay)."""
    items = list(seq)
    for i in range(len(items) - 1):
        a, b = items[i], items[i + 1]
        if isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d):
            seq[i] = fuse_conv_bn_eval(a, b)
            seq[i + 1] = nn.Identity()


def fold_batch_norms(model: nn.Module) -> nn.Module:
    """Fold every eval-mode BatchNorm2d of the detector into the convolution before it, in
    place (the BasicBlocks' ``bn1`` / ``bn2`` and shortcut, the ``conv, bn, relu`` stems);
    returns ``model``. Only for inference: the folded model has no batch statistics left."""
    if model.training:
        raise ValueError("fold_batch_norms needs a model in eval mode (its running statistics)")
    for m in model.modules():
        if isinstance(m, BasicBlock):
            m.conv1, m.bn1 = fuse_conv_bn_eval(m.conv1, m.bn1), nn.Identity()
            m.conv2, m.bn2 = fuse_conv_bn_eval(m.conv2, m.bn2), nn.Identity()
        elif isinstance(m, nn.Sequential):
            _fold_sequential(m)
    left = [n for n, m in model.named_modules() if isinstance(m, nn.BatchNorm2d)]
    if left:
        raise ValueError(f"fold_batch_norms: batch norms left unfolded: {left}")
    return model


def inference_model(model: DualHeadsDetector, fold_bn: bool = True,
                    channels_last: bool = True) -> DualHeadsDetector:
    """A copy of a trained ``model`` for inference only (eval mode, no gradients): with
    ``fold_bn`` its batch norms folded into the convolutions (:func:`fold_batch_norms`), with
    ``channels_last`` its weights and its network input in the channels-last memory format.
    Detections equal the model's up to float rounding (:data:`INFERENCE_TOLERANCES`). The
    copy is for inference only (its batch norms are gone): train the original."""
    m = copy.deepcopy(model).eval()
    for p in m.parameters():
        p.requires_grad_(False)
    if fold_bn:
        fold_batch_norms(m)
    if channels_last:
        m = m.to(memory_format=torch.channels_last)
        m.input_memory_format = torch.channels_last
    return m


__all__ = ["INFERENCE_TOLERANCES", "fold_batch_norms", "inference_model"]
