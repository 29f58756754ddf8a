"""Closed-loop drives in the synthetic world: the rover side (jtrav.deploy) steering the simulator's rover.

A mission is one synthetic world (terrain, rocks, sun) with a start and a goal `length_m` apart.
Each cycle the rover, stopped at its pose, takes a NavCam stereo pair (rendered by jtrav.sim at
that true pose), computes stereo range (input_pipeline.stereo.stereo_range), a hazard image (by
mode), adds both to its height map, runs terrain analysis and the ENav-like planner, turns and
drives the first `drive_step_m` of the chosen path. The rover never reads the truth height map;
truth is used to pose the rover on the ground (the simulator's suspension solution, which also
gives the ground under its own wheels, as a rover knows it from its attitude and encoders; the
never-seen ground within blind_radius_m is taken as the plane of the wheels), to render, and to
score: slip from jtrav.sim.slip (noise-free model slip of each 4 cm step), rock contacts from
the truth rocks. By default the rover knows its true pose; with `vo_drift` the pose it maps and
plans with drifts from the truth by a seeded fraction of the distance driven (visual-odometry
drift, `vo_drift_rate`, `vo_drift_step`; docs/deploy.md).

Modes (paired: the same missions, the same render noise for the same cycle):
- geometry: no hazard image (every cell's average hazard is `unknown_avg_hazard`);
- learned: the trained run's hazard (`jtrav.inference.Predictor`) of the left image;
- oracle: the truth vehicle-scale slip (`jtrav.sim.slip.vehicle_slip_toward`) of the ground each
  pixel sees, heading from the rover: an upper bound of what a hazard image can give.

When every path the planner checked failed and the best of them failed only on unseen ground after
a turn (`PlannerFault.look_turn`), the rover looks around: it turns in place that way and images
again (a cycle that drives nothing; at most MAX_LOOKS_IN_ROW in a row, recorded in `looks`).
A drive ends at the goal (within goal_tolerance_m), on a fault (planner faults MAX_GLOBAL_HAZARD,
NO_PATH, NO_SAFE_PATH; SLIP_LIMIT when a step's mean slip exceeds the simulator's fault-protection
limit), when stalled (no 0.5 m of progress in 8 cycles) or after max_cycles.
"""

from __future__ import annotations

import dataclasses
import time
import types

import numpy as np

from jtrav.deploy import ace, costmap, frames, heightmap, planner as dplanner
from jtrav.sim import camera, classes, render, rover, slip
from jtrav.sim import planner as splanner
from jtrav.sim import world as sworld
from jtrav.sim.presets import get_config
from jtrav.sim.terrain import make_terrain
from input_pipeline import stereo

MODES = ("geometry", "learned", "oracle")
HIGH_SLIP = 0.2
STEP_M = 0.04                  # physics resolution along the driven arc (the simulator's path step)
TURN_RATE_RAD_S = 0.042 / 1.2  # turning in place: wheels at 4.2 cm/s about 1.2 m from the centre (approximation)
ORACLE_BIN = 4                 # the oracle's slip is computed on every 4th pixel (vehicle-scale truth is smooth)


@dataclasses.dataclass
class Mission:
    seed: int
    index: int
    region: str
    route: str
    terrain: object
    truth: object
    scene: object
    sun: tuple                 # (sun vector SITE, elevation deg)
    start: tuple               # (x, y, yaw)
    goal: tuple                # (x, y)
    cfg: object
    family: str = "default"    # mission family (FAMILIES): how the world was drawn
    detour: dict | None = None  # the detour family's acceptance numbers (truth), else None


FAMILIES = ("default", "detour")
# The detour family (docs/deploy.md): a climb like the simulator's climb_sandy_slope policy on the rim,
# with more sand and Hidden Valley-sized ripples, kept only when the simulator's own truth says the
# straight line slips on ground geometry rates safe and a firm way around exists.
DETOUR_POLICY = dict(bias=dict(sand=0.8, ripples=0.6), climb_pitch_deg=(10.0, 14.0), ripple_height_m=(0.08, 0.20))
DETOUR_REGION = "rim_slopes"
DETOUR_MIN_HIGH_SLIP = 0.2         # at least this share of the straight line (and 1 m) is ground above HIGH_SLIP ...
DETOUR_MAX_TILT_DEG = 20.0         # ... all of it below this vehicle-scale tilt (ENav's limit is 25) ...
DETOUR_MAX_RATIO = 1.5             # ... and a way around on ground below HIGH_SLIP at most this x the straight length
DETOUR_GRID_M = 0.5
DETOUR_TRIES = 40


class NoMission(RuntimeError):
    """No world of a mission family's kind was found in its draws (the detour family's acceptance)."""


def _scene_sun_truth(rng, terr, cfg):
    """A mission's rendered scene, its sun (vector, elevation; drawn from `rng` after the terrain) and its truth."""
    scene = render.make_scene(terr, tile_m=cfg.render.tile_m)
    el, az = render.sun_angles(float(rng.uniform(0, 360)), float(rng.uniform(10.5, 14.0)))
    s_vec = render.sun_vector_site(float(el), float(az))
    scene.set_sun(float(el), float(az), s_vec)
    truth = types.SimpleNamespace(height=terr.height, classes=terr.classes, origin_xy=terr.origin_xy, cell_m=terr.cell_m,
                                  class_names=classes.CLASSES)
    return scene, (s_vec, float(el)), truth


