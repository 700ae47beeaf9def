"""Geometry conventions of docs/conventions.md: Euler angles, quaternions, intrinsics, frames."""

from __future__ import annotations

import numpy as np
import pytest

from nmr6d import geometry as g
from nmr6d.corpus import generate_model
from nmr6d.render import MeshBatch, ViewSet, hard_rasterize


def test_euler_closed_forms():
    a, b, c = 0.3, -0.7, 2.9
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    np.testing.assert_allclose(g.euler_to_matrix([a, b, c]), rz @ ry @ rx, atol=1e-15)
    # "extrinsic x then y then z": rotating a vector by Rx first
    v = np.array([0.2, -0.4, 1.0])
    np.testing.assert_allclose(g.euler_to_matrix([a, b, c]) @ v, rz @ (ry @ (rx @ v)))
    # and it differs from the Rz Rx Ry composition some baselines use
    assert np.abs(g.euler_to_matrix([a, b, c]) - rz @ rx @ ry).max() > 0.05


def test_round_trips():
    rng = np.random.default_rng(0)
    abc = np.stack([rng.uniform(-np.pi, np.pi, 200), rng.uniform(-1.5, 1.5, 200),
                    rng.uniform(-np.pi, np.pi, 200)], 1)
    R = g.euler_to_matrix(abc)
    np.testing.assert_allclose(g.euler_to_matrix(g.matrix_to_euler(R)), R, atol=1e-12)
    q = g.matrix_to_quat(R)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(g.quat_to_matrix(q), R, atol=1e-12)
    np.testing.assert_allclose(g.euler_to_matrix(g.quat_to_euler(g.euler_to_quat(abc))), R,
                               atol=1e-12)


def test_quaternion_closed_form():
    # rotation by theta about z: q = (cos(theta/2), 0, 0, sin(theta/2))
    th = 0.8
    np.testing.assert_allclose(g.euler_to_quat([0.0, 0.0, th]),
                               [np.cos(th / 2), 0, 0, np.sin(th / 2)], atol=1e-15)
    # heading +pi and -pi are the same rotation
    np.testing.assert_allclose(g.euler_to_matrix([0.1, np.pi, 0.2]),
                               g.euler_to_matrix([0.1, -np.pi, 0.2]), atol=1e-12)


def test_so3_exp():
    w = np.array([0.3, -0.4, 1.2])
    th = np.linalg.norm(w)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    want = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
    np.testing.assert_allclose(g.so3_exp(w), want, atol=1e-14)
    np.testing.assert_allclose(g.so3_exp(np.zeros(3)), np.eye(3))
    assert g.rotation_angle_deg(g.so3_exp(w), np.eye(3)) == pytest.approx(np.degrees(th))


def test_intrinsics_scale_crop_roi():
    K = g.Intrinsics.kaggle()
    assert (K.width, K.height) == (3384, 2710)
    s = K.scaled(0.25)
    assert s.fx == pytest.approx(2304.5479 * 0.25) and s.cy == pytest.approx(1354.9849 * 0.25)
    assert (s.width, s.height) == (846, 678)
    c = g.Intrinsics.kaggle(crop_top=True)
    assert c.cy == pytest.approx(1354.9849 - 1480) and c.height == 1230
    assert g.Intrinsics.kaggle(0.25, crop_top=True).width == 846
    # a point projects to the same place in the image and in an ROI window around it
    P = np.array([[1.0, 2.0, 20.0]])
    uv, _ = g.project(P, K)
    box = (uv[0, 0] - 40, uv[0, 1] - 30, uv[0, 0] + 40, uv[0, 1] + 50)
    roi = K.roi(box, 64, 64)
    uv_r, _ = g.project(P, roi)
    np.testing.assert_allclose(uv_r[0], [(uv[0, 0] - box[0]) * 64 / 80,
                                         (uv[0, 1] - box[1]) * 64 / 80], atol=1e-9)
    # downscale maps u -> s u exactly (corner-origin pixel convention)
    np.testing.assert_allclose(g.project(P, s)[0], uv * 0.25, atol=1e-9)


def test_stored_frame_flip():
    v = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(g.stored_to_pose_frame(v), [[-1.0, -2.0, 3.0]])


def test_labelled_upright_car_renders_roof_up():
    """A car at a typical Kaggle pose (a ~ 0.15, c ~ pi) renders with its roof at the top."""
    m = generate_model(20)
    v = m.pose_vertices()
    R = g.euler_to_matrix([0.15, 0.3, np.pi])
    t = np.array([0.5, 1.5, 12.0])
    K = g.Intrinsics.kaggle(0.25)
    uv, _ = g.project(g.transform(v, R, t), K)
    roof = m.vertices[:, 1] < m.vertices[:, 1].min() + 0.05  # stored frame: roof at -y
    ground = m.vertices[:, 1] > m.vertices[:, 1].max() - 0.05  # wheel bottoms at +y
    assert uv[roof, 1].mean() < uv[ground, 1].mean() - 10  # image v grows downwards
    # and the hard silhouette is on the road side of the principal point (y > 0 below horizon)
    out = hard_rasterize(MeshBatch.pack([(v, m.faces)]), [R], [t], ViewSet([K]))
    rows = np.nonzero((out.instance[0] == 0).any(1))[0]
    assert rows.min() < uv[roof, 1].mean() + 3 and rows.max() > uv[ground, 1].mean() - 3
    # without the flip the same label renders upside down
    uv_bad, _ = g.project(g.transform(m.vertices, R, t), K)
    assert uv_bad[roof, 1].mean() > uv_bad[ground, 1].mean()


def test_pose_to_Rt_validates():
    with pytest.raises(ValueError, match="pose"):
        g.pose_to_Rt([0, 0, 0, 1, 2])
    with pytest.raises(ValueError, match="pose"):
        g.pose_to_Rt([0, 0, np.nan, 1, 2, 3])
    R, t = g.pose_to_Rt([0.1, 0.2, 0.3, 1, 2, 3])
    np.testing.assert_allclose(R, g.euler_to_matrix([0.1, 0.2, 0.3]))
    np.testing.assert_allclose(t, [1, 2, 3])


def test_project_depth_floor():
    # the one projection: u = fx X / Z + cx; znear (metres) turns points at Z <= znear into NaN
    K = g.Intrinsics(1000.0, 900.0, 320.0, 240.0, 640, 480)
    P = np.array([[1.0, -0.5, 10.0], [0.2, 0.1, 1e-3], [0.3, 0.2, 0.05], [0.1, 0.1, -2.0]])
    uv, z = g.project(P, K)
    np.testing.assert_array_equal(uv[0], [1000.0 * 1.0 / 10.0 + 320.0,
                                          900.0 * -0.5 / 10.0 + 240.0])
    np.testing.assert_array_equal(z, P[:, 2])
    assert not np.shares_memory(z, P)  # a copy
    for znear, front in ((1e-3, [True, False, True, False]), (0.1, [True, False, False, False])):
        uvf, zf = g.project(P, K, znear=znear)
        assert np.array_equal(np.isfinite(uvf[:, 0]), front) and np.array_equal(zf, z)
        np.testing.assert_array_equal(uvf[front], uv[front])
        assert np.isnan(uvf[~np.array(front)]).all()
