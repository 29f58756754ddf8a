import json

import numpy as np
import pytest

from conftest import CI_WORLD_SEED
from input_pipeline import m2020
from jtrav.deploy import frames as rf
from jtrav.sim import classes, raymarch, render, rocks, rover, slip, world
from jtrav.sim.presets import CLASS_INDEX, get_config
from jtrav.sim.run import assign_sols


# ------------------------------------------------------------------ components against references
def test_golombek_area_fraction_matches_the_law():
    rng = np.random.default_rng(0)
    k, area = 0.08, 4000.0
    d = rocks.sample_diameters(rng, k, 0.1, 2.0, area)
    for d0 in (0.15, 0.3, 0.6):
        measured = (np.pi * d[d >= d0] ** 2 / 4).sum() / area
        law = rocks.cumulative_area(d0, k) - rocks.cumulative_area(2.0, k)
        assert measured == pytest.approx(law, rel=0.15), d0


def test_rover_pose_on_planes_and_a_bump():
    th, ph = np.deg2rad(8.0), np.deg2rad(4.0)
    plane = lambda x, y: np.tan(th) * x - np.tan(ph) * y          # noqa: E731  uphill ahead, right side low
    u, centres, _, resid = rover.solve_pose(plane, np.array([[1.0, 2.0]]), np.zeros(1))
    assert resid < 1e-6
    assert np.rad2deg(u[0, 2]) == pytest.approx(8.0, abs=0.01)
    assert np.rad2deg(u[0, 1]) == pytest.approx(np.rad2deg(np.arctan(np.tan(ph) * np.cos(th))), abs=0.01)
    assert np.abs(u[0, 3:]).max() < 1e-6                             # suspension straight on a plane
    bump = lambda x, y: np.where((x > 1.0) & (x < 1.4) & (y < -0.8), 0.1, 0.0)   # noqa: E731  under the left front wheel
    u, centres, _, resid = rover.solve_pose(bump, np.zeros((1, 2)), np.zeros(1))
    elev = -centres[0, :, 2]
    assert resid < 1e-6 and elev[0] == pytest.approx(rover.WHEEL_RADIUS_M + 0.1, abs=1e-6)
    assert np.allclose(elev[1:], rover.WHEEL_RADIUS_M, atol=1e-6)
    rb = rover.rocker_bogie_angles(u)[0]
    assert rb[0] > 0 and rb[1] == pytest.approx(-rb[0]) and u[0, 2] > 0     # left rocker nose-up, body pitched up


def _brute_force_hits(h, origin, cell, o, d, step=0.002, t_max=30.0):
    ts = np.arange(0.05, t_max, step)
    out = np.full(len(o), np.nan)
    from jtrav.sim.terrain import bilinear
    for k in range(len(o)):
        p = o[k] + ts[:, None] * d[k]
        below = -p[:, 2] <= bilinear(h, (p[:, 0] - origin[0]) / cell, (p[:, 1] - origin[1]) / cell)
        if below.any():
            out[k] = ts[below.argmax()]
    return out


def test_ray_march_matches_dense_stepping():
    rng = np.random.default_rng(1)
    cell, n = 0.05, 200
    x = np.arange(n) * cell
    h = 0.3 * np.sin(x[:, None] / 0.7) * np.cos(x[None, :] / 0.9) + 0.02 * rng.standard_normal((n, n))
    h[90:100, 120:126] += 0.4                                          # a rock-like block
    g = raymarch.build_grid(h, (0.0, 0.0), cell, tile_m=0.5)
    o = np.tile([2.0, 2.0, -1.8], (300, 1))
    az, el = rng.uniform(0, 2 * np.pi, 300), rng.uniform(np.deg2rad(-60), np.deg2rad(5), 300)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)], 1)
    t, stats = raymarch.march(g, o, d, t_near=0.05, t_far=30.0, floor_rad=0.002, max_iter=400, refine_iter=8)
    ref = _brute_force_hits(h, (0.0, 0.0), cell, o, d)
    assert stats["unfinished"] == 0
    same = np.isnan(t) == np.isnan(ref)
    assert same.mean() > 0.98
    both = ~np.isnan(t) & ~np.isnan(ref)
    err = np.abs(t[both] - ref[both])
    assert np.median(err) < 0.003 and np.percentile(err, 95) < 0.01


