"""Realism statistics of the synthetic drives: per sol (stored in done.json) and pooled (printed)."""

import numpy as np
from scipy import ndimage

from jtrav.sim import planner, rover
from jtrav.sim.presets import CLASSES


def _wheel_footprint_points():
    """Points of a wheel's vertical projection (diameter x width), wheel-local (along, across)."""
    a, b = np.meshgrid(np.linspace(-1, 1, 7) * rover.WHEEL_RADIUS_M, np.linspace(-1, 1, 3) * rover.WHEEL_WIDTH_M / 2,
                       indexing="ij")
    return np.stack([a.ravel(), b.ravel()], 1)


def _to_site(px, py, yaw, lx, ly):
    """Rover-local (x forward, y right) offsets to SITE (x, y); broadcasts a trailing point axis."""
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    return px[..., None] + c * lx - s * ly, py[..., None] + s * lx + c * ly


def hazard_contacts(terrain, ph, *, belly_limit_m, n_driven=None):
    """Counts of path samples where a wheel footprint touches a wheel-hazard rock, or the belly covers a tall one.

    Only the first `n_driven` samples count: a drive that fault protection stopped never drove the rest.
    """
    if n_driven is not None:
        ph = {k: ph[k][:n_driven] for k in ("yaw", "p_true")}
    prot = terrain.rocks["protrusion"]
    rid = terrain.rock_id
    haz_ids = np.flatnonzero(prot >= planner.WHEEL_HAZARD_M)
    tall_ids = np.flatnonzero(prot >= belly_limit_m)
    yaw = ph["yaw"]
    px, py = ph["p_true"][:, 0], ph["p_true"][:, 1]
    cx, cy = _to_site(px, py, yaw, rover.WHEELS_6x3[:, 0], rover.WHEELS_6x3[:, 1])        # N x 6
    fp = _wheel_footprint_points()
    wx, wy = _to_site(cx, cy, yaw[:, None], fp[:, 0], fp[:, 1])                             # N x 6 x P
    under = terrain.lookup_nearest(rid, wx, wy)
    wheel_hits = np.isin(under, haz_ids).any(axis=(1, 2))
    touched_small = np.unique(under[(under >= 0) & ~np.isin(under, haz_ids)])
    bp = planner._body_points()
    bx, by = _to_site(px, py, yaw, bp[:, 0], bp[:, 1])
    belly_hits = np.isin(terrain.lookup_nearest(rid, bx, by), tall_ids).any(1)
    free = ~np.isin(rid, haz_ids) if haz_ids.size else np.ones(rid.shape, bool)
    dist = ndimage.distance_transform_edt(free) * terrain.cell_m
    clearance = float(terrain.lookup_nearest(dist, cx, cy).min() - rover.WHEEL_WIDTH_M / 2) if haz_ids.size else None
    return int(wheel_hits.sum()), int(belly_hits.sum()), int(touched_small.size), clearance


def sol_stats(terrain, ph, segs, tel, path, cfg, region):
    """Numbers a reviewer checks against Mars experience; JSON-ready."""
    n_driven = segs[-1]["b"] + 1 if segs else None
    wheel_hits, belly_hits, small, clearance = hazard_contacts(terrain, ph, belly_limit_m=cfg.rocks.belly_limit_m,
                                                               n_driven=n_driven)
    seg_cls = []
    for sg in segs:
        c = ph["classes"][sg["a"]:sg["b"]].ravel()
        seg_cls.append(CLASSES[int(np.bincount(c, minlength=len(CLASSES)).argmax())])
    deg = np.rad2deg
    rb = deg(tel["rocker_bogie"])
    end = "slip_limit" if segs and segs[-1]["slip"] > cfg.drive.slip_limit else path["reason"]
    return dict(
        region=region, route=path.get("route"), end=end, frames=len(segs) + 1, telemetry_samples=int(len(tel["time"])),
        duration_s=float(tel["time"][-1]), distance_wo_m=float(sum(s["dist_wo"] for s in segs)),
        segment_slip=[float(s["slip"]) for s in segs], segment_class=seg_cls,
        wheel_hazard_contacts=wheel_hits, belly_hazard_contacts=belly_hits, small_rocks_driven_over=small,
        min_wheel_clearance_m=clearance, rocks_listed=int(len(terrain.rocks["x"])),
        wheel_hazard_rocks=int((terrain.rocks["protrusion"] >= planner.WHEEL_HAZARD_M).sum()),
        tilt_deg_max=float(deg(tel["tilt"]).max()), tilt_deg_p99=float(np.percentile(deg(tel["tilt"]), 99)),
        rocker_deg_range=[float(rb[:, :2].min()), float(rb[:, :2].max())],
        bogie_deg_range=[float(rb[:, 2:].min()), float(rb[:, 2:].max())],
        accel_norm_mean=float(np.linalg.norm(tel["accel"], axis=1).mean()),
        pose_residual_m=float(ph["pose_residual_m"]),
    )


