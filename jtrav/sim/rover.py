"""Perseverance-like rocker-bogie rover: geometry and the quasi-static pose on a height map.

Geometry (rover frame x forward, y right, z down, origin on the ground under the middle axle)
(derived from JPL's m2020 URDF, nasa-jpl/m2020-urdf-models): wheel centres, rocker and bogie pivots, wheel
diameter 52.5 cm (NASA), width 0.33 m. The differential makes the two rockers turn by opposite
angles; each bogie turns freely on its rocker. Six wheel contacts then fix the six unknowns
(height, roll, pitch, rocker angle, two bogie angles) for a given (x, y, yaw).
Joint angles are rotations about the body y axis, positive = the forward end up (nose-up sense).
"""

import numpy as np

from jtrav.deploy import frames

WHEEL_RADIUS_M = 0.2625
WHEEL_WIDTH_M = 0.33
WHEEL_NAMES = ("LF", "LM", "LR", "RF", "RM", "RR")
_SIDE = np.array([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])           # left = -y
WHEELS_6x3 = np.array([[1.185, 1.0625, -0.263], [0.0, 1.1845, -0.263], [-1.075, 1.0625, -0.263]] * 2)
WHEELS_6x3[:, 1] *= _SIDE
ROCKER_PIVOT = np.array([0.304, 0.800, -0.893])
BOGIE_PIVOT = np.array([-0.450, 0.920, -0.663])
BODY_HALF_LENGTH_M, BODY_HALF_WIDTH_M = 1.0, 0.85            # belly footprint checked against tall rocks
GRAVITY_MPS2 = 3.71


def _ry(a):
    """Rotations about +y, (..., 3, 3)."""
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def wheel_centres_body(rho, beta_l, beta_r):
    """Wheel centres in the body frame, N x 6 x 3, for rocker angle rho (right; left = -rho) and bogie angles."""
    n = np.shape(rho)[0]
    out = np.empty((n, 6, 3))
    for side, beta, rows in ((-1.0, beta_l, (0, 1, 2)), (1.0, beta_r, (3, 4, 5))):
        sgn = np.array([1.0, side, 1.0])
        rp, bp = ROCKER_PIVOT * sgn, BOGIE_PIVOT * sgn
        r_rock = _ry(side * rho)                              # left rocker turns by -rho
        r_bog = _ry(side * rho + beta)
        f, m, r = WHEELS_6x3[rows[0]], WHEELS_6x3[rows[1]], WHEELS_6x3[rows[2]]
        bp_now = rp + np.einsum("nij,j->ni", r_rock, bp - rp)
        out[:, rows[0]] = rp + np.einsum("nij,j->ni", r_rock, f - rp)
        out[:, rows[1]] = bp_now + np.einsum("nij,j->ni", r_bog, m - bp)
        out[:, rows[2]] = bp_now + np.einsum("nij,j->ni", r_bog, r - bp)
    return out


def body_rotation(roll, pitch, yaw):
    return frames.euler_to_matrix(roll, pitch, yaw)


def wheel_centres_site(xy_Nx2, yaw_N, u_Nx6):
    """Wheel centres in SITE (z down), N x 6 x 3; u = (z, roll, pitch, rho, beta_l, beta_r)."""
    R = body_rotation(u_Nx6[:, 1], u_Nx6[:, 2], yaw_N)
    wb = wheel_centres_body(u_Nx6[:, 3], u_Nx6[:, 4], u_Nx6[:, 5])
    p = np.concatenate([xy_Nx2, u_Nx6[:, :1]], axis=1)
    return p[:, None, :] + np.einsum("nij,nkj->nki", R, wb)


def contact_elevation(height_fn, centres_Nx6x3, yaw_N, *, n_arc=9, n_across=3):
    """Elevation of each wheel centre resting on the terrain: max over rim points of h + r cos(phi)."""
    phi = np.linspace(-np.deg2rad(65), np.deg2rad(65), n_arc)
    across = np.linspace(-0.4, 0.4, n_across) * WHEEL_WIDTH_M
    c, s = np.cos(yaw_N)[:, None, None, None], np.sin(yaw_N)[:, None, None, None]
    along = (WHEEL_RADIUS_M * np.sin(phi))[None, None, :, None]
    side = across[None, None, None, :]
    x = centres_Nx6x3[:, :, None, None, 0] + along * c - side * s
    y = centres_Nx6x3[:, :, None, None, 1] + along * s + side * c
    h = height_fn(x, y) + (WHEEL_RADIUS_M * np.cos(phi))[None, None, :, None]
    flat = h.reshape(h.shape[0], 6, -1)
    best = flat.argmax(-1)
    contact_x = np.take_along_axis(x.reshape(flat.shape), best[..., None], -1)[..., 0]
    contact_y = np.take_along_axis(y.reshape(flat.shape), best[..., None], -1)[..., 0]
    return flat.max(-1), np.stack([contact_x, contact_y], -1)


def solve_pose(height_fn, xy_Nx2, yaw_N, *, u0=None, iters=6):
    """Quasi-static pose on the terrain for each (x, y, yaw): u = (z, roll, pitch, rho, beta_l, beta_r).

    Newton's method on wheel-centre elevation = contact elevation for all six wheels (Jacobian by
    central differences of the kinematics, the contact heights held fixed within a step).
    Returns u (N x 6), wheel centres (N x 6 x 3, SITE) and wheel contact points (N x 6 x 2).
    """
    n = len(yaw_N)
    if u0 is None:
        u0 = np.zeros((n, 6))
        ground = height_fn(xy_Nx2[:, 0], xy_Nx2[:, 1])
        u0[:, 0] = -ground
    u = np.array(u0, dtype=np.float64)
    eps = 1e-5
    for _ in range(iters):
        centres = wheel_centres_site(xy_Nx2, yaw_N, u)
        target, _ = contact_elevation(height_fn, centres, yaw_N)
        resid = -centres[..., 2] - target                       # N x 6, elevation error
        jac = np.empty((n, 6, 6))
        for k in range(6):
            du = np.zeros(6)
            du[k] = eps
            e_plus = -wheel_centres_site(xy_Nx2, yaw_N, u + du)[..., 2]
            e_minus = -wheel_centres_site(xy_Nx2, yaw_N, u - du)[..., 2]
            jac[:, :, k] = (e_plus - e_minus) / (2 * eps)
        step = np.linalg.solve(jac, -resid[..., None])[..., 0]
        step[:, 1:] = np.clip(step[:, 1:], -0.2, 0.2)           # keep the angles in the linear range
        u += step
    centres = wheel_centres_site(xy_Nx2, yaw_N, u)
    target, contacts = contact_elevation(height_fn, centres, yaw_N)
    return u, centres, contacts, float(np.abs(-centres[..., 2] - target).max(initial=0.0))


def rocker_bogie_angles(u_Nx6):
    """Telemetry order: left rocker, right rocker, left bogie, right bogie (radians)."""
    return np.stack([-u_Nx6[:, 3], u_Nx6[:, 3], u_Nx6[:, 4], u_Nx6[:, 5]], axis=1)


def quaternion(u_Nx6, yaw_N):
    return frames.euler_to_quat(u_Nx6[:, 1], u_Nx6[:, 2], yaw_N)