def test_compiled_march_gives_the_numpy_reference_bit_for_bit():
    """The compiled per-ray loop against the whole-array NumPy march, rays that hit, miss, graze,
    leave the grid (mirrored) and run out of steps, on a grid whose slopes need the tile bounds."""
    rng = np.random.default_rng(2)
    cell, n = 0.04, 150
    x = np.arange(n) * cell
    h = 0.4 * np.sin(x[:, None] / 0.5) * np.cos(x[None, :] / 0.8) + 0.03 * rng.standard_normal((n, n))
    h[60:66, 80:90] += 0.5
    g = raymarch.build_grid(h, (0.0, 0.0), cell, tile_m=0.4)
    m = 20000
    o = np.column_stack([rng.uniform(0.5, 5.5, m), rng.uniform(0.5, 5.5, m), rng.uniform(-2.5, -0.8, m)])
    az, el = rng.uniform(0, 2 * np.pi, m), rng.uniform(np.deg2rad(-70), np.deg2rad(20), m)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)], 1)
    for max_iter in (400, 12):                                        # 12: many rays unfinished
        kw = dict(t_near=0.05, t_far=25.0, floor_rad=0.004, max_iter=max_iter, refine_iter=6, far_m=8.0)
        t, st = raymarch.march(g, o, d, **kw)
        t_ref, st_ref = raymarch.march_reference(g, o, d, **kw)
        assert t.dtype == t_ref.dtype == np.float32
        np.testing.assert_array_equal(t, t_ref)                       # NaN where both found no ground
        assert st == st_ref
        if max_iter == 400:
            assert 0.2 < np.isfinite(t).mean() < 0.98 and st["unfinished"] == 0
    assert st["unfinished"] > 0


def test_compiled_field_lookup_and_rotation_give_the_numpy_bits():
    rng = np.random.default_rng(3)
    h = rng.standard_normal((70, 90)).cumsum(0) * 0.01
    g = raymarch.build_grid(h, (-1.0, 2.0), 0.05, tile_m=0.5)
    fields = rng.standard_normal((70, 90, 5)).astype(np.float32)
    x, y = rng.uniform(-3.0, 6.0, 5000), rng.uniform(0.0, 9.0, 5000)     # inside, and mirrored outside
    np.testing.assert_array_equal(render._sample(fields, g, x, y), render.sample_reference(fields, g, x, y))
    p, R, t = rng.standard_normal((4000, 3)), np.linalg.qr(rng.standard_normal((3, 3)))[0], rng.standard_normal(3)
    ref = p[:, :1] * R[:, 0] + p[:, 1:2] * R[:, 1] + p[:, 2:3] * R[:, 2]
    np.testing.assert_array_equal(render._to_site(p, R, None), ref)
    np.testing.assert_array_equal(render._to_site(p, R, t), ref + t)


def test_shadow_map_matches_a_per_cell_sweep():
    n, cell = 60, 0.1
    h = np.zeros((n, n), np.float32)
    h[30:33, 10:50] = 1.0                                              # a wall across x
    el, az = 30.0, 180.0                                               # sun in the south (-x)
    lit = render.shadow_map(h, cell, el, az, margin_m=0.0)
    # reference: a cell is dark if walking toward the sun some cell rises above the sun ray
    ref = np.ones((n, n))
    for i in range(n):
        for j in range(n):
            for s in range(1, i + 1):
                if h[i - s, j] > h[i, j] + s * cell * np.tan(np.deg2rad(el)) + 1e-3:
                    ref[i, j] = 0
                    break
    inner = (slice(2, n - 2), slice(2, n - 2))
    assert np.mean(np.abs(lit[inner] - ref[inner]) > 0.5) < 0.03
    assert lit[40, 30] < 0.5 and lit[20, 30] > 0.5                  # behind the wall (north) dark, in front lit


