"""Geometry channels from a frame's own stereo: per patch of the encoder grid, what the ground does there.

A rover computes stereo range onboard (the labels already read it, `input_pipeline/stereo.py`), and the
slip of every terrain class rises steeply with the slope the rover climbs (`jtrav/sim/slip.py`,
Heverly et al. 2013). Appearance alone cannot give that slope, so `geom-v1` appends, to each patch
token of the frozen encoder, a robust local ground-plane fit of the stereo points that fall in the
patch. Channels (`CHANNELS`, each divided by the scale in `SCALES` and clipped to +-`CLIP`):

 0 slope_along   the plane's slope along the horizontal ray from the rover to the patch (deg, + = the
                 ground rises away from the rover: the slope a rover driving there would climb)
 1 slope_cross   the slope across that ray (deg, + = rising to the right)
 2 roughness     RMS distance of the patch's points from the plane (m)
 3 step          highest minus lowest point relative to the plane (m): rocks, ledges
 4-6             slope_along, slope_cross and roughness of one plane fitted over the patch and its 8
                 neighbours (3 x 3 patches): a support nearer the rover's 2.3 m wheelbase, steadier
                 against stereo noise (0 where that support has fewer than 3 x `MIN_POINTS` points)
 7 height        mean height of the points above the rover's ground plane (m, rover frame, + = up)
 8 range         mean stereo range of the points (m)
 9 valid_frac    fraction of the patch's samples with a stereo range
10 has_stereo    1 where the patch has at least `MIN_POINTS` stereo points, else 0: missing stereo is
                 this explicit value, and every other channel is 0 there

Slopes are taken in the level frame (the rover frame turned by the rover's roll and pitch from its
attitude: gravity down, heading kept), so a rover standing on a slope still sees that slope ahead;
heights in the rover frame itself. The plane h = a + b (x - x_m) + c (y - y_m) is fitted by
iteratively reweighted least squares (Cauchy weights at twice the residual RMS, `IRLS_STEPS` rounds),
so a rock in a patch raises `step` and `roughness` without tilting the plane much.

Each patch is read at `K x K` samples of the range image at fixed pixel positions (`sample_index`),
so the function is plain array code on fixed shapes: `tokens(...)` runs on NumPy arrays in the
features job and on JAX arrays under jit and ONNX export (`xp=jax.numpy`) with the same numbers.
"""

from __future__ import annotations

import functools

import numpy as np
from jtrav.deploy import frames

NAME = "geom-v1"
CHANNELS = ("slope_along", "slope_cross", "roughness", "step", "slope_along_3x3", "slope_cross_3x3",
            "roughness_3x3", "height", "range", "valid_frac", "has_stereo")
DIM = len(CHANNELS)
SCALES = (10.0, 10.0, 0.05, 0.2, 10.0, 10.0, 0.05, 1.0, 10.0, 1.0, 1.0)   # deg, deg, m, m, deg, deg, m, m, m, -, -
CLIP = 5.0
K = 8                 # samples per patch side
MIN_POINTS = 6        # stereo points a plane needs (3 define it; 6 give it a residual)
IRLS_STEPS = 2
_FLOOR_M = 0.01       # residual scale floor of the Cauchy weights (stereo noise at a few metres)


def encoder_name(base: str, geometry: str | None) -> str:
    """The features' encoder name: the base encoder's, plus `+geom-v1` when the channels are appended."""
    return base if not geometry else f"{base}+{geometry}"


def check_name(geometry: str | None) -> str | None:
    if geometry in (None, "", "none"):
        return None
    if geometry != NAME:
        raise ValueError(f"geometry channels {geometry!r}: the only version is {NAME!r} (or none)")
    return geometry


@functools.lru_cache(maxsize=32)
def sample_index(hw: tuple[int, int], grid: tuple[int, int], k: int = K) -> tuple[np.ndarray, np.ndarray]:
    """(rows Hp*k, cols Wp*k): the pixel read for each sample; patch i covers image rows
    [i H / Hp, (i + 1) H / Hp) of an image of H rows (the encoder resizes the image onto its grid the same way)."""
    def axis(n, g):
        t = (np.arange(g * k) + 0.5) * n / (g * k) - 0.5   # sample centres in pixel coordinates
        return np.clip(np.rint(t), 0, n - 1).astype(np.int64)
    return axis(int(hw[0]), int(grid[0])), axis(int(hw[1]), int(grid[1]))


