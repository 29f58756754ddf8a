"""Rocks after Golombek & Rapp (1997): cumulative fractional area F(D) = k exp(-q(k) D), q = 1.79 + 0.152/k.

The number of rocks per square metre with diameter in [D, D + dD] follows from dF = -(pi D^2 / 4) dN:
n(D) = k q exp(-q D) / (pi D^2 / 4).
"""

import numpy as np

from jtrav.sim import classes


def golombek_q(k):
    return 1.79 + 0.152 / k


def cumulative_area(d, k):
    """F(D): fraction of the ground covered by rocks of diameter >= D."""
    return k * np.exp(-golombek_q(k) * np.asarray(d, dtype=np.float64))


def number_density(d, k):
    """Rocks per m^2 per metre of diameter at diameter D."""
    d = np.asarray(d, dtype=np.float64)
    q = golombek_q(k)
    return k * q * np.exp(-q * d) / (np.pi * d * d / 4.0)


def _cdf_table(k, d_min, d_max, n=2048):
    d = np.geomspace(d_min, d_max, n)
    pdf = number_density(d, k)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (pdf[1:] + pdf[:-1]) * np.diff(d))])
    return d, cdf


def expected_count(k, d_min, d_max, area_m2):
    d, cdf = _cdf_table(k, d_min, d_max)
    return float(cdf[-1] * area_m2)


def sample_diameters(rng, k, d_min, d_max, area_m2):
    """Diameters of the rocks on `area_m2` of ground with cover k (a Poisson draw of the count)."""
    d, cdf = _cdf_table(k, d_min, d_max)
    count = rng.poisson(cdf[-1] * area_m2)
    return np.interp(rng.random(count) * cdf[-1], cdf, d)


def sample_rocks(rng, class_map, class_names, origin_xy, cell_m, region_k, *, d_min, d_max, height_ratio):
    """Rock centres, sizes and shapes per terrain class of `class_map` (indices into class_names)."""
    rows = []
    for ci, name in enumerate(class_names):
        k = region_k * classes.get(name).rock_affinity      # rocks lie on bedrock and gravel, rarely on sand
        cells = np.flatnonzero(class_map.ravel() == ci)
        if k <= 0 or cells.size == 0:
            continue
        diam = sample_diameters(rng, k, d_min, d_max, cells.size * cell_m ** 2)
        pick = cells[rng.integers(0, cells.size, diam.size)]
        ix, iy = np.unravel_index(pick, class_map.shape)
        x = origin_xy[0] + (ix + rng.random(diam.size) - 0.5) * cell_m
        y = origin_xy[1] + (iy + rng.random(diam.size) - 0.5) * cell_m
        rows.append(np.stack([x, y, diam], axis=1))
    xyd = np.concatenate(rows) if rows else np.zeros((0, 3))
    n = len(xyd)
    ratio = np.clip(rng.normal(height_ratio[0], height_ratio[1], n), 0.2, 0.8)
    aspect = rng.uniform(0.65, 1.0, n)
    return dict(
        x=xyd[:, 0], y=xyd[:, 1], diameter=xyd[:, 2],
        # semi-axes with the area of a disc of diameter D
        major=xyd[:, 2] / 2 / np.sqrt(aspect), minor=xyd[:, 2] / 2 * np.sqrt(aspect),
        yaw=rng.uniform(0, np.pi, n), height_ratio=ratio,
        bury=rng.uniform(0.0, 0.25, n),          # fraction of the rock's height below ground
        lobes=rng.normal(0, 0.08, (n, 4)), phase=rng.uniform(0, 2 * np.pi, (n, 2)),
        albedo=np.clip(rng.normal(0.19, 0.04, n), 0.08, 0.35),
    )


def stamp_rocks(height, origin_xy, cell_m, rocks):
    """Raise `height` (elevation up, modified in place) with each rock.

    Returns (rock_id map, protrusion above the ground, ground elevation at the centre) per rock.
    """
    nx, ny = height.shape
    rock_id = np.full(height.shape, -1, np.int32)
    protrusion = np.zeros(len(rocks["x"]), np.float64)
    ground_c = np.full(len(rocks["x"]), np.nan)
    ground = height.copy()
    for r in range(len(rocks["x"])):
        a, b = rocks["major"][r], rocks["minor"][r]
        ix0 = int(np.floor((rocks["x"][r] - a - origin_xy[0]) / cell_m)) - 1
        iy0 = int(np.floor((rocks["y"][r] - a - origin_xy[1]) / cell_m)) - 1
        ix1, iy1 = ix0 + int(2 * a / cell_m) + 4, iy0 + int(2 * a / cell_m) + 4
        if ix1 < 0 or iy1 < 0 or ix0 >= nx or iy0 >= ny:
            continue
        ix0, iy0, ix1, iy1 = max(ix0, 0), max(iy0, 0), min(ix1, nx), min(iy1, ny)
        gx = origin_xy[0] + np.arange(ix0, ix1) * cell_m - rocks["x"][r]
        gy = origin_xy[1] + np.arange(iy0, iy1) * cell_m - rocks["y"][r]
        dx, dy = np.meshgrid(gx, gy, indexing="ij")
        c, s = np.cos(rocks["yaw"][r]), np.sin(rocks["yaw"][r])
        u, v = (c * dx + s * dy) / a, (-s * dx + c * dy) / b
        ang = np.arctan2(v, u)
        lob = rocks["lobes"][r]
        # irregular outline: low-order harmonics of the radius
        scale = 1 + lob[0] * np.cos(2 * ang + rocks["phase"][r, 0]) + lob[1] * np.cos(3 * ang + rocks["phase"][r, 1])
        rho2 = (u * u + v * v) / scale ** 2
        h = rocks["height_ratio"][r] * rocks["diameter"][r]
        ground_c[r] = ground[(ix0 + ix1) // 2, (iy0 + iy1) // 2]
        base = ground_c[r] - rocks["bury"][r] * h
        # a flattened dome, facets from the third harmonic term
        top = base + h * np.clip(1 - rho2, 0, None) ** 0.55 * (1 + lob[2] * u + lob[3] * v)
        patch = height[ix0:ix1, iy0:iy1]
        above = (rho2 < 1) & (top > patch + 1e-3)
        patch[above] = top[above]
        rock_id[ix0:ix1, iy0:iy1][above] = r
        protrusion[r] = float((top - ground[ix0:ix1, iy0:iy1]).max(initial=0.0))
    return rock_id, protrusion, ground_c
