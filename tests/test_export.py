"""ONNX export (jtrav/export.py, `launch.py export`): onnxruntime matches JAX (max abs <= 1e-4) on
random and real inputs, for every readout, at any batch; the sidecar says how to feed the model;
an export that does not match is refused. A run on stereo geometry channels exports with the range
image and the level rotation as inputs (random and real stereo range), its features-only export takes
the tokens with the channels, and a plain run still exports with one input."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from ship_helpers import RAW_HW, export_random, export_random_geometry, random_geometry_predictor, random_predictor


@pytest.fixture(scope="module")
def ci_exports(ci_run, tmp_path_factory):
    """The ci smoke run exported both ways, through the job (with encoder) and the library."""
    from jtrav.export import export_run

    out = tmp_path_factory.mktemp("export")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "launch.py", "export", "--workdir", str(ci_run["run"]), "--out",
                        str(out / "with_encoder.onnx"), "--with-encoder"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    side_enc = json.loads((out / "with_encoder.onnx.json").read_text())
    side_dec = export_run(ci_run["run"], out / "decoder.onnx", with_encoder=False)
    return {"dir": out, "enc": side_enc, "dec": side_dec, "stdout": r.stdout}


def test_sidecar_records_the_input_contract_and_provenance(ci_exports, ci_run):
    from input_pipeline.m2020 import open_dataset
    from jtrav.realdata.geometry import trained_rad_per_pixel

    s = ci_exports["enc"]
    frame = open_dataset(ci_run["world"]).sols[0].frames[0].load_left()
    assert s["with_encoder"] and s["input"]["name"] == "image" and s["input"]["dtype"] == "float32"
    assert s["input"]["shape"] == ["B", *frame.shape] and s["input_hw"] == list(frame.shape)
    assert s["output"]["shape"] == ["B", *frame.shape]
    assert s["encoder"].startswith("texture") and s["grid"] == [8, 11] and s["image_size"] == [112, 154]
    assert "255" in s["normalisation"] and "4095" in s["normalisation"]
    assert s["commit"] and s["objective"] == "ours" and "metrics" in s
    assert s["trained_rad_per_pixel"] == pytest.approx(trained_rad_per_pixel(ci_run["run"]))
    assert "onnxruntime vs JAX" in ci_exports["stdout"]
    d = ci_exports["dec"]
    assert not d["with_encoder"] and d["input"]["name"] == "features" and d["input"]["shape"] == ["B", 8, 11, 48]
    # a run without geometry channels exports exactly as before: one input, no range
    for side, name in ((s, "with_encoder.onnx"), (d, "decoder.onnx")):
        assert [i["name"] for i in side["inputs"]] == [side["input"]["name"]] and not side["needs_range"]
        assert side["geometry"] is None and "camera" not in side
    from jtrav.serve.backends import onnx_session

    assert [i.name for i in onnx_session(ci_exports["dir"] / "with_encoder.onnx").get_inputs()] == ["image"]


def test_parity_on_random_inputs_both_exports(ci_exports):
    for side in (ci_exports["enc"], ci_exports["dec"]):
        assert side["parity"]["random"] <= 1e-4, side["parity"]


def test_parity_on_real_features_of_the_training_world(ci_exports):
    p = ci_exports["dec"]["parity"]
    assert p["real_frames"] == 2 and p["real"] <= 1e-4, p


def test_parity_on_real_frames_with_the_encoder(ci_exports):
    p = ci_exports["enc"]["parity"]
    assert p["real_frames"] == 2 and p["real"] <= 1e-4, p


def test_onnx_model_file_matches_the_predictor_on_a_batch(ci_exports, ci_run):
    """The written file, run fresh, against the run's JAX model on random [0, 1] images, batch 1 and 3."""
    import jax
    import jax.numpy as jnp

    from jtrav.inference import Predictor
    from jtrav.serve.backends import onnx_session

    pred = Predictor.from_workdir(ci_run["run"])
    sess = onnx_session(ci_exports["dir"] / "with_encoder.onnx")
    hw = tuple(ci_exports["enc"]["input_hw"])
    x = np.random.default_rng(3).uniform(0, 1, (3, *hw)).astype(np.float32)
    fn = jax.jit(pred.hazard_fn)
    for b in (1, 3):
        got = sess.run(None, {"image": x[:b]})[0]
        ref = np.asarray(fn(pred.params, jnp.asarray(x[:b])))
        assert got.shape == (b, *hw)
        assert np.abs(got - ref).max() <= 1e-4


