"""One sol of the synthetic world, end to end: terrain -> plan -> drive -> render -> files."""

import json
import pathlib
import shutil

import numpy as np

from jtrav import files
from jtrav.sim import camera, drive, planner, realism, render, slip
from jtrav.sim.presets import CLASSES, REGIONS
from jtrav.sim.terrain import make_terrain

FORMAT = "jtrav-m2020"
FORMAT_VERSION = 1
SUN_REDO_DEG = 2.5           # recompute the shadow map when the sun has moved this much


def sol_name(i):
    return f"sol_{i:04d}"


def sol_rng(seed, index):
    """Independent of how sols are spread over workers."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def _bounds(cfg, heading, length):
    g = cfg.grid
    c, s = np.cos(heading), np.sin(heading)
    pts = [(a, b) for a in (-g.back_m, length + g.ahead_m) for b in (-g.side_m, g.side_m)]
    xs = [a * c - b * s for a, b in pts]
    ys = [a * s + b * c for a, b in pts]
    return float(min(xs)), float(max(xs)), float(min(ys)), float(max(ys))


def plan_and_drive(rng, cfg, region, *, tries=4):
    """Route policy, terrain, then a path (re-planned toward another heading when the planner got
    stuck short), then physics. A drive that fault protection stopped is kept (it is what happened)."""
    route = planner.draw_route(rng, cfg.routes[region])
    policy = planner.ROUTES[route]
    best = None
    for attempt in range(tries):
        length = rng.uniform(*cfg.sol_length_m)
        jitter = np.deg2rad(cfg.grid.heading_jitter_deg)
        heading = rng.integers(0, 4) * np.pi / 2 + rng.uniform(-jitter, jitter)
        uphill = heading + np.deg2rad(rng.uniform(-10.0, 10.0)) if policy["climb"] else None
        pitch = rng.uniform(*policy["climb_pitch_deg"]) if policy["climb"] else None
        across = heading + np.deg2rad(rng.uniform(-30.0, 30.0)) if policy.get("across_crests") else None
        bounds = _bounds(cfg, heading, length)
        terr = make_terrain(rng, cfg, region, bounds, bias_shift=policy["bias"], uphill_azimuth=uphill,
                            climb_pitch_deg=pitch, crest_normal=across, ripple_height_m=policy.get("ripple_height_m"))
        path = planner.plan(terr, (0.0, 0.0, heading), (length * np.cos(heading), length * np.sin(heading)), cfg, rng,
                            bounds=bounds, route=route)
        ph = drive.physics(terr, path, cfg, rng)
        segs, s_wo, cum_wo = drive.segments(ph, cfg, rng)
        got = sum(sg["dist_wo"] for sg in segs)
        cand = (got, terr, path, ph, segs, s_wo, cum_wo, dict(heading_deg=float(np.rad2deg(heading)), planned_length_m=float(length),
                                                          bounds=bounds, attempt=attempt, route=route))
        if best is None or got > best[0]:
            best = cand
        stopped = bool(segs) and segs[-1]["slip"] > cfg.drive.slip_limit
        if stopped:
            best = cand
        if stopped or (got >= 0.6 * length and len(segs) >= 2):
            break
    if len(best[4]) < 1:
        raise RuntimeError(f"no drivable path in {tries} tries (region {region})")
    return best[1:]


def simulate_sol(out_dir, cfg, seed, index, region, split):
    """Write one sol folder; returns its realism statistics (also stored in done.json)."""
    out = pathlib.Path(out_dir) / sol_name(index)
    if out.exists():
        shutil.rmtree(out)
    rng = sol_rng(seed, index)
    terr, path, ph, segs, s_wo, cum_wo, geo = plan_and_drive(rng, cfg, region)
    tel, frm, truth_tr = drive.telemetry(ph, segs, s_wo, cum_wo, cfg, rng)
    ls = float(rng.uniform(0, 360))
    ltst0 = float(rng.uniform(10.5, 14.0))
    hour_s = render.SOL_S / 24.0

    cam = camera.from_config(cfg)
    left_m, right_m = camera.navcam_pair(**cam)
    rays = camera.pixel_rays(**cam)
    pixel_rad = float(1.0 / np.linalg.norm(np.cross(left_m.A, left_m.H)))    # at the image centre
    scene = render.make_scene(terr, tile_m=cfg.render.tile_m)
    name = sol_name(index)
    frames_json, sun_rows, ranges = [], [], []
    stats_render = dict(steps=0, rays=0)
    for k in range(len(frm["time"])):
        t = float(frm["time"][k])
        el, az = render.sun_angles(ls, ltst0 + t / hour_s)
        el, az = float(el), float(az)
        s_vec = render.sun_vector_site(el, az)
        if scene.shadow_sun is None or np.degrees(np.arccos(min(1.0, float(s_vec @ scene.shadow_sun)))) > SUN_REDO_DEG:
            scene.set_sun(el, az, s_vec)
        i = int(frm["sample"][k])
        R = render.pose_matrix(frm["quaternion"][k])
        left, right, rng_img, st = render.render_pair(scene, rays, R, ph["p_true"][i], s_vec, el, cfg, rng, pixel_rad=pixel_rad)
        stats_render["steps"] += st["steps"]
        stats_render["rays"] += st["rays"]
        stem = f"{k:06d}"
        files.write_png(out / "images" / "left" / f"{stem}.png", left)
        files.write_png(out / "images" / "right" / f"{stem}.png", right)
        ranges.append(rng_img.astype(np.float16))
        files.write_npy(out / "truth" / "range" / f"{stem}.npy", ranges[-1])
        frames_json.append(dict(index=k, time=t, position=frm["position"][k], quaternion=frm["quaternion"][k],
                                left=f"images/left/{stem}.png", right=f"images/right/{stem}.png",
                                range=f"truth/range/{stem}.npy", cameras="default"))
        sun_rows.append((k, t, ltst0 + t / hour_s, el, az, *s_vec))

    files.write_json(out / "cameras.json", {"default": {"left": left_m.to_dict(), "right": right_m.to_dict()}})
    files.write_json(out / "frames.json", frames_json)
    files.write_npz(out / "telemetry.npz", {k: np.asarray(v) for k, v in tel.items()})
    exp = slip.expected_slip_field(terr.height, terr.classes, terr.cell_m)
    files.write_npz(out / "truth" / "terrain.npz", dict(
        height=terr.height, classes=terr.classes, expected_slip=exp.astype(np.float16),
        origin_xy=np.array(terr.origin_xy), cell_m=np.array(terr.cell_m)))
    rk = terr.rocks
    files.write_csv(out / "truth" / "rocks.csv", dict(
        id=np.arange(len(rk["x"])), x=rk["x"], y=rk["y"],
        z_ground=-rk["ground"],
        diameter=rk["diameter"], height=rk["protrusion"], major=rk["major"], minor=rk["minor"], yaw=rk["yaw"],
        wheel_hazard=rk["protrusion"] >= planner.WHEEL_HAZARD_M, belly_hazard=rk["protrusion"] >= cfg.rocks.belly_limit_m))
    sun_cols = ("frame", "time", "ltst_hours", "elevation_deg", "azimuth_deg", "x", "y", "z")
    files.write_csv(out / "truth" / "sun.csv", {c: [r[j] for r in sun_rows] for j, c in enumerate(sun_cols)})
    files.write_npz(out / "truth" / "trajectory.npz", {k: np.asarray(v) for k, v in truth_tr.items()})
    files.write_npz(out / "truth" / "intervals.npz", drive.intervals(ph, segs, tel))
    files.write_json(out / "truth" / "config.json", dict(
        seed=int(seed), sol_index=int(index), preset=cfg.preset, config=cfg.to_dict(), region=region,
        region_params=REGIONS[region], terrain_params=terr.params, classes=list(CLASSES), geometry=geo,
        planner=dict(end=path["reason"], goal=path["goal"], route=path["route"], class_cost=path["class_cost"]),
        solar_longitude_deg=ls, ltst_start_hours=ltst0))
    files.write_json(out / "sol.json", dict(
        name=name, region=region, split=split, synthetic=True, format=FORMAT, format_version=FORMAT_VERSION,
        time_reference="seconds since the start of the drive", ltst_start_hours=ltst0, solar_longitude_deg=ls,
        image_bits=int(cfg.camera.bits), image_size=[int(left_m.width), int(left_m.height)],
        frames=len(frames_json), telemetry_samples=int(len(tel["time"])), telemetry_hz=float(cfg.drive.telemetry_hz)))
    stats = realism.sol_stats(terr, ph, segs, tel, path, cfg, region)
    stats["render"] = stats_render
    stats["track_px_per_segment"] = realism.track_pixels_per_segment(tel, frm, ranges, left_m)
    files.write_json(out / "done.json", stats)
    return stats


def load_done(out_dir, index):
    """The sol's done.json (its statistics), or None when the sol is not finished: no done.json, or
    one that does not read (a damaged file; the sol is then simulated again, and the log says so)."""
    p = pathlib.Path(out_dir) / sol_name(index) / "done.json"
    if not p.exists():
        return None
    try:
        stats = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        stats, why = None, f"{type(e).__name__}: {e}"
    else:
        why = None if isinstance(stats, dict) else "not a JSON object"
    if why is not None:
        print(f"simulate: {p}: unreadable ({why}); simulating {sol_name(index)} again")
        return None
    return stats
