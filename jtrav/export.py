"""A trained run as an ONNX model for onnxruntime, with a JSON sidecar that says how to feed it.

`export_run(workdir, out, with_encoder=...)` traces the run's hazard readout
(`model.hazard_image(feats, out_hw)[0]`, whatever the objective) with jax2onnx:
- without the encoder the graph takes patch features `features`: B x Hp x Wp x D float32 (what
  the features job stores) and returns `hazard`: B x H x W float32 at the trained raw image size;
- with it (`with_encoder=True`) the graph takes the raw left NavCam image `image`: B x H x W
  float32 in [0, 1] (8-bit / 255, 12-bit / 4095) and returns `hazard` at the same H x W, so the
  rover side needs only onnxruntime.
The batch dimension is dynamic: jax2onnx traces the graph of one image and an ONNX Loop runs it
over the batch (`loop_over_batch`). A symbolic batch traced by jax2onnx itself fails in
onnxruntime (the decoder's broadcasting Einsum has its batch inferred as 1; DINOv2 does not run),
and the Loop keeps every image's arithmetic identical whatever the batch.

Every export is checked before it is written: onnxruntime against JAX on random inputs (max abs
difference <= `TOLERANCE`) and on real (training-world) frames (the same limit), else nothing is
written (docs/shipping.md says why real frames need the texture bank's tie tolerance); the measured differences go
into the sidecar (`out + '.json'`) with the input contract, encoder, normalisation, commit, the
training angular resolution (for `launch.py infer`) and the run's metrics.
"""

from __future__ import annotations

import functools
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from jtrav.serve.backends import SIDECAR_FORMAT, SIDECAR_VERSION, load_sidecar, onnx_session, sidecar_path  # noqa: F401
from jtrav.serve.protocol import to_unit_float
from jtrav.rundir import Run

TOLERANCE = 1e-4
NORMALISATION = "uint8 / 255, uint16 (12-bit) / 4095, as float32 in [0, 1]"


