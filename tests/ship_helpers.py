"""Small untrained models for the export / serve / infer tests (tests/test_export.py, test_serve.py,
test_infer.py): a randomly initialised smoke-size model behind the texture bank at a tiny image
size, wrapped as a `jtrav.inference.Predictor`, so those tests need no training run. Each kind is
exported once per test process and copied to where a test wants it."""

import atexit
import json
import pathlib
import shutil
import tempfile

RAW_HW = (40, 56)      # the frames the model takes
IMAGE_SIZE = (28, 42)  # the encoder's internal size: 2 x 3 patches of 14 px
_EXPORTED: dict = {}


def random_predictor(*, readout: str = "quantile", seed: int = 0, dinov2_weights=None):
    """Texture bank, or the DINOv2 checkpoint `dinov2_weights` (tests/fixtures/dinov2) when given."""
    from experiments.smoke import get_config
    from jtrav.inference import Predictor
    from jtrav.models.encoders import build_encoder
    from jtrav.models.traversability import build_model

    config = get_config("fake")
    config.model.readout = readout
    if dinov2_weights is None:
        enc = build_encoder("texture", image_size=IMAGE_SIZE)
    else:
        enc = build_encoder("dinov2", weights=dinov2_weights, image_size=IMAGE_SIZE)
    model = build_model(config.model, feat_dim=enc.dim, psd_dim=16, seed=seed)
    return Predictor(model, {"slip_unsafe_threshold": 0.3}, config, enc)


def export_random(out, *, with_encoder: bool = True, readout: str = "quantile", rad_per_pixel=None):
    """A random model exported to `out` (.onnx + sidecar, with `rad_per_pixel` as its training
    resolution); returns the sidecar."""
    from jtrav.export import export_predictor

    return _copy_exported((bool(with_encoder), readout), out, rad_per_pixel, lambda src: export_predictor(
        random_predictor(readout=readout), src, with_encoder=with_encoder, input_hw=RAW_HW))


def _copy_exported(key, out, rad_per_pixel, export):
    """The model exported once per session under `key` (by `export(path)`), copied to `out` with its
    sidecar, which gets `out`'s name and `rad_per_pixel` as the training resolution; the sidecar."""
    if key not in _EXPORTED:
        folder = pathlib.Path(tempfile.mkdtemp(prefix="jtrav_ship_"))
        atexit.register(shutil.rmtree, folder, True)
        src = folder / "m.onnx"
        export(src)
        _EXPORTED[key] = src
    src, out = _EXPORTED[key], pathlib.Path(out)
    shutil.copy(src, out)
    side = json.loads(pathlib.Path(str(src) + ".json").read_text())
    side.update(onnx=out.name, trained_rad_per_pixel=rad_per_pixel)
    pathlib.Path(str(out) + ".json").write_text(json.dumps(side, indent=2, sort_keys=True) + "\n")
    return side


def geometry_camera():
    """A left NavCam (rover frame) of RAW_HW pixels: the sim's, binned and cropped."""
    from jtrav.sim import camera

    left, _ = camera.navcam_pair(bin_factor=24, pitch_deg=28.0, baseline_m=0.4244)
    return left.cropped(0, 0, RAW_HW[1], RAW_HW[0])


def random_geometry_predictor(*, seed: int = 0, camera_model=None):
    """A random smoke-size model on texture tokens + the geom-v1 channels, trained camera `camera_model`
    (default `geometry_camera()`), at RAW_HW unless the camera says otherwise."""
    from experiments.smoke import get_config
    from input_pipeline import geometry
    from jtrav.inference import Predictor
    from jtrav.models.encoders import build_encoder
    from jtrav.models.traversability import build_model

    config = get_config("fake")
    enc = build_encoder("texture", image_size=IMAGE_SIZE)
    model = build_model(config.model, feat_dim=enc.dim + geometry.DIM, psd_dim=16, seed=seed)
    cam = geometry_camera() if camera_model is None else camera_model
    return Predictor(model, {"slip_unsafe_threshold": 0.3}, config, enc, trained_left_model=cam,
                     geometry=geometry.NAME)


def export_random_geometry(out, *, rad_per_pixel=None):
    """`random_geometry_predictor()` exported with its encoder to `out` (image, range, level in); the sidecar."""
    from jtrav.export import export_predictor

    return _copy_exported("geometry", out, rad_per_pixel,
                          lambda src: export_predictor(random_geometry_predictor(), src, with_encoder=True))
