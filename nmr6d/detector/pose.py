"""Rotation and translation parameterisations (torch): quaternions (w, x, y, z), the allocentric
ray rotation, the box in world units, and the encode / decode of the rotation and of t = (x, y,
z) metres in the OpenCV camera frame.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import DIMS_PRIOR, DetectorConfig


def quat_mul(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Hamilton product of (..., 4) quaternions (w, x, y, z): R(p q) = R(p) R(q)."""
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack([pw * qw - px * qx - py * qy - pz * qz,
                        pw * qx + px * qw + py * qz - pz * qy,
                        pw * qy - px * qz + py * qw + pz * qx,
                        pw * qz + px * qy - py * qx + pz * qw], -1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (the inverse of a unit quaternion), (..., 4)."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def canonical_quat(q: torch.Tensor) -> torch.Tensor:
    """Normalise (..., 4) quaternions and flip them to w >= 0."""
    q = F.normalize(q, dim=-1)
    return torch.where(q[..., :1] < 0, -q, q)


def ray_quat(uv_world: torch.Tensor) -> torch.Tensor:
    """Quaternion (..., 4) of R_ray: the smallest rotation taking the optical axis (0, 0, 1) to
    the ray (u', v', 1) through the normalised image point ``uv_world`` (..., 2) =
    ((u - cx) / fx, (v - cy) / fy)."""
    d = F.normalize(torch.cat([uv_world, torch.ones_like(uv_world[..., :1])], -1), dim=-1)
    q = torch.stack([1.0 + d[..., 2], -d[..., 1], d[..., 0], torch.zeros_like(d[..., 0])], -1)
    return F.normalize(q, dim=-1)


def box_world(boxes: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Boxes (n, 4) px and per-box intrinsics (n, 4) = (fx, fy, cx, cy) px -> (n, 4) world units
    ``((u - cx) / fx, (v - cy) / fy, w / fx, h / fy)`` with (u, v) the box centre."""
    fx, fy, cx, cy = K.unbind(-1)
    u = 0.5 * (boxes[:, 0] + boxes[:, 2])
    v = 0.5 * (boxes[:, 1] + boxes[:, 3])
    w = (boxes[:, 2] - boxes[:, 0]).clamp_min(1e-3)
    h = (boxes[:, 3] - boxes[:, 1]).clamp_min(1e-3)
    return torch.stack([(u - cx) / fx, (v - cy) / fy, w / fx, h / fy], -1)


def box_features(bw: torch.Tensor) -> torch.Tensor:
    """The box input of the translation head: (n, 6) = world-unit box (n, 4) and the logs of its
    width and height (shifted to about unit range)."""
    return torch.cat([bw, 0.25 * torch.log(bw[:, 2:4]) + 1.0], -1)


def encode_dims(dims: torch.Tensor) -> torch.Tensor:
    """Car size (n, 3) metres (width x, height y, length z) -> the dimensions head's target
    log(dims / DIMS_PRIOR) (n, 3)."""
    prior = torch.tensor(DIMS_PRIOR, dtype=dims.dtype, device=dims.device)
    return torch.log(dims.clamp_min(1e-3) / prior)


def decode_dims(log_dims: torch.Tensor) -> torch.Tensor:
    """The dimensions head's output (n, 3) -> car size (n, 3) metres (the inverse of
    :func:`encode_dims`; the log ratio clamped to +- 1.5, sizes within e^1.5 of the prior)."""
    prior = torch.tensor(DIMS_PRIOR, dtype=log_dims.dtype, device=log_dims.device)
    return prior * torch.exp(log_dims.clamp(-1.5, 1.5))


def encode_translation(t: torch.Tensor, bw: torch.Tensor, cfg: DetectorConfig) -> torch.Tensor:
    """Translation (n, 3) metres, camera frame -> regression target (n, 3) (module docs)."""
    if cfg.trans_param == "direct":
        return t / 10.0
    z = t[:, 2].clamp_min(1e-3)
    return torch.stack([(t[:, 0] / z - bw[:, 0]) / bw[:, 2], (t[:, 1] / z - bw[:, 1]) / bw[:, 3],
                        torch.log(z) - torch.log(cfg.prior_height / bw[:, 3])], -1)


def decode_translation(p: torch.Tensor, bw: torch.Tensor, cfg: DetectorConfig) -> torch.Tensor:
    """Inverse of :func:`encode_translation`: (n, 3) parameters -> t (n, 3) metres."""
    if cfg.trans_param == "direct":
        return p * 10.0
    z = torch.exp(p[:, 2].clamp(-6.0, 6.0)) * cfg.prior_height / bw[:, 3]
    return torch.stack([z * (bw[:, 0] + p[:, 0] * bw[:, 2]), z * (bw[:, 1] + p[:, 1] * bw[:, 3]),
                        z], -1)


def encode_rotation(q_ego: torch.Tensor, bw: torch.Tensor, cfg: DetectorConfig) -> torch.Tensor:
    """Camera-frame (egocentric) unit quaternions (n, 4) -> the head's target frame."""
    if cfg.rotation_frame == "egocentric":
        return canonical_quat(q_ego)
    return canonical_quat(quat_mul(quat_conj(ray_quat(bw[:, :2])), q_ego))


def decode_rotation(q: torch.Tensor, bw: torch.Tensor, cfg: DetectorConfig) -> torch.Tensor:
    """The head's quaternions (n, 4) -> camera-frame unit quaternions (n, 4), w >= 0."""
    q = F.normalize(q, dim=-1)
    if cfg.rotation_frame == "egocentric":
        return canonical_quat(q)
    return canonical_quat(quat_mul(ray_quat(bw[:, :2]), q))
