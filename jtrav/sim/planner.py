"""Drive paths as a planner would choose them: arcs scored for hazards, terrain and progress.

Like ENav/GESTALT (PIA26073: ENav scores candidate paths of ~6 m), each step scores a fan
of constant-curvature arcs from the current pose and drives a short piece of the best one. Wheels
never touch a rock that is a geometric hazard; rocks taller than the belly limit never pass under
the body; a human planner's taste is in the class costs, set per sol by its route policy (`ROUTES`):
sand avoided, or accepted, or a ripple field crossed, or a sandy slope climbed.
"""

import numpy as np
from scipy import ndimage

from jtrav.sim import classes, rover

WHEEL_HAZARD_M = 0.15     # rocks protruding this much are never driven over (approximation)

# Route policies: what the operators ask of a sol's drive (docs/sim.md, with the drives they are
# modelled on). `cost`: class -> (lo, hi) planner cost per metre drawn per sol, overriding the
# class record's; `bias`: class -> log-odds added to the region's (where the drive goes); `climb`:
# the goal lies up the regional slope, climbed at a pitch drawn from `climb_pitch_deg` (obliquely
# where the slope is steeper: below sand's sharp slip transition at ~17 deg, Heverly et al. 2013);
# `across_crests`: the ripple crests lie across the drive (+-30 deg), the field is in the way;
# `ripple_height_m`: the bedforms crossed are Hidden Valley-sized (~0.2 m, Arvidson et al. 2017).
ROUTES = {
    "avoid_sand": dict(cost=dict(sand=(1.2, 2.0)), bias={}, climb=False),
    "direct": dict(cost=dict(sand=(0.0, 1.2)), bias={}, climb=False),
    "cross_ripples": dict(cost=dict(sand=(0.0, 0.3), ripples=(0.1, 0.3), dune=(0.5, 1.0)), bias=dict(ripples=1.2, dune=0.5),
                          climb=False, across_crests=True, ripple_height_m=(0.08, 0.20)),
    "climb_sandy_slope": dict(cost=dict(sand=(0.0, 0.3)), bias=dict(sand=0.8), climb=True, climb_pitch_deg=(8.0, 14.0)),
}


def draw_route(rng, probabilities: dict) -> str:
    """One route policy name from {name: probability} (a region's entry of cfg.routes)."""
    names = sorted(probabilities)
    for n in names:
        if n not in ROUTES:
            raise KeyError(f"unknown route policy {n!r}; policies are {sorted(ROUTES)}")
    p = np.array([float(probabilities[n]) for n in names])
    if p.min() < 0 or p.sum() <= 0:
        raise ValueError(f"route probabilities must be >= 0 with a positive sum, got {dict(probabilities)}")
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def class_costs(rng, route: str) -> np.ndarray:
    """Planner cost per class (CLASSES order): the class records', with the route's draws."""
    cost_c = classes.table("planner_cost")
    for name, (lo, hi) in sorted(ROUTES[route]["cost"].items()):
        cost_c[classes.CLASS_INDEX[classes.get(name).name]] = rng.uniform(lo, hi)
    return cost_c


def hazard_maps(terrain, *, wheel_margin_m, belly_limit_m):
    """Boolean grids: where a wheel centre may not be, where the belly may not be."""
    prot = terrain.rocks["protrusion"]
    rid = terrain.rock_id
    on = rid >= 0
    tall = np.zeros(terrain.shape, bool)
    tall[on] = prot[rid[on]] >= WHEEL_HAZARD_M
    belly = np.zeros(terrain.shape, bool)
    belly[on] = prot[rid[on]] >= belly_limit_m
    cell = terrain.cell_m
    d_wheel = ndimage.distance_transform_edt(~tall) * cell
    d_belly = ndimage.distance_transform_edt(~belly) * cell
    # a wheel centre keeps half the wheel width plus the margin from the rock's footprint; the
    # sweep of consecutive centres covers the wheel's length along the path
    return d_wheel < rover.WHEEL_WIDTH_M / 2 + wheel_margin_m + cell, d_belly < 0.05 + cell


def vehicle_tilt_deg(terrain):
    """Tilt the rover would take, estimated from the slope of the height map at vehicle scale."""
    h = ndimage.gaussian_filter(terrain.height, 0.8 / terrain.cell_m, mode="reflect")
    gx, gy = np.gradient(h, terrain.cell_m)
    return np.rad2deg(np.arctan(np.hypot(gx, gy))).astype(np.float32)


def refine_goal(terrain, goal_xy, wheel_bad, tilt, *, radius_m=4.0):
    """The nearest good spot to the nominal goal: clear of hazards, not ripples or dunes, not steep."""
    r = int(radius_m / terrain.cell_m)
    u, v = (int(round(c)) for c in terrain.to_grid(*goal_xy))
    i0, i1 = max(u - r, 0), min(u + r + 1, terrain.shape[0])
    j0, j1 = max(v - r, 0), min(v + r + 1, terrain.shape[1])
    if i0 >= i1 or j0 >= j1:
        return goal_xy
    near_bad = ndimage.binary_dilation(wheel_bad[i0:i1, j0:j1], iterations=max(int(1.2 / terrain.cell_m), 1))
    bedform = np.isin(terrain.classes[i0:i1, j0:j1], classes.index_of(("ripples", "dune")))
    ok = ~near_bad & ~bedform & (tilt[i0:i1, j0:j1] < 15.0)
    if not ok.any():
        return goal_xy
    ii, jj = np.nonzero(ok)
    k = np.argmin((ii + i0 - u) ** 2 + (jj + j0 - v) ** 2)
    return (terrain.origin_xy[0] + (ii[k] + i0) * terrain.cell_m, terrain.origin_xy[1] + (jj[k] + j0) * terrain.cell_m)


