"""A sol's terrain: height map (elevation up, metres), terrain classes, rocks and albedo.

Grid convention (as written to truth/): cell (i, j) has its centre at SITE
x = x0 + i * cell, y = y0 + j * cell; elevation = -z_SITE. Outside the grid the terrain continues
as the grid mirrored across its edges (so rays that leave the map see ground, not a cliff).
"""

import dataclasses

import numpy as np
import scipy.fft
from scipy import ndimage

from jtrav.sim import classes as classlib
from jtrav.sim import rocks as rocklib
from jtrav.sim.grid import bilinear, reflect_index  # noqa: F401  (bilinear re-exported: tests import it from here)
from jtrav.sim.presets import REGIONS


# ---------------------------------------------------------------- random fields (FFT synthesis, float32)

def _fast_shape(shape):
    return tuple(scipy.fft.next_fast_len(int(n), real=True) for n in shape)


def _from_spectrum(rng, shape, cell_m, amp_of_f):
    """White noise filtered by amplitude(|f|) on an FFT-friendly grid, cropped to `shape`, unit std."""
    big = _fast_shape(shape)
    fx = np.fft.fftfreq(big[0], d=cell_m).astype(np.float32)
    fy = np.fft.rfftfreq(big[1], d=cell_m).astype(np.float32)
    amp = amp_of_f(np.sqrt(fx[:, None] ** 2 + fy[None, :] ** 2)).astype(np.float32)
    white = rng.standard_normal(big, dtype=np.float32)
    field = scipy.fft.irfft2(scipy.fft.rfft2(white) * amp, s=big)[: shape[0], : shape[1]]
    field = np.ascontiguousarray(field, dtype=np.float32)
    sd = float(field.std())
    return field / sd if sd > 0 else field


def gaussian_field(rng, shape, cell_m, corr_m):
    """Unit-variance Gaussian random field with a Gaussian covariance of length `corr_m`."""
    return _from_spectrum(rng, shape, cell_m, lambda f: np.exp(-((np.pi * corr_m * f) ** 2)))


def power_law_field(rng, shape, cell_m, *, lo_m, hi_m, beta=2.0):
    """Unit-variance band-limited fractal field: amplitude ~ f^(-beta/2) between 1/hi_m and 1/lo_m."""
    def amp(f):
        with np.errstate(divide="ignore"):
            a = np.where(f > 0, np.maximum(f, 1.0 / hi_m) ** (-beta / 2.0), 0.0)
        return a * np.exp(-((f * lo_m) ** 4))       # smooth roll-off above the band
    return _from_spectrum(rng, shape, cell_m, amp)


def _interp_axis(a, n_out, axis):
    n_in = a.shape[axis]
    u = np.arange(n_out, dtype=np.float64) * ((n_in - 1) / max(n_out - 1, 1))
    i0 = np.minimum(np.floor(u).astype(np.int64), max(n_in - 2, 0))
    w = (u - i0).astype(np.float32)
    i1 = np.minimum(i0 + 1, n_in - 1)
    shape = [1] * a.ndim
    shape[axis] = n_out
    w = w.reshape(shape)
    return np.take(a, i0, axis=axis) * (1 - w) + np.take(a, i1, axis=axis) * w


def upsample(coarse, shape):
    """Bilinear upsampling of a coarse field (or a stack, last two axes) onto a grid of the same extent."""
    out = _interp_axis(np.asarray(coarse, np.float32), shape[0], coarse.ndim - 2)
    return np.ascontiguousarray(_interp_axis(out, shape[1], coarse.ndim - 1), dtype=np.float32)


def smooth(field, sigma_cells):
    return ndimage.gaussian_filter(field, sigma_cells, mode="reflect").astype(np.float32)