def loop_over_batch(model_1, *, input_name: str, more=()):
    """ONNX model taking B x ... from `model_1`, a graph of batch 1 (input 1 x ..., output 1 x ...):
    an ONNX Loop runs it on one image at a time. Its initializers move to the outer graph (the
    body reads outer-scope values), so the weights are stored once.

    `more`: the graph's further inputs, in order, each (name, batched, default): a batched one is
    B x ... like the first (the body takes its image's slice); an unbatched one is read whole by
    every image, and when `default` (an array) is given it is also an initializer of that name, so
    a caller may leave it out (onnxruntime then uses the default) or feed its own."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    g1 = model_1.graph
    ins, (out,) = list(g1.input), g1.output
    if len(ins) != 1 + len(more):
        raise ValueError(f"the traced graph has {len(ins)} inputs, expected {1 + len(more)}")
    specs = [(input_name, True, None), *more]
    out_item = [d.dim_value for d in out.type.tensor_type.shape.dim][1:]
    nodes, rename, outer_inputs, extra_inits = [], {}, [], []
    for k, (inp, (name, batched, default)) in enumerate(zip(ins, specs)):
        dims = [d.dim_value for d in inp.type.tensor_type.shape.dim]
        if batched:
            xi, x1 = f"jtrav_loop_x{k}i", f"jtrav_loop_x{k}1"
            nodes += [helper.make_node("Gather", [name, "jtrav_loop_i"], [xi], axis=0),
                      helper.make_node("Unsqueeze", [xi, "jtrav_loop_axis0"], [x1])]
            rename[inp.name] = x1
            outer_inputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, ["B", *dims[1:]]))
        else:
            rename[inp.name] = name   # the body reads the outer graph's input itself
            outer_inputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, dims))
            if default is not None:
                extra_inits.append(numpy_helper.from_array(np.asarray(default, np.float32).reshape(dims), name))
    for n in g1.node:
        m = onnx.NodeProto()
        m.CopyFrom(n)
        for k, name in enumerate(m.input):
            if name in rename:
                m.input[k] = rename[name]
        nodes.append(m)
    nodes += [helper.make_node("Squeeze", [out.name, "jtrav_loop_axis0"], ["jtrav_loop_hi"]),
              helper.make_node("Identity", ["jtrav_loop_cond_in"], ["jtrav_loop_cond_out"])]
    body = helper.make_graph(
        nodes, "jtrav_hazard_one_image",
        [helper.make_tensor_value_info("jtrav_loop_i", TensorProto.INT64, []),
         helper.make_tensor_value_info("jtrav_loop_cond_in", TensorProto.BOOL, [])],
        [helper.make_tensor_value_info("jtrav_loop_cond_out", TensorProto.BOOL, []),
         helper.make_tensor_value_info("jtrav_loop_hi", TensorProto.FLOAT, out_item)],
        value_info=list(g1.value_info))
    outer = [helper.make_node("Shape", [input_name], ["jtrav_shape"], start=0, end=1),
             helper.make_node("Squeeze", ["jtrav_shape", "jtrav_loop_axis0"], ["jtrav_batch"]),
             helper.make_node("Loop", ["jtrav_batch", "jtrav_true"], ["hazard"], body=body)]
    inits = list(g1.initializer) + extra_inits + [helper.make_tensor("jtrav_loop_axis0", TensorProto.INT64, [1], [0]),
                                                  helper.make_tensor("jtrav_true", TensorProto.BOOL, [], [True])]
    graph = helper.make_graph(
        outer, "jtrav_hazard", outer_inputs,
        [helper.make_tensor_value_info("hazard", TensorProto.FLOAT, ["B", *out_item])], initializer=inits)
    model = helper.make_model(graph, opset_imports=list(model_1.opset_import), producer_name="jtrav")
    model.ir_version = model_1.ir_version
    onnx.checker.check_model(model)
    return model


def trace(fn_1, *, item_shape, input_name: str, more=()):
    """ONNX model with input `input_name` (B x item_shape float32) -> `hazard`, from `fn_1` (a batch
    of one): jax2onnx traces it at batch 1, `loop_over_batch` makes the batch dynamic.

    `more`: further inputs of `fn_1`, in order, each (name, shape, batched, default): `shape`
    without the batch for a batched one (traced at batch 1), the whole shape otherwise; `default`
    as in `loop_over_batch`.

    jax2onnx's own symbolic batch does not serve here: onnxruntime's shape inference of the
    decoder's broadcasting Einsum fixes such a graph's batch to 1, and DINOv2 traced with a
    symbolic batch (directly or under lax.map) fails in onnxruntime."""
    import logging

    from jax2onnx import to_onnx

    # the serializer logs a warning for each untyped shape constant of the resize (harmless: the
    # shapes are known from the graph), which would bury the job's own lines
    logging.getLogger("onnx_ir.serde").setLevel(logging.ERROR)
    shapes = [(1, *(int(v) for v in item_shape))]
    shapes += [((1,) if batched else ()) + tuple(int(v) for v in shape) for _, shape, batched, _ in more]
    model_1 = to_onnx(fn_1, shapes, input_names=["x", *(f"x{k + 1}" for k in range(len(more)))],
                      output_names=["hazard_1"], model_name="jtrav_hazard_1")
    return loop_over_batch(model_1, input_name=input_name,
                           more=[(name, batched, default) for name, _, batched, default in more])


def max_abs_diff(sess, jax_fn, x, *more) -> float:
    """max |onnxruntime - JAX| of one input batch (inf where either is not finite); `more`: the
    graph's further inputs, in the order of `sess.get_inputs()` (those with a default left out)."""
    names = [i.name for i in sess.get_inputs()]
    arrays = [np.asarray(v, np.float32) for v in (x, *more)]
    got = sess.run(None, dict(zip(names, arrays)))[0]
    ref = np.asarray(jax_fn(*(jnp.asarray(v) for v in arrays)))
    if got.shape != ref.shape:
        raise AssertionError(f"onnxruntime gives {got.shape}, JAX {ref.shape}")
    if not (np.all(np.isfinite(got)) and np.all(np.isfinite(ref))):
        return float("inf")
    return float(np.abs(got.astype(np.float64) - ref).max())


def _resize_to(img_HxW, hw) -> np.ndarray:
    import cv2

    if img_HxW.shape == tuple(hw):
        return img_HxW
    return cv2.resize(img_HxW, (int(hw[1]), int(hw[0])), interpolation=cv2.INTER_AREA)


