"""jtrav.inference.Predictor: a trained run's model behind the encoder its features came from."""

import json

import numpy as np
import pytest

from input_pipeline.m2020 import open_dataset


@pytest.fixture(scope="module")
def predictor(ci_run):
    from jtrav.inference import Predictor

    return Predictor.from_workdir(ci_run["run"])


def test_hazard_equals_model_on_the_features_dataset_encoder(predictor, ci_run):
    """The predictor's hazard is the model's readout of the features the encoder gives the raw frame,
    the encoder rebuilt from the features metadata (same name, image size and grid as training)."""
    import jax.numpy as jnp

    meta = json.loads((ci_run["features"] / "metadata.json").read_text())
    assert list(predictor.encoder.grid) == meta["grid"] and predictor.encoder.dim == meta["dim"]
    assert list(predictor.encoder.image_size) == [112, 154]
    fr = open_dataset(ci_run["world"]).sols[0].frames[0]
    img = fr.load_left()
    haz = predictor(img)
    assert haz.shape == img.shape and haz.dtype == np.float32 and np.all(np.isfinite(haz))
    feats = predictor.encoder(img[None])
    ref = np.asarray(predictor.model.hazard_image(jnp.asarray(feats), img.shape)[0])[0]
    np.testing.assert_allclose(haz, ref, rtol=1e-5, atol=1e-6)
    # a batch gives each image's own answer, and the traceable path agrees with the eager one
    batch = np.stack([img, img[::-1].copy()])
    hb = predictor(batch)
    np.testing.assert_allclose(hb[0], haz, rtol=1e-5, atol=1e-6)
    scale = 1.0 / (255.0 if img.dtype == np.uint8 else 4095.0)
    ht = np.asarray(predictor.hazard_fn(predictor.params, jnp.asarray(batch, jnp.float32) * scale))
    np.testing.assert_allclose(ht, hb, rtol=1e-4, atol=1e-5)
    assert not np.allclose(hb[0], hb[1])


def test_describe_and_training_geometry(predictor, ci_run):
    d = predictor.describe()
    assert d["encoder"].startswith("texture") and d["grid"] == [8, 11]
    fr = open_dataset(ci_run["world"]).sols[0].frames[0]
    assert tuple(d["image_hw_trained"]) == fr.load_left().shape
    assert predictor.trained_left_model.to_dict() == fr.left_model.to_dict()


def test_bad_images_are_refused(predictor):
    with pytest.raises(ValueError, match="grey images"):
        predictor(np.zeros((2, 3, 4, 5), np.uint8))
    with pytest.raises(ValueError, match="12-bit"):
        predictor(np.full((40, 50), 5000, np.uint16))


def test_missing_features_metadata_names_the_file(ci_run, tmp_path):
    import shutil

    from jtrav.inference import Predictor

    run = tmp_path / "run"
    shutil.copytree(ci_run["run"], run)
    info = json.loads((run / "run.json").read_text())
    info["data_dir"] = str(tmp_path / "gone")
    (run / "run.json").write_text(json.dumps(info))
    with pytest.raises(FileNotFoundError, match="gone/metadata.json"):
        Predictor.from_workdir(run)


def test_geometry_run_takes_the_range_image(ci_world):
    """A run on tokens with stereo geometry channels: the predictor appends the channels of the frame's
    range exactly as the features job stores them, refuses a call without the range, and its traceable
    path (the export's) agrees with the eager one."""
    import jax
    import jax.numpy as jnp

    from experiments.smoke import get_config
    from input_pipeline import geometry
    from jtrav.export import export_predictor
    from jtrav.inference import Predictor
    from jtrav.models.encoders import build_encoder
    from jtrav.models.traversability import build_model

    enc = build_encoder("texture", image_size=(112, 154))
    config = get_config()
    model = build_model(config.model, feat_dim=enc.dim + geometry.DIM, psd_dim=8)
    fr = open_dataset(ci_world).sols[0].frames[1]
    img, rng_img = fr.load_left(), fr.load_range()
    pred = Predictor(model, {"slip_unsafe_threshold": 0.1}, config, enc, trained_left_model=fr.left_model,
                     geometry=geometry.NAME)
    assert pred.needs_range and pred.describe()["encoder"] == "texture-bank-v1+geom-v1"
    with pytest.raises(ValueError, match="stereo geometry channels"):
        pred(img)
    with pytest.raises(ValueError, match="must match"):
        pred(img, rng_img[:-1])
    haz = pred(img, rng_img, quaternion=fr.quaternion)
    feats = np.concatenate([enc(img[None]), geometry.frame_tokens(rng_img, fr.left_model, fr.quaternion,
                                                                  enc.grid)[None]], axis=-1)
    ref = np.asarray(model.hazard_image(jnp.asarray(feats), img.shape)[0])[0]
    np.testing.assert_allclose(haz, ref, rtol=1e-5, atol=1e-6)
    # the range matters: without stereo (every channel 0 with the mask) the hazard changes
    assert not np.allclose(pred(img, np.full_like(rng_img, np.nan), quaternion=fr.quaternion), haz)
    rays = pred.geometry_inputs(img.shape)
    lev = geometry.level_rotation(fr.quaternion)[None]
    scale = 1.0 / (255.0 if img.dtype == np.uint8 else 4095.0)
    f = jax.jit(lambda p, x, r: pred.hazard_fn(p, x, r, lev, rays))
    ht = np.asarray(f(pred.params, jnp.asarray(img[None], jnp.float32) * scale, jnp.asarray(rng_img[None])))[0]
    np.testing.assert_allclose(ht, haz, rtol=1e-4, atol=1e-5)
    # its export takes the range too (tests/test_export.py), of the training camera's frames only
    with pytest.raises(ValueError, match="frames of the training camera"):
        export_predictor(pred, "/nonexistent/x.onnx", with_encoder=True, input_hw=(img.shape[0] + 2, img.shape[1]))
