"""Pose distances of the two metrics: A3DP-Abs (metres, degrees of 2 acos |q_p . q_g|, with
the official evaluator's quaternion formula and float32 cast as options) and A3DP-Rel
(relative translation, the angle of q_p^-1 q_g).

Poses are ``a b c x y z``: radians with R = Rz(c) Ry(b) Rx(a), metres, OpenCV camera frame.
"""

from __future__ import annotations

import numpy as np

from nmr6d.geometry import euler_to_quat
from nmr6d.metrics.simmat import check_sim_mat


def _official_quats(abc: np.ndarray) -> np.ndarray:
    """The official ``euler_angles_to_quaternions`` (w, x, y, z), in abc's dtype, not unit."""
    roll, pitch, yaw = abc[..., 0], abc[..., 1], abc[..., 2]
    cy, sy = np.cos(yaw * 0.5), np.sin(yaw * 0.5)
    cr, sr = np.cos(roll * 0.5), np.sin(roll * 0.5)
    cp, sp = np.cos(pitch * 0.5), np.sin(pitch * 0.5)
    q = np.zeros(abc.shape[:-1] + (4,))  # float64, as np.zeros in the official code
    q[..., 0] = cy * cr * cp + sy * sr * sp
    q[..., 1] = cy * sr * cp - sy * cr * sp
    q[..., 2] = cy * cr * sp + sy * sr * cp
    q[..., 3] = sy * cr * cp - cy * sr * sp
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def abs_rot_from_quats(qp: np.ndarray, qg: np.ndarray, official_acos: bool) -> np.ndarray:
    """(..., P, 4), (..., G, 4) unit quaternions -> (..., P, G) degrees."""
    if official_acos:
        d = qp[..., :, None, :] - qg[..., None, :, :]
        arg = np.abs(1.0 - np.sum(np.square(d), axis=-1) / 2.0)
        with np.errstate(invalid="ignore"):
            return 2.0 * np.arccos(arg) * 180.0 / np.pi
    arg = np.abs(np.einsum("...pk,...gk->...pg", qp, qg))
    return np.degrees(2.0 * np.arccos(np.minimum(arg, 1.0)))


def abs_quats(abc: np.ndarray, official_acos: bool, official_float32: bool) -> np.ndarray:
    abc = np.asarray(abc, dtype=np.float32 if official_float32 else np.float64)
    if official_acos or official_float32:
        return _official_quats(abc)
    return euler_to_quat(abc)


def abs_rotation_distance(abc_pred: np.ndarray, abc_gt: np.ndarray, *, official_acos: bool = False,
                          official_float32: bool = False) -> np.ndarray:
    """A3DP-Abs rotation distance ``2 acos(|q_p . q_g|)`` in degrees, (P, 3) x (G, 3) -> (P, G).

    Angles are ``a b c`` in radians. By default the acos argument is clipped to 1, so identical
    rotations give 0. ``official_acos=True``: the official formula ``|1 - |q_p - q_g|^2 / 2|``
    with no clip (NaN when rounding pushes it past 1). ``official_float32=True``: cast the angles
    to float32 first, as the official code does (implies the official quaternion formula).
    """
    qp = abs_quats(np.reshape(abc_pred, (-1, 3)), official_acos, official_float32)
    qg = abs_quats(np.reshape(abc_gt, (-1, 3)), official_acos, official_float32)
    return abs_rot_from_quats(qp, qg, official_acos)


def abs_pair_distances(pred_ids: np.ndarray, pred_poses: np.ndarray, gt_ids: np.ndarray,
                       gt_poses: np.ndarray, sim_mat: np.ndarray, *, official_acos: bool = False,
                       official_float32: bool = False
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A3DP-Abs distances of every prediction to every ground truth of one image.

    Args:
        pred_ids, gt_ids: (P,), (G,) car model ids 0..78.
        pred_poses, gt_poses: (P, 6), (G, 6) poses ``a b c x y z`` (radians, metres).
        sim_mat: (79, 79) shape similarity, ``sim_mat[pred_id, gt_id]``.

    Returns:
        (shape similarity, translation distance in metres, rotation distance in degrees),
        each (P, G).
    """
    sim_mat = check_sim_mat(sim_mat)
    pid = np.asarray(pred_ids, dtype=np.int64).reshape(-1)
    gid = np.asarray(gt_ids, dtype=np.int64).reshape(-1)
    dtype = np.float32 if official_float32 else np.float64
    pp = np.asarray(pred_poses, dtype=dtype).reshape(-1, 6)
    gp = np.asarray(gt_poses, dtype=dtype).reshape(-1, 6)
    shape = sim_mat[pid[:, None], gid[None, :]]
    trans = np.linalg.norm(pp[:, None, 3:] - gp[None, :, 3:], axis=-1)
    rot = abs_rotation_distance(pp[:, :3], gp[:, :3], official_acos=official_acos,
                                official_float32=official_float32)
    return shape, trans, rot


def rel_pair_distances(pred_poses: np.ndarray, gt_poses: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """A3DP-Rel distances, (P, 6) x (G, 6) poses -> ((P, G) relative translation, (P, G) deg).

    Relative translation ``|t_p - t_g| / |t_g|`` (inf when ``|t_g| = 0``); rotation the angle of
    q_p^-1 q_g: ``2 acos(clip(w, -1, 1))`` in degrees, folded to ``360 - angle`` above 180.
    """
    pp = np.asarray(pred_poses, dtype=np.float64).reshape(-1, 6)
    gp = np.asarray(gt_poses, dtype=np.float64).reshape(-1, 6)
    return rel_trans(pp[:, None, 3:], gp[None, :, 3:]), rel_rot(
        euler_to_quat(pp[:, :3])[:, None, :], euler_to_quat(gp[:, :3])[None, :, :])


def rel_trans(tp: np.ndarray, tg: np.ndarray) -> np.ndarray:
    d = tp - tg
    diff1 = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2)
    diff0 = np.sqrt(tg[..., 0] ** 2 + tg[..., 1] ** 2 + tg[..., 2] ** 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = diff1 / diff0
    return np.where(np.isnan(out), np.inf, out)


def rel_rot(qp: np.ndarray, qg: np.ndarray) -> np.ndarray:
    # w of conj(q_p) * q_g is the 4-vector dot product of the unit quaternions
    w = np.clip(np.sum(qp * qg, axis=-1), -1.0, 1.0)
    ang = np.arccos(w) * 360.0 / np.pi
    return np.where(ang > 180.0, 360.0 - ang, ang)