@pytest.mark.parametrize("readout", ["quantile", "prototype", "slip"])
def test_every_readout_exports_with_dynamic_batch(tmp_path, readout):
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from jtrav.serve.backends import onnx_session

    side = export_random(tmp_path / "m.onnx", with_encoder=False, readout=readout)
    assert side["parity"]["random"] <= 1e-4
    pred = random_predictor(readout=readout)
    sess = onnx_session(tmp_path / "m.onnx")
    f = np.random.default_rng(1).standard_normal((4, 2, 3, 48)).astype(np.float32)
    ref = np.asarray(jax.jit(lambda p, x: nnx.merge(pred.graphdef, p).hazard_image(x, RAW_HW)[0])(
        pred.params, jnp.asarray(f)))
    outs = [sess.run(None, {"features": f[:b]})[0] for b in (1, 2, 4)]
    for b, got in zip((1, 2, 4), outs):
        assert got.shape == (b, *RAW_HW)
        assert np.abs(got - ref[:b]).max() <= 1e-4
    np.testing.assert_array_equal(outs[0][0], outs[2][0])  # an image's answer does not depend on its batch


def test_a_dinov2_encoder_exports_with_the_model(tmp_path):
    from conftest import FIXTURES
    from jtrav import export
    from jtrav.serve.backends import onnx_session

    pred = random_predictor(dinov2_weights=FIXTURES / "dinov2" / "plain_hf")
    assert pred.encoder.name.startswith("dinov2")
    frames = [np.random.default_rng(k).integers(0, 256, (60, 84), dtype=np.uint8) for k in range(2)]
    side = export.export_predictor(pred, tmp_path / "d.onnx", with_encoder=True, input_hw=RAW_HW,
                                   real_images=frames)
    assert side["encoder"] == pred.encoder.name and side["input"]["shape"] == ["B", *RAW_HW]
    assert side["parity"]["random"] <= 1e-4 and side["parity"]["real"] <= 1e-4, side["parity"]
    sess = onnx_session(tmp_path / "d.onnx")
    assert sess.run(None, {"image": np.zeros((3, *RAW_HW), np.float32)})[0].shape == (3, *RAW_HW)


def test_an_export_that_does_not_match_jax_is_refused(tmp_path, monkeypatch):
    from jtrav import export

    real_trace = export.trace

    def off_by_a_bit(fn_1, **kw):
        return real_trace(lambda x: fn_1(x) + 1e-3, **kw)

    monkeypatch.setattr(export, "trace", off_by_a_bit)
    with pytest.raises(AssertionError, match="differs from JAX"):
        export.export_predictor(random_predictor(), tmp_path / "bad.onnx", with_encoder=False, input_hw=RAW_HW)
    assert not (tmp_path / "bad.onnx").exists() and not (tmp_path / "bad.onnx.json").exists()