def training_frames(workdir, *, n: int = 2, with_range: bool = False) -> list:
    """Left images of the first frames the run was trained on (empty when the sols are gone).

    `with_range`: (left image, stereo range, attitude quaternion) of each frame instead, the range
    computed from the frame's own left/right pair with the settings the run's features were made
    with (`input_pipeline.features.stereo_range`, what the features job fed the geometry channels)."""
    from jtrav.realdata.geometry import trained_data_dir

    try:
        from input_pipeline.m2020 import open_dataset

        ds = open_dataset(trained_data_dir(workdir))
    except (OSError, ValueError):
        return []
    settings = _features_settings(workdir) if with_range else None
    out = []
    for sol in ds.sols:
        for fr in sol.frames:
            img = fr.load_left()
            if with_range:
                from input_pipeline import features

                rng = features.stereo_range(fr, img, settings, features.image_bits(sol, img))
                out.append((img, rng, np.asarray(fr.quaternion, np.float64)))
            else:
                out.append(img)
            if len(out) == n:
                return out
    return out


def _features_settings(workdir):
    """`input_pipeline.features.Settings` of the features the run was trained on (defaults where unknown)."""
    import dataclasses

    from input_pipeline.features import Settings

    try:
        saved = Run(workdir).features.settings()
    except (OSError, ValueError):  # DataError is a ValueError: defaults where the run's files are unusable
        saved = {}
    known = {f.name for f in dataclasses.fields(Settings)}
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in saved.items() if k in known}
    kw.setdefault("encoder", "texture")
    return Settings(**kw)


RANGE_WHAT = ("stereo range of each left pixel in metres along the left camera's ray, float32; NaN, +-inf or "
              "<= 0 where stereo has none (the geometry channels count only finite ranges > 0)")
LEVEL_WHAT = ("rotation rover frame -> level frame (the rover's roll and pitch removed, heading kept) of each "
              "frame: input_pipeline.geometry.level_rotation(quaternion w, x, y, z); identity for a level rover")
RAYS_WHAT = ("{} of the rays (rover frame) of the geometry samples (input_pipeline.geometry.rays: {} x {} "
             "samples of the image); default: the training camera at the input size; feed another camera's "
             "(e.g. a window of a resampled real image) to override")