def test_slip_curves_follow_the_logistic_fits():
    sand, bed = CLASS_INDEX["sand"], CLASS_INDEX["bedrock"]
    s = lambda c, th: float(slip.longitudinal(c, th))                # noqa: E731
    flat_sand = classes.get("sand").slip[3]
    assert s(sand, 13.5) == pytest.approx(flat_sand + (0.77 - flat_sand) / 2, abs=1e-6)   # theta50 is the midpoint
    assert s(sand, 17.0) > 0.6 > s(bed, 17.0)
    assert s(bed, 24.0) == pytest.approx(classes.get("bedrock").slip[3] + (0.77 - classes.get("bedrock").slip[3]) / 2, abs=1e-6)
    assert s(sand, -10.0) < s(sand, 0.0) < s(sand, 5.0)


# ------------------------------------------------------------------ the ci world
def _done(ci_world):
    return [json.loads((ci_world / world.sol_name(i) / "done.json").read_text()) for i in range(3)]


def test_ci_world_realism(ci_world):
    from jtrav.sim import realism
    s = realism.summarize(_done(ci_world))
    assert s["segments"] >= 10
    assert s["slip_percentiles"]["50"] < 0.12                          # most segments low ...
    assert s["slip_skewness"] > 0                                      # ... with a tail to the right
    assert s["wheel_hazard_contacts"] == 0 and s["belly_hazard_contacts"] == 0
    assert s["tilt_deg_max"] < 30.0
    assert -30 < s["rocker_deg_range"][0] <= s["rocker_deg_range"][1] < 30
    assert -35 < s["bogie_deg_range"][0] <= s["bogie_deg_range"][1] < 35
    assert s["accel_norm_mean"] == pytest.approx(rover.GRAVITY_MPS2, abs=0.05)


def test_slip_holds_by_construction(ci_world):
    ds = m2020.open_dataset(ci_world)
    for sol in ds.sols:
        tel = sol.telemetry
        frames = sol.frames
        s = np.linalg.norm(tel["segment_dp_wo"] - tel["segment_dp_vo"], axis=1) / tel["segment_dist_wo"]
        assert np.allclose(s, tel["segment_slip"], atol=1e-9)
        assert len(s) == len(frames) - 1
        # the same from the 8 Hz arrays: wheel odometry at the end of segment k (the rover stands still at
        # frame k+1 until its capture) against the VO pose of frame k+1
        for k in range(len(s)):
            i = np.searchsorted(tel["time"], frames[k + 1].time) - 1
            while tel["segment_index"][i] != k:
                i -= 1
            gap = np.linalg.norm(tel["position_wo"][i] - frames[k + 1].position)
            assert gap / tel["segment_dist_wo"][k] == pytest.approx(s[k], abs=1e-6)
        assert np.all(tel["slip"] == tel["segment_slip"][tel["segment_index"]])
        assert np.allclose(tel["segment_dist_wo"], 1.0, atol=0.05)


def test_hazard_rocks_are_never_under_a_wheel(ci_world):
    ds = m2020.open_dataset(ci_world)
    checked = 0
    for sol in ds.sols:
        tr = sol.truth
        r = tr.rocks
        haz = r["wheel_hazard"] > 0
        contacts = tr.trajectory["wheel_contacts"].reshape(-1, 2)
        for x, y, a in zip(r["x"][haz], r["y"][haz], r["major"][haz]):
            d = np.hypot(contacts[:, 0] - x, contacts[:, 1] - y)
            assert d.min() > a * 0.9, (sol.name, x, y)
            checked += 1
    assert checked > 0


def test_range_images_land_on_the_height_map(ci_world):
    sol = m2020.open_dataset(ci_world).sols[0]
    tr = sol.truth
    traj = tr.trajectory
    for f in sol.frames[::3]:
        rng_img = f.load_range()
        ok = np.isfinite(rng_img)
        assert 0.3 < ok.mean() < 1.0                                   # ground and some sky
        # rendered from the true pose at the capture time (the frame pose is the VO estimate)
        k = int(np.argmin(np.abs(traj["time"] - f.time)))
        pose = rf.Pose(traj["position"][k], traj["quaternion"][k])
        vs, us = np.nonzero(ok)
        pick = np.linspace(0, len(us) - 1, 200).astype(int)
        o, d = f.left_model.unproject(np.stack([us[pick], vs[pick]], 1).astype(float))
        p = pose.apply(o + rng_img[vs[pick], us[pick]].astype(float)[:, None] * d)
        z = tr.z_at(p[:, 0], p[:, 1])
        on = np.isfinite(z)
        assert on.mean() > 0.8
        assert np.median(np.abs(p[on, 2] - z[on])) < 0.02
        # near pixels at the bottom of the image, far ones higher up
        mid = len(rng_img) // 2
        assert np.nanmedian(rng_img[-1]) < np.nanmedian(rng_img[mid])