def make_mission(seed: int, index: int, *, length_m: float, preset: str = "default", family: str = "default") -> Mission:
    """World `index` of mission seed `seed` in mission family `family` (FAMILIES).

    default: the simulator's region (cycling), route policy, terrain and sun. detour: `make_detour_mission`.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown mission family {family!r}; families are {FAMILIES}")
    if family == "detour":
        return make_detour_mission(seed, index, length_m=length_m, preset=preset)
    cfg = get_config(preset)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 77_000 + int(index)]))
    region = list(cfg.regions)[index % len(cfg.regions)]
    route = splanner.draw_route(rng, cfg.routes[region])
    policy = splanner.ROUTES[route]
    heading = float(rng.uniform(-np.pi, np.pi))
    uphill = heading + np.deg2rad(rng.uniform(-10.0, 10.0)) if policy["climb"] else None
    pitch = rng.uniform(*policy["climb_pitch_deg"]) if policy["climb"] else None
    across = heading + np.deg2rad(rng.uniform(-30.0, 30.0)) if policy.get("across_crests") else None
    bounds = sworld._bounds(cfg, heading, length_m)
    terr = make_terrain(rng, cfg, region, bounds, bias_shift=policy["bias"], uphill_azimuth=uphill, climb_pitch_deg=pitch,
                        crest_normal=across, ripple_height_m=policy.get("ripple_height_m"))
    wheel_bad, _ = splanner.hazard_maps(terr, wheel_margin_m=cfg.planner.wheel_margin_m, belly_limit_m=cfg.rocks.belly_limit_m)
    goal = splanner.refine_goal(terr, (length_m * np.cos(heading), length_m * np.sin(heading)), wheel_bad,
                                splanner.vehicle_tilt_deg(terr))
    scene, sun, truth = _scene_sun_truth(rng, terr, cfg)
    return Mission(seed=int(seed), index=int(index), region=region, route=route, terrain=terr, truth=truth, scene=scene,
                   sun=sun, start=(0.0, 0.0, heading), goal=(float(goal[0]), float(goal[1])), cfg=cfg)


def truth_slip_grid(terr, heading, grid_m=DETOUR_GRID_M):
    """The simulator's noise-free vehicle slip (`slip.vehicle_slip_toward`) driving along `heading` at every
    grid_m point of the terrain: (xs, ys, slip nx x ny)."""
    x0, y0 = terr.origin_xy
    xs = np.arange(x0 + 2.0, x0 + (terr.shape[0] - 1) * terr.cell_m - 2.0, grid_m)
    ys = np.arange(y0 + 2.0, y0 + (terr.shape[1] - 1) * terr.cell_m - 2.0, grid_m)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    truth = types.SimpleNamespace(height=terr.height, classes=terr.classes, origin_xy=terr.origin_xy, cell_m=terr.cell_m,
                                  class_names=classes.CLASSES)
    out = np.empty(len(pts))
    # every point driven along `heading`: seen from 1 km behind it
    back = np.array([np.cos(heading), np.sin(heading)]) * 1000.0
    for k in range(0, len(pts), 4096):
        sl = slice(k, k + 4096)
        out[sl] = slip.vehicle_slip_toward(truth, pts[sl], pts[sl].mean(0) - back)
    return xs, ys, out.reshape(X.shape)


def detour_check(terr, start_xy, goal_xy, heading, cfg) -> dict:
    """What the simulator's truth says about a start-goal pair: metres of the straight line above HIGH_SLIP,
    its largest vehicle-scale tilt, and the shortest way (8-connected, DETOUR_GRID_M cells) on ground
    below HIGH_SLIP, below DETOUR_MAX_TILT_DEG and away from rocks taller than a step (ratio to the
    straight length; inf when none)."""
    from scipy import ndimage
    from scipy.sparse import csgraph, coo_matrix

    xs, ys, sl = truth_slip_grid(terr, heading)
    tilt = splanner.vehicle_tilt_deg(terr)
    length = float(np.hypot(goal_xy[0] - start_xy[0], goal_xy[1] - start_xy[1]))
    t = np.linspace(0.0, 1.0, int(length / 0.1) + 1)
    lx, ly = start_xy[0] + t * (goal_xy[0] - start_xy[0]), start_xy[1] + t * (goal_xy[1] - start_xy[1])
    line_slip = slip.vehicle_slip_toward(types.SimpleNamespace(height=terr.height, classes=terr.classes,
                                                               origin_xy=terr.origin_xy, cell_m=terr.cell_m,
                                                               class_names=classes.CLASSES),
                                         np.stack([lx, ly], 1), (start_xy[0] - 1000 * np.cos(heading),
                                                                 start_xy[1] - 1000 * np.sin(heading)))
    high_m = float((line_slip > HIGH_SLIP).mean() * length)
    line_tilt = float(terr.lookup_nearest(tilt, lx, ly).max())
    # free cells for the way around: low slip, moderate tilt, no tall rock within the rover's half-width
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    tall = np.zeros(terr.shape, bool)
    on = terr.rock_id >= 0
    tall[on] = terr.rocks["protrusion"][terr.rock_id[on]] > 0.3
    near_tall = ndimage.distance_transform_edt(~tall) * terr.cell_m < 1.4
    free = (sl <= HIGH_SLIP) & (terr.lookup_nearest(tilt, X, Y) < DETOUR_MAX_TILT_DEG) & ~terr.lookup_nearest(near_tall, X, Y)
    nx, ny = free.shape
    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, w = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = (slice(0, nx - di), slice(max(-dj, 0), ny - max(dj, 0)))
        b = (slice(di, nx), slice(max(dj, 0), ny - max(-dj, 0)))
        keep = free[a] & free[b]
        rows.append(idx[a][keep]), cols.append(idx[b][keep])
        w.append(np.full(int(keep.sum()), DETOUR_GRID_M * np.hypot(di, dj)))
    g = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(nx * ny, nx * ny)).tocsr()
    cell = lambda p: (int(np.clip(np.rint((p[0] - xs[0]) / DETOUR_GRID_M), 0, nx - 1)),       # noqa: E731
                      int(np.clip(np.rint((p[1] - ys[0]) / DETOUR_GRID_M), 0, ny - 1)))
    (si, sj), (gi, gj) = cell(start_xy), cell(goal_xy)
    way = float("inf")
    if free[si, sj] and free[gi, gj]:
        way = float(csgraph.dijkstra(g, directed=False, indices=int(idx[si, sj]))[idx[gi, gj]])
    return dict(straight_m=length, high_slip_m=high_m, max_tilt_deg=line_tilt, detour_m=way,
                detour_ratio=way / max(length, 1e-9), line_slip_max=float(np.nanmax(line_slip)))


def make_detour_mission(seed: int, index: int, *, length_m: float, preset: str = "default") -> Mission:
    """A mission of the detour family: the straight line climbs sandy, rippled ground that slips, below
    the tilt limit, with a firmer way around (docs/deploy.md).

    Drawn as the simulator draws a climbing sol: region DETOUR_REGION, the climb up the regional tilt
    (uphill within +-10 deg of the heading, climbed at 10-14 deg, obliquely where steeper), class
    biases DETOUR_POLICY, ripples across the line; then kept only if `detour_check` on the simulator's
    truth finds >= DETOUR_MIN_HIGH_SLIP of the straight line (and >= 1 m) above HIGH_SLIP, its tilt below
    DETOUR_MAX_TILT_DEG, and a way around below HIGH_SLIP of at most DETOUR_MAX_RATIO x its length;
    otherwise the next draw of the same mission's seed sequence (at most DETOUR_TRIES). No model
    output is looked at.
    """
    cfg = get_config(preset)
    region, pol = DETOUR_REGION, DETOUR_POLICY
    for attempt in range(DETOUR_TRIES):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 88_000 + int(index), attempt]))
        heading = float(rng.uniform(-np.pi, np.pi))
        uphill = heading + np.deg2rad(rng.uniform(-10.0, 10.0))
        pitch = rng.uniform(*pol["climb_pitch_deg"])
        across = heading + np.deg2rad(rng.uniform(-30.0, 30.0))
        bounds = sworld._bounds(cfg, heading, length_m)
        terr = make_terrain(rng, cfg, region, bounds, bias_shift=pol["bias"], uphill_azimuth=uphill, climb_pitch_deg=pitch,
                            crest_normal=across, ripple_height_m=pol["ripple_height_m"])
        wheel_bad, _ = splanner.hazard_maps(terr, wheel_margin_m=cfg.planner.wheel_margin_m, belly_limit_m=cfg.rocks.belly_limit_m)
        goal = splanner.refine_goal(terr, (length_m * np.cos(heading), length_m * np.sin(heading)), wheel_bad,
                                    splanner.vehicle_tilt_deg(terr))
        chk = detour_check(terr, (0.0, 0.0), goal, heading, cfg)
        chk["attempt"] = attempt
        if (chk["high_slip_m"] >= max(DETOUR_MIN_HIGH_SLIP * chk["straight_m"], 1.0) and chk["max_tilt_deg"] < DETOUR_MAX_TILT_DEG
                and chk["detour_ratio"] <= DETOUR_MAX_RATIO):
            break
    else:
        raise NoMission(f"no detour mission in {DETOUR_TRIES} draws (seed {seed}, index {index}, {length_m} m)")
    scene, sun, truth = _scene_sun_truth(rng, terr, cfg)
    return Mission(seed=int(seed), index=int(index), region=region, route="sandy_climb_detour", terrain=terr, truth=truth,
                   scene=scene, sun=sun, start=(0.0, 0.0, heading), goal=(float(goal[0]), float(goal[1])),
                   cfg=cfg, family="detour", detour=chk)


def _height_fn(terr):
    return lambda x, y: terr.sample(terr.height, x, y)


def true_pose(terr, x, y, yaw):
    """The rover's pose on the ground at (x, y, yaw): the simulator's suspension solution."""
    u, _, _, _ = rover.solve_pose(_height_fn(terr), np.array([[x, y]]), np.array([yaw]))
    q = rover.quaternion(u, np.array([yaw]))[0]
    return frames.Pose(np.array([x, y, u[0, 0]]), q, frame="ROVER_NAV_FRAME", reference="SITE_FRAME"), u[0]


def wheel_ground_points(x, y, yaw, u_6) -> np.ndarray:
    """Ground under the rover's six wheels from its own state (pose, rocker and bogie angles).

    The cameras cannot see under the rover, so without these the ground it stands on would be
    unknown; a rover knows it from its attitude and suspension encoders (telemetry `rocker_bogie`).
    """
    c = rover.wheel_centres_site(np.array([[x, y]]), np.array([yaw]), u_6[None, :])[0]      # 6 x 3
    da, db = np.meshgrid(np.linspace(-0.25, 0.25, 11), np.linspace(-0.15, 0.15, 7), indexing="ij")   # ~3 per 0.1 m cell
    ca, sa = np.cos(yaw), np.sin(yaw)
    px = c[:, None, 0] + (ca * da - sa * db).ravel()
    py = c[:, None, 1] + (sa * da + ca * db).ravel()
    pz = np.repeat(c[:, 2:3] + rover.WHEEL_RADIUS_M, da.size, 1)
    return np.stack([px.ravel(), py.ravel(), pz.ravel()], 1)


def footprint_fill_points(hm: heightmap.HeightMap, wheel_pts_Px3, x, y, radius_m) -> np.ndarray:
    """Points on the plane through the rover's wheel ground points, on the never-seen cells within radius_m.

    The cameras cannot see under the rover; the ground it stands on is the plane of its six wheel
    contacts (what it turns in place on). Cells with stereo data keep theirs.
    """
    A = np.c_[np.ones(len(wheel_pts_Px3)), wheel_pts_Px3[:, 0] - x, wheel_pts_Px3[:, 1] - y]
    coef = np.linalg.lstsq(A, wheel_pts_Px3[:, 2], rcond=None)[0]
    g = np.arange(-radius_m, radius_m + 1e-9, hm.cell_m / 2)
    gx, gy = np.meshgrid(x + g, y + g, indexing="ij")
    gx, gy = gx.ravel(), gy.ravel()
    keep = np.hypot(gx - x, gy - y) <= radius_m
    i, j = hm.cell_index(gx, gy)
    keep &= hm.contains(gx, gy)
    keep[keep] &= ~hm.known[i[keep], j[keep]]
    gx, gy = gx[keep], gy[keep]
    return np.stack([gx, gy, coef[0] + coef[1] * (gx - x) + coef[2] * (gy - y)], 1)


LEARNED_HAZARDS = ("hazard", "q50")


class MedianSlip:
    """A Predictor whose hazard is its quantile readout's q50 (the predicted median slip) instead of the
    readout's max(q90 - q10, q50): `launch.py drive --learned-hazard q50`. The uncertainty term q90 - q10
    carried next to no slip on the tuning seed's detour images (`drive --agreement`, docs/deploy.md)."""

    def __init__(self, predictor):
        self.predictor = predictor
        self.needs_range = getattr(predictor, "needs_range", False)

    def __call__(self, images, range_image=None, *, output="hazard", **kw):
        if output not in ("hazard", "quantiles"):
            raise ValueError(f"output must be 'hazard' or 'quantiles', got {output!r}")
        q = self.predictor(images, range_image, output="quantiles", **kw)
        return q if output == "quantiles" else q[..., 1]

    def describe(self) -> dict:
        return {**self.predictor.describe(), "hazard": "q50"}


