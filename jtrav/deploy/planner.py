"""An ENav-like local planner: a tree of candidate paths ranked on the cost map, checked with ACE (NumPy/SciPy).

Each cycle (the rover stopped, a new stereo pair in the height map):
1. Tree: 14 turn-in-place headings x 11 curvatures for the first arc x 11 for the second (1,694
   paths, the size public descriptions of Mars 2020's ENav give), each arc `arc_length_m` long
   (2 x 3 m: the ~6 m horizon of ENav's candidate paths, PIA26073). The tree is built once in the
   rover frame and moved to the rover's pose.
2. Cost to go: Dijkstra from the goal over the cost map (8-connected; an edge of length d between
   cells a and b costs d (1 + (cost_a + cost_b) / 2); untraversable cells cost UNTRAVERSABLE_CTG_COST).
3. Rank: total = path length + turn_cost_m_per_rad |turn| (time, in metres of driving) + the sum
   of cell cost x path_sample_m along the path + cost to go from its end, each path taken at its
   best sample past drive_step_m (so a path may end at the goal). A path is cut where it leaves the
   map, enters a cell above `max_global_avg_hazard` or enters an untraversable cell (a path starting
   on untraversable ground within `blind_radius_m`, where geometry comes partly from the rover's own
   wheels, may drive off it), and out when that happens before drive_step_m; if no path is left and some were out only for cells above
   `max_global_avg_hazard`, the cycle raises PlannerFault('MAX_GLOBAL_HAZARD'), else 'NO_PATH'.
4. Check, in rank order (at most `max_ace_checks` paths): ACE (`jtrav.deploy.ace`) at every pose of
   the turn (every 15 deg) and of the arcs. A path passes when no known pose is unsafe and every
   pose of its first drive_step_m (what it drives before the next image) is known (ground within blind_radius_m of the rover, which
   the cameras cannot see under it, is filled from the pose's known wheels: `ace.check_poses`).
   None passing: PlannerFault('MAX_GLOBAL_HAZARD') if some paths were cut by cells above
   max_global_avg_hazard (the hazard is in the way), else PlannerFault('NO_SAFE_PATH').
The rover then turns and drives the first `drive_step_m` of the chosen path, and plans again.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from jtrav.deploy import ace
from jtrav.deploy.costmap import CostMap, Params
from jtrav.deploy.heightmap import HeightMap

HEADINGS_DEG = (0.0, -10.0, 10.0, -20.0, 20.0, -30.0, 30.0, -45.0, 45.0, -60.0, 60.0, -90.0, 90.0, 180.0)
N_CURVATURES = 11
TURN_CHECK_DEG = 15.0
UNTRAVERSABLE_CTG_COST = 100.0      # per metre, in the cost to go only
STEP_LEAVE_TOL_M = 0.05             # a wheel leaving a step zone may come this much closer (rim samples, turning)


class PlannerFault(RuntimeError):
    """The planner found no acceptable path; `code` is the fault's name (MAX_GLOBAL_HAZARD, NO_PATH, NO_SAFE_PATH).

    `look_turn`: after the ACE checks, the turn of the best-ranked path that failed only because
    ground in its committed metre beyond the turn is unseen (None if none did): turning in place
    that way and imaging again may show it (`jtrav.closed_loop` does, a look-around).
    """

    def __init__(self, code: str, message: str, look_turn: float | None = None):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.look_turn = look_turn


@dataclasses.dataclass(frozen=True)
class PathTree:
    """Candidate paths in the rover frame: P paths of S samples (x, y, yaw), the turn, the curvatures, the arc length."""

    turn_P: np.ndarray
    kappa_Px2: np.ndarray
    local_PxSx3: np.ndarray
    s_S: np.ndarray               # arc length of each sample after the turn

    @property
    def n_paths(self) -> int:
        return self.turn_P.shape[0]


def _arc(x, y, yaw, kappa, s):
    """Poses s along an arc of curvature kappa from (x, y, yaw) (chord formula, exact for kappa = 0)."""
    half = kappa * s / 2
    chord = s * np.sinc(half / np.pi)
    return x + chord * np.cos(yaw + half), y + chord * np.sin(yaw + half), yaw + 2 * half


def build_tree(params: Params) -> PathTree:
    turns = np.deg2rad(np.array(HEADINGS_DEG))
    kap = np.linspace(-params.max_curvature_per_m, params.max_curvature_per_m, N_CURVATURES)
    L = params.arc_length_m
    n_half = max(int(round(L / params.path_sample_m)), 1)
    s1 = np.arange(n_half + 1) * (L / n_half)                     # 0 .. L on each arc
    T, K1, K2 = np.meshgrid(turns, kap, kap, indexing="ij")
    T, K1, K2 = T.ravel(), K1.ravel(), K2.ravel()
    x1, y1, h1 = _arc(0.0, 0.0, T[:, None], K1[:, None], s1[None, :])
    x2, y2, h2 = _arc(x1[:, -1:], y1[:, -1:], h1[:, -1:], K2[:, None], s1[None, 1:])
    local = np.stack([np.concatenate([x1, x2], 1), np.concatenate([y1, y2], 1), np.concatenate([h1, h2], 1)], -1)
    s = np.concatenate([s1, L + s1[1:]])
    return PathTree(turn_P=T, kappa_Px2=np.stack([K1, K2], 1), local_PxSx3=local, s_S=s)


def to_site(tree: PathTree, x: float, y: float, yaw: float) -> np.ndarray:
    """The tree's poses (P x S x 3) in SITE for a rover at (x, y, yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly, lh = tree.local_PxSx3[..., 0], tree.local_PxSx3[..., 1], tree.local_PxSx3[..., 2]
    return np.stack([x + c * lx - s * ly, y + s * lx + c * ly, yaw + lh], -1)


