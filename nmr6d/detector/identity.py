"""The identity head: the car's sub-class (model id) from a finer RoI than the 6-DoF head's.

The 6-DoF head's sub-class logits share its 14 x 14 RoI and its FC features with the rotation,
and their loss is weighted down by the Bayesian weighting as it stays high (docs/detector.md,
"Where the model identity is lost"). The identity head is a separate branch trained on its own
(:mod:`nmr6d.train.identity`) on a trained detector whose other weights stay frozen, so boxes,
masks, rotations, translations and sizes are bit for bit those of the detector it was trained
on. It sees, per RoI:

* ``p2`` (stride 4) and ``c1`` (stride 2) sampled at ``mask_size x mask_size`` (28 x 28: the
  stride-2 map's resolution over a quarter-scale car a few dozen pixels long),
* the mask head's logits (28 x 28, the same box frame: the silhouette is the shape cue),
* the 6-DoF head's FC features (what it knows of the rotation) and the world-unit box
  features (the box's size and place).

With :attr:`DetectorConfig.identity_head` set, :class:`~nmr6d.detector.network.RoIHeads`
returns the identity head's logits as ``cls_logits``.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import DetectorConfig
from .roi import roi_align


def identity_features(p2: torch.Tensor, c1: torch.Tensor, rois: torch.Tensor,
                      cfg: DetectorConfig, stride: int = 4) -> torch.Tensor:
    """The identity head's RoI features (K, fpn_channels + widths[0], M, M), M = mask_size, of
    ``rois`` (K, 5) (batch, u0, v0, u1, v1) network px."""
    M = cfg.mask_size
    return torch.cat([roi_align(p2, rois, M, 1.0 / stride, cfg.sampling_ratio),
                      roi_align(c1, rois, M, 2.0 / stride, cfg.sampling_ratio)], 1)


class IdentityHead(nn.Module):
    """RoI features + mask logits -> 3 convs (strides 2, 1, 2: M -> M / 4) -> FC, joined with
    the 6-DoF head's FC features and the box features -> FC -> ``num_classes`` logits."""

    def __init__(self, cfg: DetectorConfig) -> None:
        super().__init__()
        cin = cfg.fpn_channels + cfg.widths[0] + 1
        c = cfg.identity_channels
        self.conv = nn.Sequential(
            nn.Conv2d(cin, c, 3, 2, 1), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 3, 1, 1), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
            nn.Conv2d(c, 3 * c // 2, 3, 2, 1), nn.BatchNorm2d(3 * c // 2), nn.ReLU(inplace=True))
        side = (cfg.mask_size + 3) // 4
        fc = cfg.identity_fc
        self.fc1 = nn.Sequential(nn.Linear(3 * c // 2 * side * side, fc), nn.ReLU(inplace=True))
        self.fc2 = nn.Sequential(nn.Linear(fc + cfg.pose_fc + 6, fc), nn.ReLU(inplace=True),
                                 nn.Dropout(cfg.identity_dropout), nn.Linear(fc, cfg.num_classes))

    def forward(self, feats: torch.Tensor, mask_logits: torch.Tensor, pose_h: torch.Tensor,
                box_feats: torch.Tensor) -> torch.Tensor:
        """feats (K, C, M, M) (:func:`identity_features`), mask_logits (K, M, M), pose_h (K,
        pose_fc), box_feats (K, 6) -> logits (K, num_classes)."""
        x = torch.cat([feats, mask_logits[:, None].to(feats.dtype)], 1)
        z = self.fc1(self.conv(x).flatten(1))
        return self.fc2(torch.cat([z, pose_h.to(z.dtype), box_feats.to(z.dtype)], 1))