def test_images_are_terrain_not_noise(ci_world):
    f = m2020.open_dataset(ci_world).sols[1].frames[2]
    im = f.load_left().astype(np.float64)
    rng_img = f.load_range()
    ground = np.isfinite(rng_img)
    assert im[ground].std() > 2.0                                      # texture, not a flat fill
    a, b = im[:, :-1][ground[:, :-1] & ground[:, 1:]], im[:, 1:][ground[:, :-1] & ground[:, 1:]]
    assert np.corrcoef(a, b)[0, 1] > 0.5                              # neighbouring pixels agree: not white noise
    right = f.load_right().astype(np.float64)
    assert 0.5 < right.mean() / im.mean() < 2.0


def test_same_seed_same_bytes_whatever_the_workers(ci_world, tmp_path):
    # the fixture ran 2 workers; here sol 1 is simulated again, alone, in this process
    cfg = get_config("ci")
    name = world.sol_name(1)
    region, split = [(r, s) for i, _, r, s in assign_sols(cfg, CI_WORLD_SEED) if i == 1][0]
    world.simulate_sol(tmp_path, cfg, CI_WORLD_SEED, 1, region, split)
    a_files = sorted(p.relative_to(ci_world / name) for p in (ci_world / name).rglob("*") if p.is_file())
    b_files = sorted(p.relative_to(tmp_path / name) for p in (tmp_path / name).rglob("*") if p.is_file())
    assert a_files == b_files and len(a_files) > 10
    for rel in a_files:
        assert (ci_world / name / rel).read_bytes() == (tmp_path / name / rel).read_bytes(), rel


def test_resume_keeps_finished_sols_and_refuses_another_world(ci_world, tmp_path):
    import shutil
    from jtrav.sim.run import simulate
    w = tmp_path / "w"
    shutil.copytree(ci_world, w)
    before = {p: p.stat().st_mtime_ns for p in w.rglob("*.png")}
    res = simulate(w, "ci", seed=CI_WORLD_SEED, progress=False)
    assert res["simulated"] == 0 and res["reused"] == 3
    assert before == {p: p.stat().st_mtime_ns for p in w.rglob("*.png")}
    assert (w / "manifest.json").read_bytes() == (ci_world / "manifest.json").read_bytes()
    with pytest.raises(ValueError, match="another world"):
        simulate(w, "ci", seed=CI_WORLD_SEED + 1, progress=False)


def test_simulate_job_help():
    from jtrav.jobs import simulate
    with pytest.raises(SystemExit) as e:
        simulate.main(["--help"])
    assert e.value.code == 0


# ------------------------------------------------------------------ interval and dense truth
class _PlaneTruth:
    """A Truth-like grid: one class on a plane rising `deg` toward +x."""

    def __init__(self, cls_name, deg, n=200, cell=0.05):
        from jtrav.sim import classes
        x = np.arange(n) * cell
        self.height = np.repeat((np.tan(np.deg2rad(deg)) * x)[:, None], n, 1).astype(np.float32)
        self.classes = np.full((n, n), classes.CLASS_INDEX[cls_name], np.uint8)
        self.origin_xy, self.cell_m, self.class_names = (0.0, 0.0), cell, classes.CLASSES


