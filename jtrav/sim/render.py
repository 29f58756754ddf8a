"""NavCam images of the terrain: the sun at Jezero, ray casting, Lambertian sun + sky light, cast shadows, sensor.

Radiance of a ground point: albedo / pi * (E_sun * max(0, n.s) * lit + E_sky * (1 + n_z) / 2 * ao),
with E_sky from the diffuse share of the horizontal light (diffuse_fraction), lit from a
shadow map swept along the sun's azimuth, ao a cavity term. Sky: a smooth gradient brighter toward
the horizon and the sun. The sensor: auto-exposure, shot and read noise at the CMV20000-like full
well scaled by the binning, 12-bit quantisation (8-bit images keep the top 8 bits).
"""

import dataclasses

import numba
import numpy as np
from scipy import ndimage

from jtrav.deploy import frames as fr
from jtrav.sim import raymarch

FULL_WELL_E = 13500.0        # electrons at 4095 DN, native pixel (approximation, unverified)
READ_NOISE_E = 12.0          # per native pixel (approximation, unverified)
HAZE_M = 400.0               # extinction length of the dusty air for the far field (approximation)


# ---------------------------------------------------------------- the sun at Jezero
# Jezero at latitude 18.44 N, Mars obliquity 25.19 deg. Spherical astronomy with local true solar time
# (LTST): declination sin(d) = sin(eps) sin(Ls), hour angle 15 deg per Mars hour from noon.
# SITE frame: x north, y east, z down.
JEZERO_LATITUDE_DEG = 18.44
MARS_OBLIQUITY_DEG = 25.19
SOL_S = 88775.244               # seconds in a sol; a Mars "hour" is 1/24 of it


def sun_angles(ls_deg, ltst_hours, lat_deg=JEZERO_LATITUDE_DEG):
    """(elevation, azimuth) in degrees; azimuth clockwise from north."""
    phi = np.deg2rad(lat_deg)
    dec = np.arcsin(np.sin(np.deg2rad(MARS_OBLIQUITY_DEG)) * np.sin(np.deg2rad(ls_deg)))
    h = np.deg2rad(15.0 * (np.asarray(ltst_hours, dtype=np.float64) - 12.0))
    sin_el = np.sin(phi) * np.sin(dec) + np.cos(phi) * np.cos(dec) * np.cos(h)
    el = np.arcsin(np.clip(sin_el, -1, 1))
    az = np.arctan2(-np.cos(dec) * np.sin(h), np.sin(dec) * np.cos(phi) - np.cos(dec) * np.sin(phi) * np.cos(h))
    return np.rad2deg(el), np.mod(np.rad2deg(az), 360.0)


def sun_vector_site(el_deg, az_deg):
    """Unit vector from the ground toward the sun, SITE frame (z down)."""
    el, az = np.deg2rad(el_deg), np.deg2rad(az_deg)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)], axis=-1)


def diffuse_fraction(el_deg):
    """Diffuse share of the horizontal irradiance at dust optical depth ~0.5.

    Derived from Appelbaum and Flood's tables of Martian surface irradiance: ~0.33 with the sun at the zenith, ~0.53 at
    60 deg from the zenith; linear in zenith angle between (and clipped beyond) those points.
    """
    zen = 90.0 - np.asarray(el_deg, dtype=np.float64)
    return np.clip(0.33 + (0.53 - 0.33) * zen / 60.0, 0.3, 0.7)


@dataclasses.dataclass
class Scene:
    grid: raymarch.MarchGrid
    fields: np.ndarray       # nx x ny x 5 float32: albedo, dh/dx, dh/dy, ao, lit fraction (set_sun)
    terrain: object
    shadow_sun: np.ndarray = None
    detail: np.ndarray = None

    def set_sun(self, el_deg, az_deg, sun_vec_site):
        self.fields[..., 4] = shadow_map(self.terrain.height, self.terrain.cell_m, el_deg, az_deg)
        self.shadow_sun = np.asarray(sun_vec_site, np.float64)


def make_scene(terrain, *, tile_m):
    h = terrain.height
    gx, gy = np.gradient(h.astype(np.float32), terrain.cell_m)
    blur = ndimage.gaussian_filter(h, 0.25 / terrain.cell_m, mode="reflect")
    ao = np.clip(1.0 - 3.0 * np.maximum(blur - h, 0.0), 0.55, 1.0)
    fields = np.stack([terrain.albedo, gx, gy, ao, np.ones_like(ao)], -1).astype(np.float32)
    detail = np.random.default_rng(12345).standard_normal((256, 256)).astype(np.float32)
    detail = ndimage.gaussian_filter(detail, 1.0, mode="wrap")
    detail /= detail.std()
    return Scene(grid=raymarch.build_grid(h, terrain.origin_xy, terrain.cell_m, tile_m=tile_m), fields=fields,
                 terrain=terrain, detail=detail)