@dataclasses.dataclass
class Terrain:
    region: str
    origin_xy: tuple          # SITE (x, y) of the centre of cell (0, 0)
    cell_m: float
    height: np.ndarray        # nx x ny float32, elevation up
    classes: np.ndarray       # nx x ny uint8, index into classes.CLASSES
    albedo: np.ndarray        # nx x ny float32
    rocks: dict               # arrays per rock (see rocks.sample_rocks) + 'protrusion'
    rock_id: np.ndarray       # nx x ny int32, -1 where no rock
    params: dict              # what was drawn for this sol (tilt, ripple wavelength, ...)

    @property
    def shape(self):
        return self.height.shape

    def to_grid(self, x, y):
        """Continuous grid coordinates of SITE (x, y)."""
        return (np.asarray(x) - self.origin_xy[0]) / self.cell_m, (np.asarray(y) - self.origin_xy[1]) / self.cell_m

    def sample(self, field, x, y):
        """Bilinear lookup of a grid field at SITE (x, y), mirrored outside the grid."""
        return bilinear(field, *self.to_grid(x, y))

    def lookup_nearest(self, field, x, y):
        u, v = self.to_grid(x, y)
        i = reflect_index(np.rint(u).astype(np.int64), field.shape[0])
        j = reflect_index(np.rint(v).astype(np.int64), field.shape[1])
        return field[i, j]


def _ripple_profile(phase, lee_frac):
    """Asymmetric ripple cross-section in [0, 1]: a gentle stoss side, a steep lee side (C1)."""
    f = np.mod(phase, 1.0)
    stoss = 1.0 - lee_frac
    up = 0.5 - 0.5 * np.cos(np.pi * np.minimum(f, stoss) / stoss)
    down = 0.5 + 0.5 * np.cos(np.pi * (f - stoss) / lee_frac)
    return np.where(f < stoss, up, down).astype(np.float32)


def _weight_of(w_c, names, recipe):
    """Summed mixture weight of the classes whose micro-geometry is `recipe` (zeros if none)."""
    rows = [i for i, n in enumerate(names) if classlib.get(n).micro == recipe]
    return w_c[rows].sum(0) if rows else np.zeros(w_c.shape[1:], np.float32)