def summarize(all_stats):
    """Pooled realism figures (dict) from a list of sol_stats."""
    slips = np.concatenate([np.asarray(s["segment_slip"]) for s in all_stats]) if all_stats else np.zeros(0)
    cls = sum((list(s["segment_class"]) for s in all_stats), [])
    regions = sorted({s["region"] for s in all_stats})
    out = dict(
        sols=len(all_stats), segments=int(slips.size), distance_m=float(sum(s["distance_wo_m"] for s in all_stats)),
        slip_percentiles={str(p): float(np.percentile(slips, p)) for p in (10, 50, 75, 90, 95, 99)} if slips.size else {},
        slip_max=float(slips.max()) if slips.size else None,
        slip_frac_ge={str(v): float((slips >= v).mean()) for v in (0.1, 0.2, 0.3)} if slips.size else {},
        slip_skewness=_skewness(slips) if slips.size > 2 else None,
        slip_by_region={r: _describe(np.concatenate([np.asarray(s["segment_slip"]) for s in all_stats if s["region"] == r]))
                        for r in regions},
        slip_by_class={c: _describe(slips[np.array(cls) == c]) for c in sorted(set(cls))},
        slip_by_route={r: _describe(np.concatenate([np.asarray(s["segment_slip"]) for s in all_stats if s.get("route") == r]))
                       for r in sorted({s.get("route") for s in all_stats if s.get("route")})},
        sols_by_route={r: sum(s.get("route") == r for s in all_stats) for r in sorted({s.get("route") for s in all_stats if s.get("route")})},
        wheel_hazard_contacts=int(sum(s["wheel_hazard_contacts"] for s in all_stats)),
        belly_hazard_contacts=int(sum(s["belly_hazard_contacts"] for s in all_stats)),
        min_wheel_clearance_m=min((s["min_wheel_clearance_m"] for s in all_stats if s["min_wheel_clearance_m"] is not None), default=None),
        small_rocks_driven_over=int(sum(s["small_rocks_driven_over"] for s in all_stats)),
        tilt_deg_max=max(s["tilt_deg_max"] for s in all_stats),
        rocker_deg_range=[min(s["rocker_deg_range"][0] for s in all_stats), max(s["rocker_deg_range"][1] for s in all_stats)],
        bogie_deg_range=[min(s["bogie_deg_range"][0] for s in all_stats), max(s["bogie_deg_range"][1] for s in all_stats)],
        accel_norm_mean=float(np.mean([s["accel_norm_mean"] for s in all_stats])),
        drive_ends={e: sum(s["end"] == e for s in all_stats) for e in sorted({s["end"] for s in all_stats})},
    )
    return out


def _skewness(x):
    """Sample skewness (the biased, moment estimator)."""
    d = x - x.mean()
    sd = np.sqrt((d * d).mean())
    return float((d ** 3).mean() / sd ** 3) if sd > 0 else 0.0


def _describe(x):
    x = np.asarray(x)
    if x.size == 0:
        return dict(n=0)
    return dict(n=int(x.size), median=float(np.median(x)), p90=float(np.percentile(x, 90)), max=float(x.max()))


def format_summary(s):
    p = s["slip_percentiles"]
    lines = [
        f"realism: {s['sols']} sols, {s['segments']} segments, {s['distance_m']:.0f} m driven (wheel odometry)",
        "  slip percentiles  " + "  ".join(f"p{k}={v:.3f}" for k, v in p.items()) + f"  max={s['slip_max']:.3f}",
        "  slip >= 0.1/0.2/0.3: " + " / ".join(f"{v:.1%}" for v in s["slip_frac_ge"].values())
        + f"   skewness {s['slip_skewness']:.2f}" if s["slip_skewness"] is not None else "",
    ]
    for name, group in (("region", s["slip_by_region"]), ("class", s["slip_by_class"]), ("route", s.get("slip_by_route", {}))):
        for k, d in group.items():
            if d["n"]:
                lines.append(f"  slip by {name:6s} {k:16s} n={d['n']:4d} median={d['median']:.3f} p90={d['p90']:.3f} max={d['max']:.3f}")
    clr = s["min_wheel_clearance_m"]
    lines += [
        f"  hazard rocks driven over: wheels {s['wheel_hazard_contacts']}, under the belly {s['belly_hazard_contacts']}"
        f" (closest wheel edge {clr:.2f} m)" if clr is not None else "  no hazard rocks on these maps",
        f"  small (non-hazard) rocks driven over: {s['small_rocks_driven_over']}",
        f"  tilt max {s['tilt_deg_max']:.1f} deg; rocker {s['rocker_deg_range'][0]:.1f}..{s['rocker_deg_range'][1]:.1f} deg; "
        f"bogie {s['bogie_deg_range'][0]:.1f}..{s['bogie_deg_range'][1]:.1f} deg; |accel| mean {s['accel_norm_mean']:.3f} m/s^2",
        "  drives ended by: " + ", ".join(f"{k} {v}" for k, v in s["drive_ends"].items()),
    ]
    return "\n".join(lines)


