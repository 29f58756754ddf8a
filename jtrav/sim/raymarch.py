"""Vectorised ray marching into a height map, with bisection and a final secant step.

Each step advances every live ray by a distance that cannot cross the surface: a gap divided by
how fast that gap can close (a bound on the slope of what is below, plus the ray's own descent).
Two bounds: far from the ground, the gap to a gently sloped upper envelope of the terrain (slope
<= L_env everywhere, so no tiles are needed); once below the envelope, the gap to the highest
corner of the current cell, with the steepest slope of the surrounding tiles. Steps are floored
at a fraction of the pixel footprint so grazing rays do not crawl. A step that lands below
the surface brackets the hit; bisection then a secant step on the bilinear surface refine it.
Outside the grid the terrain is the grid mirrored across its edges.

`march` runs each ray to its end in one compiled loop (numba, `_march_rays`); `march_reference` is
the same algorithm as whole-array NumPy steps (every live ray one step at a time, compacting the
finished ones). Both do the same float32 and float64 operations in the same order, so they give
the same bits (tests/test_sim.py compares them); the compiled loop skips the per-step array
temporaries, gathers and compaction: 2.3x faster on a default-preset frame (benchmarks/sim_bench.py),
of which marching 16 rays side by side instead of one at a time gives 1.7x.
"""

import dataclasses

import numba
import numpy as np
from scipy import ndimage

# rows of the per-ray state array (float32; compacted as rays finish)
_U0, _V0, _E0, _DU, _DV, _DE, _T, _TPREV, _ID, _DXY, _CAP = range(11)


@dataclasses.dataclass
class MarchGrid:
    origin_xy: tuple
    cell_m: float
    shape: tuple
    cells: np.ndarray        # ncell x 8 float32: `packed`, `h4`, 0 (one 32-byte row a cell: one cache line's half)
    e_max: float
    tile_m: float
    l_env: float             # slope bound of the envelope

    @property
    def packed(self):
        """ncell x 3: max of the 4 corners, slope bound of the tile, envelope max."""
        return self.cells[:, :3]

    @property
    def h4(self):
        """ncell x 4: the corners (i,j), (i,j+1), (i+1,j), (i+1,j+1)."""
        return self.cells[:, 3:7]


def upper_envelope(h, a):
    """The least function >= h whose change is <= a per cell along each axis (cummax passes)."""
    u = h.astype(np.float64)
    for axis in (0, 1):
        shape = [1, 1]
        shape[axis] = u.shape[axis]
        ramp = a * np.arange(u.shape[axis], dtype=np.float64).reshape(shape)
        fwd = np.maximum.accumulate(u + ramp, axis=axis) - ramp
        bwd = np.flip(np.maximum.accumulate(np.flip(u - ramp, axis), axis=axis), axis) + ramp
        u = np.maximum(fwd, bwd)
    return u.astype(np.float32)


