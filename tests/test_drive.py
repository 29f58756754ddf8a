"""`launch.py drive` end to end on tiny missions (ci camera, 4 m): geometry and oracle modes, and the learned
mode with the session's smoke run; bad flags end with one line."""

import json
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import ROOT


def test_drive_quick_geometry_and_oracle(tmp_path):
    from jtrav.jobs import drive

    assert drive.main(["--quick", "--worlds", "2", "--seed", "3", "--modes", "geometry,oracle", "--out", str(tmp_path),
                       "--figure", str(tmp_path / "fig.png")]) == 0
    res = json.loads((tmp_path / "drive.json").read_text())
    assert len(res["missions"]) == 4 and res["modes"] == ["geometry", "oracle"]
    for m in res["missions"]:
        assert m["cycles"] >= 1 and m["path_m"] > 0
        assert m["end"] == "goal" or m["end"].startswith(("fault:", "stalled", "max_cycles"))
        for k in ("success", "path_m", "time_s", "mean_slip", "high_slip_m", "faults", "rock_contacts"):
            assert k in m
    assert set(res["summary"]["modes"]) == {"geometry", "oracle"} and "oracle - geometry" in res["summary"]["paired"]
    assert (tmp_path / "fig.png").stat().st_size > 10_000


def test_drive_learned_mode_with_a_trained_run(ci_run, tmp_path):
    import shutil

    from jtrav.deploy import costmap
    from jtrav.jobs import drive

    run = tmp_path / "run"                       # a copy: calibration writes into the run's folder
    shutil.copytree(ci_run["run"], run)
    assert drive.main(["--quick", "--worlds", "1", "--workdir", str(run), "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "drive.json").read_text())
    assert [m["mode"] for m in res["missions"]] == ["geometry", "learned", "oracle"]
    assert res["predictor"]["encoder"].startswith("texture")
    assert res["params_file"].endswith("jtrav/deploy/enav_params.json")
    # --calibrate writes the run's own parameter file, and later drives with that run use it
    assert drive.main(["--quick", "--calibrate", "--worlds", "1", "--workdir", str(run)]) == 0
    own = json.loads((run / "enav_params.json").read_text())
    p = costmap.load_params(run / "enav_params.json")
    assert p.learned_avg_hazard_cost_threshold == own["learned_avg_hazard_cost_threshold"]
    assert p.learned_max_global_avg_hazard > p.learned_avg_hazard_cost_threshold
    assert p.max_tilt_deg == costmap.load_params().max_tilt_deg          # the other keys are the package's
    assert drive.main(["--quick", "--worlds", "1", "--workdir", str(run), "--modes", "learned", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "drive.json").read_text())
    assert res["params_file"] == str(run / "enav_params.json")
    assert res["params"]["learned_avg_hazard_cost_weight"] == own["learned_avg_hazard_cost_weight"]


def test_agreement_reports_the_hazard_and_its_two_parts(ci_run, capsys):
    from jtrav import losses
    from jtrav.inference import Predictor
    from jtrav.jobs import drive

    pred = Predictor.from_workdir(ci_run["run"])
    img = np.random.default_rng(0).integers(0, 255, (120, 160), dtype=np.uint8)
    q = pred(img, output="quantiles")
    assert q.shape == (120, 160, 3)
    np.testing.assert_allclose(pred(img), np.asarray(losses.traversability(q.reshape(-1, 3))).reshape(120, 160),
                               rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="output must be"):
        pred(img, output="q50")
    from jtrav import closed_loop as cl

    med = cl.MedianSlip(pred)                    # drive --learned-hazard q50
    np.testing.assert_array_equal(med(img), q[..., 1])
    assert med.needs_range == pred.needs_range and med.describe()["hazard"] == "q50"
    assert drive.main(["--quick", "--agreement", "--worlds", "1", "--workdir", str(ci_run["run"])]) == 0
    out = json.loads(capsys.readouterr().out.split("\n", 1)[1])          # after the "parameters:" line
    assert out["pixels"] > 1000 and 0.0 <= out["share_hazard_is_q50"] <= 1.0
    for part in ("hazard", "q50", "q90-q10"):
        assert set(out[part]) == {"0-3 m", "3-5 m", "all"} and out[part]["all"]["pixels"] == out["pixels"]
    assert "high_above_threshold" in out["hazard"]["all"] and "high_above_threshold" not in out["q50"]["all"]


@pytest.mark.parametrize("args, message", [
    (["--modes", "geometry,fast"], "--modes: unknown mode 'fast'"),
    (["--modes", "learned"], "the learned mode needs --workdir"),
    (["--worlds", "0"], "--worlds=0"),
    (["--family", "rim"], "--family: unknown family 'rim'"),
    (["--vo-drift", "0.02,0.01"], "--vo-drift=0.02,0.01"),
])
def test_drive_bad_flags(args, message):
    out = subprocess.run([sys.executable, "launch.py", "drive", "--quick", *args], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr


def test_vo_drift_is_seeded_and_grows_with_distance():
    from jtrav import closed_loop as cl

    m = cl.make_mission(3, 0, length_m=4.0)
    rate, direction = cl.vo_drift_rate(m, (0.01, 0.02))
    assert (rate, direction) == cl.vo_drift_rate(m, (0.01, 0.02)) and 0.01 <= rate <= 0.02
    other = cl.vo_drift_rate(cl.make_mission(3, 1, length_m=4.0), (0.01, 0.02))
    assert other != (rate, direction)
    # a straight 10 m in 1 m steps: |error| = rate x distance; driving back and forth: it cancels
    err = np.zeros(2)
    for _ in range(10):
        err = cl.vo_drift_step(err, rate, direction, np.full(25, 0.3), np.full(25, 0.04))
    assert abs(np.hypot(*err) - 10 * rate) < 1e-9
    back = cl.vo_drift_step(err, rate, direction, np.full(250, 0.3 + np.pi), np.full(250, 0.04))
    assert np.hypot(*back) < 1e-9


def test_drive_with_vo_drift_is_deterministic_and_drifts_by_its_rate():
    from jtrav import closed_loop as cl
    from jtrav.deploy import costmap

    params = costmap.load_params()
    m = cl.make_mission(3, 0, length_m=4.0)
    a = cl.drive(m, "geometry", params, max_cycles=3, vo_drift=(0.01, 0.02))
    b = cl.drive(m, "geometry", params, max_cycles=3, vo_drift=(0.01, 0.02))
    truth = cl.drive(m, "geometry", params, max_cycles=3)
    assert a["path_xy"] == b["path_xy"] and a["vo_error_m"] == b["vo_error_m"]
    assert truth["vo_error_m"] == 0.0 and a["path_m"] > 1.0
    rate, _ = cl.vo_drift_rate(m, (0.01, 0.02))
    # |error| <= rate x path, equal on a straight path (the arcs here turn by < 90 deg in all)
    assert 0.5 * rate * a["path_m"] <= a["vo_error_m"] <= rate * a["path_m"] + 1e-9


def test_drive_reports_each_family_and_all(tmp_path):
    from jtrav.jobs import drive

    assert drive.main(["--quick", "--worlds", "1", "--seed", "3", "--modes", "geometry", "--family", "all",
                       "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "drive.json").read_text())
    assert sorted(m["family"] for m in res["missions"]) == ["default", "detour"]
    assert set(res["summary_by_family"]) == {"default", "detour", "all"}
    assert res["summary_by_family"]["all"]["modes"]["geometry"]["missions"] == 2
    det = next(m for m in res["missions"] if m["family"] == "detour")
    # the detour family's world: the straight line slips on ground below the tilt limit, a firm way around exists
    d = det["detour"]
    assert d["high_slip_m"] >= 1.0 and d["max_tilt_deg"] < 20.0 and d["detour_ratio"] <= 1.5


def test_a_detour_world_not_found_is_reported_not_hidden(tmp_path, monkeypatch):
    from jtrav import closed_loop as cl
    from jtrav.jobs import drive

    monkeypatch.setattr(cl, "DETOUR_TRIES", 0)
    with pytest.raises(cl.NoMission, match="no detour mission in 0 draws"):
        cl.make_mission(3, 0, length_m=4.0, family="detour")
    assert drive.main(["--quick", "--worlds", "1", "--seed", "3", "--modes", "geometry", "--family", "detour",
                       "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "drive.json").read_text())
    assert res["missions"] == [] and res["not_drawn"][0]["mission"] == 0


def test_learned_hazard_feeds_a_geometry_run_the_stereo_range_and_attitude():
    """A predictor that needs the range gets the frame's stereo range, attitude and camera; others the image alone."""
    from jtrav import closed_loop
    from jtrav.deploy import frames

    seen = {}

    class Geo:
        needs_range = True

        def __call__(self, img, rng=None, *, quaternion=None, camera_model=None):
            seen.update(rng=rng, q=quaternion, cam=camera_model)
            return np.zeros_like(img, np.float32)

    class Plain:
        def __call__(self, img):
            return np.ones_like(img, np.float32)

    pose = frames.Pose(np.zeros(3), frames.euler_to_quat(0.05, -0.1, 1.0))
    img, depth = np.zeros((4, 5), np.uint8), np.full((4, 5), 3.0, np.float32)
    assert closed_loop.learned_hazard(Geo(), img, depth, pose, "camera").shape == (4, 5)
    assert seen["rng"] is depth and seen["cam"] == "camera"
    np.testing.assert_allclose(seen["q"], pose.quaternion)
    assert np.all(closed_loop.learned_hazard(Plain(), img, depth, pose, "camera") == 1)


def test_hazard_agreement_against_sklearn_and_by_range():
    from sklearn.metrics import roc_auc_score

    from jtrav import closed_loop as cl
    from jtrav.deploy import costmap

    rng = np.random.default_rng(0)
    oracle = rng.uniform(0, 0.6, 4000)
    learned = np.round(oracle * 4 + rng.normal(0, 0.5, oracle.size), 1)      # ties on purpose
    ranges = rng.uniform(0, 5, oracle.size)
    assert abs(cl._auroc(learned, oracle > 0.2) - roc_auc_score(oracle > 0.2, learned)) < 1e-12
    assert np.isnan(cl._auroc(learned, np.zeros(oracle.size, bool)))
    params = costmap.load_params()
    near = ranges < 3
    learned[~near] = rng.permutation(learned[~near])          # far pixels carry nothing
    a = cl.hazard_agreement(learned, oracle, ranges, threshold=0.5, top=2.0, params=params)
    assert a["0-3 m"]["pixels"] == near.sum() and a["all"]["pixels"] == oracle.size
    assert a["0-3 m"]["auroc_high"] > 0.8 and abs(a["3-5 m"]["auroc_high"] - 0.5) < 0.06
    assert a["0-3 m"]["rho"] > 0.6 and abs(a["3-5 m"]["rho"]) < 0.06
    high = near & (oracle > 0.2)
    assert a["0-3 m"]["high_above_threshold"] == (learned[high] > 0.5).mean()