def arc_poses(x, y, yaw, kappa_K, s_S):
    """Poses along arcs of curvature kappa from (x, y, yaw): K x S arrays (chord formula)."""
    k = kappa_K[:, None]
    s = s_S[None, :]
    half = k * s / 2
    chord = s * np.sinc(half / np.pi)
    return x + chord * np.cos(yaw + half), y + chord * np.sin(yaw + half), yaw + 2 * half


def _body_points():
    bx, by = np.meshgrid(np.linspace(-rover.BODY_HALF_LENGTH_M, rover.BODY_HALF_LENGTH_M, 6),
                         np.linspace(-rover.BODY_HALF_WIDTH_M, rover.BODY_HALF_WIDTH_M, 4), indexing="ij")
    return np.stack([bx.ravel(), by.ravel()], 1)


def _footprint(px, py, pyaw, local_Px2):
    c, s = np.cos(pyaw)[..., None], np.sin(pyaw)[..., None]
    return px[..., None] + c * local_Px2[:, 0] - s * local_Px2[:, 1], py[..., None] + s * local_Px2[:, 0] + c * local_Px2[:, 1]


def plan(terrain, start_xyyaw, goal_xy, cfg, rng, *, bounds, route="direct"):
    """Dense path samples (x, y, yaw) every cfg.drive.path_step_m, and why the drive ended."""
    pc = cfg.planner
    wheel_bad, belly_bad = hazard_maps(terrain, wheel_margin_m=pc.wheel_margin_m, belly_limit_m=cfg.rocks.belly_limit_m)
    tilt = vehicle_tilt_deg(terrain)
    cost_c = class_costs(rng, route)
    wheels = rover.WHEELS_6x3[:, :2]
    body = _body_points()
    x0, x1, y0, y1 = bounds
    edge = 2.0

    def score(x, y, yaw, kappas, lookahead):
        s = np.arange(1, int(round(lookahead / 0.1)) + 1) * 0.1
        px, py, pyaw = arc_poses(x, y, yaw, kappas, s)
        wx, wy = _footprint(px, py, pyaw, wheels)
        bxx, byy = _footprint(px, py, pyaw, body)
        blocked = terrain.lookup_nearest(wheel_bad, wx, wy).any(-1) | terrain.lookup_nearest(belly_bad, bxx, byy).any(-1)
        blocked |= terrain.lookup_nearest(tilt, px, py) > pc.max_tilt_deg
        blocked |= (px < x0 + edge) | (px > x1 - edge) | (py < y0 + edge) | (py > y1 - edge)
        first = np.where(blocked.any(1), blocked.argmax(1), len(s))          # samples before the first block
        cls = terrain.lookup_nearest(terrain.classes, wx, wy)
        terr = cost_c[cls].mean(-1) + (terrain.lookup_nearest(tilt, px, py) / pc.slope_cost_deg) ** 2
        free = np.arange(len(s))[None, :] < first[:, None]
        terr_cost = (terr * free).sum(1) * 0.1
        end = np.maximum(first - 1, 0)
        ex, ey = px[np.arange(len(kappas)), end], py[np.arange(len(kappas)), end]
        progress = np.hypot(ex - goal_xy[0], ey - goal_xy[1])
        total = progress + terr_cost + 6.0 * (1 - first / len(s))
        total[first * 0.1 < pc.advance_m + rover.WHEEL_RADIUS_M + 0.1] = np.inf
        return total

    goal_xy = refine_goal(terrain, goal_xy, wheel_bad, tilt)
    x, y, yaw = map(float, start_xyyaw)
    step = cfg.drive.path_step_m
    xs, ys, yaws = [x], [y], [yaw]
    kappas = np.linspace(-pc.max_curvature, pc.max_curvature, pc.n_arcs)
    wide = np.linspace(-1.0, 1.0, 2 * pc.n_arcs + 1)
    k_prev, length, reason = 0.0, 0.0, "length"
    dist0 = np.hypot(goal_xy[0] - x, goal_xy[1] - y)
    best = [dist0]
    while True:
        dist = np.hypot(goal_xy[0] - x, goal_xy[1] - y)
        best.append(min(best[-1], dist))
        if dist < 1.0:
            reason = "goal"
            break
        if length > 1.8 * dist0 + 2.0:
            break
        back = int(round(6.0 / pc.advance_m))
        if len(best) > back and best[-back - 1] - best[-1] < 0.5:
            reason = "stalled"
            break
        total = score(x, y, yaw, kappas, pc.lookahead_m) + 0.8 * np.abs(kappas - k_prev)
        cand = kappas
        if not np.isfinite(total).any():
            total, cand = score(x, y, yaw, wide, 1.5) + 0.3 * np.abs(wide), wide
            if not np.isfinite(total).any():
                reason = "blocked"
                break
        k = float(cand[int(np.argmin(total))])
        s = np.arange(1, int(round(pc.advance_m / step)) + 1) * step
        px, py, pyaw = arc_poses(x, y, yaw, np.array([k]), s)
        xs.extend(px[0]), ys.extend(py[0]), yaws.extend(pyaw[0])
        x, y, yaw, k_prev = float(px[0, -1]), float(py[0, -1]), float(pyaw[0, -1]), k
        length += pc.advance_m
    return dict(x=np.array(xs), y=np.array(ys), yaw=np.array(yaws), reason=reason, route=route,
                class_cost={c: float(v) for c, v in zip(classes.CLASSES, cost_c)},
                goal=tuple(map(float, goal_xy)))