def build_grid(height, origin_xy, cell_m, *, tile_m, env_slope=0.35):
    """Precompute the per-cell bounds of a height map (elevation up) for marching."""
    h = height.astype(np.float32)
    nx, ny = h.shape
    c00, c01, c10, c11 = h[:-1, :-1], h[:-1, 1:], h[1:, :-1], h[1:, 1:]
    h4 = np.stack([c00, c01, c10, c11], -1).reshape(-1, 4)
    hmax = np.maximum(np.maximum(c00, c01), np.maximum(c10, c11))
    # the bilinear patch's gradient is bounded by its largest edge differences
    gx = np.maximum(np.abs(c10 - c00), np.abs(c11 - c01)) / cell_m
    gy = np.maximum(np.abs(c01 - c00), np.abs(c11 - c10)) / cell_m
    lc = np.sqrt(gx * gx + gy * gy)
    t = max(int(round(tile_m / cell_m)), 1)
    px, py = (-lc.shape[0]) % t, (-lc.shape[1]) % t
    tiles = np.pad(lc, ((0, px), (0, py)), mode="edge").reshape(lc.shape[0] // t + (px > 0), t, -1, t).max(axis=(1, 3))
    tiles = ndimage.maximum_filter(tiles, size=3, mode="nearest") * 1.05 + 1e-3
    l_cell = np.repeat(np.repeat(tiles, t, 0), t, 1)[: lc.shape[0], : lc.shape[1]]
    env = upper_envelope(h, env_slope * cell_m) + np.float32(1e-4)
    emax = np.maximum(np.maximum(env[:-1, :-1], env[:-1, 1:]), np.maximum(env[1:, :-1], env[1:, 1:]))
    cells = np.zeros((h4.shape[0], 8), np.float32)
    cells[:, :3] = np.stack([hmax, l_cell, emax], -1).reshape(-1, 3)
    cells[:, 3:7] = h4
    return MarchGrid(origin_xy=tuple(origin_xy), cell_m=float(cell_m), shape=(nx, ny), cells=cells,
                     e_max=float(h.max()), tile_m=t * cell_m,
                     l_env=float(env_slope * np.sqrt(2.0) * 1.01))


def _reflect(u, n):
    """Mirror into [0, n - 1); exact for u in [-(n - 1), 2 (n - 1)], clamped beyond (far outside the map)."""
    m = np.float32(n - 1)
    r = np.abs(u)
    np.subtract(m, r, out=r)
    np.abs(r, out=r)
    np.subtract(m, r, out=r)
    return np.clip(r, 0, np.float32(n - 1.001), out=r)


def _cells(g, u, v):
    """Flat cell index and the fractional position inside the cell."""
    ur, vr = _reflect(u, g.shape[0]), _reflect(v, g.shape[1])
    i, j = ur.astype(np.int32), vr.astype(np.int32)
    return i * np.int32(g.shape[1] - 1) + j, ur - i, vr - j


def _bilinear4(c4, fu, fv):
    a = c4[:, 0] + (c4[:, 1] - c4[:, 0]) * fv
    b = c4[:, 2] + (c4[:, 3] - c4[:, 2]) * fv
    return a + (b - a) * fu


def surface_gap(g, u0, v0, e0, du, dv, de, t, *, h4=None):
    """Exact gap (ray elevation - bilinear terrain) at distances t; all arguments per ray (`h4`: a
    contiguous copy of g.h4, faster to gather from than the view)."""
    k, fu, fv = _cells(g, u0 + t * du, v0 + t * dv)
    return e0 + t * de - _bilinear4(np.take(g.h4 if h4 is None else h4, k, axis=0), fu, fv)


def _ray_state(g, origin_Nx3, dir_Nx3, t_near):
    """The per-ray state rows (float32, 11 x N) and the float64 origins and unit directions."""
    n = len(origin_Nx3)
    o = np.asarray(origin_Nx3, np.float64)
    d = np.asarray(dir_Nx3, np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    s = np.empty((11, n), np.float32)
    s[_U0] = (o[:, 0] - g.origin_xy[0]) / g.cell_m
    s[_V0] = (o[:, 1] - g.origin_xy[1]) / g.cell_m
    s[_E0] = -o[:, 2]
    s[_DU], s[_DV], s[_DE] = d[:, 0] / g.cell_m, d[:, 1] / g.cell_m, -d[:, 2]
    s[_T] = t_near
    s[_TPREV] = t_near
    s[_ID] = np.arange(n)
    dxy = np.hypot(d[:, 0], d[:, 1])
    s[_DXY] = dxy
    s[_CAP] = g.tile_m / np.maximum(dxy, 1e-6)
    return s, o, d


def march(g, origin_Nx3, dir_Nx3, *, t_near, t_far, floor_rad, max_iter, refine_iter, far_m=20.0):
    """Distance along each ray (SITE, z down) to the terrain; NaN where none within t_far.

    The smallest step is floor_rad * t, growing further beyond far_m (x t / far_m), where detail is
    sub-pixel. Returns (t_N float32, stats) with stats['steps'] = total ray-steps marched (the
    refinement's surface evaluations included) and stats['unfinished'] = rays still marching after
    max_iter steps. Bit for bit `march_reference`, one compiled loop per ray.
    """
    s, _, _ = _ray_state(g, origin_Nx3, dir_Nx3, t_near)
    f32 = np.float32
    out, steps, unfinished = _march_rays(
        s, g.cells, int(g.shape[0]), int(g.shape[1]), f32(t_near), f32(t_far), f32(0.3 * g.cell_m),
        f32(floor_rad), f32(1.0 / far_m), f32(g.l_env), f32(g.e_max), int(max_iter), int(refine_iter))
    return out, dict(steps=int(steps), unfinished=int(unfinished), rays=int(len(out)))


@numba.njit(cache=True, inline="always", error_model="numpy")
def _reflect1(u, n):
    """`_reflect` of one float32 value."""
    m = np.float32(n - 1)
    r = m - abs(m - abs(u))
    hi = np.float32(n - 1.001)
    return np.float32(0) if r < 0 else (hi if r > hi else r)


@numba.njit(cache=True, inline="always", error_model="numpy")
def _gap1(cells, nx, ny, u0, v0, e0, du, dv, de, t):
    """`surface_gap` of one ray at one distance: float64, as NumPy promotes it there."""
    ur, vr = _reflect1(u0 + t * du, nx), _reflect1(v0 + t * dv, ny)
    i, j = np.int32(ur), np.int32(vr)
    k = i * np.int32(ny - 1) + j
    fu, fv = np.float64(ur) - np.float64(i), np.float64(vr) - np.float64(j)
    c0, c1, c2, c3 = cells[k, 3], cells[k, 4], cells[k, 5], cells[k, 6]
    a = c0 + (c1 - c0) * fv
    b = c2 + (c3 - c2) * fv
    return (e0 + t * de) - (a + (b - a) * fu)


LANES = 16  # rays marched side by side in the compiled loop: independent gathers overlap in the CPU


@numba.njit(cache=True, error_model="numpy")
def _march_rays(s, cells, nx, ny, t_near, t_far, floor_abs, floor_rad, far_inv, l_env, e_max, max_iter,
                refine_iter):
    """Each ray of the state rows `s` (11 x N float32) marched, then refined; (t_N, steps, unfinished).

    LANES rays are in flight at once, one step each in turn, a finished ray's lane taking the next
    ray: each ray's steps form a chain of dependent loads, and side by side the chains overlap."""
    n = s.shape[1]
    out = np.full(n, np.nan, np.float32)
    lo = np.empty(n, np.float32)
    hi = np.empty(n, np.float32)
    hit_ray = np.zeros(n, np.bool_)
    eps, big, half, one = np.float32(1e-6), np.float32(1e9), np.float32(0.5), np.float32(1)
    steps, unfinished = 0, 0
    lane_ray = np.full(LANES, -1, np.int64)
    lane_t = np.empty(LANES, np.float32)
    lane_tprev = np.empty(LANES, np.float32)
    lane_it = np.zeros(LANES, np.int64)
    nxt = 0
    live = 0
    for ln in range(LANES):
        if nxt < n:
            lane_ray[ln], lane_t[ln], lane_tprev[ln], lane_it[ln] = nxt, t_near, t_near, 0
            nxt += 1
            live += 1
    while live > 0:
        for ln in range(LANES):
            r = lane_ray[ln]
            if r < 0:
                continue
            t = lane_t[ln]
            lane_it[ln] += 1
            du, dv, de = s[_DU, r], s[_DV, r], s[_DE, r]
            e = s[_E0, r] + t * de
            ur, vr = _reflect1(s[_U0, r] + t * du, nx), _reflect1(s[_V0, r] + t * dv, ny)
            i, j = np.int32(ur), np.int32(vr)
            k = i * np.int32(ny - 1) + j
            gap = e - cells[k, 0]
            finished = False
            if gap <= 0:
                fu, fv = np.float64(ur) - np.float64(i), np.float64(vr) - np.float64(j)
                c0, c1, c2, c3 = cells[k, 3], cells[k, 4], cells[k, 5], cells[k, 6]
                a = c0 + (c1 - c0) * fv
                b = c2 + (c3 - c2) * fv
                ge = e - (a + (b - a) * fu)
                if ge <= 0:
                    hit_ray[r], lo[r], hi[r] = True, lane_tprev[ln], t
                    finished = True
                gap = np.float32(ge)
            if not finished and ((de > 0 and e > e_max) or t > t_far):
                finished = True
            if not finished:
                dxy = s[_DXY, r]
                closing = cells[k, 1] * dxy - de
                gap_env = e - cells[k, 2]
                closing_env = l_env * dxy - de
                dt = gap / closing if closing > eps else big
                dt = min(dt, s[_CAP, r])
                if gap_env > 0:
                    dt_env = gap_env / closing_env if closing_env > eps else t_far
                    dt = min(max(dt_env, dt), t_far)
                fl = max(t * far_inv, one)
                fl = fl * (floor_rad * t)
                dt = max(dt, max(fl, floor_abs))
                lane_tprev[ln] = t
                lane_t[ln] = t + dt
                if lane_it[ln] >= max_iter:
                    unfinished += 1
                    finished = True
            if finished:
                steps += lane_it[ln]
                if nxt < n:
                    lane_ray[ln], lane_t[ln], lane_tprev[ln], lane_it[ln] = nxt, t_near, t_near, 0
                    nxt += 1
                else:
                    lane_ray[ln] = -1
                    live -= 1
    # bisection of [lo, hi], then a secant step on the bilinear surface (float64 gaps)
    for r in range(n):
        if not hit_ray[r]:
            continue
        u0, v0, e0, du, dv, de = s[_U0, r], s[_V0, r], s[_E0, r], s[_DU, r], s[_DV, r], s[_DE, r]
        a, b = lo[r], hi[r]
        ga = _gap1(cells, nx, ny, u0, v0, e0, du, dv, de, a)
        gb = _gap1(cells, nx, ny, u0, v0, e0, du, dv, de, b)
        for _ in range(refine_iter):
            m = half * (a + b)
            gm = _gap1(cells, nx, ny, u0, v0, e0, du, dv, de, m)
            if gm > 0:
                a, ga = m, gm
            else:
                b, gb = m, gm
        frac = ga / (ga - gb) if ga - gb > 0 else 0.5
        frac = 0.0 if frac < 0 else (1.0 if frac > 1 else frac)
        out[r] = np.float32(a + (b - a) * frac)
        steps += refine_iter + 2
    return out, steps, unfinished


def march_reference(g, origin_Nx3, dir_Nx3, *, t_near, t_far, floor_rad, max_iter, refine_iter, far_m=20.0):
    """`march` as whole-array NumPy steps: the readable reference the compiled loop is tested against."""
    s, o, d = _ray_state(g, origin_Nx3, dir_Nx3, t_near)
    n = s.shape[1]
    floor_abs, floor_rad, far_inv = np.float32(0.3 * g.cell_m), np.float32(floor_rad), np.float32(1.0 / far_m)
    l_env = np.float32(g.l_env)
    packed, h4 = np.ascontiguousarray(g.packed), np.ascontiguousarray(g.h4)
    out = np.full(n, np.nan, np.float32)
    lo_ids, lo_t, hi_t = [], [], []
    steps = 0
    alive = np.ones(n, bool)
    for _ in range(max_iter):
        if s.shape[1] == 0:
            break
        steps += int(alive.sum())
        t = s[_T]
        u, v, e = s[_U0] + t * s[_DU], s[_V0] + t * s[_DV], s[_E0] + t * s[_DE]
        ur, vr = _reflect(u, g.shape[0]), _reflect(v, g.shape[1])
        i, j = ur.astype(np.int32), vr.astype(np.int32)
        k = i * np.int32(g.shape[1] - 1) + j
        pk = np.take(packed, k, axis=0)
        gap = e - pk[:, 0]
        near = np.flatnonzero(gap <= 0)
        hit = np.zeros(len(t), bool)
        if near.size:
            fu, fv = ur[near] - i[near], vr[near] - j[near]
            ge = e[near] - _bilinear4(np.take(h4, k[near], axis=0), fu, fv)
            hit[near[ge <= 0]] = True
            gap[near] = ge
        hit &= alive
        if hit.any():
            lo_ids.append(s[_ID, hit].astype(np.int64))
            lo_t.append(s[_TPREV, hit])
            hi_t.append(t[hit])
        closing = pk[:, 1] * s[_DXY] - s[_DE]
        gap_env = e - pk[:, 2]
        closing_env = l_env * s[_DXY] - s[_DE]
        with np.errstate(divide="ignore", invalid="ignore"):
            dt = np.where(closing > 1e-6, gap / closing, np.float32(1e9))
            np.minimum(dt, s[_CAP], out=dt)
            dt_env = np.where(closing_env > 1e-6, gap_env / closing_env, np.float32(t_far))
        dt = np.where(gap_env > 0, np.minimum(np.maximum(dt_env, dt), np.float32(t_far)), dt)
        fl = np.maximum(t * far_inv, 1)
        fl *= floor_rad * t
        np.maximum(dt, np.maximum(fl, floor_abs, out=fl), out=dt)
        alive &= ~hit & ~(((s[_DE] > 0) & (e > g.e_max)) | (t > t_far))
        s[_TPREV] = t
        s[_T] = t + dt
        # compact only when enough rays have finished: a gather of every row costs several steps
        if alive.size - np.count_nonzero(alive) > 0.1 * alive.size:
            keep = np.flatnonzero(alive)
            s = np.take(s, keep, axis=1)
            alive = np.ones(keep.size, bool)
    s = s[:, alive]
    stats = dict(steps=int(steps), unfinished=int(s.shape[1]), rays=int(n))
    if not lo_ids:
        return out, stats
    ids, a, b = np.concatenate(lo_ids), np.concatenate(lo_t), np.concatenate(hi_t)
    u0 = ((o[ids, 0] - g.origin_xy[0]) / g.cell_m).astype(np.float32)
    v0 = ((o[ids, 1] - g.origin_xy[1]) / g.cell_m).astype(np.float32)
    e0 = (-o[ids, 2]).astype(np.float32)
    du, dv, de = (d[ids, 0] / g.cell_m).astype(np.float32), (d[ids, 1] / g.cell_m).astype(np.float32), (-d[ids, 2]).astype(np.float32)
    gap = lambda tt: surface_gap(g, u0, v0, e0, du, dv, de, tt, h4=h4)   # noqa: E731
    ga, gb = gap(a), gap(b)
    for _ in range(refine_iter):
        m = 0.5 * (a + b)
        gm = gap(m)
        above = gm > 0
        a, ga = np.where(above, m, a), np.where(above, gm, ga)
        b, gb = np.where(above, b, m), np.where(above, gb, gm)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(ga - gb > 0, ga / (ga - gb), 0.5)
    out[ids] = a + (b - a) * np.clip(frac, 0, 1)
    stats["steps"] += len(ids) * (refine_iter + 2)
    return out, stats
