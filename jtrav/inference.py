"""Image in, hazard out: a trained run's model with the encoder its features were made with.

`Predictor.from_workdir(W)` is what every consumer of a trained run uses (closed-loop drives,
export, the inference server, real-image scoring), so that they all feed the model exactly what
training saw: the raw NavCam image goes through the same encoder (name, weights, image size from
the features dataset's metadata) and the hazard comes back at the input's own pixel size.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from input_pipeline import geometry
from jtrav import objectives
from jtrav.errors import MissingFileError
from jtrav.files import git_commit
from jtrav.rundir import FeaturesDir
from jtrav.models.encoders import BUILDS, build_encoder
from jtrav.realdata.geometry import trained_left_model
from jtrav.train import load_model


def _features_metadata(data_dir) -> dict:
    feats = FeaturesDir(data_dir)
    if not feats.exists():
        raise MissingFileError(f"{feats.metadata_file}: the run's features metadata is missing (run.json field "
                               "'data_dir' names the features dataset the run was trained on)")
    return {"meta": feats.metadata, "encoder": feats.encoder, "name": feats.encoder["name"]}


def _training_left_model(data_dir):
    """The left NavCam model of the first frame the features were made from, or None when the raw
    sols are not at hand (a run copied without its world)."""
    try:
        return trained_left_model(data_dir)
    except (OSError, ValueError):  # DataError is a ValueError; JSONDecodeError too
        return None


class Predictor:
    """`predictor(image_HxW | images_BxHxW) -> hazard` (float32, same pixel size, high = hazardous).

    Images are raw NavCam frames: uint8, uint16 holding 12-bit values, or float in [0, 1]."""

    def __init__(self, model, run: dict, config, encoder, *, trained_left_model=None, geometry=None):
        self.model, self.run, self.config, self.encoder = model, run, config, encoder
        self.geometry = geometry   # input_pipeline.geometry.NAME when the tokens carry stereo geometry channels
        self.graphdef, self.params = nnx.split(model)
        self.trained_left_model = trained_left_model
        m = trained_left_model
        self.image_hw_trained = None if m is None or m.width is None else (int(m.height), int(m.width))

    @classmethod
    def from_workdir(cls, workdir, *, weights=None) -> "Predictor":
        """The run in `workdir` (needs run.json, config.json, checkpoints) and its encoder.

        `weights`: the DINOv2 weights file when the run's features were made with DINOv2 and the
        path recorded in the features metadata has moved (nothing is ever downloaded)."""
        model, run, config = load_model(workdir)
        info = _features_metadata(run["data_dir"])
        enc = info["encoder"]
        kw = {} if enc.get("image_size") is None else {"image_size": tuple(enc["image_size"])}
        w = weights if weights is not None else enc.get("weights")
        base = info["name"].split("+")[0]
        kind = BUILDS.get(base) or ("dinov2" if base.startswith("dinov2") else None)
        if kind is None:
            raise ValueError(f"{run['data_dir']}/metadata.json: encoder {info['name']!r} is not one "
                             "images can be run through (texture-bank-v1/v2 or dinov2)")
        encoder = build_encoder(kind, weights=w if kind == "dinov2" else None, **kw)
        geom = enc.get("geometry")
        if geom is not None and geom != geometry.NAME:
            raise ValueError(f"{run['data_dir']}/metadata.json: field 'encoder.geometry' is {geom!r}; "
                             f"this version computes {geometry.NAME!r} only")
        dim = int(encoder.dim) + (geometry.DIM if geom else 0)
        if tuple(encoder.grid) != tuple(run["grid"]) or dim != int(run["dim"]):
            raise ValueError(f"{run['data_dir']}/metadata.json: encoder {info['name']} gives grid "
                             f"{encoder.grid} x {dim}, but the run was trained on "
                             f"{tuple(run['grid'])} x {run['dim']}")
        return cls(model, run, config, encoder, trained_left_model=_training_left_model(run["data_dir"]),
                   geometry=geom)

    @property
    def objective(self) -> str:
        return objectives.name_of(self.config)  # the objectives registry owns the default

    @property
    def needs_range(self) -> bool:
        """True when the model reads stereo geometry channels: every call needs the frame's range image."""
        return self.geometry is not None

    @property
    def name(self) -> str:
        return geometry.encoder_name(self.encoder.name, self.geometry)

    def geometry_inputs(self, hw, camera_model=None):
        """(origin, direction) rays of the geometry samples for images of `hw` pixels (constants of the
        traced graph): of `camera_model`, else the training camera (which must have that size)."""
        m = camera_model if camera_model is not None else self.trained_left_model
        if m is None:
            raise ValueError(f"the model reads stereo geometry channels ({self.name}) but the training camera "
                             "is unknown (its raw sols are not at hand): pass camera_model")
        if camera_model is None and m.width is not None and (int(m.height), int(m.width)) != tuple(hw):
            raise ValueError(f"range image {tuple(hw)} is not the training camera's {(int(m.height), int(m.width))}: "
                             "pass the camera_model of this frame")
        return geometry.cached_rays(m, tuple(int(v) for v in hw), tuple(int(g) for g in self.encoder.grid))

    def features_fn(self, images_BxHxW, range_BxHxW=None, level_Bx3x3=None, rays=None):
        """Traceable: the stored-token layout (encoder tokens, then the geometry channels if the run has them)."""
        feats = self.encoder.features(images_BxHxW)
        if not self.geometry:
            return feats
        o, d = rays
        g = geometry.tokens(geometry.sample_range(range_BxHxW, self.encoder.grid, xp=jnp), o, d, level_Bx3x3,
                            grid=self.encoder.grid, xp=jnp)
        return jnp.concatenate([feats.astype(jnp.float32), g], axis=-1)

    def hazard_fn(self, params, images_BxHxW, range_BxHxW=None, level_Bx3x3=None, rays=None):
        """Traceable (jit, jax2onnx): float32 images in [0, 1] (and, for a geometry run, the stereo range
        in metres, NaN = none, the level rotations and the rays of `geometry_inputs`) -> hazard at the same size."""
        feats = self.features_fn(images_BxHxW, range_BxHxW, level_Bx3x3, rays)
        model = nnx.merge(self.graphdef, params)
        return model.hazard_image(feats, tuple(images_BxHxW.shape[1:3]))[0]

    @functools.cached_property
    def _from_feats(self):
        """jit(params, feats, out_hw, part): hazard_image's part 0 (the hazard) or 1 (the quantiles)."""
        graphdef = self.graphdef

        @functools.partial(jax.jit, static_argnums=(2, 3))
        def fn(params, feats, out_hw, part):
            return nnx.merge(graphdef, params).hazard_image(feats, out_hw)[part]
        return fn

    def __call__(self, images, range_image=None, *, quaternion=None, camera_model=None, output="hazard") -> np.ndarray:
        """Hazard of images (H x W or B x H x W). A geometry run also needs `range_image` (the frame's
        stereo range in metres, same pixel size, NaN or <= 0 where stereo has none) and the rover's
        attitude `quaternion` (w, x, y, z; or B x 4; roll and pitch are used; default level);
        `camera_model`: the left camera of these frames when it is not the training camera.
        output="quantiles": the readout's (q10, q50, q90) instead (... x 3), from which the hazard is made."""
        if output not in ("hazard", "quantiles"):
            raise ValueError(f"output must be 'hazard' or 'quantiles', got {output!r}")
        x = np.asarray(images)
        single = x.ndim == 2
        if single:
            x = x[None]
        feats = self.encoder(x)  # checks dtype, range and shape
        if self.geometry:
            if range_image is None:
                raise ValueError(f"the model reads stereo geometry channels ({self.name}): pass the frame's "
                                 "stereo range image with the image")
            r = np.asarray(range_image, np.float32)
            r = r[None] if r.ndim == 2 else r
            if r.shape != x.shape:
                raise ValueError(f"range image of shape {r.shape} for images of shape {x.shape}: they must match")
            q = np.tile([1.0, 0, 0, 0], (len(x), 1)) if quaternion is None else np.asarray(quaternion, np.float64).reshape(-1, 4)
            if len(q) != len(x):
                raise ValueError(f"{len(q)} quaternions for {len(x)} images")
            o, d = self.geometry_inputs(x.shape[1:3], camera_model)
            lev = np.stack([geometry.level_rotation(qq) for qq in q])
            g = geometry.tokens(geometry.sample_range(r, self.encoder.grid), o, d, lev, grid=self.encoder.grid)
            feats = np.concatenate([np.asarray(feats, np.float32), g], axis=-1)
        haz = np.asarray(self._from_feats(self.params, jnp.asarray(feats), tuple(int(v) for v in x.shape[1:3]),
                                          0 if output == "hazard" else 1), np.float32)
        return haz[0] if single else haz

    def describe(self) -> dict:
        """What an exported model's sidecar records about where it came from."""
        enc = self.encoder
        return {"encoder": self.name, "geometry": self.geometry, "image_size": list(enc.image_size), "grid": list(enc.grid),
                "dim": int(enc.dim), "objective": self.objective, "commit": git_commit(),
                "image_hw_trained": None if self.image_hw_trained is None else list(self.image_hw_trained),
                "normalisation": "uint8 / 255, uint16 / 4095 (12-bit), float as given in [0, 1]",
                "slip_unsafe_threshold": self.run.get("slip_unsafe_threshold")}