def random_range(rng, b: int, hw, *, invalid: float = 0.2) -> np.ndarray:
    """Plausible stereo range (metres, 1.5-30 m, growing up the image as ground does) with about
    `invalid` of the pixels without stereo: NaN, 0, negative or inf."""
    h, w = (int(v) for v in hw)
    rows = np.linspace(1.0, 0.0, h)[:, None] * np.ones((1, w))
    base = 1.5 + 28.5 * rows ** 3
    r = base[None] * rng.uniform(0.9, 1.1, (b, h, w))
    bad = rng.random((b, h, w))
    r[bad < invalid * 0.55] = np.nan
    r[(bad >= invalid * 0.55) & (bad < invalid * 0.75)] = 0.0
    r[(bad >= invalid * 0.75) & (bad < invalid * 0.9)] = -1.0
    r[(bad >= invalid * 0.9) & (bad < invalid)] = np.inf
    r[:, : h // 5] = np.nan   # sky
    return r.astype(np.float32)


def random_levels(rng, b: int, *, max_deg: float = 10.0) -> np.ndarray:
    """B x 3 x 3 level rotations of random small roll and pitch (and any heading)."""
    from input_pipeline import geometry
    from jtrav.deploy import frames

    out = []
    for _ in range(b):
        roll, pitch = np.deg2rad(rng.uniform(-max_deg, max_deg, 2))
        q = frames.euler_to_quat(float(roll), float(pitch), float(rng.uniform(-np.pi, np.pi)))
        out.append(geometry.level_rotation(q))
    return np.stack(out).astype(np.float32)


def export_predictor(predictor, out, *, with_encoder: bool, input_hw=None, real_images=(),
                     extra: dict | None = None, tolerance: float = TOLERANCE, seed: int = 0) -> dict:
    """Export `predictor` (jtrav.inference.Predictor) to `out`; returns the sidecar it wrote.

    `input_hw`: the image size the graph takes (default the trained frames' size); `real_images`:
    raw frames for the parity check (resized to `input_hw`), for a run on stereo geometry channels
    (image, range, quaternion) triples of real frames of the training camera; `extra`: more sidecar fields.
    Raises AssertionError, writing nothing, when onnxruntime and JAX differ by more than `tolerance`.

    A geometry run (`predictor.needs_range`) with its encoder takes three inputs: `image`, `range`
    (B x H x W metres, `RANGE_WHAT`) and `level` (B x 3 x 3, `LEVEL_WHAT`), plus `ray_origin` and
    `ray_direction` (Hk x Wk x 3) whose defaults are the training camera's rays at `input_hw`
    (`Predictor.geometry_inputs`), so the training camera at that size is needed. Without the
    encoder it takes the stored tokens, geometry channels included (B x Hp x Wp x (D + 11)).
    """
    from flax import nnx

    from input_pipeline import geometry

    out = pathlib.Path(out)
    geom = bool(getattr(predictor, "needs_range", False))
    hw = tuple(int(v) for v in (input_hw or predictor.image_hw_trained or ()))
    if len(hw) != 2 or min(hw) <= 0:
        raise ValueError("input_hw: the trained image size is unknown (the run's sols are gone); "
                         "give the input size (--image-size H W)")
    enc, rng = predictor.encoder, np.random.default_rng(seed)
    real_raw = list(real_images)
    if geom and with_encoder:
        cam = predictor.trained_left_model
        if cam is None:
            raise ValueError(f"the run's tokens carry stereo geometry channels ({predictor.name}) and its graph "
                             "bakes the training camera's rays, but the training camera is unknown (the run's "
                             "raw sols are not at hand)")
        cam_hw = (int(cam.height), int(cam.width))
        if hw != cam_hw:
            raise ValueError(f"the run reads stereo geometry channels ({predictor.name}): the graph takes frames "
                             f"of the training camera, {cam_hw[0]} x {cam_hw[1]} (H x W), not {hw[0]} x {hw[1]} "
                             "(--image-size must be left out or equal it)")
        rays = tuple(np.asarray(v, np.float32) for v in predictor.geometry_inputs(hw))
    real = [to_unit_float(_resize_to(np.asarray(im[0] if geom else im), hw)) for im in real_raw]
    more, inputs = (), None
    if with_encoder:
        params = predictor.params
        item, name = hw, "image"
        rand = [rng.uniform(0.0, 1.0, (2, *hw)).astype(np.float32)]
        real_x = [np.stack(real)] if real else None
        if geom:
            o, d = rays

            def fn_1(x, r, lev, oo, dd):
                return predictor.hazard_fn(params, x, r, lev, (oo, dd))
            more = (("range", hw, True, None), ("level", (3, 3), True, None),
                    ("ray_origin", o.shape, False, o), ("ray_direction", d.shape, False, d))
            rand += [random_range(rng, 2, hw), random_levels(rng, 2)]
            if real:
                real_x += [np.stack([np.asarray(t[1], np.float32) for t in real_raw]),
                           np.stack([geometry.level_rotation(t[2]) for t in real_raw]).astype(np.float32)]

            def ref_1(x1, r1, l1):
                return fn_1(x1[None], r1[None], l1[None], o, d)[0]
        else:
            fn_1 = functools.partial(predictor.hazard_fn, params)

            def ref_1(x1):
                return fn_1(x1[None])[0]
    else:
        graphdef, params = predictor.graphdef, predictor.params

        def fn_1(feats):
            return nnx.merge(graphdef, params).hazard_image(feats, hw)[0]

        def ref_1(x1):
            return fn_1(x1[None])[0]
        dim = int(enc.dim) + (geometry.DIM if geom else 0)
        item, name = (*enc.grid, dim), "features"
        rand = [rng.standard_normal((2, *item)).astype(np.float32)]
        real_x = None
        if real and geom:
            toks = []
            for t in real_raw:
                r = np.asarray(t[1], np.float32)
                o, d = predictor.geometry_inputs(r.shape)   # real frames are the training camera's
                toks.append(np.asarray(jax.jit(predictor.features_fn)(
                    jnp.asarray(to_unit_float(np.asarray(t[0])))[None], jnp.asarray(r)[None],
                    jnp.asarray(geometry.level_rotation(t[2]))[None], (o, d)))[0])
            real_x = [np.stack(toks)]
        elif real:
            real_x = [np.asarray(jax.jit(enc.features)(jnp.asarray(np.stack(real))))]
    model = trace(fn_1, item_shape=item, input_name=name, more=more)
    sess = onnx_session(model)
    ref = jax.jit(jax.vmap(ref_1))
    parity = {"random": max_abs_diff(sess, ref, *rand),
              "real": None if real_x is None else max_abs_diff(sess, ref, *real_x),
              "real_frames": len(real), "tolerance": tolerance}
    if geom and with_encoder:
        parity["random_range_invalid"] = float(np.mean(~(np.isfinite(rand[1]) & (rand[1] > 0))))
        if real:
            parity["real_range_valid"] = float(np.mean(np.isfinite(real_x[1]) & (real_x[1] > 0)))
    if not parity["random"] <= tolerance:
        raise AssertionError(f"{out}: onnxruntime differs from JAX by {parity['random']:.3g} on random "
                             f"inputs (> {tolerance}); not written ({parity})")
    if parity["real"] is not None and not parity["real"] <= tolerance:
        raise AssertionError(f"{out}: onnxruntime differs from JAX by {parity['real']:.3g} on the run's "
                             f"real frames (> {tolerance}); not written ({parity})")
    import onnxruntime
    from importlib.metadata import version

    desc = predictor.describe()
    first = {"name": name, "shape": ["B", *item], "dtype": "float32",
             "what": ("raw left NavCam image, grey, " + NORMALISATION) if with_encoder else
             (f"{predictor.name} tokens: {enc.name} patch features of a {list(enc.image_size)} (H, W) image"
              + (f", then the {geometry.DIM} {geometry.NAME} channels of the frame's stereo range "
                 "(input_pipeline.geometry.tokens)" if geom else ""))}
    inputs = [first]
    if more:
        hk, wk = rays[0].shape[:2]
        inputs += [{"name": "range", "shape": ["B", *hw], "dtype": "float32", "what": RANGE_WHAT},
                   {"name": "level", "shape": ["B", 3, 3], "dtype": "float32", "what": LEVEL_WHAT},
                   {"name": "ray_origin", "shape": [hk, wk, 3], "dtype": "float32", "optional": True,
                    "what": RAYS_WHAT.format("origins", hk, wk)},
                   {"name": "ray_direction", "shape": [hk, wk, 3], "dtype": "float32", "optional": True,
                    "what": RAYS_WHAT.format("unit directions", hk, wk)}]
    side = {
        "format": SIDECAR_FORMAT, "version": SIDECAR_VERSION, "onnx": out.name,
        "with_encoder": bool(with_encoder),
        "input": first, "inputs": inputs, "needs_range": bool(geom and with_encoder),
        "output": {"name": "hazard", "shape": ["B", *hw], "dtype": "float32",
                   "what": f"per-pixel hazard of the {desc.get('objective')} objective, high = hazardous"},
        "input_hw": list(hw), **desc, "normalisation": NORMALISATION,
        "parity": parity, "jax2onnx": version("jax2onnx"), "onnxruntime": onnxruntime.__version__,
        **(extra or {}),
    }
    if geom:
        cam = predictor.trained_left_model
        side["camera"] = None if cam is None else {
            "hw": [int(cam.height), int(cam.width)], "model": json.loads(json.dumps(
                cam.to_dict(), default=lambda v: np.asarray(v).tolist())),
            "what": "the training left camera (rover frame) whose rays the graph's defaults are; frames of "
                    "another size are refused"}
        side["geometry_samples"] = {"per_patch": geometry.K, "grid": list(enc.grid)}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(model.SerializeToString())
    tmp.replace(out)
    sidecar_path(out).write_text(json.dumps(side, indent=2, sort_keys=True) + "\n")
    return side


def _run_metrics(workdir) -> dict | None:
    path = pathlib.Path(workdir) / "metrics.json"
    if not path.is_file():
        return None
    m = json.loads(path.read_text())
    keys = ("auroc", "ap", "max_f1", "f1", "precision", "recall", "spearman", "coverage", "threshold",
            "dense_auroc", "dense_spearman", "data_dir")
    return {k: m[k] for k in keys if k in m}


def export_run(workdir, out, *, with_encoder: bool, input_hw=None, weights=None) -> dict:
    """The run in `workdir` -> `out` (.onnx) and its sidecar, through `Predictor.from_workdir`."""
    from jtrav.inference import Predictor
    from jtrav.realdata import geometry

    pred = Predictor.from_workdir(workdir, weights=weights)
    try:
        rad = geometry.trained_rad_per_pixel(workdir)
    except (OSError, ValueError):
        rad = None  # sols moved: infer will refuse this model rather than guess
    extra = {"trained_rad_per_pixel": rad, "workdir": str(pathlib.Path(workdir).resolve()),
             "metrics": _run_metrics(workdir)}
    return export_predictor(pred, out, with_encoder=with_encoder, input_hw=input_hw,
                            real_images=training_frames(workdir, with_range=pred.needs_range), extra=extra)