def cost_to_go(cm: CostMap, goal_xy) -> np.ndarray:
    """Dijkstra cost (metre-equivalents) from every cost cell to the goal's cell; inf where unreachable."""
    gi, gj = cm.cell_index(*goal_xy)
    if not cm.inside(gi, gj):
        raise ValueError(f"goal ({goal_xy[0]:.2f}, {goal_xy[1]:.2f}) is outside the cost map")
    NX, NY = cm.shape
    idx = np.arange(NX * NY).reshape(NX, NY)
    # untraversable cells stay in the graph at a high cost: the cost to go is a guide over the whole
    # map, and one far-off wall of (possibly noisy) untraversable cells must not make the goal unreachable
    # for every path; the paths themselves are still cut at untraversable cells (`rank`)
    ok = np.ones(cm.shape, bool)
    c = np.where(cm.untraversable, UNTRAVERSABLE_CTG_COST, cm.cost)
    rows, cols, w = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = (slice(0, NX - di), slice(max(-dj, 0), NY - max(dj, 0)))
        b = (slice(di, NX), slice(max(dj, 0), NY - max(-dj, 0)))
        keep = ok[a] & ok[b]
        d = cm.cell_m * np.hypot(di, dj)
        wt = d * (1.0 + 0.5 * (c[a] + c[b]))
        rows.append(idx[a][keep]), cols.append(idx[b][keep]), w.append(wt[keep])
    rows, cols, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    g = sparse.coo_matrix((w, (rows, cols)), shape=(NX * NY, NX * NY)).tocsr()
    dist = csgraph.dijkstra(g, directed=False, indices=int(idx[gi, gj]))
    return dist.reshape(NX, NY)