def shadow_map(height, cell_m, el_deg, az_deg, *, margin_m=8.0):
    """Lit fraction per cell (0 = in a cast shadow): a sweep toward the sun in rotated coordinates."""
    nx, ny = height.shape
    a = np.array([np.cos(np.deg2rad(az_deg)), np.sin(np.deg2rad(az_deg))])      # toward the sun, grid axes
    p = np.array([-a[1], a[0]])
    corners = np.array([[0, 0], [nx - 1, 0], [0, ny - 1], [nx - 1, ny - 1]], np.float64)
    s_lo, s_hi = (corners @ a).min(), (corners @ a).max() + margin_m / cell_m
    w_lo, w_hi = (corners @ p).min(), (corners @ p).max()
    S, W = np.meshgrid(np.arange(s_lo, s_hi + 1), np.arange(w_lo, w_hi + 1), indexing="ij")
    coords = [S * a[0] + W * p[0], S * a[1] + W * p[1]]
    hr = ndimage.map_coordinates(height, coords, order=1, mode="mirror")
    g = hr - (S - s_lo) * cell_m * np.tan(np.deg2rad(max(el_deg, 0.5)))
    ahead = np.maximum.accumulate(g[::-1], axis=0)[::-1]
    ahead = np.concatenate([ahead[1:], np.full((1, g.shape[1]), -np.inf)], 0)
    lit = (g >= ahead - 1e-3).astype(np.float32)
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    back = [ii * a[0] + jj * a[1] - s_lo, ii * p[0] + jj * p[1] - w_lo]
    return ndimage.map_coordinates(lit, back, order=1, mode="nearest").astype(np.float32)


def _sample(fields, g, x, y):
    """Bilinear lookup of all field channels at SITE (x, y) (mirrored outside the grid): N x C float64.

    One compiled loop (`_sample_rows`) doing what the NumPy lines of `sample_reference` do, in the
    same order and precision (float32 cell coordinates, float64 weights), so the same bits."""
    nx, ny = g.shape
    u = ((x - g.origin_xy[0]) / g.cell_m).astype(np.float32)
    v = ((y - g.origin_xy[1]) / g.cell_m).astype(np.float32)
    return _sample_rows(np.ascontiguousarray(fields.reshape(nx * ny, -1), np.float32), u, v, nx, ny)


@numba.njit(cache=True, error_model="numpy")
def _sample_rows(flat, u, v, nx, ny):
    n, c = len(u), flat.shape[1]
    out = np.empty((n, c), np.float64)
    for r in range(n):
        ur, vr = raymarch._reflect1(u[r], nx), raymarch._reflect1(v[r], ny)
        i, j = np.int32(ur), np.int32(vr)
        fu, fv = np.float64(ur) - np.float64(i), np.float64(vr) - np.float64(j)
        k = np.int64(i) * ny + j
        for q in range(c):
            out[r, q] = ((flat[k, q] * (1 - fv) + flat[k + 1, q] * fv) * (1 - fu)
                         + (flat[k + ny, q] * (1 - fv) + flat[k + ny + 1, q] * fv) * fu)
    return out


def sample_reference(fields, g, x, y):
    """`_sample` as whole-array NumPy (the reference tests/test_sim.py compares the compiled one with)."""
    nx, ny = g.shape
    u = raymarch._reflect(((x - g.origin_xy[0]) / g.cell_m).astype(np.float32), nx)
    v = raymarch._reflect(((y - g.origin_xy[1]) / g.cell_m).astype(np.float32), ny)
    i, j = u.astype(np.int32), v.astype(np.int32)
    fu, fv = (u - i)[:, None], (v - j)[:, None]
    flat = fields.reshape(nx * ny, -1)
    k = i * ny + j
    f00, f01 = np.take(flat, k, axis=0), np.take(flat, k + 1, axis=0)
    f10, f11 = np.take(flat, k + ny, axis=0), np.take(flat, k + ny + 1, axis=0)
    return (f00 * (1 - fv) + f01 * fv) * (1 - fu) + (f10 * (1 - fv) + f11 * fv) * fu