def rays(model, hw: tuple[int, int], grid: tuple[int, int], k: int = K) -> tuple[np.ndarray, np.ndarray]:
    """(origin, direction), each (Hp*k) x (Wp*k) x 3 float32 in the rover frame, of the sampled pixels
    of camera `model` (a `jtrav.deploy.cahvore.CameraModel` in the rover frame). NaN where the model
    cannot unproject."""
    rows, cols = sample_index(tuple(hw), tuple(grid), k)
    uv = np.stack(np.meshgrid(cols, rows), axis=-1).astype(np.float64)      # (Hk, Wk, 2) as (sample, line)
    o, d = model.unproject(uv.reshape(-1, 2))
    shape = (len(rows), len(cols), 3)
    return o.reshape(shape).astype(np.float32), d.reshape(shape).astype(np.float32)


def level_rotation(quaternion) -> np.ndarray:
    """3 x 3 rotation rover frame -> level frame (roll and pitch removed, heading kept)."""
    roll, pitch, _ = frames.quat_to_euler(np.asarray(quaternion, np.float64))
    return frames.euler_to_matrix(float(roll), float(pitch), 0.0).astype(np.float32)


def sample_range(range_HxW, hw_grid: tuple[int, int], k: int = K, xp=np):
    """Range read at the samples of `sample_index` ((..., H, W) -> (..., Hp*k, Wp*k))."""
    rows, cols = sample_index(tuple(range_HxW.shape[-2:]), tuple(hw_grid), k)
    return xp.take(xp.take(range_HxW, xp.asarray(rows), axis=-2), xp.asarray(cols), axis=-1)


def _fit(x, y, h, m, xp):
    """Robust plane h = a + gx (x - xm) + gy (y - ym) over the last axis (weights start at the mask m):
    (xm, ym, gx, gy, residual e)."""
    def once(w):
        sw = xp.maximum(w.sum(-1), 1e-6)
        xm, ym, hm = ((w * v).sum(-1) / sw for v in (x, y, h))
        dx, dy, dh = x - xm[..., None], y - ym[..., None], h - hm[..., None]
        sxx, sxy, syy = ((w * p * q).sum(-1) for p, q in ((dx, dx), (dx, dy), (dy, dy)))
        sxh, syh = (w * dx * dh).sum(-1), (w * dy * dh).sum(-1)
        det = sxx * syy - sxy * sxy
        det = xp.where(det > 1e-12, det, 1e-12)
        gx, gy = (syy * sxh - sxy * syh) / det, (sxx * syh - sxy * sxh) / det
        return xm, ym, gx, gy, dh - gx[..., None] * dx - gy[..., None] * dy

    w = m
    xm, ym, gx, gy, e = once(w)
    for _ in range(IRLS_STEPS):
        s = xp.sqrt((w * e * e).sum(-1) / xp.maximum(w.sum(-1), 1e-6)) + _FLOOR_M
        w = m / (1.0 + (e / (2.0 * s[..., None])) ** 2)
        xm, ym, gx, gy, e = once(w)
    return xm, ym, gx, gy, e


def _slopes(xm, ym, gx, gy, xp):
    """(along, across) the horizontal ray from the rover origin to (xm, ym), deg; + across = rising to the right."""
    norm = xp.maximum(xp.sqrt(xm * xm + ym * ym), 1e-6)
    ux, uy = xm / norm, ym / norm
    return xp.degrees(xp.arctan(gx * ux + gy * uy)), xp.degrees(xp.arctan(gy * ux - gx * uy))


def _neighbourhood(a, xp):
    """B x Hp x Wp x n -> B x Hp x Wp x 9n: each patch's samples with those of its 8 neighbours (0 outside)."""
    hp, wp = a.shape[1], a.shape[2]
    p = xp.pad(a, ((0, 0), (1, 1), (1, 1), (0, 0)))
    return xp.concatenate([p[:, i:i + hp, j:j + wp] for i in range(3) for j in range(3)], axis=-1)