def rank(tree: PathTree, pose_xyyaw, cm: CostMap, ctg: np.ndarray, params: Params) -> dict:
    """Total cost per path (inf: out), the sample it is taken at, and why paths are out (P bools).

    A path is scored at its best sample k (at least drive_step_m along it): length s_k + turn cost
    + cell costs up to k + cost to go from k, so that near the goal a path ending past it is not
    preferred to one passing through it. Cells off the map, above `max_global_avg_hazard` or
    untraversable end a path (samples from there on are out), except the untraversable cells a path
    starts in, up to where it first reaches traversable ground or leaves `blind_radius_m`.
    """
    x, y, yaw = (float(v) for v in pose_xyyaw)
    site = to_site(tree, x, y, yaw)
    i, j = cm.cell_index(site[..., 0], site[..., 1])
    inside = cm.inside(i, j)
    ii, jj = np.where(inside, i, 0), np.where(inside, j, 0)
    near = np.hypot(site[..., 0] - x, site[..., 1] - y) <= params.blind_radius_m
    glob_s = cm.global_hazard[ii, jj] & inside             # the hazard near the rover was seen: not exempt
    geom_bad = cm.untraversable[ii, jj] & ~cm.global_hazard[ii, jj] & inside
    # a path may leave untraversable ground it starts in (near the rover the ground is partly its own
    # wheels' and the fill under it, where a seam with the stereo cells reads as a step), never enter it:
    # only the leading run of untraversable samples within blind_radius_m is waived (waiving every
    # untraversable cell within blind_radius_m let the committed metre run into rocks seen for cycles)
    geom_s = geom_bad & ~(near & np.logical_and.accumulate(geom_bad, axis=1))
    bad_s = np.logical_or.accumulate(~inside | glob_s | geom_s, axis=1)
    ds = np.concatenate([[0.0], np.diff(tree.s_S)])
    cum_cost = np.cumsum(cm.cost[ii, jj] * ds[None, :], axis=1)
    total_s = tree.s_S[None, :] + params.turn_cost_m_per_rad * np.abs(tree.turn_P)[:, None] + cum_cost + ctg[ii, jj]
    k_min = int(np.searchsorted(tree.s_S, params.drive_step_m - 1e-9))
    total_s = np.where(bad_s, np.inf, total_s)
    total_s[:, :k_min] = np.inf
    best_k = np.argmin(total_s, axis=1)
    total = total_s[np.arange(tree.n_paths), best_k]
    # why a path is out before it reaches drive_step_m: the first bad sample's reason
    first = np.argmax(np.logical_or.accumulate(~inside | glob_s | geom_s, axis=1), axis=1)
    early = ~np.isfinite(total)
    off_map = early & ~inside[np.arange(tree.n_paths), first]
    glob = early & ~off_map & glob_s[np.arange(tree.n_paths), first]
    blocked = early & ~off_map & ~glob
    return dict(total=total, best_k=best_k, off_map=off_map, blocked=blocked, global_hazard=glob, site=site,
                cut_by_hazard=(glob_s & ~np.logical_or.accumulate(~inside | geom_s, axis=1)).any(1))


def _turn_poses(x, y, yaw, turn):
    n = max(int(np.ceil(abs(np.degrees(turn)) / TURN_CHECK_DEG)), 1)
    return yaw + turn * np.arange(1, n + 1) / n