def test_vehicle_slip_toward_follows_the_heading():
    from jtrav.sim import classes
    sand = classes.CLASS_INDEX["sand"]
    t = _PlaneTruth("sand", 12.0)
    p = np.array([[5.0, 5.0]])
    up = slip.vehicle_slip_toward(t, p, (2.0, 5.0))[0]            # driving toward +x: uphill
    down = slip.vehicle_slip_toward(t, p, (8.0, 5.0))[0]
    across = slip.vehicle_slip_toward(t, p, (5.0, 2.0))[0]
    assert up == pytest.approx(float(slip.longitudinal(sand, 12.0)), rel=0.02)
    assert down < float(slip.longitudinal(sand, 0.0))
    lat = float(slip.lateral(sand, 12.0))
    assert across == pytest.approx(float(slip.vehicle_slip(slip.longitudinal(sand, 0.0), lat)), rel=0.05)
    assert down < across < up
    exact = slip.vehicle_slip_toward(t, p, (2.0, 5.0), exact=True)[0]
    assert exact == pytest.approx(up, rel=0.01)
    assert np.isnan(slip.vehicle_slip_toward(t, np.array([[-1.0, 5.0], [np.nan, 1.0]]), (0.0, 0.0))).all()
    t.class_names = ("sand",)
    with pytest.raises(ValueError, match="classes"):
        slip.vehicle_slip_toward(t, p, (2.0, 5.0))


def test_interval_slip_is_the_measured_quantity_without_noise():
    # one straight step: WO along the crabbed body axis, the true step along the path
    s, lat, d = 0.2, 0.1, 0.04
    c = np.arcsin(lat)
    ds_wo = d * np.cos(c) / (1 - s)
    err = np.array([ds_wo * np.cos(c) - d, ds_wo * np.sin(c)])
    want = np.linalg.norm(err) / ds_wo
    got = slip.interval_slip(np.full(25, s), np.full(25, lat), np.ones(25), np.full(25, d), np.full(25, 0.7))
    assert got == pytest.approx(want, rel=1e-9) and float(slip.vehicle_slip(s, lat)) == pytest.approx(want, rel=1e-9)


def test_intervals_truth_matches_telemetry_and_the_dense_truth(ci_world):
    ds = m2020.open_dataset(ci_world)
    gaps = []
    for sol in ds.sols:
        iv, tel, tr = sol.truth.intervals, sol.telemetry, sol.truth.trajectory
        assert set(iv) == {"start_time", "end_time", "expected_slip", "class"}
        assert np.array_equal(iv["start_time"], tel["segment_start_time"]) and np.array_equal(iv["end_time"], tel["segment_end_time"])
        assert iv["expected_slip"].dtype == np.float32 and iv["class"].dtype == np.int32
        assert ((iv["class"] >= 0) & (iv["class"] < len(sol.truth.class_names))).all()
        assert np.median(np.abs(iv["expected_slip"] - tel["segment_slip"])) < 0.02
        # the dense truth along the driven path, heading along the path, agrees with the interval truth
        for k in range(len(iv["start_time"])):
            m = (tr["time"] >= iv["start_time"][k]) & (tr["time"] < iv["end_time"][k])
            p, yaw = tr["position"][m][::6, :2], tr["yaw"][m][::6]
            back = p - np.stack([np.cos(yaw), np.sin(yaw)], 1)
            dense = np.mean([slip.vehicle_slip_toward(sol.truth, p[i:i + 1], back[i])[0] for i in range(len(p))])
            gaps.append(abs(dense - iv["expected_slip"][k]))
    assert np.median(gaps) < 0.005 and np.max(gaps) < 0.03


def test_truth_intervals_absent_is_none(ci_world, tmp_path):
    import shutil
    w = tmp_path / "w"
    shutil.copytree(ci_world / world.sol_name(0), w / world.sol_name(0))
    (w / world.sol_name(0) / "truth" / "intervals.npz").unlink()
    assert m2020.Truth(w / world.sol_name(0) / "truth").intervals is None


