"""Drive the rover along a planned path: suspension pose, slip, odometry, 8 Hz telemetry, frames.

Slip is integrated, not asserted: each path step the wheels roll ds_wo = (x_body . dp_true) / (1 - s),
wheel odometry (WO) dead-reckons ds_wo along the body's x axis, visual odometry (VO) measures the
true displacement with a small error, and each 1 m segment's slip is S = |dp_wo - dp_vo| / dist_wo.
"""

import numpy as np
from scipy import ndimage

from jtrav.deploy import frames as fr
from jtrav.sim import classes, rover, slip

_HARD = classes.table("hardness")   # vibration hardness per class (classes.py): sand damps impacts
VIB_MPS2_PER_CM = 0.05      # vibration RMS per cm of wheel-scale roughness at full speed (approximation)
IMU_NOISE_MPS2 = 0.003
ENCODER_NOISE_RAD = 3e-4


def _correlated(rng, n, corr_samples):
    """Unit-variance AR(1) sequence with the given correlation length (in samples)."""
    a = np.exp(-1.0 / max(corr_samples, 1.0))
    e = rng.standard_normal(n) * np.sqrt(1 - a * a)
    out = np.empty(n)
    out[0] = rng.standard_normal()
    for i in range(1, n):
        out[i] = a * out[i - 1] + e[i]
    return out


def physics(terrain, path, cfg, rng):
    """Per path sample: pose, slip (model and drawn), odometry increments, roughness."""
    h = lambda x, y: terrain.sample(terrain.height, x, y)     # noqa: E731
    xy = np.stack([path["x"], path["y"]], 1)
    yaw_path = np.unwrap(path["yaw"])
    n = len(yaw_path)
    step = cfg.drive.path_step_m
    u, centres, contacts, _ = rover.solve_pose(h, xy, yaw_path)
    cls_fn = lambda x, y: terrain.lookup_nearest(terrain.classes, x, y)     # noqa: E731
    s_long_model, s_lat_model, cls_w = slip.wheel_slip(h, cls_fn, u, contacts, yaw_path)
    smooth = max(int(round(0.3 / step)), 1)
    s_long_model = ndimage.uniform_filter1d(s_long_model, smooth, mode="nearest")
    s_lat_model = ndimage.uniform_filter1d(s_lat_model, smooth, mode="nearest")
    corr = 1.0 / step
    mult = np.exp(0.35 * _correlated(rng, n, corr) - 0.35 ** 2 / 2)
    s_long = np.clip(s_long_model * mult + 0.004 * _correlated(rng, n, 0.2 * corr), 0.0, 0.9)
    s_lat = np.clip(s_lat_model * mult, 0.0, 0.5)
    # the rover yaws up-slope to hold its path against lateral slip (crab angle)
    crab_sign = -np.sign(u[:, 1])
    yaw_body = yaw_path + crab_sign * np.arcsin(s_lat)
    u, centres, contacts, resid = rover.solve_pose(h, xy, yaw_body, u0=u, iters=3)
    target, _ = rover.contact_elevation(h, centres, yaw_body)
    p_true = np.concatenate([xy, u[:, :1]], 1)
    R = fr.euler_to_matrix(u[:, 1], u[:, 2], yaw_body)
    dp_true = np.diff(p_true, axis=0)
    along = np.einsum("ni,ni->n", R[:-1, :, 0], dp_true)
    ds_wo = np.maximum(along, 0.0) / (1.0 - s_long[:-1])
    dp_wo = ds_wo[:, None] * R[:-1, :, 0]
    hp = target - ndimage.uniform_filter1d(target, max(int(round(0.25 / step)), 1), axis=0, mode="nearest")
    rough = np.sqrt(ndimage.uniform_filter1d((hp ** 2).mean(1), max(int(round(0.1 / step)), 1), mode="nearest"))
    hard = _HARD[cls_w].mean(1)
    return dict(u=u, yaw=yaw_body, p_true=p_true, contacts=contacts, classes=cls_w, s_long_model=s_long_model,
                s_lat_model=s_lat_model, s_long=s_long, s_lat=s_lat, ds_wo=ds_wo, dp_wo=dp_wo, rough=rough, hard=hard,
                pose_residual_m=resid, yaw_path=yaw_path, crab_sign=crab_sign)