def tokens(range_BxHkxWk, origin_HkxWkx3, dir_HkxWkx3, level_Bx3x3, *, grid, k: int = K, xp=np):
    """Normalised geometry channels B x Hp x Wp x DIM (float32) from sampled stereo range (NaN or <= 0:
    no stereo) and the sampled pixels' rays. Runs with NumPy or, `xp=jax.numpy`, traced."""
    hp, wp = int(grid[0]), int(grid[1])
    r = xp.asarray(range_BxHkxWk, dtype=xp.float32)
    b = r.shape[0]
    o, d = xp.asarray(origin_HkxWkx3, dtype=xp.float32), xp.asarray(dir_HkxWkx3, dtype=xp.float32)
    ray_ok = xp.all(xp.isfinite(o), axis=-1) & xp.all(xp.isfinite(d), axis=-1)
    o, d = xp.where(ray_ok[..., None], o, 0.0), xp.where(ray_ok[..., None], d, 0.0)
    valid = xp.isfinite(r) & (r > 0) & ray_ok[None]
    r0 = xp.where(valid, r, 0.0)
    P = o[None] + r0[..., None] * d[None]                                               # rover frame
    L = xp.einsum("bij,bhwj->bhwi", xp.asarray(level_Bx3x3, dtype=xp.float32), P)      # level frame

    def patches(a):  # B x Hk x Wk -> B x Hp x Wp x k*k
        return a.reshape(b, hp, k, wp, k).transpose(0, 1, 3, 2, 4).reshape(b, hp, wp, k * k)

    m = patches(valid.astype(xp.float32))
    x, y, h = patches(L[..., 0]), patches(L[..., 1]), -patches(L[..., 2])
    h_rover, rng = -patches(P[..., 2]), patches(r0)
    n = m.sum(-1)
    has = n >= MIN_POINTS
    safe_n = xp.maximum(n, 1.0)
    xm, ym, gx, gy, e = _fit(x, y, h, m, xp)
    along, cross = _slopes(xm, ym, gx, gy, xp)
    rough = xp.sqrt((m * e * e).sum(-1) / safe_n)
    big = 1e6
    step = xp.max(xp.where(m > 0, e, -big), axis=-1) - xp.min(xp.where(m > 0, e, big), axis=-1)
    # the same plane over the patch and its 8 neighbours: a slope at a scale nearer the rover's wheelbase
    nb = [_neighbourhood(v, xp) for v in (x, y, h, m)]
    n3 = nb[3].sum(-1)
    has3 = n3 >= 3 * MIN_POINTS
    xm3, ym3, gx3, gy3, e3 = _fit(*nb, xp)
    along3, cross3 = _slopes(xm3, ym3, gx3, gy3, xp)
    rough3 = xp.sqrt((nb[3] * e3 * e3).sum(-1) / xp.maximum(n3, 1.0))
    height = (m * h_rover).sum(-1) / safe_n
    mean_range = (m * rng).sum(-1) / safe_n
    valid_frac = n / float(k * k)
    z3 = has3 & has
    chans = [along, cross, rough, step, xp.where(z3, along3, 0.0), xp.where(z3, cross3, 0.0),
             xp.where(z3, rough3, 0.0), height, mean_range, valid_frac, xp.ones_like(n)]
    out = xp.stack([xp.clip(c / s, -CLIP, CLIP) for c, s in zip(chans, SCALES)], axis=-1)
    return xp.where(has[..., None], out, 0.0).astype(xp.float32)


def frame_tokens(range_HxW, model, quaternion, grid, k: int = K) -> np.ndarray:
    """Hp x Wp x DIM geometry channels of one frame (NumPy): the features job's entry point."""
    hw = tuple(int(v) for v in range_HxW.shape)
    o, d = cached_rays(model, hw, tuple(int(g) for g in grid), k)
    r = sample_range(np.asarray(range_HxW, np.float32), grid, k)[None]
    return tokens(r, o, d, level_rotation(quaternion)[None], grid=grid, k=k)[0]


_RAYS: dict = {}


def cached_rays(model, hw, grid, k: int = K):
    """`rays`, kept for the last few cameras (a camera model is the same for every frame of a sol or a drive)."""
    import json

    key = (json.dumps(model.to_dict(), sort_keys=True, default=lambda v: np.asarray(v).tolist()), hw, grid, k)
    if key not in _RAYS:
        if len(_RAYS) > 16:
            _RAYS.clear()
        _RAYS[key] = rays(model, hw, grid, k)
    return _RAYS[key]