# ------------------------------------------------------------------ classes and route policies
def test_each_class_is_one_record_and_unknown_names_fail():
    from jtrav.sim import drive, planner, presets
    for i, name in enumerate(classes.CLASSES):
        rec = classes.get(name)
        assert tuple(slip._TABLE[i]) == rec.slip and drive._HARD[i] == rec.hardness
    with pytest.raises(KeyError, match="lava"):
        classes.get("lava")
    with pytest.raises(KeyError, match="teleport"):
        planner.draw_route(np.random.default_rng(0), {"teleport": 1.0})
    # a region whose biases name a class without a record fails instead of falling back to a default
    from jtrav.sim import terrain
    cfg = get_config("ci")
    bad = dict(presets.REGIONS["crater_floor"], bias=dict(presets.REGIONS["crater_floor"]["bias"], lava=1.0))
    presets.REGIONS["lava_plain"] = bad
    try:
        with pytest.raises((KeyError, ValueError), match="lava"):
            terrain.make_terrain(np.random.default_rng(0), cfg, "lava_plain", (-4.0, 12.0, -7.0, 7.0))
    finally:
        del presets.REGIONS["lava_plain"]
    with pytest.raises(KeyError, match="lava"):
        terrain.make_terrain(np.random.default_rng(0), cfg, "crater_floor", (-4.0, 12.0, -7.0, 7.0), bias_shift=dict(lava=1.0))


def test_route_policies_set_costs_and_the_slope():
    from jtrav.sim import planner, terrain
    rng = np.random.default_rng(0)
    draws = [planner.draw_route(rng, {"avoid_sand": 0.5, "cross_ripples": 0.5}) for _ in range(200)]
    assert 70 < draws.count("cross_ripples") < 130
    ripples, sand = classes.CLASS_INDEX["ripples"], classes.CLASS_INDEX["sand"]
    cross, avoid = planner.class_costs(rng, "cross_ripples"), planner.class_costs(rng, "avoid_sand")
    assert cross[ripples] < 0.5 < classes.get("ripples").planner_cost == avoid[ripples] and avoid[sand] > cross[sand]
    # the climb policy's ground rises along the heading
    cfg = get_config("ci")
    t = terrain.make_terrain(np.random.default_rng(1), cfg, "delta_front", (-4.0, 12.0, -7.0, 7.0), uphill_azimuth=0.0)
    assert t.params["tilt_azimuth_deg"] == 0.0
    assert t.height[-40:].mean() > t.height[:40].mean() + 0.3


def test_ci_world_records_its_route_policy(ci_world):
    from jtrav.sim import planner
    ds = m2020.open_dataset(ci_world)
    for sol in ds.sols:
        assert sol.truth.config["planner"]["route"] in planner.ROUTES
        assert json.loads((ci_world / sol.name / "done.json").read_text())["route"] == sol.truth.config["planner"]["route"]


def test_split_counts_count_intervals_and_pixels_above_the_training_cut():
    from jtrav.sim import realism
    mk = lambda slips, px, cls="sand": dict(segment_slip=slips, segment_class=[cls] * len(slips), track_px_per_segment=px)  # noqa: E731
    stats = [mk([0.01] * 9 + [0.5], [100] * 10), mk([0.02] * 10, [100] * 10, "bedrock"),
             mk([0.3, 0.4, 0.6, 0.01], [10, 10, 10, 970], "ripples")]
    c = realism.split_counts(stats, ["train", "train", "test"])
    assert c["interval_cut"] == pytest.approx(np.percentile([0.01] * 9 + [0.5] + [0.02] * 10, 90))
    t = c["splits"]["test"]
    assert (t["intervals"], t["above_cut"], t["sols_with_min"], t["classes_above"]) == (4, 3, 1, ["ripples"])
    assert t["track_px"] == 1000 and t["track_px_above"] == 30
    assert "calibration" not in c["splits"] and realism.split_counts(stats, ["test"] * 3) is None


def test_resume_refuses_another_holdout(ci_world, tmp_path):
    import shutil
    from jtrav.sim.run import simulate
    w = tmp_path / "w"
    shutil.copytree(ci_world, w)
    with pytest.raises(ValueError, match="holdout"):
        simulate(w, "ci", seed=CI_WORLD_SEED, holdout_region="ripple_field", progress=False)
    with pytest.raises(ValueError, match="not a region"):
        simulate(tmp_path / "x", "ci", seed=CI_WORLD_SEED, holdout_region="rim_slopes", progress=False)
    assert not (tmp_path / "x").exists()
