"""Rover and site frames: quaternions, rotation matrices, roll/pitch/yaw and poses, in NumPy.

Conventions (PDS / JPL surface frames): x forward, y right, z down; metres, radians.
- Quaternions are (w, x, y, z), Hamilton product, and rotate rover vectors into site:
  p_site = q p_rover q* = quat_to_matrix(q) @ p_rover. Unit length is enforced (normalised).
- Roll, pitch, yaw: R = Rz(yaw) Ry(pitch) Rx(roll); positive pitch raises the nose (x turns to -z),
  positive yaw turns x toward y (clockwise seen from above), positive roll lowers the right side.
- tilt = arccos(cos(roll) cos(pitch)): the angle between the rover's z axis and the site's.
Every function works over leading dimensions (broadcast as NumPy does).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from jtrav.deploy import pds4

_ORTHO_TOL = 1e-6


def _arr(name: str, value, last: int) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric, got {value!r}") from None
    if a.ndim < 1 or a.shape[-1] != last:
        raise ValueError(f"{name} must have shape (..., {last}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite values")
    return a


def quat_normalize(q) -> np.ndarray:
    q = _arr("q", q, 4)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("q has a zero-length quaternion")
    return q / n


def quat_conjugate(q) -> np.ndarray:
    q = _arr("q", q, 4)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_multiply(q1, q2) -> np.ndarray:
    """Hamilton product q1 q2 (apply q2, then q1)."""
    a, b = _arr("q1", q1, 4), _arr("q2", q2, 4)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)


def quat_to_matrix(q) -> np.ndarray:
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def _check_rotation(R: np.ndarray, name: str = "R") -> None:
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(initial=0.0)
    if err > _ORTHO_TOL or np.any(np.linalg.det(R) <= 0):
        raise ValueError(f"{name} is not a rotation matrix (orthonormality error {err:.2e} or det <= 0)")


def matrix_to_quat(R) -> np.ndarray:
    """Unit quaternion (w >= 0) of rotation matrices (..., 3, 3) (Shepperd's method: largest pivot)."""
    R = np.asarray(R, dtype=np.float64)
    if R.ndim < 2 or R.shape[-2:] != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"R must be finite with shape (..., 3, 3), got {R.shape}")
    _check_rotation(R)
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.diagonal(m, axis1=1, axis2=2)
    pivot = np.argmax(np.concatenate([tr[:, None], diag], axis=1), axis=1)  # 0: w, 1..3: x, y, z
    q = np.empty((m.shape[0], 4))
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    s01, s02, s12 = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    with np.errstate(all="ignore"):
        cand = [
            (1 + tr, d21, d02, d10),
            (d21, 1 + 2 * diag[:, 0] - tr, s01, s02),
            (d02, s01, 1 + 2 * diag[:, 1] - tr, s12),
            (d10, s02, s12, 1 + 2 * diag[:, 2] - tr),
        ]
    for k, comps in enumerate(cand):
        sel = pivot == k
        if sel.any():
            v = np.stack([c[sel] for c in comps], axis=1)
            q[sel] = v / (2.0 * np.sqrt(v[:, k])[:, None])
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return (q / np.linalg.norm(q, axis=1, keepdims=True)).reshape(R.shape[:-2] + (4,))


def euler_to_quat(roll, pitch, yaw) -> np.ndarray:
    """q of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (np.asarray(v, dtype=np.float64) / 2.0 for v in (roll, pitch, yaw))
    for name, v in (("roll", r), ("pitch", p), ("yaw", y)):
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} has non-finite values")
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)


def euler_to_matrix(roll, pitch, yaw) -> np.ndarray:
    return quat_to_matrix(euler_to_quat(roll, pitch, yaw))


def quat_to_euler(q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, yaw) with pitch in [-pi/2, pi/2]; at pitch = +-pi/2 roll is set to 0 (gimbal lock)."""
    R = quat_to_matrix(q)
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    locked = np.abs(R[..., 2, 0]) > 1.0 - 1e-12
    roll = np.where(locked, 0.0, np.arctan2(R[..., 2, 1], R[..., 2, 2]))
    yaw = np.where(locked, np.arctan2(-R[..., 0, 1], R[..., 1, 1]), np.arctan2(R[..., 1, 0], R[..., 0, 0]))
    return roll, pitch, yaw


