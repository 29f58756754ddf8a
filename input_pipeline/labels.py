"""Wheel-track labels: the front wheels' contact paths of the drive after an image, in its pixels.

Rules (constants below; docs/labels.md and docs/examples.md repeat them):
- Wheels: by default the two front wheels (`WHEEL_SETS["front"]`), as in the paper: they are the
  ones that meet the terrain first and whose slip the ranking learns, and the rear wheels run in
  their lines (same y). Perseverance's wheel centres (rover frame, x forward, y right, z down,
  origin on the ground under the middle axle; from JPL's m2020 URDF, the same numbers as
  jtrav/sim/rover.py): front (1.185, -+1.0625) m, middle (0.0, -+1.1845) m, rear (-1.075,
  -+1.0625) m, so the middle wheels run ~12 cm wider than the front and rear ones and leave their
  own strip outside the front tracks. `wheels="six"` projects all six. The contact path is the
  ground point below each centre, z = 0 of the rover frame at each telemetry pose, 0.33 m wide
  (`WHEEL_WIDTH_M`) across the rover's y axis.
- Drive: from the image time, the telemetry poses that follow, until the rover origin has
  travelled `TRACK_LENGTH_M` = 6 m (ENav's ~6 m candidate-path horizon, NASA/JPL PIA26073)
  or the sol's telemetry ends; `until_next_image=True` also stops at the next image's time.
- Sampling: along each wheel's own path (so turns in place count), at a metric step of
  `PX_STEP` = 0.5 of the camera's pixel footprint at the sample's range, and the same across the
  wheel; every projected sample falls within half a pixel of the next, so the rounded pixels
  form a hole-free ribbon. Points are taken from SITE into the rover frame of the image pose and
  projected through the image's camera model (which lives in that ROVER_NAV frame).
- Pixels: sample (x, y) rounded to the nearest pixel centre, inside the image; each pixel keeps the
  sample nearest the camera (its range and segment).
- Visibility: a pixel is kept if the frame's range image (stereo, in input_pipeline/features.py)
  is valid there (finite, > 0) and
  |range - |P - C|| <= max(`RANGE_ABS_TOL_M` 0.15 m, `RANGE_REL_TOL` 3% of the range), C the
  camera centre; stereo range error grows with range, hence the relative term. Without a range
  image every in-image pixel is kept (counted as `unverified` in the stats).
- Slip and segment: the visual-odometry interval (input_pipeline/segments.py) holding the time of
  the pixel's sample (the telemetry time interpolated along the path) gives both: one chassis-level
  slip for every track pixel of an interval, whichever wheel made it, as in the paper. Samples
  outside every interval get segment -1 (no label).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jtrav.deploy import frames

FRONT_WHEELS_XY = ((1.185, -1.0625), (1.185, 1.0625))
WHEEL_SETS = {
    "front": FRONT_WHEELS_XY,
    "six": FRONT_WHEELS_XY + ((0.0, -1.1845), (0.0, 1.1845), (-1.075, -1.0625), (-1.075, 1.0625)),
}
WHEEL_WIDTH_M = 0.33
TRACK_LENGTH_M = 6.0
PX_STEP = 0.5
RANGE_ABS_TOL_M = 0.15
RANGE_REL_TOL = 0.03
MIN_STEP_M, MAX_STEP_M = 2e-4, 0.05
MAX_POINTS = 8_000_000  # per image; a denser request means a nonsensical camera/pose, refuse it


@dataclasses.dataclass(frozen=True)
class Track:
    """Track pixels of one image (N unique pixels)."""

    uv_Nx2: np.ndarray      # int32 (sample, line)
    seg_N: np.ndarray       # int32 global segment id
    range_N: np.ndarray     # float32 distance of the pixel's sample from the camera centre (m)
    visible_N: np.ndarray   # bool, passed the range test (all True without a range image)


def ifov_rad(model, hw: tuple[int, int]) -> float:
    """Smallest angle between neighbouring pixel rays over a few image points (rad per pixel)."""
    H, W = hw
    pts = np.array([[W / 2, H / 2], [1, 1], [W - 2, 1], [1, H - 2], [W - 2, H - 2], [W / 2, H - 2]], float)
    uv = np.concatenate([pts, pts + [1, 0], pts + [0, 1]])
    _, d = model.unproject(uv)
    n = len(pts)
    ang = []
    for k in (1, 2):
        c = np.clip(np.sum(d[:n] * d[k * n:(k + 1) * n], axis=1), -1, 1)
        ang.append(np.arccos(c))
    ang = np.concatenate(ang)
    ang = ang[np.isfinite(ang) & (ang > 0)]
    if ang.size == 0:
        raise ValueError("camera model gives no finite pixel rays; cannot size the track sampling")
    return float(ang.min())


def drive_window(time_T, dist_T, t_image: float, *, length_m: float, t_stop: float | None = None) -> slice:
    """Telemetry samples of the drive after `t_image`: up to `length_m` travelled or `t_stop`."""
    lo = min(int(np.searchsorted(time_T, t_image, side="left")), len(time_T) - 1)
    d0 = dist_T[lo]
    hi = int(np.searchsorted(dist_T, d0 + length_m, side="right"))
    if t_stop is not None:
        hi = min(hi, int(np.searchsorted(time_T, t_stop, side="right")))
    return slice(lo, max(hi, lo))


def _interp_rows(a_NxK, i_M, f_M):
    """Linear interpolation between rows i and i+1 at fraction f."""
    return a_NxK[i_M] + (a_NxK[np.minimum(i_M + 1, len(a_NxK) - 1)] - a_NxK[i_M]) * f_M[:, None]


def wheel_points(pos_Nx3, quat_Nx4, dist_N, image_pose, cam_C, ifov, *,
                 wheels_xy=FRONT_WHEELS_XY, width_m=WHEEL_WIDTH_M, px_step=PX_STEP):
    """Dense contact-path samples in the image's rover frame: (P_Mx3, dist_N interpolated at each sample_M).

    `dist_N` is any per-pose value carried to the samples (distance travelled, or the telemetry time)."""
    to_image = image_pose.inverse()
    R_Nx3x3 = frames.quat_to_matrix(quat_Nx4)
    lat_Nx3 = R_Nx3x3[:, :, 1] @ to_image.rotation().T  # rover y axis at each pose, in the image frame
    out_P, out_d = [], []
    for wx, wy in wheels_xy:
        c_site = pos_Nx3 + R_Nx3x3 @ np.array([wx, wy, 0.0])
        c_Nx3 = to_image.apply(c_site)
        rng_N = np.linalg.norm(c_Nx3 - cam_C, axis=1)
        step_N = np.clip(px_step * ifov * rng_N, MIN_STEP_M, MAX_STEP_M)
        if len(c_Nx3) > 1:
            seg_len = np.linalg.norm(np.diff(c_Nx3, axis=0), axis=1)
            n_sub = np.maximum(1, np.ceil(seg_len / np.minimum(step_N[:-1], step_N[1:]))).astype(np.int64)
            i_M = np.repeat(np.arange(len(seg_len)), n_sub)
            start = np.repeat(np.cumsum(n_sub) - n_sub, n_sub)
            f_M = (np.arange(len(i_M)) - start) / np.repeat(n_sub, n_sub)
            i_M = np.append(i_M, len(c_Nx3) - 2)
            f_M = np.append(f_M, 1.0)
        else:
            i_M, f_M = np.zeros(1, np.int64), np.zeros(1)
        centre = _interp_rows(c_Nx3, i_M, f_M)
        lat = _interp_rows(lat_Nx3, i_M, f_M)
        lat /= np.linalg.norm(lat, axis=1, keepdims=True)
        d_M = _interp_rows(dist_N[:, None], i_M, f_M)[:, 0]
        step = np.clip(px_step * ifov * np.linalg.norm(centre - cam_C, axis=1), MIN_STEP_M, MAX_STEP_M)
        n_across = np.ceil(width_m / step).astype(np.int64) + 1
        if n_across.sum() > MAX_POINTS:
            raise ValueError(f"track sampling needs {n_across.sum()} points (> {MAX_POINTS}); "
                             "is the camera model in the rover frame of the image pose?")
        j = np.repeat(np.arange(len(centre)), n_across)
        k = np.arange(len(j)) - np.repeat(np.cumsum(n_across) - n_across, n_across)
        s = (k / np.repeat(n_across - 1, n_across) - 0.5) * width_m
        out_P.append(centre[j] + s[:, None] * lat[j])
        out_d.append(d_M[j])
    return np.concatenate(out_P), np.concatenate(out_d)


def rasterise(model, P_Mx3, seg_M, hw, range_HxW=None, *, abs_tol=RANGE_ABS_TOL_M, rel_tol=RANGE_REL_TOL) -> Track:
    """Project samples, keep one per pixel (nearest the camera), test it against the range image."""
    H, W = hw
    uv = model.project(P_Mx3)
    px = np.rint(uv)
    ok = np.all(np.isfinite(px), axis=1)
    ok[ok] = (px[ok, 0] >= 0) & (px[ok, 0] < W) & (px[ok, 1] >= 0) & (px[ok, 1] < H)
    px, P, seg = px[ok].astype(np.int64), P_Mx3[ok], seg_M[ok]
    rng = np.linalg.norm(P - model.C, axis=1)
    flat = px[:, 1] * W + px[:, 0]
    order = np.lexsort((rng, flat))
    first = np.ones(len(order), bool)
    first[1:] = flat[order][1:] != flat[order][:-1]
    sel = order[first]
    uv_N, rng_N, seg_N = px[sel], rng[sel], seg[sel]
    if range_HxW is None:
        vis = np.ones(len(sel), bool)
    else:
        if range_HxW.shape != (H, W):
            raise ValueError(f"range image is {range_HxW.shape}, image is {(H, W)}")
        r = range_HxW[uv_N[:, 1], uv_N[:, 0]].astype(np.float64)
        vis = np.isfinite(r) & (r > 0) & (np.abs(r - rng_N) <= np.maximum(abs_tol, rel_tol * rng_N))
    return Track(uv_N.astype(np.int32), seg_N.astype(np.int32), rng_N.astype(np.float32), vis)


def project_track(telemetry, segments, image_pose, model, hw, range_HxW=None, *, t_image: float,
                  t_stop: float | None = None, length_m: float = TRACK_LENGTH_M, width_m: float = WHEEL_WIDTH_M,
                  px_step: float = PX_STEP, abs_tol: float = RANGE_ABS_TOL_M, rel_tol: float = RANGE_REL_TOL,
                  wheels_xy=FRONT_WHEELS_XY) -> tuple[Track, slice]:
    """Track pixels of one image and the telemetry window they come from (module docstring)."""
    win = drive_window(telemetry["time"], segments.dist_T, t_image, length_m=length_m, t_stop=t_stop)
    pos, quat = telemetry["position"][win], telemetry["quaternion"][win]
    t_N = np.asarray(telemetry["time"][win], np.float64)
    if len(pos) < 2:
        empty = np.zeros((0,), np.int32)
        return Track(np.zeros((0, 2), np.int32), empty, np.zeros(0, np.float32), np.zeros(0, bool)), win
    P, t_M = wheel_points(np.asarray(pos, float), np.asarray(quat, float), t_N, image_pose, model.C,
                          ifov_rad(model, hw), wheels_xy=wheels_xy, width_m=width_m, px_step=px_step)
    seg = segments.at_time(t_M)
    return rasterise(model, P, seg, hw, range_HxW, abs_tol=abs_tol, rel_tol=rel_tol), win