def segments(ph, cfg, rng):
    """Frame sample indices (one per ~1 m of wheel odometry) and per-segment WO/VO slip."""
    s_wo = np.concatenate([[0.0], np.cumsum(ph["ds_wo"])])
    spacing = cfg.drive.frame_spacing_m
    marks = np.arange(0.0, s_wo[-1] + 1e-9, spacing)
    idx = np.unique(np.searchsorted(s_wo, marks).clip(0, len(s_wo) - 1))
    cum_wo = np.concatenate([np.zeros((1, 3)), np.cumsum(ph["dp_wo"], 0)])
    out = []
    for k in range(len(idx) - 1):
        a, b = idx[k], idx[k + 1]
        dist = s_wo[b] - s_wo[a]
        if dist < 0.5 * spacing:
            break
        dp_wo = cum_wo[b] - cum_wo[a]
        dp_vo = ph["p_true"][b] - ph["p_true"][a] + rng.normal(0, cfg.drive.vo_sigma_m, 3)
        s = float(np.linalg.norm(dp_wo - dp_vo) / dist)
        out.append(dict(a=int(a), b=int(b), dist_wo=float(dist), dp_wo=dp_wo, dp_vo=dp_vo, slip=s))
        if s > cfg.drive.slip_limit:
            break
    return out, s_wo, cum_wo


