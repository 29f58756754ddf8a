"""CameraModel against JPL's cmod (values in tests/fixtures/cahvore_reference.json), a scalar
transcription of Gennery's equations, and its own round trips and derived models."""

import dataclasses
import json
import math
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from conftest import NAVCAM_JSON, NAVCAM_LABEL, ROOT
from jtrav.deploy import cahvore
from jtrav.deploy.cahvore import CameraModel

REF = json.loads((pathlib.Path(__file__).parent / "fixtures" / "cahvore_reference.json").read_text())
NAMES = list(REF["models"])
LABEL = NAVCAM_LABEL


def model(name) -> CameraModel:
    return CameraModel.from_dict(REF["models"][name]["model"])


@pytest.fixture(scope="module")
def navcam():
    return CameraModel.from_dict(json.loads(NAVCAM_JSON.read_text()))


def grid(m, step):
    ys, xs = np.mgrid[0:m.height:step, 0:m.width:step].astype(float)
    pts = np.stack([xs, ys], -1).reshape(-1, 2)
    corners = np.array([[0, 0], [m.width - 1, 0], [0, m.height - 1], [m.width - 1, m.height - 1]], float)
    return np.concatenate([pts, corners])


# ---------------------------------------------------------------- slow scalar reference (Gennery 2006)
def scalar_project(d, P):
    C, A, H, V = (np.array(d[k], float) for k in "CAHV")
    p = np.array(P, float) - C
    if d["type"] == "CAHV":
        return np.array([p @ H, p @ V]) / (p @ A)
    O, R = np.array(d["O"], float), d["R"]
    O = O / np.linalg.norm(O)
    E = d.get("E", [0.0, 0.0, 0.0])
    L = 1.0 if d["type"] == "CAHVOR" else {1: 1.0, 2: 0.0}.get(d["mtype"], d["mparm"])
    zeta = p @ O
    lam_v = p - zeta * O
    lam = math.sqrt(lam_v @ lam_v)
    theta = math.atan2(lam, zeta)
    while True:  # Newton on zeta sin(t) - lam cos(t) - (t - sin t) E(t) = 0, to convergence
        e = E[0] + E[1] * theta**2 + E[2] * theta**4
        de = 2 * E[1] * theta + 4 * E[2] * theta**3
        f = zeta * math.sin(theta) - lam * math.cos(theta) - (theta - math.sin(theta)) * e
        fp = zeta * math.cos(theta) + lam * math.sin(theta) - (1 - math.cos(theta)) * e - (theta - math.sin(theta)) * de
        theta -= f / fp
        if abs(f / fp) < 1e-15:
            break
    chi = theta if L == 0 else (math.tan(L * theta) / L if L > 0 else math.sin(L * theta) / L)
    chi2 = chi * (1 + R[0] + R[1] * chi**2 + R[2] * chi**4)
    ray = O + chi2 * lam_v / lam
    return np.array([ray @ H, ray @ V]) / (ray @ A)


def scalar_unproject(d, uv):
    C, A, H, V = (np.array(d[k], float) for k in "CAHV")
    x, y = uv
    ray = np.cross(H - x * A, V - y * A)  # normal to both pixel planes (cmod builds it this way)
    ray = ray / np.linalg.norm(ray) * np.sign(np.cross(H, V) @ A)  # forward for either handedness
    if d["type"] == "CAHV":
        return C, ray
    O, R = np.array(d["O"], float), d["R"]
    O = O / np.linalg.norm(O)
    E = d.get("E", [0.0, 0.0, 0.0])
    L = 1.0 if d["type"] == "CAHVOR" else {1: 1.0, 2: 0.0}.get(d["mtype"], d["mparm"])
    zeta = ray @ O
    lam_v = ray - zeta * O
    chip = math.sqrt(lam_v @ lam_v) / zeta
    chi = chip
    for _ in range(100):
        chi -= (chi * (1 + R[0] + R[1] * chi**2 + R[2] * chi**4) - chip) / (1 + R[0] + 3 * R[1] * chi**2 + 5 * R[2] * chi**4)
    theta = chi if L == 0 else (math.atan(L * chi) / L if L > 0 else math.asin(L * chi) / L)
    shift = (theta / math.sin(theta) - 1) * (E[0] + E[1] * theta**2 + E[2] * theta**4)
    u = lam_v / math.sqrt(lam_v @ lam_v)
    return C + shift * O, math.cos(theta) * O + math.sin(theta) * u


# ---------------------------------------------------------------- against JPL cmod
@pytest.mark.parametrize("name", NAMES)
def test_project_matches_cmod(name):
    r = REF["models"][name]
    uv, n_fb = model(name)._project_core(np.array(r["P"]))
    assert np.abs(uv - np.array(r["P_uv"])).max() < 1e-6