def _weighted_percentile(x, w, q):
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, q / 100.0 * cw[-1])]) if cw.size and cw[-1] > 0 else float("nan")


def split_counts(all_stats, splits_of, *, min_per_sol=3):
    """What each split holds for evaluation: intervals and track pixels above the training cut.

    The interval cut is the 90th percentile of the training split's interval slips; the pixel cut the
    90th percentile of its track pixels' slip (each interval weighted by its visible track pixels,
    `track_px_per_segment` of done.json: truth range, every `TRACK_FRAME_STRIDE`-th frame).
    """
    split_names = [s for s in ("train", "calibration", "test") if s in set(splits_of)]
    slip = [np.asarray(s["segment_slip"]) for s in all_stats]
    px = [np.asarray(s.get("track_px_per_segment", np.zeros(len(a))), np.float64) for s, a in zip(all_stats, slip)]
    train = [i for i, sp in enumerate(splits_of) if sp == "train"]
    if not train:
        return None
    tr_slip = np.concatenate([slip[i] for i in train])
    cut = float(np.percentile(tr_slip, 90))
    px_cut = _weighted_percentile(tr_slip, np.concatenate([px[i] for i in train]), 90)
    out = dict(interval_cut=cut, pixel_cut=px_cut, splits={})
    for sp in split_names:
        idx = [i for i, x in enumerate(splits_of) if x == sp]
        hi = [int((slip[i] >= cut).sum()) for i in idx]
        cls = sorted({c for i in idx for c, v in zip(all_stats[i]["segment_class"], slip[i]) if v >= cut})
        p_all = float(sum(px[i].sum() for i in idx))
        p_hi = float(sum(px[i][slip[i] >= px_cut].sum() for i in idx))
        out["splits"][sp] = dict(sols=len(idx), intervals=int(sum(len(slip[i]) for i in idx)), above_cut=int(sum(hi)),
                                 sols_above=int(sum(h > 0 for h in hi)), sols_with_min=int(sum(h >= min_per_sol for h in hi)),
                                 classes_above=cls, track_px=int(p_all), track_px_above=int(p_hi),
                                 track_px_above_frac=p_hi / p_all if p_all else None)
    return out


def format_split_counts(c, *, min_per_sol=3):
    if c is None:
        return "split counts: no training split"
    lines = [f"splits: interval cut (train p90) {c['interval_cut']:.3f}; track-pixel cut (train pixel p90, estimated "
             f"from truth range) {c['pixel_cut']:.3f}"]
    for sp, d in c["splits"].items():
        frac = d["track_px_above_frac"]
        lines.append(f"  {sp:11s} {d['sols']:3d} sols {d['intervals']:5d} intervals, {d['above_cut']:4d} above the cut from "
                     f"{d['sols_above']} sols ({d['sols_with_min']} with >= {min_per_sol}), classes {', '.join(d['classes_above']) or '-'}; "
                     f"track px ~{d['track_px']:,}, above the pixel cut ~{d['track_px_above']:,}"
                     + (f" ({frac:.1%})" if frac is not None else ""))
    return "\n".join(lines)


TRACK_FRAME_STRIDE = 1      # every frame (~0.04 cpu-s each at 320 x 240, a tenth of its rendering)


def track_pixels_per_segment(tel, frames, ranges, left_model, *, stride=TRACK_FRAME_STRIDE):
    """Visible front-wheel track pixels per VO interval, as the labels will project them (input_pipeline.labels,
    default settings) but through the truth range, on every `stride`-th frame, scaled by `stride`."""
    import types

    from input_pipeline import labels, segments
    from jtrav.deploy import frames as fr

    start, end = np.asarray(tel["segment_start_time"]), np.asarray(tel["segment_end_time"])
    # the two fields of segments.Segments that project_track reads (no spectra needed here)
    segs = types.SimpleNamespace(dist_T=segments.cumulative_distance(np.asarray(tel["position"], np.float64)),
                                 at_time=lambda t: segments.interval_of(start, end, t))
    hw = (int(left_model.height), int(left_model.width))
    count = np.zeros(len(start), np.float64)
    for k in range(0, len(frames["time"]), stride):
        pose = fr.Pose(frames["position"][k], frames["quaternion"][k])
        track, _ = labels.project_track(tel, segs, pose, left_model, hw, ranges[k].astype(np.float32),
                                        t_image=float(frames["time"][k]))
        s = track.seg_N[track.visible_N]
        count += np.bincount(s[s >= 0], minlength=len(start))[: len(start)]
    return (count * stride).round().astype(int).tolist()
