"""Quaternions, roll/pitch/yaw, poses, and the rover pose of the real NavCam label."""

import math

import numpy as np
import pytest

from conftest import NAVCAM_LABEL
from jtrav.deploy import frames as fr

LABEL = NAVCAM_LABEL


def rx(a):
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def ry(a):
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def rz(a):
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


@pytest.fixture
def quats():
    q = np.random.default_rng(0).normal(size=(5, 7, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def test_matrix_round_trip(quats):
    R = fr.quat_to_matrix(quats)
    assert R.shape == (5, 7, 3, 3)
    assert np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max() < 1e-12
    q = fr.matrix_to_quat(R)
    same = np.minimum(np.abs(q - quats).max(-1), np.abs(q + quats).max(-1))  # q and -q: one rotation
    assert same.max() < 1e-12 and (q[..., 0] >= 0).all()
    # the half-turns exercise every pivot of Shepperd's method
    for axis in np.eye(3):
        for angle in (math.pi, math.pi - 1e-9, 0.5):
            qa = np.r_[math.cos(angle / 2), math.sin(angle / 2) * axis]
            back = fr.matrix_to_quat(fr.quat_to_matrix(qa))
            assert min(np.abs(back - qa).max(), np.abs(back + qa).max()) < 1e-9


def test_matrix_is_sandwich_product(quats):
    v = np.random.default_rng(1).normal(size=(5, 7, 3))
    qv = np.concatenate([np.zeros((5, 7, 1)), v], -1)
    rotated = fr.quat_multiply(fr.quat_multiply(quats, qv), fr.quat_conjugate(quats))[..., 1:]
    assert np.abs(rotated - (fr.quat_to_matrix(quats) @ v[..., None])[..., 0]).max() < 1e-12


def test_multiply_is_matrix_product(quats):
    a, b = quats[0], quats[1]
    assert np.abs(fr.quat_to_matrix(fr.quat_multiply(a, b)) - fr.quat_to_matrix(a) @ fr.quat_to_matrix(b)).max() < 1e-12
    ident = fr.quat_multiply(a, fr.quat_conjugate(a))
    assert np.abs(ident - [1, 0, 0, 0]).max() < 1e-12


def test_euler_convention_and_round_trip():
    rng = np.random.default_rng(2)
    roll, pitch, yaw = rng.uniform(-3, 3, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(-3, 3, 50)
    R = fr.euler_to_matrix(roll, pitch, yaw)
    for i in range(50):
        assert np.abs(R[i] - rz(yaw[i]) @ ry(pitch[i]) @ rx(roll[i])).max() < 1e-12
    r2, p2, y2 = fr.quat_to_euler(fr.euler_to_quat(roll, pitch, yaw))
    assert np.abs(r2 - roll).max() < 1e-9 and np.abs(p2 - pitch).max() < 1e-9 and np.abs(y2 - yaw).max() < 1e-9
    # z down: positive pitch lifts the nose, positive yaw turns x toward y, positive roll drops the right side
    assert fr.euler_to_matrix(0, 0.1, 0)[:, 0][2] < 0
    assert fr.euler_to_matrix(0, 0, 0.1)[:, 0][1] > 0
    assert fr.euler_to_matrix(0.1, 0, 0)[:, 1][2] > 0
    g = fr.quat_to_euler(fr.euler_to_quat(0.3, math.pi / 2, 0.2))  # gimbal lock: roll set to 0
    assert abs(g[1] - math.pi / 2) < 1e-6 and abs(g[0]) < 1e-12
    assert np.abs(fr.euler_to_matrix(*g) - fr.euler_to_matrix(0.3, math.pi / 2, 0.2)).max() < 1e-6


def test_tilt_is_angle_of_z_axis():
    rng = np.random.default_rng(3)
    roll, pitch, yaw = rng.uniform(-0.6, 0.6, (3, 20))
    z_axis = fr.euler_to_matrix(roll, pitch, yaw)[..., :, 2]
    assert np.abs(fr.tilt(roll, pitch) - np.arccos(z_axis[..., 2])).max() < 1e-12
    assert fr.tilt(0.0, 0.0) == 0.0


def test_pose_compose_inverse_apply(quats):
    rng = np.random.default_rng(4)
    a = fr.Pose(rng.normal(size=3), quats[0, 0], frame="ROVER", reference="SITE")
    b = fr.Pose(rng.normal(size=3), quats[0, 1], frame="MAST", reference="ROVER")
    P = rng.normal(size=(10, 3))
    ab = a.compose(b)
    assert (ab.frame, ab.reference) == ("MAST", "SITE")
    assert np.abs(ab.apply(P) - a.apply(b.apply(P))).max() < 1e-12
    assert np.abs(a.inverse().apply(a.apply(P)) - P).max() < 1e-12
    assert np.abs(fr.site_to_rover(a, fr.rover_to_site(a, P)) - P).max() < 1e-12
    T = a.matrix()
    assert np.abs((T @ np.c_[P, np.ones(10)].T).T[:, :3] - a.apply(P)).max() < 1e-12
    assert np.abs(a.inverse().matrix() - np.linalg.inv(T)).max() < 1e-12
    with pytest.raises(ValueError, match="compose"):
        b.compose(a)


def test_batched_poses(quats):
    rng = np.random.default_rng(5)
    poses = fr.Pose(rng.normal(size=(7, 3)), quats[0])
    P = rng.normal(size=(7, 3))
    out = poses.apply(P)
    for i in range(7):
        assert np.abs(out[i] - fr.Pose(poses.position[i], quats[0, i]).apply(P[i])).max() < 1e-12
    assert poses.matrix().shape == (7, 4, 4)


def test_bad_input():
    with pytest.raises(ValueError, match="zero"):
        fr.quat_normalize([0, 0, 0, 0])
    with pytest.raises(ValueError, match="non-finite"):
        fr.quat_to_matrix([1, np.nan, 0, 0])
    with pytest.raises(ValueError, match="shape"):
        fr.quat_multiply([1, 0, 0], [1, 0, 0, 0])
    with pytest.raises(ValueError, match="rotation"):
        fr.matrix_to_quat(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="position"):
        fr.Pose([0, 0], [1, 0, 0, 0])
    with pytest.raises(ValueError, match="pitch"):
        fr.euler_to_quat(0.0, np.nan, 0.0)


def test_pose_from_label():
    pose = fr.pose_from_pds4_label(LABEL)
    assert pose.reference == "SITE_FRAME_30" and pose.frame.startswith("ROVER_NAV_FRAME_30_1344_4")
    assert np.allclose(pose.position, [94.6281, -118.938, -7.51133])
    assert np.allclose(pose.quaternion, np.array([0.174493, 0.034765, 0.0422949, -0.983135]), atol=1e-6)
    R = pose.rotation()
    # the label's gravity, measured in the rover frame, points down the site's z axis
    g_rover = np.array([-0.08021072911388244, -0.06839581830437126, 0.9944286052671126])
    assert math.degrees(math.acos((R @ g_rover)[2])) < 0.3
    # the label's sun direction (rover frame) has the site azimuth/elevation the label states
    sun = R @ np.array([0.516395, 0.0543869, -0.854622])
    assert abs(math.degrees(math.atan2(sun[1], sun[0])) % 360 - 199.087) < 0.05
    assert abs(math.degrees(math.asin(-sun[2])) - 63.6787) < 0.05
    roll, pitch, yaw = fr.quat_to_euler(pose.quaternion)
    assert abs(math.degrees(yaw) + 160.04) < 0.01 and 0 < math.degrees(pitch) < 6 and math.degrees(roll) < 0


def test_pose_label_errors(tmp_path):
    no_rover = tmp_path / "no_rover.xml"
    no_rover.write_text(LABEL.read_text().replace("ROVER_NAV_FRAME", "OTHER_FRAME"))
    with pytest.raises(ValueError, match="ROVER_NAV_FRAME"):
        fr.pose_from_pds4_label(no_rover)