@pytest.mark.parametrize("name", NAMES)
def test_unproject_matches_cmod(name):
    r = REF["models"][name]
    origin, direction = model(name).unproject(np.array(r["uv"]))
    ref_dir = np.array(r["dir"])
    ref_dir /= np.linalg.norm(ref_dir, axis=1, keepdims=True)
    angle = np.arcsin(np.minimum(np.linalg.norm(np.cross(direction, ref_dir), axis=1), 1.0))
    assert np.all(np.sum(direction * ref_dir, axis=1) > 0)
    assert angle.max() < 1e-9
    assert np.abs(origin - np.array(r["origin"])).max() < 1e-9
    assert np.abs(np.linalg.norm(direction, axis=1) - 1).max() < 1e-12


@pytest.mark.parametrize("name", NAMES)
def test_matches_scalar_transcription(name):
    d, m = REF["models"][name]["model"], model(name)
    rng = np.random.default_rng(1)
    uv = rng.uniform([0, 0], [m.width - 1, m.height - 1], (12, 2))
    origin, direction = m.unproject(uv)
    for q, o, u in zip(uv, origin, direction):
        o_ref, u_ref = scalar_unproject(d, q)
        assert np.abs(u - u_ref).max() < 1e-12 and np.abs(o - o_ref).max() < 1e-12
        for r in (1.0, 30.0):
            assert np.abs(m.project(o + r * u) - scalar_project(d, o + r * u)).max() < 1e-8
            assert np.abs(scalar_project(d, o + r * u) - q).max() < 1e-8


# ---------------------------------------------------------------- round trips, Newton convergence
@pytest.mark.parametrize("name", NAMES)
def test_round_trip_whole_image(name):
    m = model(name)
    uv = grid(m, 9)
    origin, direction, n_fb = m._unproject_core(uv)
    assert n_fb == 0 and not np.isnan(direction).any()
    for r in (0.5, 1.0, 3.0, 30.0, 1e3, 1e5):
        back, _ = m._project_core(origin + r * direction)
        assert np.abs(back - uv).max() < 1e-6, (name, r)


def test_navcam_every_pixel_with_fixed_iterations(navcam):
    origin, direction = navcam.pixel_rays()
    assert direction.shape == (976, 1296, 3) and origin.shape == (976, 1296, 3)
    ys, xs = np.mgrid[0:976, 0:1296]
    for r in (0.1, 2.0, 1e4):
        uv, n_fb = navcam._project_core(origin + r * direction)
        assert n_fb == 0  # THETA_ITERS fixed steps suffice everywhere in the NavCam image
        assert np.abs(uv[..., 0] - xs).max() < 1e-6 and np.abs(uv[..., 1] - ys).max() < 1e-6


def test_strong_entrance_pupil_needs_fallback_but_stays_exact():
    m = model("fisheye_large_E")
    uv = grid(m, 16)
    origin, direction = m.unproject(uv)
    back, n_fb = m._project_core(origin + 0.5 * direction)
    assert n_fb > 0  # close to a camera with E ~ 0.1 the fixed steps are not enough...
    assert np.abs(back - uv).max() < 1e-6  # ...and the fallback finishes the job
    _, n_far = m._project_core(origin + 10.0 * direction)
    assert n_far == 0


def test_non_unique_close_points_are_nan_never_wrong():
    m = model("fisheye_large_E")
    rng = np.random.default_rng(2)
    uv = rng.uniform([0, 0], [m.width - 1, m.height - 1], (400, 2))
    origin, direction = m.unproject(uv)
    P = origin + rng.uniform(0.01, 0.4, (400, 1)) * direction
    back = m.project(P)
    assert np.isnan(back).any()  # inside the pupil caustic: refused
    ok = ~np.isnan(back[:, 0])
    assert np.abs(back[ok] - uv[ok]).max() < 1e-6  # every pixel it does return is the right one


# ---------------------------------------------------------------- NaN rules and bad input
def test_nan_rows(navcam):
    C = navcam.C
    P = np.array([[np.nan, 0, 0], C, C - 5 * navcam.A, C + 5 * navcam.A, [np.inf, 1, 1]])
    uv = navcam.project(P)
    assert np.isnan(uv[[0, 1, 2, 4]]).all() and np.isfinite(uv[3]).all()
    o, d = navcam.unproject([[np.nan, 3.0], [600.0, 500.0]])
    assert np.isnan(o[0]).all() and np.isnan(d[0]).all() and np.isfinite(d[1]).all()


@pytest.mark.parametrize("name", ["cahv", "cahvor", "perspective_cahvore", "general_L0.4"])
def test_behind_the_camera_is_nan(name):
    m = model(name)
    P = m.C - np.array([[2.0], [10.0]]) * m.A + 0.1 * np.cross(m.A, [0, 0, 1])
    assert np.isnan(m.project(P)).all()


