"""Non-driven geometric hazards from depth: the rock negatives of the ranking loss.

Rule (constants below; docs/examples.md repeats them), in the spirit of ENav's height-map checks:
1. Unproject the range image (the frame's stereo range) to 3D in the rover frame of the image:
   P = origin + range * dir along each pixel's ray (range measured from the camera along the ray);
   pixels with invalid range (non-finite, <= 0) or beyond `MAX_RANGE_M` (6 m) are ignored. Stereo
   range error grows as range squared (dZ = Z^2 dd / (f B)); beyond ~6 m at the default world's
   320 x 240 pair it exceeds the 0.15 m height test and the "rocks" are mostly noise: on 2 default
   sols (every third frame) 92% of the negative pixels lay on true rocks within 6 m, 31% within 8 m,
   10% within 15 m (docs/labels.md). 6 m is also ENav's candidate-path horizon, the tracks' length.
   Large images are evaluated on every `stride`-th pixel (stride chosen so about `TARGET_POINTS`
   remain), enough for the few hundred negatives an image keeps.
2. Grid the points in rover x, y into `CELL_M` (1 m) cells. For each cell, fit the ground plane
   z = a x + b y + c to the points of the 3 x 3 cells around it (>= `MIN_POINTS`), robustly: least
   squares, then three refits on the points within 2.5 sigmas of the plane (sigma: RMS residual of
   the previous fit's points) and not more than HEIGHT_M / 2 above it, so rocks do not lift it.
3. A point is a hazard if it stands more than `HEIGHT_M` (0.15 m) above its cell's plane (z is
   down, so "above" is -z). 0.15 m is ~0.3 of Perseverance's 52.5 cm wheel: rocks the wheels ride
   up on, well under the 40 cm it can climb (NASA's Mars 2020 wheels page), i.e. the hazards a ranking loss should
   place below flat driven ground.
4. Pixels of the wheel tracks (dilated by `EXCLUDE_DILATE_PX`) are removed: driven is not a negative.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

CELL_M = 1.0
HEIGHT_M = 0.15
MAX_RANGE_M = 6.0
MIN_POINTS = 30
TARGET_POINTS = 250_000
EXCLUDE_DILATE_PX = 2


def default_stride(hw: tuple[int, int]) -> int:
    return max(1, int(np.ceil(np.sqrt(hw[0] * hw[1] / TARGET_POINTS))))


def range_to_points(model, range_HxW, *, stride: int = 1, max_range_m: float = MAX_RANGE_M):
    """(uv_Nx2 int pixels, P_Nx3 rover-frame points) of the valid range pixels on a stride grid."""
    H, W = range_HxW.shape
    ys, xs = np.mgrid[0:H:stride, 0:W:stride]
    uv = np.stack([xs.ravel(), ys.ravel()], axis=1)
    r = range_HxW[uv[:, 1], uv[:, 0]].astype(np.float64)
    ok = np.isfinite(r) & (r > 0) & (r <= max_range_m)
    uv, r = uv[ok], r[ok]
    origin, direction = model.unproject(uv.astype(np.float64))
    P = origin + r[:, None] * direction
    good = np.all(np.isfinite(P), axis=1)
    return uv[good].astype(np.int32), P[good]


def _box3(a_XxY: np.ndarray) -> np.ndarray:
    """Sum over each cell's 3 x 3 neighbourhood (zero outside the grid)."""
    p = np.pad(a_XxY, 1)
    return sum(p[1 + di:p.shape[0] - 1 + di, 1 + dj:p.shape[1] - 1 + dj] for di in (-1, 0, 1) for dj in (-1, 0, 1))


def hazard_mask_points(P_Nx3, *, cell_m: float = CELL_M, height_m: float = HEIGHT_M,
                       min_points: int = MIN_POINTS, iters: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(hazard bool N, height above the local ground plane N; NaN where no plane could be fit).

    All cells at once: the least-squares normal equations of z = a x + b y + c are accumulated per
    cell (bincount), summed over 3 x 3 neighbourhoods and solved as a batch of 3 x 3 systems.
    """
    n = len(P_Nx3)
    if n == 0:
        return np.zeros(0, bool), np.zeros(0)
    ij = np.floor(P_Nx3[:, :2] / cell_m).astype(np.int64)
    ij -= ij.min(axis=0)
    shape = tuple(int(v) + 1 for v in ij.max(axis=0))
    cell = ij[:, 0] * shape[1] + ij[:, 1]
    # Centre coordinates on the data so the normal equations stay well conditioned.
    x, y, z = (P_Nx3 - P_Nx3.mean(axis=0)).T
    terms = (np.ones(n), x, y, x * x, x * y, y * y, z, x * z, y * z)
    keep = np.ones(n, bool)
    res = np.zeros(n)
    ok_cell = np.zeros(shape, bool)
    for _ in range(iters):
        w = keep.astype(np.float64)
        S = [_box3(np.bincount(cell, weights=w * t, minlength=shape[0] * shape[1]).reshape(shape)) for t in terms]
        cnt, sx, sy, sxx, sxy, syy, sz, sxz, syz = S
        A = np.stack([np.stack([sxx, sxy, sx], -1), np.stack([sxy, syy, sy], -1), np.stack([sx, sy, cnt], -1)], -2)
        rhs = np.stack([sxz, syz, sz], -1)
        ok_cell = cnt >= min_points
        A[~ok_cell] = np.eye(3)
        det = np.linalg.det(A)
        ok_cell &= np.abs(det) > 1e-9 * np.maximum(cnt, 1) ** 3
        A[~ok_cell] = np.eye(3)
        coef = np.linalg.solve(A, rhs[..., None])[..., 0].reshape(-1, 3)
        c = coef[cell]
        res = z - (c[:, 0] * x + c[:, 1] * y + c[:, 2])  # > 0 below the plane (z down)
        ss = _box3(np.bincount(cell, weights=w * res * res, minlength=shape[0] * shape[1]).reshape(shape))
        sigma = np.sqrt(ss / np.maximum(cnt, 1)).reshape(-1)[cell] + 1e-3
        keep = (np.abs(res) <= 2.5 * sigma) & (-res <= height_m / 2)
    valid = ok_cell.reshape(-1)[cell]
    height = np.where(valid, -res, np.nan)
    return valid & (-res > height_m), height


def hazard_pixels(model, range_HxW, *, exclude_uv=None, stride: int | None = None, cell_m: float = CELL_M,
                  height_m: float = HEIGHT_M, max_range_m: float = MAX_RANGE_M, min_points: int = MIN_POINTS,
                  dilate_px: int = EXCLUDE_DILATE_PX) -> np.ndarray:
    """All hazard pixels (uv_Nx2 int32) of one image, track pixels `exclude_uv` removed."""
    stride = default_stride(range_HxW.shape) if stride is None else stride
    uv, P = range_to_points(model, range_HxW, stride=stride, max_range_m=max_range_m)
    hazard, _ = hazard_mask_points(P, cell_m=cell_m, height_m=height_m, min_points=min_points)
    uv = uv[hazard]
    if exclude_uv is not None and len(exclude_uv):
        H, W = range_HxW.shape
        driven = np.zeros((H, W), bool)
        driven[exclude_uv[:, 1], exclude_uv[:, 0]] = True
        if dilate_px > 0:
            driven = ndimage.binary_dilation(driven, iterations=dilate_px)
        uv = uv[~driven[uv[:, 1], uv[:, 0]]]
    return uv


def sample_rows(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted indices of min(n, k) rows drawn without replacement."""
    if n <= k:
        return np.arange(n)
    return np.sort(rng.choice(n, size=k, replace=False))