def tilt(roll, pitch) -> np.ndarray:
    return np.arccos(np.clip(np.cos(roll) * np.cos(pitch), -1.0, 1.0))


@dataclasses.dataclass(frozen=True, eq=False)
class Pose:
    """Pose of a frame (e.g. ROVER_NAV) in its reference (e.g. SITE): p_ref = R(q) p + position."""

    position: np.ndarray
    quaternion: np.ndarray
    frame: str | None = None
    reference: str | None = None

    def __post_init__(self):
        pos, q = _arr("position", self.position, 3), quat_normalize(self.quaternion)
        try:
            np.broadcast_shapes(pos.shape[:-1], q.shape[:-1])
        except ValueError:
            raise ValueError(f"position {pos.shape} and quaternion {q.shape} do not broadcast") from None
        object.__setattr__(self, "position", pos)
        object.__setattr__(self, "quaternion", q)

    def rotation(self) -> np.ndarray:
        return quat_to_matrix(self.quaternion)

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous transforms (..., 4, 4) taking frame coordinates to reference coordinates."""
        R = self.rotation()
        lead = np.broadcast_shapes(R.shape[:-2], self.position.shape[:-1])
        T = np.zeros(lead + (4, 4))
        T[..., :3, :3] = R
        T[..., :3, 3] = self.position
        T[..., 3, 3] = 1.0
        return T

    def apply(self, P_Nx3) -> np.ndarray:
        """Points (..., 3) in `frame` -> `reference` (pose and point leading dims broadcast)."""
        P = _arr("P", P_Nx3, 3)
        return (self.rotation() @ P[..., None])[..., 0] + self.position

    def inverse(self) -> "Pose":
        qi = quat_conjugate(self.quaternion)
        return Pose(-(quat_to_matrix(qi) @ self.position[..., None])[..., 0], qi,
                    frame=self.reference, reference=self.frame)

    def compose(self, other: "Pose") -> "Pose":
        """self after other: (a.compose(b)).apply(P) == a.apply(b.apply(P))."""
        if self.frame is not None and other.reference is not None and self.frame != other.reference:
            raise ValueError(f"cannot compose: pose of {other.frame!r} is in {other.reference!r}, "
                             f"not in {self.frame!r}")
        return Pose(self.apply(other.position), quat_multiply(self.quaternion, other.quaternion),
                    frame=other.frame, reference=self.reference)


def rover_to_site(pose: Pose, P_Nx3) -> np.ndarray:
    return pose.apply(P_Nx3)


def site_to_rover(pose: Pose, P_Nx3) -> np.ndarray:
    return pose.inverse().apply(P_Nx3)


def pose_from_pds4_label(path) -> Pose:
    """The rover's pose in its SITE frame: the label's ROVER_NAV_FRAME Coordinate_Space_Definition.

    Its Vector_Origin_Offset is the rover origin in site coordinates and its Quaternion_Plus_Direction
    (qcos, qsin1, qsin2, qsin3; rotation_direction Forward) rotates rover vectors into site.
    `frame` / `reference` are the label's identifiers (e.g. ROVER_NAV_FRAME_30_1344_4_..., SITE_FRAME_30).
    """
    for d in pds4.frame_definitions(path):
        if d["frame_type"] != "ROVER_NAV_FRAME" or not (d["reference"] or "").startswith("SITE_FRAME"):
            continue
        if d["offset"] is None or d["quaternion"] is None:
            raise ValueError(f"{d['where']}: no Vector_Origin_Offset / Quaternion_Plus_Direction")
        if d["rotation_direction"] not in (None, "Forward"):
            raise ValueError(f"{d['where']}: rotation_direction {d['rotation_direction']!r} is not supported")
        return Pose(d["offset"], d["quaternion"], frame=d["ids"][0] if d["ids"] else "ROVER_NAV_FRAME",
                    reference=d["reference"])
    raise ValueError(f"{path}: no ROVER_NAV_FRAME Coordinate_Space_Definition relative to a SITE_FRAME")