def test_radial_fold_is_nan():
    d = dict(REF["models"]["cahvor"]["model"], R=[0.0, -0.3, 0.0])  # chi' stops growing at chi = 1.05
    m = CameraModel.from_dict(d)
    fold = 1 / math.sqrt(0.9)
    right = m.H - (m.H @ m.A) * m.A
    right /= np.linalg.norm(right)
    O = m._k.O
    P = m.C + O + np.array([[0.5 * fold], [1.2 * fold]]) * (right - (right @ O) * O)
    uv = m.project(P)
    assert np.isfinite(uv[0]).all() and np.isnan(uv[1]).all()
    far_uv = m.project(m.C + O + 0.999 * fold * (right - (right @ O) * O))
    _, d_far = m.unproject(far_uv + np.array([[0.0, 0.0], [1e4, 0.0]]))
    assert np.isfinite(d_far[0]).all() and np.isnan(d_far[1]).all()  # past the fold: no ray


@pytest.mark.parametrize("change, field", [
    ({"type": "CAHVX"}, "type"), ({"mtype": 4}, "mtype"), ({"mtype": 3, "mparm": None}, "mparm"),
    ({"C": [0, 0, np.nan]}, "C"), ({"H": [1, 2]}, "H"), ({"O": [0, 0, 0]}, "O"),
    ({"H": [-0.35631 * 5, 0.916392 * 5, 0.182443 * 5]}, "H"), ({"V": [-0.35631, 0.916392, 0.182443]}, "V"),
    ({"O": [0.35631, -0.916392, -0.182443]}, "O"), ({"A": [0, 0, 2.0]}, "A"), ({"R": [-1.0, 0, 0]}, "R"),
    ({"width": -5}, "width"), ({"height": 2.5}, "height"), ({"E": None}, "E"),
])
def test_bad_models_raise_naming_the_field(navcam, change, field):
    d = dict(navcam.to_dict(), **change)
    with pytest.raises(ValueError, match=field):
        CameraModel.from_dict(d)


def test_bad_type_combinations():
    cahv = REF["models"]["cahv"]["model"]
    with pytest.raises(ValueError, match="O"):
        CameraModel.from_dict(dict(cahv, O=[0, 0, 1]))
    with pytest.raises(ValueError, match="O is required"):
        CameraModel.from_dict(dict(cahv, type="CAHVOR"))
    with pytest.raises(ValueError, match="mtype"):
        CameraModel.from_dict(dict(REF["models"]["cahvor"]["model"], mtype=1))
    with pytest.raises(ValueError, match="type"):
        CameraModel.from_dict({"C": [0, 0, 0]})


def test_bad_shapes(navcam):
    with pytest.raises(ValueError, match="P"):
        navcam.project(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="uv"):
        navcam.unproject(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="width"):
        dataclasses.replace(navcam, width=None).pixel_rays()
    assert navcam.project(np.ones((2, 5, 3))).shape == (2, 5, 2)
    assert navcam.unproject([3.0, 4.0])[1].shape == (3,)


# ---------------------------------------------------------------- I/O
def test_dict_round_trip_and_label(navcam):
    assert CameraModel.from_dict(navcam.to_dict()) == navcam
    for name in NAMES:
        assert CameraModel.from_dict(model(name).to_dict()) == model(name)
    lab = CameraModel.from_pds4_label(LABEL)
    assert lab == navcam
    assert (lab.type, lab.mtype, lab.mparm, lab.frame) == ("CAHVORE", 2, 0.0, "ROVER_NAV_FRAME")
    assert (lab.width, lab.height) == (1296, 976)
    with pytest.raises(ValueError, match="cannot read"):
        CameraModel.from_pds4_label(ROOT / "no_such_label.xml")