def check_path(maps: ace.AceMaps, site_Sx3, s_S, turn, params: Params) -> dict:
    """ACE along one path (turn, then the arcs): `ok` and the reason when not."""
    x, y, yaw = site_Sx3[0]
    # the rover's present pose (yaw - turn) is where it stands: not checked; the turn's poses are
    turn_yaw = _turn_poses(x, y, yaw - turn, turn) if turn != 0 else np.zeros(0)
    site_Sx3, s_S = (site_Sx3[1:], s_S[1:]) if turn == 0 else (site_Sx3, s_S)
    px = np.concatenate([np.full(len(turn_yaw), x), site_Sx3[:, 0]])
    py = np.concatenate([np.full(len(turn_yaw), y), site_Sx3[:, 1]])
    pyaw = np.concatenate([turn_yaw, site_Sx3[:, 2]])
    s = np.concatenate([np.zeros(len(turn_yaw)), s_S])
    res = ace.check_poses(maps, px, py, pyaw, params, blind_xy=(x, y))
    committed = s <= params.drive_step_m
    # wheels near a step: a wheel that stands within ace.STEP_ZONE_M of one now may drive out of the
    # zone (the leading run of its poses inside it), never closer than it is; others may not enter it
    now = ace.check_poses(maps, [x], [y], [yaw - turn], params, blind_xy=(x, y))["wheel_step_dist_m"][0]
    d = res["wheel_step_dist_m"]
    inside = d < ace.STEP_ZONE_M
    leaving = np.logical_and.accumulate(inside, axis=0) & (now < ace.STEP_ZONE_M) & (d >= now - STEP_LEAVE_TOL_M)
    step_bad = (inside & ~leaving).any(1)
    unsafe = (res["known"] & ~res["safe"]) | step_bad
    if unsafe.any():
        k = int(np.argmax(unsafe))
        why = ("wheel near a step" if step_bad[k] else
               "tilt" if res["tilt_deg"][k] > params.ace_max_tilt_deg else "clearance")
        return dict(ok=False, reason=f"{why} at s={s[k]:.1f} m", ace=res)
    blind = committed & ~res["known"]
    if blind.any():
        s_blind = float(s[int(np.argmax(blind))])
        return dict(ok=False, reason=f"unknown terrain at s={s_blind:.1f} m", ace=res, blind_s=s_blind)
    return dict(ok=True, reason="", ace=res)


def plan(tree: PathTree, pose_xyyaw, hm: HeightMap, cm: CostMap, goal_xy, params: Params) -> dict:
    """One planning cycle after the terrain analysis: the chosen path (index, turn, curvatures, SITE poses).

    Raises PlannerFault (module docstring). Returns also the ranking and the ACE checks made.
    """
    ctg = cost_to_go(cm, goal_xy)
    r = rank(tree, pose_xyyaw, cm, ctg, params)
    total = r["total"]
    if not np.isfinite(total).any():
        only_hazard = r["global_hazard"] & ~r["off_map"] & ~r["blocked"]
        if only_hazard.any():
            raise PlannerFault("MAX_GLOBAL_HAZARD", f"{int(only_hazard.sum())} paths would be free but enter cells "
                               f"with average hazard > max_global_avg_hazard = {params.max_global_avg_hazard}")
        raise PlannerFault("NO_PATH", "every candidate path leaves the map or enters an untraversable cell")
    maps = ace.prepare(hm, params)
    order = np.argsort(total, kind="stable")
    n_fin = int(np.isfinite(total).sum())
    checks, look_turn = [], None
    for p in order[:min(int(params.max_ace_checks), n_fin)]:
        k = int(r["best_k"][p]) + 1
        c = check_path(maps, r["site"][p][:k], tree.s_S[:k], tree.turn_P[p], params)
        checks.append((int(p), c["reason"]))
        if look_turn is None and c.get("blind_s", 0.0) > 0.0 and tree.turn_P[p] != 0.0:
            look_turn = float(tree.turn_P[p])     # safe to turn (no known pose failed); unseen ground after it
        if c["ok"]:
            return dict(index=int(p), turn=float(tree.turn_P[p]), kappa=tree.kappa_Px2[p].copy(), site=r["site"][p][:k],
                        total=float(total[p]), rank=r, checks=checks, ctg=ctg)
    if r["cut_by_hazard"].any():
        raise PlannerFault("MAX_GLOBAL_HAZARD", f"the {len(checks)} best-ranked paths failed the ACE check "
                           f"(first: {checks[0][1]}) and {int(r['cut_by_hazard'].sum())} are cut by cells with average "
                           f"hazard > max_global_avg_hazard = {params.max_global_avg_hazard}", look_turn)
    raise PlannerFault("NO_SAFE_PATH", f"the {len(checks)} best-ranked paths all failed the ACE check "
                       f"(first: {checks[0][1]})", look_turn)
