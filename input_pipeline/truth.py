"""What a synthetic sol's truth says at the labels' pixels: evaluation columns and reports, never a label.

The features job stores, beside every label, columns only a simulated world can fill (the truth
terrain class and the noise-free slip at each track pixel's ground point, the dense truth of every
visible pixel, each VO interval's noise-free slip) and reports the stereo range and the rock
negatives against the truth. They are here, apart from the labels, for two reasons: nothing here
may feed a label (a real sol has no truth and gets NaN / -1 / no report), and this is the one module
of `input_pipeline` that imports the simulator (`jtrav.sim.slip`: the slip the world would give at a
point is the simulator's own function, so the oracle and the dense truth cannot drift from it).
"""

from __future__ import annotations

import pathlib

import numpy as np

from input_pipeline import hazards
from jtrav.errors import DataError
from input_pipeline import stereo
from jtrav.sim.slip import vehicle_slip_toward


def truth_range(sol, fr) -> np.ndarray | None:
    """The ray-cast truth range of a synthetic frame, for evaluation and reports only (None without it)."""
    if sol.truth is None or fr.range is None or not pathlib.Path(fr.range).is_file():
        return None
    return fr.load_range()


def truth_points(model, range_HxW, uv_Nx2, pose) -> np.ndarray:
    """SITE points of pixels by a range image (NaN rows where it is invalid)."""
    uv = np.asarray(uv_Nx2, np.int64).reshape(-1, 2)
    if len(uv) == 0:
        return np.zeros((0, 3))
    r = range_HxW[uv[:, 1], uv[:, 0]].astype(np.float64)
    out = np.full((len(uv), 3), np.nan)
    ok = r > 0  # False for NaN too
    if ok.any():
        origin, direction = model.unproject(uv[ok].astype(np.float64))
        P = origin + r[ok, None] * direction
        good = np.all(np.isfinite(P), axis=1)
        idx = np.flatnonzero(ok)[good]
        out[idx] = pose.apply(P[good])
    return out


def truth_class(truth, model, truth_HxW, uv_Nx2, pose, *, site_Nx3=None) -> np.ndarray:
    """Truth terrain class at each pixel's ground point (-1: no truth, or no truth range there);
    `site_Nx3`: the pixels' `truth_points` when the caller has them already."""
    n = len(uv_Nx2)
    if truth is None or truth_HxW is None or n == 0:
        return np.full(n, -1.0, np.float32)
    P = truth_points(model, truth_HxW, uv_Nx2, pose) if site_Nx3 is None else site_Nx3
    out = np.full(n, -1.0, np.float32)
    ok = np.all(np.isfinite(P), axis=1)
    c = truth.class_at(P[ok, 0], P[ok, 1])  # NaN off the grid
    out[ok] = np.where(np.isfinite(c), c, -1.0)
    return out


def pixel_truth(truth, site_Nx3, pose) -> np.ndarray:
    """N x 2 (pixel_slip, pixel_pitch_deg) at pixels' truth ground points (`truth_points`): the noise-free
    slip the rover would feel standing there heading from its position at the image, and its body
    pitch (`jtrav.sim.slip.vehicle_slip_toward`, the dense truth's function); NaN without truth."""
    out = np.full((len(site_Nx3), 2), np.nan, np.float32)
    if truth is None or len(site_Nx3) == 0:
        return out
    ok = np.all(np.isfinite(site_Nx3), axis=1)
    if ok.any():
        slip, pitch = vehicle_slip_toward(truth, site_Nx3[ok, :2], np.asarray(pose.position, np.float64)[:2],
                                          with_pitch=True)
        out[ok, 0], out[ok, 1] = np.clip(slip, 0, 1), pitch
    return out