def test_export_flags_are_checked(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "launch.py", "export", "--workdir", str(tmp_path), "--out",
                        str(tmp_path / "m.txt")], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--out" in r.stderr and ".onnx" in r.stderr
    r = subprocess.run([sys.executable, "launch.py", "export", "--workdir", str(tmp_path / "nope"), "--out",
                        str(tmp_path / "m.onnx")], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--workdir" in r.stderr and "no such folder" in r.stderr


# ------------------------------------------------------------------ runs on stereo geometry channels
def test_geometry_export_takes_the_range_and_the_level_rotation(tmp_path):
    """A random geometry model: image, range and level in (ray defaults baked), parity on random
    range with invalid pixels of every kind and random roll / pitch, the same answer as the eager
    Predictor given the quaternion, at any batch; the range and the attitude both matter."""
    from input_pipeline import geometry
    from jtrav import export
    from jtrav.deploy import frames
    from jtrav.serve.backends import onnx_session

    side = export_random_geometry(tmp_path / "g.onnx")
    assert side["needs_range"] and side["geometry"] == "geom-v1" and side["encoder"] == "texture-bank-v1+geom-v1"
    names = [(i["name"], i["shape"]) for i in side["inputs"]]
    assert names[:3] == [("image", ["B", *RAW_HW]), ("range", ["B", *RAW_HW]), ("level", ["B", 3, 3])]
    assert [n for n, _ in names[3:]] == ["ray_origin", "ray_direction"] and all(i["optional"] for i in side["inputs"][3:])
    assert "NaN" in side["inputs"][1]["what"] and "<= 0" in side["inputs"][1]["what"]
    assert side["camera"]["hw"] == list(RAW_HW) and side["input_hw"] == list(RAW_HW)
    p = side["parity"]
    assert p["random"] <= 1e-4 and p["random_range_invalid"] > 0.2, p
    sess = onnx_session(tmp_path / "g.onnx")
    assert [i.name for i in sess.get_inputs()] == ["image", "range", "level"]
    rng = np.random.default_rng(7)
    img = rng.integers(0, 256, (3, *RAW_HW), dtype=np.uint8)
    rang = export.random_range(rng, 3, RAW_HW)
    q = np.stack([frames.euler_to_quat(*np.deg2rad(rng.uniform(-8, 8, 2)), float(rng.uniform(-3, 3)))
                  for _ in range(3)])
    lev = np.stack([geometry.level_rotation(v) for v in q])
    pred = random_geometry_predictor()
    ref = pred(img, rang, quaternion=q)
    feed = {"image": img.astype(np.float32) / np.float32(255.0), "range": rang, "level": lev}
    got = sess.run(None, feed)[0]
    assert got.shape == (3, *RAW_HW) and np.abs(got - ref).max() <= 1e-4
    one = sess.run(None, {k: v[:1] for k, v in feed.items()})[0]
    np.testing.assert_array_equal(one[0], got[0])
    # the range and the attitude reach the hazard
    no_stereo = sess.run(None, dict(feed, range=np.full_like(rang, np.nan)))[0]
    assert np.abs(no_stereo - got).max() > 1e-3
    level = sess.run(None, dict(feed, level=np.tile(np.eye(3, dtype=np.float32), (3, 1, 1))))[0]
    assert np.abs(level - got).max() > 1e-5
    # NaN, inf and <= 0 all mean "no stereo", as in input_pipeline.geometry.tokens
    r2 = rang.copy()
    bad = ~(np.isfinite(r2) & (r2 > 0))
    r2[bad] = np.where(np.arange(bad.sum()) % 2, -3.0, np.inf)
    np.testing.assert_allclose(sess.run(None, dict(feed, range=r2))[0], got, atol=1e-6)
    # the ray defaults can be overridden (another camera); the training camera's rays give the default answer
    o, d = pred.geometry_inputs(RAW_HW)
    np.testing.assert_array_equal(sess.run(None, dict(feed, ray_origin=o, ray_direction=d))[0], got)


def test_geometry_export_refuses_another_size_or_an_unknown_camera(tmp_path):
    from jtrav.export import export_predictor

    with pytest.raises(ValueError, match="frames of the training camera, 40 x 56"):
        export_predictor(random_geometry_predictor(), tmp_path / "x.onnx", with_encoder=True, input_hw=(80, 112))
    pred = random_geometry_predictor()
    pred.trained_left_model = None
    with pytest.raises(ValueError, match="training camera is unknown"):
        export_predictor(pred, tmp_path / "x.onnx", with_encoder=True, input_hw=RAW_HW)
    assert not list(tmp_path.iterdir())


def test_geometry_export_on_real_frames_with_their_stereo_range(ci_world, tmp_path):
    """The ci world's camera and first two frames, with the stereo range the features job computes
    from each frame's own pair and its attitude: onnxruntime == JAX within 1e-4, with the encoder and
    on the tokens (features-only export: the geometry channels are in its input)."""
    from input_pipeline.m2020 import open_dataset
    from jtrav import export

    fr = open_dataset(ci_world).sols[0].frames[0]
    frames_ = export.training_frames(ci_world, with_range=True)
    assert len(frames_) == 2 and frames_[0][1].shape == frames_[0][0].shape
    valid = np.mean([np.mean(np.isfinite(r) & (r > 0)) for _, r, _ in frames_])
    assert 0.2 < valid < 1.0, valid   # real stereo: much of the ground, not the sky
    pred = random_geometry_predictor(camera_model=fr.left_model)
    side = export.export_predictor(pred, tmp_path / "g.onnx", with_encoder=True, real_images=frames_)
    p = side["parity"]
    assert side["input_hw"] == list(frames_[0][0].shape)
    assert p["real_frames"] == 2 and p["random"] <= 1e-4 and p["real"] <= 1e-4, p
    assert p["real_range_valid"] == pytest.approx(valid, rel=1e-6)
    dec = export.export_predictor(pred, tmp_path / "t.onnx", with_encoder=False, real_images=frames_)
    assert dec["input"]["name"] == "features" and dec["input"]["shape"] == ["B", 2, 3, 48 + 11]
    assert "geom-v1" in dec["input"]["what"] and not dec["needs_range"]
    assert dec["parity"]["real"] <= 1e-4 and dec["parity"]["random"] <= 1e-4, dec["parity"]


@pytest.fixture(scope="module")
def ci_geom_run(ci_world, tmp_path_factory):
    """The ci world's features with the geom-v1 channels and the smoke run trained on them."""
    from conftest import CI_IMAGE_SIZE
    from input_pipeline.features import build_features
    from jtrav.configs import apply_overrides, load_config
    from jtrav.train import train

    root = tmp_path_factory.mktemp("geom_run")
    build_features(ci_world, root / "features", encoder="texture", image_size=CI_IMAGE_SIZE, workers=2,
                   geometry="geom-v1", progress=False, log=lambda *a, **k: None)
    config = apply_overrides(load_config(str(ROOT / "experiments" / "smoke.py")),
                             [f"--config.data.dir={root / 'features'}"])
    train(config, root / "run", progress=False)
    return root / "run"


def test_export_job_exports_a_geometry_run(ci_geom_run, tmp_path):
    """`launch.py export --with-encoder` on a run trained on texture + geom-v1 tokens: the graph takes
    image, range and level; parity on the run's first two frames with their stereo range; the
    written model answers as the run's Predictor."""
    from input_pipeline import geometry
    from jtrav import export
    from jtrav.inference import Predictor
    from jtrav.serve.backends import onnx_session
    from jtrav.serve.protocol import to_unit_float

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = tmp_path / "geom.onnx"
    r = subprocess.run([sys.executable, "launch.py", "export", "--workdir", str(ci_geom_run), "--out", str(out),
                        "--with-encoder"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "range" in r.stdout and "level" in r.stdout, r.stdout
    side = json.loads((tmp_path / "geom.onnx.json").read_text())
    pred = Predictor.from_workdir(ci_geom_run)
    assert side["encoder"] == "texture-bank-v1+geom-v1" and side["needs_range"]
    assert [i["name"] for i in side["inputs"]] == ["image", "range", "level", "ray_origin", "ray_direction"]
    assert side["camera"]["hw"] == list(pred.image_hw_trained) == side["input_hw"]
    p = side["parity"]
    assert p["real_frames"] == 2 and p["random"] <= 1e-4 and p["real"] <= 1e-4 and p["real_range_valid"] > 0.2, p
    img, rng_img, q = export.training_frames(ci_geom_run, n=1, with_range=True)[0]
    got = onnx_session(out).run(None, {"image": to_unit_float(img)[None], "range": rng_img[None],
                                        "level": geometry.level_rotation(q)[None]})[0][0]
    np.testing.assert_allclose(got, pred(img, rng_img, quaternion=q), atol=1e-4)