def test_immutable(navcam):
    with pytest.raises(ValueError):
        navcam.C[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        navcam.C = np.zeros(3)


# ---------------------------------------------------------------- derived models
@pytest.mark.parametrize("name", ["navcam", "cahv", "general_L0.4"])
def test_cropped(name):
    m = model(name)
    sub = m.cropped(100, 50, 300, 200)
    assert (sub.width, sub.height) == (300, 200)
    P = m.unproject(grid(m, 97))[0] + 4.0 * m.unproject(grid(m, 97))[1]
    assert np.abs(sub.project(P) - (m.project(P) - [100, 50])).max() < 1e-9
    with pytest.raises(ValueError, match="exceeds"):
        m.cropped(m.width - 10, 0, 20, 10)
    with pytest.raises(ValueError, match="first_sample"):
        m.cropped(-1, 0, 10, 10)


@pytest.mark.parametrize("name", ["navcam", "cahvor"])
def test_binned_pixel_centre_convention(name):
    m = model(name)
    b = m.binned(2)
    assert (b.width, b.height) == (m.width // 2, m.height // 2)
    # new pixel (0, 0) covers old pixels 0..1 x 0..1: its centre is old (0.5, 0.5)
    o, d = m.unproject([0.5, 0.5])
    assert np.abs(b.project(o + 5 * d) - [0, 0]).max() < 1e-9
    o, d = m.unproject([2 * 7 + 0.5, 2 * 3 + 0.5])
    assert np.abs(b.project(o + 5 * d) - [7, 3]).max() < 1e-9
    b3 = m.binned(3)  # pixel i covers 3i..3i+2, centre 3i + 1
    o, d = m.unproject([3 * 4 + 1.0, 3 * 2 + 1.0])
    assert np.abs(b3.project(o + 5 * d) - [4, 2]).max() < 1e-9
    assert m.binned(1) == m


def test_stereo_partner():
    m = model("cahv")
    right = m.stereo_partner(0.4244)
    shift = right.C - m.C
    assert abs(np.linalg.norm(shift) - 0.4244) < 1e-12 and abs(shift @ m.A) < 1e-12
    hs = np.linalg.norm(m.H - (m.H @ m.A) * m.A)
    for depth in (2.0, 10.0):
        P = m.C + depth * m.A + 0.3 * shift
        disparity = m.project(P)[0] - right.project(P)[0]
        assert abs(disparity - hs * 0.4244 / depth) < 1e-9  # x_left - x_right = f b / Z
    assert np.allclose(m.project(m.C + 1e9 * m.A), right.project(m.C + 1e9 * m.A), atol=1e-6)


@pytest.mark.parametrize("name", ["navcam", "fisheye_large_E", "cahvor", "cahv"])
def test_transformed(name):
    m = model(name)
    a, b = 0.7, -0.2
    R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    R = R @ np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    t = np.array([10.0, -3.0, 0.5])
    mt = m.transformed(R, t, frame="SITE")
    assert mt.frame == "SITE"
    o, d = m.unproject(grid(m, 113))
    P = o + 3.0 * d
    assert np.abs(mt.project(P @ R.T + t) - m.project(P)).max() < 1e-8
    o2, d2 = mt.unproject(grid(m, 113))
    assert np.abs(o2 - (o @ R.T + t)).max() < 1e-12 and np.abs(d2 - d @ R.T).max() < 1e-12
    with pytest.raises(ValueError, match="rotation"):
        m.transformed(2 * R, t)


def test_pixel_rays_index_order(navcam):
    small = navcam.cropped(600, 400, 7, 5)
    origin, direction = small.pixel_rays()
    assert direction.shape == (5, 7, 3)
    assert np.abs(small.project(origin[3, 6] + 2 * direction[3, 6]) - [6, 3]).max() < 1e-9


def test_import_pulls_no_ml_framework():
    code = ("import sys, jtrav.deploy.cahvore, jtrav.deploy.frames; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax', 'tensorflow')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr


def test_constants_are_small_fixed_counts():
    assert cahvore.THETA_ITERS <= 4 and cahvore.CHI_ITERS <= 5


def test_unconverged_newton_is_flagged_not_wrong(monkeypatch):
    from jtrav.deploy import cahvore_math

    m = model("fisheye_large_E")
    uv = grid(m, 16)
    origin, direction = m.unproject(uv)
    monkeypatch.setattr(cahvore_math, "FALLBACK_ITERS", 0)  # no second chance: unconverged -> NaN
    back = m.project(origin + 2.0 * direction)
    bad = np.isnan(back[:, 0])
    assert 0 < bad.sum() < len(uv)
    assert np.abs(back[~bad] - uv[~bad]).max() < 1e-6
    monkeypatch.setattr(cahvore_math, "CHI_ITERS", 1)
    _, d = m.unproject(uv)
    assert np.isnan(d[:, 0]).any()


def test_label_errors(tmp_path):
    empty = tmp_path / "empty.xml"
    empty.write_text('<Product_Observational xmlns="http://pds.nasa.gov/pds4/pds/v1"/>')
    with pytest.raises(ValueError, match="empty.xml.*Camera_Model_Parameters"):
        CameraModel.from_pds4_label(empty)
    text = LABEL.read_text()
    broken = tmp_path / "broken.xml"
    broken.write_text(text.replace("<geom:c1>0.0501396</geom:c1>", "<geom:c1>x</geom:c1>"))
    with pytest.raises(ValueError, match="broken.xml.*c1"):
        CameraModel.from_pds4_label(broken)
    resized = tmp_path / "resized.xml"
    resized.write_text(text.replace("<elements>1296</elements>", "<elements>1290</elements>"))
    with pytest.raises(ValueError, match="resized.xml.*1290"):
        CameraModel.from_pds4_label(resized)