def telemetry(ph, segs, s_wo, cum_wo, cfg, rng):
    """8 Hz telemetry, the frames' capture times and estimated poses, and truth at the ticks."""
    v = cfg.drive.wheel_speed_mps
    stop = cfg.drive.stop_s
    fidx = np.array([segs[0]["a"]] + [s["b"] for s in segs])
    last = fidx[-1]
    n = last + 1
    dt = np.diff(s_wo[:n]) / v
    is_frame = np.zeros(n, bool)
    is_frame[fidx] = True
    stops_before = np.concatenate([[0], np.cumsum(is_frame)[:-1]])
    arrive = np.concatenate([[0.0], np.cumsum(dt)]) + stop * stops_before
    depart = arrive + stop * is_frame
    t_bp = np.stack([arrive, depart], 1).ravel()
    i_bp = np.repeat(np.arange(n, dtype=np.float64), 2)
    capture = arrive[fidx] + stop / 2
    hz = cfg.drive.telemetry_hz
    t = np.arange(0, int(np.floor((capture[-1] + stop / 2) * hz)) + 1) / hz
    f = np.interp(t, t_bp, i_bp)
    lerp = lambda a: np.stack([np.interp(f, np.arange(n), a[:n, j]) for j in range(a.shape[1])], 1)  # noqa: E731

    # VO error accumulates frame to frame; the estimate is the true pose plus that drift
    drift_f = np.concatenate([np.zeros((1, 3)), np.cumsum([s["dp_vo"] - (ph["p_true"][s["b"]] - ph["p_true"][s["a"]])
                                                             for s in segs], 0)])
    drift = np.stack([np.interp(f, fidx, drift_f[:, j]) for j in range(3)], 1)
    p_true = lerp(ph["p_true"])
    u = lerp(ph["u"])
    yaw = np.interp(f, np.arange(n), ph["yaw"][:n])
    # segment k runs from the capture of frame k to the capture of frame k+1 (mid-stop, rover still)
    seg = np.clip(np.searchsorted(capture, t, side="right") - 1, 0, len(segs) - 1)
    est_frames = ph["p_true"][fidx] + drift_f
    cum = lerp(cum_wo)
    position_wo = est_frames[seg] + cum - cum_wo[fidx[seg]]

    R = fr.euler_to_matrix(u[:, 1], u[:, 2], yaw)
    a_kin = np.zeros_like(p_true)
    a_kin[1:-1] = (p_true[2:] - 2 * p_true[1:-1] + p_true[:-2]) * hz * hz
    specific_site = a_kin - np.array([0.0, 0.0, rover.GRAVITY_MPS2])     # what an accelerometer measures
    accel = np.einsum("nji,nj->ni", R, specific_site)
    moving = np.gradient(f, t) > 1e-6                  # stopped at the imaging positions
    sigma = VIB_MPS2_PER_CM * (np.interp(f, np.arange(n), ph["rough"][:n]) / 0.01) * np.interp(f, np.arange(n), ph["hard"][:n])
    accel += rng.standard_normal(accel.shape) * (sigma * moving)[:, None] * np.array([0.5, 0.35, 1.0])
    accel += rng.normal(0, IMU_NOISE_MPS2, accel.shape)
    rb = rover.rocker_bogie_angles(u) + rng.normal(0, ENCODER_NOISE_RAD, (len(t), 4))
    slip_seg = np.array([s["slip"] for s in segs])
    tel = dict(
        time=t, position=p_true + drift, quaternion=fr.euler_to_quat(u[:, 1], u[:, 2], yaw), accel=accel,
        rocker_bogie=rb, tilt=fr.tilt(u[:, 1], u[:, 2]), slip=slip_seg[seg],
        position_wo=position_wo, segment_index=seg.astype(np.int32),
        segment_start_time=capture[:-1], segment_end_time=capture[1:],
        segment_dist_wo=np.array([s["dist_wo"] for s in segs]),
        segment_dp_wo=np.array([s["dp_wo"] for s in segs]), segment_dp_vo=np.array([s["dp_vo"] for s in segs]),
        segment_slip=slip_seg,
    )
    truth = dict(time=t, position=p_true, quaternion=tel["quaternion"], roll=u[:, 1], pitch=u[:, 2], yaw=yaw,
                 slip_model=np.interp(f, np.arange(n), ph["s_long_model"][:n]),
                 slip_drawn=np.interp(f, np.arange(n), ph["s_long"][:n]),
                 lateral_slip_drawn=np.interp(f, np.arange(n), ph["s_lat"][:n]),
                 wheel_contacts=ph["contacts"][np.clip(np.rint(f).astype(int), 0, n - 1)],
                 path_index=f)
    frames = dict(time=capture, position=est_frames, quaternion=fr.euler_to_quat(ph["u"][fidx, 1], ph["u"][fidx, 2], ph["yaw"][fidx]),
                  true_position=ph["p_true"][fidx], sample=fidx)
    return tel, frames, truth


def intervals(ph, segs, tel):
    """truth/intervals.npz: per VO interval (telemetry segment) its times, noise-free expected slip and class.

    expected_slip is `slip.interval_slip` of the model slips (before the log-normal draw, without VO
    noise) over the interval's path steps; class is the most frequent class under the six wheels.
    """
    step = np.linalg.norm(np.diff(ph["p_true"], axis=0), axis=1)
    exp, cls = [], []
    n_cls = len(classes.CLASSES)
    for sg in segs:
        a, b = sg["a"], sg["b"]
        exp.append(slip.interval_slip(ph["s_long_model"][a:b], ph["s_lat_model"][a:b], ph["crab_sign"][a:b], step[a:b],
                                      ph["yaw_path"][a:b]))
        cls.append(int(np.bincount(ph["classes"][a:b].ravel(), minlength=n_cls).argmax()))
    return dict(start_time=np.asarray(tel["segment_start_time"], np.float64),
                end_time=np.asarray(tel["segment_end_time"], np.float64),
                expected_slip=np.asarray(exp, np.float32), **{"class": np.asarray(cls, np.int32)})
