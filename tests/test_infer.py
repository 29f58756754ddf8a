"""`launch.py infer` on the real Perseverance NavCam label of tests/fixtures with an image made to its
size: resampled to the model's trained angular resolution through the label's CAHVORE model,
windowed, written; clear errors for a label without a camera model, a missing image and a size
mismatch."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import NAVCAM_LABEL, ROOT
from ship_helpers import RAW_HW, export_random, export_random_geometry

NAVCAM_RAD = 3.3335e-4  # the label's model at its image centre (checked below)


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    out = tmp_path_factory.mktemp("infer_model") / "model.onnx"
    # trained at 4x the label's rad/px: the 1296 x 976 frame becomes ~324 x 244
    export_random(out, with_encoder=True, rad_per_pixel=4 * NAVCAM_RAD)
    return out


def _product(folder, *, image=True, truncate=0, label_text=None):
    from jtrav.realdata import pds

    folder.mkdir(parents=True, exist_ok=True)
    label = folder / NAVCAM_LABEL.name
    if label_text is None:
        shutil.copy(NAVCAM_LABEL, label)
    else:
        label.write_text(label_text)
    lay = pds.array_layout(NAVCAM_LABEL)
    bands, h, w = lay["shape"]
    # a left-to-right ramp in every band, so the resampled image and the hazard can be checked
    arr = np.broadcast_to((np.arange(w) * 255 // (w - 1)).astype(np.uint8), (bands, h, w))
    if image:
        data = b"\0" * lay["offset"] + arr.tobytes()
        (folder / lay["file_name"]).write_bytes(data[:len(data) - truncate])
    return label, arr


def test_reads_the_real_label_and_its_image_as_downloaded(tmp_path):
    from jtrav.realdata import geometry, pds

    label, arr = _product(tmp_path / "pds")
    p = pds.read_product(label)
    assert p.image.shape == (976, 1296) and p.image.dtype == np.float32
    np.testing.assert_allclose(p.image, arr.mean(0) / 255.0, atol=1e-6)
    assert p.model.type == "CAHVORE" and (p.model.width, p.model.height) == (1296, 976)
    assert p.pose is not None and p.pose.reference == "SITE_FRAME_30"
    assert geometry.rad_per_pixel(p.model) == pytest.approx(NAVCAM_RAD, rel=1e-3)


def test_infer_resamples_to_the_trained_resolution_and_writes_outputs(tmp_path, model):
    from jtrav.jobs.infer import NOT_VALIDATED, infer
    from jtrav.realdata import geometry
    from jtrav.serve.backends import OnnxBackend

    _product(tmp_path / "pds")
    lines = []
    summary = infer(model, tmp_path / "pds", tmp_path / "out", log=lines.append)
    row, = summary["products"]
    assert summary["validated"] is False and NOT_VALIDATED in lines[-1]
    assert row["factor"] == pytest.approx(0.25, rel=2e-3)
    assert row["resampled_wh"] == [324, 244]
    n_win = len(range(0, 244 - RAW_HW[0], RAW_HW[0])) + 1
    n_win *= len(range(0, 324 - RAW_HW[1], RAW_HW[1])) + 1
    assert row["windows"] == n_win
    haz = np.load(tmp_path / "out" / f"{row['product_id']}_hazard.npy")
    assert haz.shape == (976, 1296) and haz.dtype == np.float32 and np.all(np.isfinite(haz))
    assert (tmp_path / "out" / f"{row['product_id']}_overlay.png").stat().st_size > 1000
    assert json.loads((tmp_path / "out" / "infer.json").read_text())["validated"] is False
    # the first window is exactly the model's answer on the resampled image's top-left corner
    from jtrav.realdata import pds

    img = pds.read_product(tmp_path / "pds" / NAVCAM_LABEL.name).image
    small = geometry.resample_to(img, factor=row["factor"])
    direct = OnnxBackend(model)(small[None, :RAW_HW[0], :RAW_HW[1]])[0]
    from jtrav.jobs.infer import hazard_of

    stitched, _ = hazard_of(small, OnnxBackend(model), RAW_HW)
    np.testing.assert_allclose(stitched[:RAW_HW[0] // 2, :RAW_HW[1] // 2],
                               direct[:RAW_HW[0] // 2, :RAW_HW[1] // 2], atol=1e-6)


def test_a_label_without_camera_model_is_refused(tmp_path, model):
    from jtrav.jobs.infer import infer

    text = NAVCAM_LABEL.read_text()
    start, end = text.index("<geom:Camera_Model_Parameters>"), text.index("</geom:Camera_Model_Parameters>")
    _product(tmp_path / "pds", label_text=text[:start] + text[end + len("</geom:Camera_Model_Parameters>"):])
    with pytest.raises(ValueError, match=f"{NAVCAM_LABEL.name}: no <geom:Camera_Model_Parameters>"):
        infer(model, tmp_path / "pds", tmp_path / "out", log=lambda *_: None)


def test_a_missing_image_is_one_line_naming_the_file(tmp_path, model):
    _product(tmp_path / "pds", image=False)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "launch.py", "infer", "--model", str(model), "--pds", str(tmp_path / "pds"),
                        "--out", str(tmp_path / "out")], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 1, r.stderr[-2000:]
    assert len(r.stderr.strip().splitlines()) == 1
    assert "N0301344NCAM00427_06_095J01.IMG" in r.stderr and "missing" in r.stderr


def test_an_image_shorter_than_its_label_says_is_refused(tmp_path, model):
    from jtrav.jobs.infer import infer

    _product(tmp_path / "pds", truncate=1296)
    with pytest.raises(ValueError, match=r"bytes, but its label .* describes Band 3 x Line 976 x Sample 1296"):
        infer(model, tmp_path / "pds", tmp_path / "out", log=lambda *_: None)


def test_a_model_without_training_resolution_is_refused(tmp_path, model):
    from jtrav.jobs.infer import infer

    out = tmp_path / "m.onnx"
    shutil.copy(model, out)
    side = json.loads((model.parent / "model.onnx.json").read_text())
    (tmp_path / "m.onnx.json").write_text(json.dumps({**side, "trained_rad_per_pixel": None}))
    _product(tmp_path / "pds")
    with pytest.raises(ValueError, match="trained_rad_per_pixel.*--rad-per-pixel"):
        infer(out, tmp_path / "pds", tmp_path / "out", log=lambda *_: None)


# ------------------------------------------------------------------ a model on stereo geometry channels
@pytest.fixture(scope="module")
def geom_model(tmp_path_factory):
    out = tmp_path_factory.mktemp("infer_geom") / "geom.onnx"
    export_random_geometry(out, rad_per_pixel=4 * NAVCAM_RAD)
    return out


SHIFT_PX = 128   # the right image is the left one moved 128 px left: ~10 m of range after resampling


def _stereo_pair(folder):
    """The fixture label, its image a random texture, and a right-eye partner NRF_... beside it: the
    same label with its camera moved to the right NavCam (0.4244 m baseline) and an image the left
    one shifted by SHIFT_PX (a constant disparity)."""
    import re

    from jtrav.deploy.cahvore import CameraModel
    from jtrav.realdata import pds

    folder.mkdir(parents=True, exist_ok=True)
    lay = pds.array_layout(NAVCAM_LABEL)
    bands, h, w = lay["shape"]
    rng = np.random.default_rng(0)
    tex = rng.integers(0, 256, (h // 8 + 1, w // 8 + 1), dtype=np.uint8).repeat(8, 0).repeat(8, 1)[:h, :w]
    left = np.broadcast_to(tex, (bands, h, w))
    right = np.broadcast_to(np.roll(tex, -SHIFT_PX, axis=1), (bands, h, w))
    text = NAVCAM_LABEL.read_text()
    shutil.copy(NAVCAM_LABEL, folder / NAVCAM_LABEL.name)
    (folder / lay["file_name"]).write_bytes(b"\0" * lay["offset"] + left.tobytes())
    c = CameraModel.from_pds4_label(NAVCAM_LABEL).stereo_partner(0.4244).C
    start, end = text.index("<geom:Vector_Center>"), text.index("</geom:Vector_Center>")
    centre = text[start:end]
    for axis, v in zip("xyz", c):
        centre = re.sub(rf"(<geom:{axis}_position unit=\"m\">)[^<]*", rf"\g<1>{v:.6f}", centre)
    rname = "R" + lay["file_name"]
    rtext = (text[:start] + centre + text[end:]).replace(f">{lay['file_name']}<", f">{rname}<")
    rlabel = folder / ("NRF" + NAVCAM_LABEL.name[3:])
    rlabel.write_text(rtext)
    (folder / rname).write_bytes(b"\0" * lay["offset"] + right.tobytes())
    return folder / NAVCAM_LABEL.name, rlabel


def test_infer_a_geometry_model_takes_the_range_from_the_stereo_partner(tmp_path, geom_model):
    from jtrav.deploy.cahvore import CameraModel
    from jtrav.jobs.infer import hazard_of, infer, stereo_of
    from jtrav.realdata import pds
    from jtrav.serve.backends import OnnxBackend

    llabel, rlabel = _stereo_pair(tmp_path / "pds")
    assert CameraModel.from_pds4_label(rlabel).C[1] != CameraModel.from_pds4_label(llabel).C[1]
    lines = []
    summary = infer(geom_model, tmp_path / "pds", tmp_path / "out", log=lines.append)
    row, = summary["products"]            # the right-eye product is the partner, not scored
    assert row["label"] == str(llabel) and row["stereo"]["partner"] == str(rlabel)
    assert row["stereo"]["range_valid"] > 0.3 and row["stereo"]["attitude"] == "label pose"
    assert "stereo from NRF_" in lines[0]
    haz = np.load(tmp_path / "out" / f"{row['product_id']}_hazard.npy")
    assert haz.shape == (976, 1296) and np.all(np.isfinite(haz))
    # the first window is the model's answer on the resampled image's corner with that corner's own
    # range and the rays of the resampled left camera cropped to it
    from input_pipeline import geometry
    from jtrav.realdata import geometry as rgeom

    left, right = pds.read_product(llabel), pds.read_product(rlabel)
    rng_small, lm = stereo_of(left, right, row["factor"])
    valid = rng_small[np.isfinite(rng_small)]
    assert 6.0 < np.median(valid) < 16.0, np.median(valid)   # f b / d of the shift
    small = rgeom.resample_to(left.image, factor=row["factor"])
    backend = OnnxBackend(geom_model)
    side = backend.sidecar
    rays = geometry.rays(lm.cropped(0, 0, RAW_HW[1], RAW_HW[0]), RAW_HW, tuple(side["grid"]))
    q = left.pose.quaternion[None]
    direct = backend(small[None, :RAW_HW[0], :RAW_HW[1]], rng_small[None, :RAW_HW[0], :RAW_HW[1]], q, rays=rays)[0]
    stitched, _ = hazard_of(small, backend, RAW_HW, range_HxW=rng_small, run_window=lambda y, x, t, r: (
        backend(t[None], r[None], q, rays=geometry.rays(lm.cropped(x, y, RAW_HW[1], RAW_HW[0]), RAW_HW,
                                                        tuple(side["grid"])))[0]))
    np.testing.assert_allclose(stitched[:RAW_HW[0] // 2, :RAW_HW[1] // 2],
                               direct[:RAW_HW[0] // 2, :RAW_HW[1] // 2], atol=1e-6)
    import cv2

    np.testing.assert_allclose(haz, cv2.resize(stitched, (1296, 976), interpolation=cv2.INTER_LINEAR), atol=1e-5)
    # the range and the window's rays matter: on a window in the middle, with range on most pixels, the
    # training camera's rays or no stereo give another hazard
    y0, x0 = small.shape[0] // 2, small.shape[1] // 2
    tile, rtile = (a[None, y0:y0 + RAW_HW[0], x0:x0 + RAW_HW[1]] for a in (small, rng_small))
    assert np.isfinite(rtile).mean() > 0.5
    rays0 = geometry.rays(lm.cropped(x0, y0, RAW_HW[1], RAW_HW[0]), RAW_HW, tuple(side["grid"]))
    mid = backend(tile, rtile, q, rays=rays0)[0]
    no_stereo = backend(tile, np.full_like(rtile, np.nan), q, rays=rays0)[0]
    trained_rays = backend(tile, rtile, q)[0]
    assert np.abs(no_stereo - mid).max() > 1e-3 and np.abs(trained_rays - mid).max() > 1e-5


def test_infer_refuses_a_geometry_model_without_the_stereo_partner(tmp_path, geom_model):
    _product(tmp_path / "pds")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "launch.py", "infer", "--model", str(geom_model), "--pds",
                        str(tmp_path / "pds"), "--out", str(tmp_path / "out")], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr[-2000:]
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert NAVCAM_LABEL.name in r.stderr and "stereo partner" in r.stderr and "NRF_" in r.stderr
    assert not (tmp_path / "out" / "infer.json").exists()