def learned_hazard(predictor, left, depth_HxW, pose: frames.Pose, left_m, **kw) -> np.ndarray:
    """The trained run's hazard of the left image; a run on stereo geometry channels also gets the
    frame's stereo range (the one the maps use) and the rover's attitude, as the features job fed it.
    kw: passed on (output="quantiles" for the readout's quantiles)."""
    if getattr(predictor, "needs_range", False):
        return predictor(left, depth_HxW, quaternion=pose.quaternion, camera_model=left_m, **kw)
    return predictor(left, **kw)


def oracle_hazard(mission: Mission, rays, pose: frames.Pose, range_truth_HxW) -> np.ndarray:
    """Truth vehicle-scale slip of the ground each pixel sees (NaN: sky), on every ORACLE_BIN-th pixel, repeated."""
    o, d = rays[0][0], rays[1][0]                          # left camera, ROVER_NAV, H x W x 3
    H, W = range_truth_HxW.shape
    b = ORACLE_BIN
    t = range_truth_HxW[b // 2::b, b // 2::b]
    p = o[b // 2::b, b // 2::b] + t[..., None] * d[b // 2::b, b // 2::b]
    site = pose.apply(np.where(np.isfinite(p), p, 0.0).reshape(-1, 3))
    val = slip.vehicle_slip_toward(mission.truth, site[:, :2], pose.position[:2]).reshape(t.shape)
    val[~np.isfinite(t)] = np.nan
    return np.repeat(np.repeat(val, b, 0), b, 1)[:H, :W].astype(np.float32)


def execute(mission: Mission, x, y, yaw, turn, kappa, length_m):
    """Turn in place, then drive `length_m` along an arc of curvature kappa; physics and scores of the step."""
    terr = mission.terrain
    h = _height_fn(terr)
    yaw1 = yaw + turn
    n = max(int(round(length_m / STEP_M)), 1)
    s = np.arange(0, n + 1) * (length_m / n)
    px, py, pyaw = dplanner._arc(x, y, yaw1, kappa, s)
    xy = np.stack([px, py], 1)
    u, centres, contacts, _ = rover.solve_pose(h, xy, pyaw)
    cls_fn = lambda a, b: terr.lookup_nearest(terr.classes, a, b)       # noqa: E731
    s_long, s_lat, _ = slip.wheel_slip(h, cls_fn, u, contacts, pyaw)
    sv = slip.vehicle_slip(s_long, s_lat)
    ds = np.diff(s)
    seg_slip = 0.5 * (sv[1:] + sv[:-1])
    drive_s = float((ds / (1.0 - np.clip(0.5 * (s_long[1:] + s_long[:-1]), 0, 0.95))).sum() / mission.cfg.drive.wheel_speed_mps)
    # rock contacts: a wheel resting on a rock the simulator's operators never drive over
    rid = terr.lookup_nearest(terr.rock_id, contacts[..., 0], contacts[..., 1])
    prot = np.where(rid >= 0, terr.rocks["protrusion"][np.maximum(rid, 0)], 0.0)
    hit = prot >= splanner.WHEEL_HAZARD_M
    contacts_list = sorted({(int(r), float(pr)) for r, pr in zip(rid[hit], prot[hit])})
    # belly clearance from the solved pose against the truth terrain
    R = frames.euler_to_matrix(u[:, 1], u[:, 2], pyaw)
    bp = ace.belly_points()
    b3 = np.concatenate([bp, np.full((len(bp), 1), -ace.BELLY_UP_M)], 1)
    pts = np.concatenate([xy, u[:, :1]], 1)[:, None, :] + np.einsum("nij,bj->nbi", R, b3)
    clearance = float((-pts[..., 2] - h(pts[..., 0], pts[..., 1])).min())
    return dict(x=float(px[-1]), y=float(py[-1]), yaw=float(pyaw[-1]), xy=xy, slip_N=seg_slip, ds_N=ds,
                yaw_N=0.5 * (pyaw[1:] + pyaw[:-1]),
                time_s=drive_s + abs(turn) / TURN_RATE_RAD_S + mission.cfg.drive.stop_s,
                rock_contacts=contacts_list, min_clearance_m=clearance,
                max_tilt_deg=float(np.degrees(frames.tilt(u[:, 1], u[:, 2])).max()),
                mean_slip=float((seg_slip * ds).sum() / max(ds.sum(), 1e-9)))


MAX_LOOKS_IN_ROW = 2              # look-arounds (turn in place, image again) before a planner fault stands

VO_DRIFT_DEFAULT = (0.01, 0.02)   # drift rate range, fraction of distance driven (docs/deploy.md)


def vo_drift_rate(mission: Mission, rate_range) -> tuple[float, float]:
    """(rate, direction) of one mission's visual-odometry drift: rate uniform in rate_range (fraction of
    the distance driven), direction uniform in the rover's frame (0 = along its heading). Seeded by the
    mission alone, so every mode of a mission drifts alike."""
    lo, hi = (float(v) for v in rate_range)
    if not (0.0 <= lo <= hi < 1.0):
        raise ValueError(f"vo_drift: expected 0 <= lo <= hi < 1, got {rate_range!r}")
    rng = np.random.default_rng(np.random.SeedSequence([mission.seed, mission.index, 31_337]))
    return float(rng.uniform(lo, hi)), float(rng.uniform(-np.pi, np.pi))


def vo_drift_step(err_xy, rate, direction, yaw_N, ds_N) -> np.ndarray:
    """The position error after driving steps ds_N at true headings yaw_N: each step adds rate x ds along
    `direction` in the rover's frame (a VO scale and heading bias); |error| = rate x distance on a straight line."""
    a = np.asarray(yaw_N, np.float64) + direction
    ds = np.asarray(ds_N, np.float64)
    return np.asarray(err_xy, np.float64) + rate * np.array([(ds * np.cos(a)).sum(), (ds * np.sin(a)).sum()])


def drive(mission: Mission, mode: str, params: costmap.Params, *, predictor=None, max_cycles=None, keep_maps=False,
          log=None, vo_drift=None) -> dict:
    """One drive of `mission` in `mode`; the per-mission record (module docstring).

    vo_drift: None (the rover knows its true pose) or a (lo, hi) rate range: the pose the rover maps,
    plans and decides with is the truth plus a drift growing at a seeded rate (`vo_drift_rate`) of
    the distance driven. The physics, the rendering and the scores use the truth; a drive succeeds
    when the rover truly ends within goal_tolerance_m (it stops where it believes it is there).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode == "learned" and predictor is None:
        raise ValueError("mode 'learned' needs a predictor (jtrav.inference.Predictor)")

    if mode == "learned":
        params = params.for_learned()
    cfg = mission.cfg
    cam = camera.from_config(cfg)
    left_m, right_m = camera.navcam_pair(**cam)
    rays = camera.pixel_rays(**cam)
    table = heightmap.RayTable.from_model(left_m)
    pixel_rad = float(1.0 / np.linalg.norm(np.cross(left_m.A, left_m.H)))
    x0, x1, y0, y1 = mission.terrain.origin_xy[0], None, mission.terrain.origin_xy[1], None
    nx, ny = mission.terrain.shape
    x1, y1 = x0 + (nx - 1) * mission.terrain.cell_m, y0 + (ny - 1) * mission.terrain.cell_m
    hm = heightmap.HeightMap.covering(x0, x1, y0, y1, cell_m=params.heightmap_cell_m)
    tree = dplanner.build_tree(params)
    x, y, yaw = mission.start
    gx, gy = mission.goal
    straight = float(np.hypot(gx - x, gy - y))
    max_cycles = max_cycles or int(np.ceil(3.0 * straight / params.drive_step_m)) + 5
    rec = dict(seed=mission.seed, mission=mission.index, region=mission.region, route=mission.route,
               family=mission.family, mode=mode,
               straight_m=straight, success=False, end="max_cycles", faults=[], path_m=0.0, time_s=0.0,
               rock_contacts=[], min_clearance_m=np.inf, max_tilt_deg=0.0, cycles=0, plan_s=[], sense_s=[], looks=[])
    looks_in_row = 0
    vo_rate, vo_dir = vo_drift_rate(mission, vo_drift) if vo_drift is not None else (0.0, 0.0)
    err = np.zeros(2)                        # believed - true position (SITE x, y)
    xy_all, slip_all, ds_all = [np.array([[x, y]])], [], []
    best = [straight]
    cm = None
    for cycle in range(max_cycles):
        ex, ey = float(x + err[0]), float(y + err[1])           # where the rover believes it is
        dist = float(np.hypot(gx - ex, gy - ey))
        best.append(min(best[-1], dist))
        if dist <= params.goal_tolerance_m:
            rec["success"], rec["end"] = True, "goal"
            break
        if len(best) > 9 and best[-9] - best[-1] < 0.5:
            rec["end"] = "stalled"
            break
        t0 = time.perf_counter()
        pose, u_now = true_pose(mission.terrain, x, y, yaw)
        noise = np.random.default_rng(np.random.SeedSequence([mission.seed, mission.index, cycle]))
        left, right, rng_truth, _ = render.render_pair(mission.scene, rays, pose.rotation(), pose.position, mission.sun[0],
                                                       mission.sun[1], cfg, noise, pixel_rad=pixel_rad)
        depth = stereo.stereo_range(left, right, left_m, right_m)
        hazard = None
        if mode == "learned":
            hazard = learned_hazard(predictor, left, depth, pose, left_m)
        elif mode == "oracle":
            hazard = oracle_hazard(mission, rays, pose, rng_truth)
        t1 = time.perf_counter()
        believed = frames.Pose(pose.position + np.array([err[0], err[1], 0.0]), pose.quaternion, frame=pose.frame,
                               reference=pose.reference) if vo_drift is not None else pose
        hm.add_image(table, depth, believed, hazard, max_range_m=params.max_range_m,
                     max_hazard_range_m=params.max_hazard_range_m)
        wheels = wheel_ground_points(ex, ey, yaw, u_now)
        hm.add_points(wheels)
        hm.add_points(footprint_fill_points(hm, wheels, ex, ey, params.blind_radius_m))
        cm = costmap.terrain_analysis(hm, params)
        try:
            choice = dplanner.plan(tree, (ex, ey, yaw), hm, cm, (gx, gy), params)
        except dplanner.PlannerFault as fault:
            if fault.look_turn is not None and looks_in_row < MAX_LOOKS_IN_ROW:
                # look-around: the best path failed only on unseen ground; turn in place toward it and image again
                yaw += fault.look_turn
                looks_in_row += 1
                rec["looks"].append(dict(cycle=cycle, turn_deg=round(float(np.degrees(fault.look_turn)), 1), code=fault.code))
                rec["time_s"] += abs(fault.look_turn) / TURN_RATE_RAD_S + cfg.drive.stop_s
                rec["cycles"] = cycle + 1
                if log:
                    log(f"  {mode} cycle {cycle}: {fault.code} on unseen ground; look-around, turn "
                        f"{np.degrees(fault.look_turn):+.0f} deg")
                continue
            rec["faults"].append(dict(code=fault.code, cycle=cycle, x=x, y=y, message=str(fault)))
            rec["end"] = f"fault:{fault.code}"
            break
        looks_in_row = 0
        rec["plan_s"].append(time.perf_counter() - t1)
        rec["sense_s"].append(t1 - t0)
        step = execute(mission, x, y, yaw, choice["turn"], float(choice["kappa"][0]), min(params.drive_step_m, dist))
        if vo_drift is not None:
            err = vo_drift_step(err, vo_rate, vo_dir, step["yaw_N"], step["ds_N"])
        x, y, yaw = step["x"], step["y"], step["yaw"]
        xy_all.append(step["xy"][1:])
        slip_all.append(step["slip_N"]), ds_all.append(step["ds_N"])
        rec["time_s"] += step["time_s"]
        rec["cycles"] = cycle + 1
        rec["min_clearance_m"] = min(rec["min_clearance_m"], step["min_clearance_m"])
        rec["max_tilt_deg"] = max(rec["max_tilt_deg"], step["max_tilt_deg"])
        for rid, prot in step["rock_contacts"]:
            if rid not in [c["rock"] for c in rec["rock_contacts"]]:
                rec["rock_contacts"].append(dict(rock=rid, protrusion_m=round(prot, 3), cycle=cycle, x=round(x, 2), y=round(y, 2)))
        if log:
            log(f"  {mode} cycle {cycle}: at ({x:.1f}, {y:.1f}), {dist:.1f} m to go, step slip {step['mean_slip']:.3f}, "
                f"{len(choice['checks'])} ACE checks")
        if step["mean_slip"] > cfg.drive.slip_limit:
            rec["faults"].append(dict(code="SLIP_LIMIT", cycle=cycle, x=x, y=y,
                                      message=f"mean slip {step['mean_slip']:.2f} over the step > {cfg.drive.slip_limit}"))
            rec["end"] = "fault:SLIP_LIMIT"
            break
    else:
        rec["end"] = "max_cycles"
    true_dist = float(np.hypot(gx - x, gy - y))
    if vo_drift is not None:
        # the rover stopped where it believed the goal was; success is judged on where it truly is
        rec["success"] = true_dist <= params.goal_tolerance_m
        if rec["end"] == "goal" and not rec["success"]:
            rec["end"] = "goal_missed_vo"
    elif not rec["success"] and true_dist <= params.goal_tolerance_m:
        rec["success"], rec["end"] = True, "goal"
    rec["vo_drift_rate"], rec["vo_error_m"] = vo_rate, float(np.hypot(*err))
    sl = np.concatenate(slip_all) if slip_all else np.zeros(0)
    ds = np.concatenate(ds_all) if ds_all else np.zeros(0)
    rec["path_m"] = float(ds.sum())
    rec["mean_slip"] = float((sl * ds).sum() / ds.sum()) if ds.sum() > 0 else float("nan")
    rec["high_slip_m"] = float(ds[sl > HIGH_SLIP].sum())
    rec["max_slip"] = float(sl.max()) if sl.size else float("nan")
    rec["final_distance_m"] = float(np.hypot(gx - x, gy - y))
    rec["n_rock_contacts"] = len(rec["rock_contacts"])
    rec["belly_contact"] = bool(rec["min_clearance_m"] < 0)
    rec["plan_s_median"] = float(np.median(rec["plan_s"])) if rec["plan_s"] else float("nan")
    rec["sense_s_median"] = float(np.median(rec["sense_s"])) if rec["sense_s"] else float("nan")
    del rec["plan_s"], rec["sense_s"]
    rec["path_xy"] = np.concatenate(xy_all).round(3).tolist()
    if keep_maps and cm is not None:
        rec["_costmap"] = cm
    return rec


def hazard_pixels(predictor, missions, params: costmap.Params, *, poses_per_mission: int = 4, parts=False):
    """(learned, oracle, truth range) of every pixel within max_hazard_range_m of the stereo pairs taken
    along each mission's straight start-goal line (poses_per_mission of them, facing the goal).
    parts: learned is N x 3, the hazard and the two parts of the quantile readout it is the larger
    of, q50 and q90 - q10 (`jtrav.losses.traversability`)."""
    cfg = missions[0].cfg
    cam = camera.from_config(cfg)
    left_m, right_m = camera.navcam_pair(**cam)
    rays = camera.pixel_rays(**cam)
    pixel_rad = float(1.0 / np.linalg.norm(np.cross(left_m.A, left_m.H)))
    learned, oracle, ranges = [], [], []
    for m in missions:
        x0, y0, _ = m.start
        for f in np.linspace(0.0, 0.75, poses_per_mission):
            x, y = x0 + f * (m.goal[0] - x0), y0 + f * (m.goal[1] - y0)
            yaw = float(np.arctan2(m.goal[1] - y, m.goal[0] - x))
            pose, _ = true_pose(m.terrain, x, y, yaw)
            left, right, rng_truth, _ = render.render_pair(m.scene, rays, pose.rotation(), pose.position, m.sun[0],
                                                           m.sun[1], m.cfg, np.random.default_rng(0), pixel_rad=pixel_rad)
            orc = oracle_hazard(m, rays, pose, rng_truth)
            ok = np.isfinite(orc) & (rng_truth <= params.max_hazard_range_m)
            depth = None
            if getattr(predictor, "needs_range", False):
                depth = stereo.stereo_range(left, right, left_m, right_m)
            h = learned_hazard(predictor, left, depth, pose, left_m)[ok]
            if parts:
                q = learned_hazard(predictor, left, depth, pose, left_m, output="quantiles")[ok]
                h = np.stack([h, q[:, 1], q[:, 2] - q[:, 0]], 1)
            learned.append(h), oracle.append(orc[ok])
            ranges.append(rng_truth[ok])
    return np.concatenate(learned), np.concatenate(oracle), np.concatenate(ranges)


def draw_missions(seed: int, indices, *, length_m: float, preset="default", families=("default",)) -> list:
    """The missions of each family at `indices` (a detour world the draws do not find is left out)."""
    out = []
    for fam in families:
        for i in indices:
            try:
                out.append(make_mission(seed, i, length_m=length_m, preset=preset, family=fam))
            except NoMission:
                continue
    return out


def calibrate_learned(predictor, seed: int, indices, params: costmap.Params, *, length_m: float, preset="default",
                      poses_per_mission: int = 4, families=("default",)) -> dict:
    """The learned_* hazard parameters by quantile mapping onto the oracle's, on tuning missions.

    On the pixels of `hazard_pixels` (stereo pairs along each mission's start-goal line, within
    max_hazard_range_m), a learned threshold (or maximum) is the learned hazard at the quantile where the
    oracle's hazard reaches avg_hazard_cost_threshold (or max_global_avg_hazard), and the weight
    is scaled so that both modes give the same cost at their maximum. Missions of each of `families`
    (a detour world the draws do not find is skipped). Returns the three values, the quantiles and
    the pixels' agreement (`hazard_agreement`).
    """
    missions = draw_missions(seed, indices, length_m=length_m, preset=preset, families=families)
    lh, oh, rh = hazard_pixels(predictor, missions, params, poses_per_mission=poses_per_mission)
    q_thr = float((oh <= params.avg_hazard_cost_threshold).mean())
    q_max = float((oh <= params.max_global_avg_hazard).mean())
    thr, top = (float(np.quantile(lh, min(q, 1.0))) for q in (q_thr, q_max))
    if q_max >= 1.0:          # the oracle never reaches its maximum on these pixels: keep the learned tail out too
        top = float(lh.max()) * 1.5
    span_o = params.max_global_avg_hazard - params.avg_hazard_cost_threshold
    weight = params.avg_hazard_cost_weight * span_o / max(top - thr, 1e-9)
    return dict(learned_avg_hazard_cost_threshold=thr, learned_avg_hazard_cost_weight=float(weight),
                learned_max_global_avg_hazard=top, quantile_threshold=q_thr, quantile_max=q_max, pixels=int(lh.size),
                missions=[dict(family=m.family, mission=m.index) for m in missions], seed=int(seed),
                agreement=hazard_agreement(lh, oh, rh, threshold=thr, top=top, params=params))


def readout_agreement(predictor, missions, params: costmap.Params, *, poses_per_mission: int = 4) -> dict:
    """`hazard_agreement` of the learned hazard and, apart, of its q50 and q90 - q10, on `hazard_pixels`;
    the hazard's with the parameters' learned_* threshold and maximum."""
    lh, oh, rh = hazard_pixels(predictor, missions, params, poses_per_mission=poses_per_mission, parts=True)
    out = dict(missions=[dict(family=m.family, mission=m.index, seed=m.seed) for m in missions], pixels=int(len(oh)),
               share_hazard_is_q50=float(np.mean(lh[:, 0] == lh[:, 1])))
    for k, name in enumerate(("hazard", "q50", "q90-q10")):
        thr, top = ((params.learned_avg_hazard_cost_threshold, params.learned_max_global_avg_hazard) if k == 0
                    else (np.inf, np.inf))
        a = hazard_agreement(lh[:, k], oh, rh, threshold=thr, top=top, params=params)
        if k:        # the calibration shares say nothing of a part
            for band in a.values():
                del band["high_above_threshold"], band["top_above_top"]
        out[name] = a
    for name, sel in (("at_slip_above_0.2", oh > HIGH_SLIP), ("at_slip_below_0.05", oh < 0.05)):
        out[f"hazard_quantiles_{name}"] = ({str(q): float(np.quantile(lh[sel, 0], q)) for q in (0.1, 0.5, 0.9)}
                                           if sel.any() else None)
    return out


def _auroc(score_N, positive_N) -> float:
    """Area under the ROC curve by ranks (ties share their mean rank); NaN with one class only."""
    from scipy import stats

    n_pos = int(positive_N.sum())
    n_neg = positive_N.size - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    r = stats.rankdata(score_N)
    return float((r[positive_N].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def hazard_agreement(learned_N, oracle_N, range_N, *, threshold, top, params: costmap.Params) -> dict:
    """How the learned hazard's pixels agree with the oracle's (the truth slip they stand for), in range bands.

    Per band (0-3 m, 3 m to max_hazard_range_m, and all): pixels, the share with oracle slip above
    HIGH_SLIP, Spearman rho of learned against oracle, AUROC of the learned hazard for oracle >
    HIGH_SLIP, and two checks of the calibration: of the pixels above HIGH_SLIP, the share the
    learned hazard puts above its cost threshold (`threshold`), and of those above the oracle's
    max_global_avg_hazard, the share it puts above its own (`top`). A link of the closed loop that
    fails shows here: a hazard that does not rank slip (rho, AUROC) or a scale that does not reach
    the cost (the shares)."""
    from scipy import stats

    out = {}
    for name, lo, hi in (("0-3 m", 0.0, 3.0), (f"3-{params.max_hazard_range_m:g} m", 3.0, params.max_hazard_range_m),
                         ("all", 0.0, np.inf)):
        sel = (range_N >= lo) & (range_N < hi) if np.isfinite(hi) else np.ones(range_N.shape, bool)
        lh, oh = learned_N[sel], oracle_N[sel]
        high, top_o = oh > HIGH_SLIP, oh > params.max_global_avg_hazard
        rho = float(stats.spearmanr(lh, oh)[0]) if lh.size > 2 and np.ptp(oh) > 0 else float("nan")
        out[name] = dict(pixels=int(lh.size), high_share=float(high.mean()) if lh.size else float("nan"), rho=rho,
                         auroc_high=_auroc(lh, high),
                         high_above_threshold=float((lh[high] > threshold).mean()) if high.any() else float("nan"),
                         top_above_top=float((lh[top_o] > top).mean()) if top_o.any() else float("nan"))
    return out


# ---------------------------------------------------------------- summaries
def summarize(records: list[dict], modes) -> dict:
    """Per mode: means over missions; paired differences of each mode against geometry (mean, 95% CI)."""
    from scipy import stats

    by = {m: sorted((r for r in records if r["mode"] == m), key=lambda r: (r.get("family", "default"), r["mission"]))
          for m in modes}
    keys = ("path_m", "time_s", "mean_slip", "high_slip_m", "max_slip")
    out = dict(modes={}, paired={})
    for m, rs in by.items():
        out["modes"][m] = dict(
            missions=len(rs), success=sum(r["success"] for r in rs), faults=sum(len(r["faults"]) for r in rs),
            rock_contacts=sum(r["n_rock_contacts"] for r in rs), belly_contacts=sum(r["belly_contact"] for r in rs),
            high_slip_m_total=float(sum(r["high_slip_m"] for r in rs)),
            **{k: float(np.nanmean([r[k] for r in rs])) if rs else float("nan") for k in keys})
    base = by.get("geometry")
    for m in modes:
        if m == "geometry" or not base:
            continue
        pairs = {}
        if [(r.get("family"), r["mission"]) for r in base] != [(r.get("family"), r["mission"]) for r in by[m]]:
            raise ValueError(f"mode {m!r} and geometry were not driven on the same missions")
        for k in keys + ("success",):
            d = np.array([float(b[k]) - float(a[k]) for a, b in zip(base, by[m])], np.float64)
            d = d[np.isfinite(d)]
            if d.size >= 2:
                half = float(stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size))
            else:
                half = float("nan")
            pairs[k] = dict(mean=float(d.mean()) if d.size else float("nan"), ci95=half, n=int(d.size),
                            better=int((d < 0).sum()), worse=int((d > 0).sum()))
        out["paired"][f"{m} - geometry"] = pairs
    return out


def format_table(records: list[dict], summary: dict) -> str:
    lines = ["| mode | missions | success | path (m) | time (s) | mean slip | m above 0.2 (total) | max slip | faults | rock contacts | belly contacts |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for m, s in summary["modes"].items():
        lines.append(f"| {m} | {s['missions']} | {s['success']} | {s['path_m']:.2f} | {s['time_s']:.0f} | {s['mean_slip']:.4f} | "
                     f"{s['high_slip_m_total']:.1f} | {s['max_slip']:.3f} | {s['faults']} | {s['rock_contacts']} | {s['belly_contacts']} |")
    for name, pairs in summary["paired"].items():
        lines += ["", f"paired differences, {name} (mean +- 95% CI over missions; better/worse = missions where it is lower/higher):",
                  "| quantity | mean difference | 95% CI half-width | lower | higher |", "| --- | ---: | ---: | ---: | ---: |"]
        for k, d in pairs.items():
            lines.append(f"| {k} | {d['mean']:+.4f} | {d['ci95']:.4f} | {d['better']} | {d['worse']} |")
    return "\n".join(lines)


def summarize_families(records: list[dict], modes) -> dict:
    """`summarize` per mission family and over all of them ('all')."""
    fams = sorted({r.get("family", "default") for r in records})
    out = {f: summarize([r for r in records if r.get("family", "default") == f], modes) for f in fams}
    out["all"] = summarize(records, modes)
    return out


def format_missions(records: list[dict]) -> str:
    lines = ["| family | mission | region | route | mode | end | path (m) | mean slip | m > 0.2 | faults | rock contacts |",
             "| --- | --- | --- | --- | --- | --- | ---: | ---: | ---: | --- | --- |"]
    for r in sorted(records, key=lambda r: (r.get("family", "default"), r["mission"], MODES.index(r["mode"]))):
        f = "; ".join(f"{x['code']} at cycle {x['cycle']}" for x in r["faults"]) or "-"
        c = "; ".join(f"rock {x['rock']} ({x['protrusion_m']} m) cycle {x['cycle']}" for x in r["rock_contacts"]) or "-"
        lines.append(f"| {r.get('family', 'default')} | {r['mission']} | {r['region']} | {r['route']} | {r['mode']} | {r['end']} | {r['path_m']:.1f} | "
                     f"{r['mean_slip']:.3f} | {r['high_slip_m']:.1f} | {f} | {c} |")
    return "\n".join(lines)


def figure(mission: Mission, recs: dict, path) -> None:
    """One mission's final cost maps (average hazard, cost) per mode with the three driven paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = [m for m in MODES if m in recs]
    fig, axes = plt.subplots(2, len(modes), figsize=(4.2 * len(modes), 7.5), squeeze=False)
    colours = dict(geometry="tab:blue", learned="tab:orange", oracle="tab:green")
    for k, m in enumerate(modes):
        cm = recs[m]["_costmap"]
        ext = (cm.origin_xy[1] - cm.cell_m / 2, cm.origin_xy[1] + (cm.shape[1] - 0.5) * cm.cell_m,
               cm.origin_xy[0] - cm.cell_m / 2, cm.origin_xy[0] + (cm.shape[0] - 0.5) * cm.cell_m)
        for row, (field, title, kw) in enumerate(((cm.avg_hazard, "average hazard", dict(vmin=0, vmax=0.5, cmap="magma")),
                                                   (np.where(cm.untraversable, np.nan, cm.cost), "cost per m (white: untraversable)",
                                                    dict(vmin=0, vmax=6, cmap="viridis")))):
            ax = axes[row, k]
            im = ax.imshow(field, origin="lower", extent=ext, **kw)
            for mm in modes:
                p = np.array(recs[mm]["path_xy"])
                ax.plot(p[:, 1], p[:, 0], color=colours[mm], lw=1.6 if mm == m else 0.8, label=mm)
            ax.plot(mission.goal[1], mission.goal[0], "w*", ms=10)
            ax.set_title(f"{m}: {title}", fontsize=9)
            ax.set_xlabel("y east (m)"), ax.set_ylabel("x north (m)")
            fig.colorbar(im, ax=ax, shrink=0.8)
        axes[0, k].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"mission {mission.index} (seed {mission.seed}, {mission.region}, route {mission.route}): final cost maps and "
                 f"the three driven paths", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
