"""What the server runs: an exported ONNX model (onnxruntime, no JAX imported) or a run's JAX model.

A backend has `input_hw` (the one image size it takes), `needs_range`, `describe()` and
`__call__(images_BxHxW float32 in [0, 1]) -> hazard_BxHxW float32`; a backend that `needs_range`
(a run on stereo geometry channels) is called `(images, ranges_BxHxW metres, quaternions_Bx4)`.
"""

from __future__ import annotations

import pathlib

import numpy as np

from jtrav.errors import DataError, UsageError, read_json

SIDECAR_FORMAT, SIDECAR_VERSION = "jtrav-onnx", 1


def sidecar_path(onnx_path) -> pathlib.Path:
    return pathlib.Path(str(onnx_path) + ".json")


def load_sidecar(onnx_path) -> dict:
    """The sidecar `launch.py export` wrote beside the model, checked for the fields consumers read;
    a missing model file is a FileNotFoundError, a missing or malformed sidecar a DataError naming it."""
    path = sidecar_path(onnx_path)
    if not pathlib.Path(onnx_path).is_file():
        raise FileNotFoundError(f"{onnx_path}: no such model file")
    side = read_json(path, "sidecar of the model (launch.py export writes it beside the .onnx)")
    if not isinstance(side, dict):
        raise DataError(f"{path}: expected a JSON object, got {type(side).__name__}")
    for key in ("format", "version", "with_encoder", "input", "input_hw"):
        if key not in side:
            raise DataError(f"{path}: field {key!r} missing")
    if side["format"] != SIDECAR_FORMAT or side["version"] != SIDECAR_VERSION:
        raise DataError(f"{path}: format {side['format']!r} version {side['version']!r}; expected "
                         f"{SIDECAR_FORMAT!r} version {SIDECAR_VERSION}")
    return side


def onnx_session(model, *, threads: int | None = None):
    """An onnxruntime CPU session of a ModelProto, serialized bytes or a path (warnings only)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3  # the batch Loop body's unused-initializer notices are noise
    if threads:
        so.intra_op_num_threads = int(threads)
    if hasattr(model, "SerializeToString"):
        model = model.SerializeToString()
    elif isinstance(model, pathlib.Path):
        model = str(model)
    return ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])


class OnnxBackend:
    """An exported model with its encoder (images in); a features-only export is refused."""

    def __init__(self, path, *, threads: int | None = None):
        self.path = pathlib.Path(path)
        self.sidecar = load_sidecar(self.path)
        if not self.sidecar["with_encoder"]:
            shape = self.sidecar["input"].get("shape")
            raise UsageError(f"{self.path}: exported without its encoder (it takes {self.sidecar['input'].get('name')}"
                             f" {shape}, not images); export again with `launch.py export --with-encoder`")
        self.input_hw = tuple(int(v) for v in self.sidecar["input_hw"])
        self.needs_range = bool(self.sidecar.get("needs_range", False))
        self.session = onnx_session(self.path, threads=threads)
        self._input = self.session.get_inputs()[0].name

    def describe(self) -> dict:
        return {"backend": "onnxruntime", "model": str(self.path), "input_hw": list(self.input_hw),
                "encoder": self.sidecar.get("encoder"), "objective": self.sidecar.get("objective"),
                "needs_range": self.needs_range}

    def __call__(self, images_BxHxW, ranges_BxHxW=None, quaternions_Bx4=None, *, rays=None) -> np.ndarray:
        """Hazard of images; a model that `needs_range` also takes the frames' stereo range (metres, NaN
        or <= 0: none) and attitude quaternions (w, x, y, z; None: level), and `rays` (origin, direction)
        to override the training camera's (`launch.py infer`)."""
        x = np.asarray(images_BxHxW, np.float32)
        feed = {self._input: x}
        if self.needs_range:
            from input_pipeline import geometry   # NumPy only

            if ranges_BxHxW is None:
                raise ValueError(f"{self.path}: the model reads stereo geometry channels "
                                 f"({self.sidecar.get('encoder')}): pass the frames' stereo range")
            r = np.asarray(ranges_BxHxW, np.float32)
            if r.shape != x.shape:
                raise ValueError(f"range of shape {r.shape} for images of shape {x.shape}: they must match")
            q = np.tile([1.0, 0.0, 0.0, 0.0], (len(x), 1)) if quaternions_Bx4 is None else \
                np.asarray(quaternions_Bx4, np.float64).reshape(len(x), 4)
            feed["range"] = r
            feed["level"] = np.stack([geometry.level_rotation(v) for v in q]).astype(np.float32)
            if rays is not None:
                feed["ray_origin"], feed["ray_direction"] = (np.asarray(v, np.float32) for v in rays)
        return self.session.run(None, feed)[0]


class JaxBackend:
    """A trained run through `jtrav.inference.Predictor` (imports JAX)."""

    def __init__(self, workdir, *, input_hw=None, weights=None):
        from jtrav.inference import Predictor

        self.predictor = Predictor.from_workdir(workdir, weights=weights)
        hw = input_hw or self.predictor.image_hw_trained
        if hw is None:
            raise UsageError(f"{workdir}: the trained image size is unknown (the run's sols are gone); "
                             "give --image-size H W")
        self.input_hw = tuple(int(v) for v in hw)
        self.needs_range = bool(self.predictor.needs_range)
        self.workdir = str(workdir)

    def describe(self) -> dict:
        d = self.predictor.describe()
        return {"backend": "jax", "workdir": self.workdir, "input_hw": list(self.input_hw),
                "encoder": d["encoder"], "objective": d["objective"], "needs_range": self.needs_range}

    def __call__(self, images_BxHxW, ranges_BxHxW=None, quaternions_Bx4=None) -> np.ndarray:
        x = np.asarray(images_BxHxW, np.float32)
        if not self.needs_range:
            return np.asarray(self.predictor(x), np.float32)
        return np.asarray(self.predictor(x, ranges_BxHxW, quaternion=quaternions_Bx4), np.float32)