def dense_truth(truth, model, range_HxW, pose, *, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Up to n visible terrain pixels (valid truth range) and the slip the rover would feel there: the
    noise-free slip of the rover standing on the point heading from its position at the image toward
    it (`jtrav.sim.slip.vehicle_slip_toward`: vehicle scale, six wheels)."""
    ys, xs = np.nonzero(np.isfinite(range_HxW) & (range_HxW > 0))
    if len(xs) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    pick = hazards.sample_rows(len(xs), n, rng)
    uv = np.stack([xs[pick], ys[pick]], axis=1).astype(np.float64)
    site = truth_points(model, range_HxW, uv, pose)
    fin = np.all(np.isfinite(site), axis=1)
    uv, site = uv[fin], site[fin]
    slip = vehicle_slip_toward(truth, site[:, :2], np.asarray(pose.position, np.float64)[:2])
    ok = np.isfinite(slip)
    return uv[ok].astype(np.float32), np.clip(slip[ok], 0, 1).astype(np.float32)


def interval_true_slip(truth, num: int) -> np.ndarray:
    """Noise-free expected slip of each VO interval from truth/intervals.npz (NaN without it)."""
    iv = getattr(truth, "intervals", None) if truth is not None else None
    if iv is None:
        return np.full(num, np.nan, np.float32)
    e = np.asarray(iv["expected_slip"], np.float32)
    if e.shape != (num,):
        raise DataError(f"{truth.path / 'intervals.npz'}: field 'expected_slip' has {e.shape[0]} rows, "
                         f"the telemetry has {num} intervals")
    return e


# --- reports against truth (evaluation only; never feed a label) -------------------------------------
ERR_EDGES = np.geomspace(1e-4, 1e2, 241)  # ~6% wide bins: medians to ~3%


def quality_acc(stereo_HxW, truth_HxW) -> dict:
    """Stereo-vs-truth counts per truth range band (`input_pipeline.stereo.BANDS_M`) of one image:
    pixels with truth, with a stereo range too, and histograms (`ERR_EDGES`) of the absolute and
    relative errors; `merge_acc` adds images up, `quality_rows` turns the sum into a table."""
    bands = stereo.BANDS_M
    E = len(ERR_EDGES) + 1
    acc = {"n_truth": np.zeros(len(bands), np.int64), "n_valid": np.zeros(len(bands), np.int64),
           "abs_hist": np.zeros((len(bands), E), np.int64), "rel_hist": np.zeros((len(bands), E), np.int64)}
    s, t = stereo_HxW.astype(np.float64), truth_HxW.astype(np.float64)
    with np.errstate(invalid="ignore"):
        for i, (lo, hi) in enumerate(bands):
            inb = np.isfinite(t) & (t >= lo) & (t < hi)
            both = inb & np.isfinite(s)
            err = np.abs(s[both] - t[both])
            acc["n_truth"][i], acc["n_valid"][i] = inb.sum(), both.sum()
            acc["abs_hist"][i] = np.bincount(np.searchsorted(ERR_EDGES, err), minlength=E)
            acc["rel_hist"][i] = np.bincount(np.searchsorted(ERR_EDGES, err / t[both]), minlength=E)
    none = ~np.isfinite(t)
    acc["no_truth"], acc["no_truth_valid"] = int(none.sum()), int((none & np.isfinite(s)).sum())
    return acc


def merge_acc(a: dict | None, b: dict | None) -> dict | None:
    """Sum of two `quality_acc` results (None: nothing; lists from a JSON marker are accepted)."""
    if a is None or b is None:
        return a if b is None else {k: np.asarray(v) for k, v in b.items()}
    return {k: np.asarray(v) + np.asarray(b[k]) for k, v in a.items()}


def _hist_median(h) -> float:
    h = np.asarray(h, np.float64)
    if h.sum() == 0:
        return float("nan")
    i = int(np.searchsorted(np.cumsum(h), h.sum() / 2))
    if i == 0:
        return float(ERR_EDGES[0] / 2)
    return float(np.sqrt(ERR_EDGES[i - 1] * ERR_EDGES[min(i, len(ERR_EDGES) - 1)]))


def quality_rows(acc: dict | None) -> list[dict]:
    """Rows like `stereo.quality` (band, n_truth, valid_fraction, median_abs_error_m, median_rel_error)."""
    if acc is None:
        return []
    rows = []
    for i, (lo, hi) in enumerate(stereo.BANDS_M):
        n = acc["n_truth"][i]
        rows.append(dict(band=f"{lo:g}-{hi:g} m", n_truth=n, valid_fraction=acc["n_valid"][i] / n if n else float("nan"),
                         median_abs_error_m=_hist_median(acc["abs_hist"][i]),
                         median_rel_error=_hist_median(acc["rel_hist"][i])))
    n = acc["no_truth"]
    rows.append(dict(band="no truth", n_truth=n, valid_fraction=acc["no_truth_valid"] / n if n else float("nan"),
                     median_abs_error_m=float("nan"), median_rel_error=float("nan")))
    return rows


def negatives_report(truth, model, truth_HxW, pose, neg_uv, cls_N, site_Nx3, hw, *, max_range_m: float) -> dict:
    """Counts for the rock negatives against truth: negative pixels on true rocks (terrain class
    'rock' at the pixel's truth ground point), and true wheel-hazard rocks in view (top point inside
    the image, within `max_range_m` of the camera, not hidden by nearer ground) found by at least one
    negative pixel within its footprint (major semi-axis + 10 cm). `cls_N`, `site_Nx3`: the negatives'
    `truth_class` and `truth_points`."""
    names = list(truth.class_names)
    rock = names.index("rock") if "rock" in names else -1
    known = cls_N >= 0
    out = {"neg_px": int(len(neg_uv)), "neg_px_with_truth": int(known.sum()),
           "neg_px_on_rock": int(np.sum(cls_N[known] == rock)), "hazard_rocks_in_view": 0, "hazard_rocks_found": 0}
    rk = truth.rocks
    if not len(rk.get("x", ())):
        return out
    hz = np.asarray(rk.get("wheel_hazard", np.zeros(len(rk["x"]))), bool)
    top = np.stack([rk["x"], rk["y"], rk["z_ground"] - rk["height"]], axis=1)[hz]
    if not len(top):
        return out
    P = pose.inverse().apply(top)
    uv = model.project(P)
    H, W = hw
    d = np.linalg.norm(P - model.C, axis=1)
    ok = np.all(np.isfinite(uv), axis=1)
    ok[ok] = (uv[ok, 0] >= 0) & (uv[ok, 0] <= W - 1) & (uv[ok, 1] >= 0) & (uv[ok, 1] <= H - 1)
    ok &= d <= max_range_m
    major = np.asarray(rk["major"])[hz]
    if ok.any():
        px = np.rint(uv[ok]).astype(np.int64)
        t = truth_HxW[px[:, 1], px[:, 0]].astype(np.float64)
        ok[np.flatnonzero(ok)] = np.isfinite(t) & (t >= d[ok] - np.maximum(0.3, major[ok]))
    out["hazard_rocks_in_view"] = int(ok.sum())
    if ok.any() and len(neg_uv):
        site = site_Nx3
        good = np.all(np.isfinite(site), axis=1)
        if good.any():
            xy = top[ok, :2]
            dist = np.hypot(site[good, None, 0] - xy[None, :, 0], site[good, None, 1] - xy[None, :, 1])
            out["hazard_rocks_found"] = int(np.sum((dist <= major[ok][None] + 0.1).any(axis=0)))
    return out
