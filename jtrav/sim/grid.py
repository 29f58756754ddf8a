"""Lookups on a sol's height-map grid (NumPy only): mirrored outside the grid, as the world continues there."""

import numpy as np


def reflect_index(i, n):
    """Mirror integer indices into [0, n): ... 2 1 0 1 2 ... n-2 n-1 n-2 ..."""
    if n == 1:
        return np.zeros_like(i)
    period = 2 * (n - 1)
    i = np.mod(i, period)
    return np.where(i < n, i, period - i)


def reflect_coord(u, n):
    """Mirror continuous coordinates into [0, n - 1]."""
    if u.size and u.min() >= 0 and u.max() <= n - 1:       # on the grid: nothing to mirror (the common case)
        return u
    period = 2.0 * (n - 1)
    u = np.mod(u, period)
    return (n - 1) - np.abs(u - (n - 1))


def bilinear(field, u, v):
    nx, ny = field.shape
    u = reflect_coord(np.asarray(u, np.float64), nx)
    v = reflect_coord(np.asarray(v, np.float64), ny)
    i = np.minimum(np.floor(u).astype(np.int64), nx - 2)
    j = np.minimum(np.floor(v).astype(np.int64), ny - 2)
    fu, fv = u - i, v - j
    flat = field.ravel()                 # one flat gather per corner is cheaper than 2-D fancy indexing
    k = i * ny + j
    f00, f01, f10, f11 = flat.take(k), flat.take(k + 1), flat.take(k + ny), flat.take(k + ny + 1)
    return (f00 * (1 - fu) + f10 * fu) * (1 - fv) + (f01 * (1 - fu) + f11 * fu) * fv
