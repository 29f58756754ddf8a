import hashlib
import shutil

import numpy as np
import pytest

from input_pipeline import m2020
from jtrav.deploy.cahvore import CameraModel


def _tree_digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_reader_exposes_the_contract(ci_world):
    ds = m2020.open_dataset(ci_world)
    manifest = [s["name"] for s in ds.manifest["sols"]]
    assert [s.name for s in ds.sols] == manifest and len(ds) == 3
    assert {s.split for s in ds.sols} == {"train", "calibration", "test"}
    sol = ds.sols[0]
    tel = sol.telemetry
    T = len(tel["time"])
    shapes = {"time": (T,), "position": (T, 3), "quaternion": (T, 4), "accel": (T, 3), "rocker_bogie": (T, 4),
              "tilt": (T,), "slip": (T,)}
    assert {k: tel[k].shape for k in shapes} == shapes
    assert np.allclose(np.median(np.diff(tel["time"])), 1 / 8)
    f = sol.frames[1]
    assert isinstance(f.left_model, CameraModel) and isinstance(f.right_model, CameraModel)
    assert f.left.name.endswith(".png") and f.right.exists() and f.range is not None
    img = f.load_left()
    assert img.dtype == np.uint8 and img.shape == (f.left_model.height, f.left_model.width)
    rng = f.load_range()
    assert rng.dtype == np.float32 and rng.shape == img.shape
    # the frame pose is the telemetry pose at the capture time
    k = np.argmin(np.abs(tel["time"] - f.time))
    assert np.allclose(tel["position"][k], f.position, atol=0.01)
    # stereo pair: the right camera 0.4244 m to the right of the left one (JPL's NavCam camera models)
    assert np.linalg.norm(f.right_model.C - f.left_model.C) == pytest.approx(0.4244, abs=1e-6)


def test_truth_lookups(ci_world):
    sol = m2020.open_dataset(ci_world).sols[1]
    tr = sol.truth
    assert tr.height.ndim == 2 and tr.classes.dtype == np.uint8 and tr.cell_m > 0
    assert tr.seed == 0 and "ripples" in tr.class_names
    p = np.array([f.position for f in sol.frames])
    # the rover origin sits on the ground under the middle axle: z_SITE ~ -height
    assert np.median(np.abs(tr.z_at(p[:, 0], p[:, 1]) - p[:, 2])) < 0.05
    assert np.all((tr.expected_slip_at(p[:, 0], p[:, 1]) >= 0) & (tr.expected_slip_at(p[:, 0], p[:, 1]) <= 1))
    x0, y0 = tr.origin_xy
    assert np.isnan(tr.height_at(x0 - 5.0, y0)) and np.isnan(m2020.truth_lookup(tr, "expected_slip", x0, y0 - 5.0))
    assert len(tr.rocks["x"]) == len(tr.rocks["diameter"]) and len(tr.sun["frame"]) == len(sol.frames)


def test_reading_is_lazy_and_read_only(ci_world, tmp_path):
    w = tmp_path / "w"
    shutil.copytree(ci_world, w)
    (w / "sol_0001" / "telemetry.npz").write_bytes(b"not a zip")
    digest = _tree_digest(w)
    ds = m2020.open_dataset(w)                      # opens: telemetry not read yet
    for sol in ds.sols:
        sol.frames, sol.cameras, sol.info
        for f in sol.frames:
            f.load_left(), f.load_right(), f.load_range()
        if sol.name != "sol_0001":
            sol.telemetry
        sol.truth.height, sol.truth.rocks, sol.truth.trajectory
    with pytest.raises(m2020.DataError, match="sol_0001/telemetry.npz"):
        ds.sols[1].telemetry
    assert _tree_digest(w) == digest


def test_open_dataset_names_the_bad_file(ci_world, tmp_path):
    w = tmp_path / "w"
    shutil.copytree(ci_world, w)
    shutil.rmtree(w / "sol_0002")
    with pytest.raises(m2020.DataError, match=r"manifest.json.*sol_0002"):
        m2020.open_dataset(w)
    (w / "manifest.json").write_text("{")
    with pytest.raises(m2020.DataError, match="manifest.json: not valid JSON"):
        m2020.open_dataset(w)
    with pytest.raises(m2020.DataError, match="missing manifest"):
        m2020.open_dataset(tmp_path / "nowhere")