def radiance(scene, origin_Nx3, dir_Nx3, t_N, sun_vec_site, el_deg, *, pixel_rad):
    """Scene radiance along each ray (unit directions; arbitrary units, albedo-1 ground under a zenith sun ~ 1/pi)."""
    d = dir_Nx3
    hit = np.isfinite(t_N)
    s_up = np.array([sun_vec_site[0], sun_vec_site[1], -sun_vec_site[2]])
    sin_el = max(np.sin(np.deg2rad(el_deg)), 0.02)
    fd = diffuse_fraction(el_deg)
    e_sky = fd / (1 - fd) * sin_el
    # sky: brighter toward the horizon and around the sun (approximation)
    ray_el = np.arcsin(np.clip(-d[:, 2], -1, 1))
    cos_sun = np.clip(d @ np.array(sun_vec_site), -1, 1)
    sky = (0.3 / np.pi) * (sin_el + e_sky) * (0.55 + 0.45 * np.exp(-np.maximum(ray_el, 0) / np.deg2rad(12))
                                               + 0.4 * np.exp(-(1 - cos_sun) / 0.02))
    out = sky.astype(np.float32)
    if hit.any():
        t = t_N[hit]
        p = origin_Nx3[hit] + t[:, None] * d[hit]
        f = _sample(scene.fields, scene.grid, p[:, 0], p[:, 1])
        lit = f[:, 4]
        n = np.stack([-f[:, 1], -f[:, 2], np.ones(len(t), np.float32)], 1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        cos_i = np.maximum(n @ s_up.astype(np.float32), 0)
        # sub-cell texture, faded out where a pixel covers more than a couple of centimetres
        foot = t * pixel_rad
        det = scene.detail[(p[:, 0] / 0.004).astype(np.int64) % 256, (p[:, 1] / 0.004).astype(np.int64) % 256]
        albedo = f[:, 0] * (1 + 0.08 * np.clip(1 - foot / 0.02, 0, 1) * det)
        ground = albedo / np.pi * (cos_i * lit + e_sky * 0.5 * (1 + n[:, 2]) * f[:, 3])
        haze = np.exp(-t / HAZE_M)
        out[hit] = ground * haze + out[hit] * (1 - haze)
    return out


def expose(rad_list, rng, *, bits, bin_factor, target):
    """Auto-exposure on the first image (shared by the pair), sensor noise, quantisation."""
    ref = np.percentile(rad_list[0], 99.5)
    gain = target * 4095.0 / max(ref, 1e-9)
    e_per_dn = FULL_WELL_E * bin_factor ** 2 / 4095.0
    out = []
    for rad in rad_list:
        dn = rad * gain
        e = np.maximum(dn * e_per_dn, 0)
        e = e + rng.standard_normal(e.shape).astype(np.float32) * np.sqrt(e + (bin_factor * READ_NOISE_E) ** 2)
        dn12 = np.clip(np.rint(e / e_per_dn), 0, 4095)
        out.append(dn12.astype(np.uint16) if bits == 12 else (dn12 // 16).astype(np.uint8))
    return out


def render_pair(scene, rays, pose_R, pose_t, sun_vec_site, el_deg, cfg, rng, *, pixel_rad):
    """Left and right images and the left range image (metres along the ray, NaN: no ground)."""
    o, d = rays                                    # 2 x H x W x 3 in ROVER_NAV, unit directions
    hw = o.shape[1:3]
    O, D = _to_site(o.reshape(-1, 3), pose_R, pose_t), _to_site(d.reshape(-1, 3), pose_R, None)
    rc = cfg.render
    t, stats = raymarch.march(scene.grid, O, D, t_near=rc.t_near_m, t_far=rc.t_far_m,
                              floor_rad=rc.step_floor_px * pixel_rad, max_iter=rc.max_iter, refine_iter=rc.refine_iter,
                              far_m=rc.far_m)
    rad = radiance(scene, O, D, t, sun_vec_site, el_deg, pixel_rad=pixel_rad).reshape(2, *hw)
    left, right = expose([rad[0], rad[1]], rng, bits=cfg.camera.bits, bin_factor=cfg.camera.bin,
                         target=rc.exposure_target)
    return left, right, t.reshape(2, *hw)[0], stats


def _to_site(p_Nx3, R, t):
    """R p + t row by row, as ((p0 R[:, 0] + p1 R[:, 1]) + p2 R[:, 2]) + t in float64 (one compiled
    loop; a BLAS matmul would sum in another order and give other bits)."""
    p = np.ascontiguousarray(p_Nx3, np.float64)
    R = np.ascontiguousarray(R, np.float64)
    return _rotate_rows(p, R, np.zeros(3) if t is None else np.asarray(t, np.float64).reshape(3), t is not None)


@numba.njit(cache=True)
def _rotate_rows(p, R, t, add):
    out = np.empty_like(p)
    for n in range(p.shape[0]):
        for r in range(3):
            v = p[n, 0] * R[r, 0] + p[n, 1] * R[r, 1] + p[n, 2] * R[r, 2]
            out[n, r] = v + t[r] if add else v
    return out


def pose_matrix(quaternion):
    return fr.quat_to_matrix(quaternion)