def make_terrain(rng, cfg, region, bounds, *, clear_xy=(0.0, 0.0), clear_r=2.5, bias_shift=None, uphill_azimuth=None,
                 climb_pitch_deg=None, crest_normal=None, ripple_height_m=None):
    """Generate the terrain of one sol over bounds = (x_min, x_max, y_min, y_max) in SITE metres.

    No rock lies within `clear_r` of `clear_xy`: the rover starts there (where the last drive ended).
    The sol's route policy (planner.ROUTES) may add `bias_shift` (class -> log-odds) to the region's
    biases (the place the operators chose to drive) and fix the azimuth of the regional tilt
    (`uphill_azimuth`, rad: the drive's heading climbs it). With `climb_pitch_deg`, a tilt steeper
    than that is climbed obliquely: the uphill azimuth turns away from the heading (either side) by
    arccos(tan(pitch) / tan(tilt)), so the heading climbs at that pitch. `crest_normal` (rad) sets
    the direction across the ripple crests (a ripple field lying across the drive), `ripple_height_m`
    (lo, hi) the range of their heights instead of the region's.
    """
    reg = REGIONS[region]
    cell = float(cfg.grid.cell_m)
    x0, x1, y0, y1 = bounds
    shape = (int(np.ceil((x1 - x0) / cell)) + 1, int(np.ceil((y1 - y0) / cell)) + 1)
    cshape = (int(np.ceil((x1 - x0) / cfg.grid.coarse_m)) + 1, int(np.ceil((y1 - y0) / cfg.grid.coarse_m)) + 1)
    gx = (x0 + np.arange(shape[0], dtype=np.float32) * cell)[:, None]
    gy = (y0 + np.arange(shape[1], dtype=np.float32) * cell)[None, :]
    coarse = lambda corr: gaussian_field(rng, cshape, cfg.grid.coarse_m, corr)   # noqa: E731
    fine = lambda lo, hi, beta=2.0: power_law_field(rng, shape, cell, lo_m=lo, hi_m=hi, beta=beta)  # noqa: E731

    # large scale: a planar tilt plus low-frequency relief
    tilt = np.deg2rad(rng.uniform(*reg["tilt_deg"]))
    tilt_az = rng.uniform(0, 2 * np.pi)
    if uphill_azimuth is not None:
        off = 0.0
        if climb_pitch_deg is not None and np.tan(tilt) > np.tan(np.deg2rad(climb_pitch_deg)):
            off = np.arccos(np.tan(np.deg2rad(climb_pitch_deg)) / np.tan(tilt)) * rng.choice([-1.0, 1.0])
        tilt_az = float(uphill_azimuth + off)
    relief_c = reg["relief_m"] * power_law_field(rng, cshape, cfg.grid.coarse_m, lo_m=5.0, hi_m=40.0, beta=3.5)
    relief = upsample(relief_c, shape)
    large = (np.tan(tilt) * (np.cos(tilt_az) * gx + np.sin(tilt_az) * gy)).astype(np.float32) + relief

    # class weights: region log-odds + smooth random fields; sand gathers in lows, bedrock crops
    # out on highs (relief normalised by its amplitude)
    lows = -relief_c / max(reg["relief_m"], 1e-6)
    names = classlib.BLENDED
    for name in bias_shift or {}:
        classlib.get(name)
    if set(reg["bias"]) != set(names):
        raise ValueError(f"region {region!r}: bias classes {sorted(reg['bias'])} differ from the blended classes {sorted(names)}")
    score_c = []
    for name in names:
        rec = classlib.get(name)
        s = reg["bias"][name] + (bias_shift or {}).get(name, 0.0) + 1.1 * coarse(rng.uniform(3.0, 6.0))
        if rec.sandy:
            s = s + 0.6 * lows
        elif rec.outcrop:
            s = s - 0.6 * lows
        score_c.append(s)
    score_c = np.stack(score_c)
    w_c = np.exp((score_c - score_c.max(0)) / 0.25)
    w_c /= w_c.sum(0)                                                     # C x cx x cy
    ci = {n: i for i, n in enumerate(names)}

    # shared fine fields: one roughness spectrum, one albedo texture, one crack network
    rough = fine(0.04, 2.0)
    tex = fine(0.03, 0.5, beta=1.0)
    crack = gaussian_field(rng, shape, cell, 0.6)
    layer_t = rng.uniform(0.05, 0.14)
    outcrop = upsample(smooth(_weight_of(w_c, names, "terraced"), 1.5 / cfg.grid.coarse_m), shape) * rng.uniform(0.2, 0.5)
    u = (large + outcrop) / layer_t + 0.3 * upsample(coarse(1.5), shape)
    peb = (rng.random(shape, dtype=np.float32) < 25.0 * cell * cell).astype(np.float32)     # ~25 pebbles per m^2
    peb *= rng.uniform(0.006, 0.025, shape).astype(np.float32)
    sig = max(0.02 / cell, 0.6)
    pebbles = smooth(peb, sig) * (2 * np.pi * sig * sig)
    del peb
    wind = rng.uniform(0, np.pi)
    if crest_normal is not None:
        wind = float(crest_normal)
    lam = rng.uniform(*reg["ripple_wavelength_m"])
    r_height = min(rng.uniform(*(ripple_height_m or reg["ripple_height_m"])), lam / 8.0)
    lee = rng.uniform(0.3, 0.4)
    phase = (np.cos(wind) * gx + np.sin(wind) * gy) / lam + 0.5 * upsample(coarse(2.5), shape)
    profile = _ripple_profile(phase, lee) - 0.5
    del phase
    ripple = r_height * np.clip(1 + 0.25 * upsample(coarse(3.0), shape), 0.4, 1.6) * profile
    dune_h = rng.uniform(*reg["dune_height_m"])
    mound = upsample(smooth(_weight_of(w_c, names, "dune"), 1.2 / cfg.grid.coarse_m), shape) * dune_h
    dust = rng.normal(0, 0.015)
    albedo_var = {name: coarse(2.0) for name in names}

    def terraced():
        frac = u - np.floor(u)
        riser = np.clip((frac - 0.75) / 0.25, 0, 1)
        return layer_t * (np.floor(u) + riser * riser * (3 - 2 * riser) - u) + outcrop + 0.004 * rough

    # micro-geometry recipes (classes.py names one per class), added with the class weight
    recipes = dict(
        cracked=lambda: 0.004 * rough - 0.015 * np.clip(1 - np.abs(crack) / 0.06, 0, None),   # polygonal cracks
        terraced=terraced,
        rough=lambda: 0.009 * rough,
        pebbly=lambda: 0.007 * rough + pebbles,
        smooth=lambda: 0.003 * smooth(rough, 0.05 / cell),
        rippled=lambda: ripple + 0.002 * rough,
        dune=lambda: 0.4 * ripple + 0.002 * rough,
    )

    def micro(name):
        recipe = classlib.get(name).micro
        if recipe not in recipes:
            raise KeyError(f"terrain class {name!r}: unknown micro-geometry {recipe!r}; recipes are {sorted(recipes)}")
        return recipes[recipe]()

    # one class at a time, so a single full-resolution weight map is held (the full preset's maps
    # have tens of millions of cells)
    height = large + mound
    del large, mound
    albedo = np.zeros(shape, np.float32)
    best = np.zeros(shape, np.float32)
    classes = np.zeros(shape, np.uint8)
    a_coarse = np.zeros(cshape, np.float32)
    sd_coarse = np.zeros(cshape, np.float32)
    for name in names:
        w = upsample(w_c[ci[name]], shape)
        better = w > best
        classes[better] = ci[name]
        np.maximum(best, w, out=best)
        height += w * micro(name)
        mean, sd = classlib.get(name).albedo
        a_coarse += w_c[ci[name]] * (mean + dust + 0.7 * sd * albedo_var[name])
        sd_coarse += w_c[ci[name]] * sd
        # albedo: dust on ripple crests, bands in layered bedrock, bright and dark pebbles
        recipe = classlib.get(name).micro
        if recipe in ("rippled", "dune"):
            albedo += w * (0.02 if recipe == "rippled" else 0.01) * profile
        elif recipe == "terraced":
            albedo += w * 0.025 * np.sin(np.floor(u) * 2.399)                           # one albedo per layer
        elif recipe == "pebbly":
            albedo += w * 2.0 * pebbles
        del w, better
    height = height.astype(np.float32)
    albedo += upsample(a_coarse, shape) + 0.5 * upsample(sd_coarse, shape) * tex
    del best, rough, crack, u, pebbles, profile, ripple

    rocks = rocklib.sample_rocks(rng, classes, names, (x0, y0), cell, reg["rock_cover"],
                                 d_min=cfg.rocks.d_min_m, d_max=cfg.rocks.d_max_m, height_ratio=cfg.rocks.height_ratio)
    keep = np.hypot(rocks["x"] - clear_xy[0], rocks["y"] - clear_xy[1]) - rocks["major"] > clear_r
    rocks = {k: v[keep] for k, v in rocks.items()}
    rock_id, rocks["protrusion"], rocks["ground"] = rocklib.stamp_rocks(height, (x0, y0), cell, rocks)
    on_rock = rock_id >= 0
    classes[on_rock] = classlib.CLASS_INDEX["rock"]
    if on_rock.any():
        albedo[on_rock] = rocks["albedo"][rock_id[on_rock]] + 0.03 * tex[on_rock]
    albedo = np.clip(albedo, 0.05, 0.45).astype(np.float32)

    params = dict(tilt_deg=float(np.rad2deg(tilt)), tilt_azimuth_deg=float(np.rad2deg(tilt_az)),
                  ripple_wavelength_m=float(lam), ripple_height_m=float(r_height), ripple_crest_normal_deg=float(np.rad2deg(wind)),
                  layer_thickness_m=float(layer_t), dune_height_m=float(dune_h), dust_albedo_offset=float(dust),
                  rock_cover=float(reg["rock_cover"]))
    return Terrain(region=region, origin_xy=(float(x0), float(y0)), cell_m=cell, height=height, classes=classes,
                   albedo=albedo, rocks=rocks, rock_id=rock_id, params=params)
