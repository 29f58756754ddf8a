"""`python launch.py infer`: hazard images of real Mars 2020 NavCam products (PDS4) from an exported model.

For each label under --pds: read the image and its CAHVORE model (jtrav/realdata/pds.py), resample
the image so that a pixel spans the angle a pixel of the model's input spanned in training
(factor = the label model's rad/px at the image centre / the sidecar's trained rad/px, scaled by
trained frame width / model input width when the model was exported at another size), cut the
resampled image into windows of the model's input size (edge-padded; overlaps averaged), run
onnxruntime, resize the hazard back to the product's own pixels, and write
OUT/<product>_hazard.npy (float32), OUT/<product>_overlay.png and OUT/infer.json.

A model trained on stereo geometry channels (sidecar `needs_range`) also needs each frame's stereo
range: it is computed from the product's stereo partner (the right-eye product beside it: the
label's name with its eye letter L -> R, `NLF_...` -> `NRF_...`), both images and camera models
resampled by the same factor (`input_pipeline.stereo.stereo_range`, the features job's default
settings), windowed like the image (NaN outside it), with the rays of each window's own camera
(the resampled left model, cropped) instead of the training camera's, and the rover's roll and
pitch from the label's pose. A left product without its partner is refused in one line; the
right-eye products are read as partners, not scored.
Nothing here is validated against ground truth: real-image outputs are not validated.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

from jtrav.errors import UsageError, existing_dir

NOT_VALIDATED = ("real-image outputs are NOT validated: the model was trained on the synthetic world "
                 "and no ground truth exists for these images")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python launch.py infer",
        description="Hazard images of Mars 2020 NavCam PDS4 products (XML label + the image it names), each "
                    "resampled to the angular resolution the model was trained at using the label's camera "
                    "model. A model on stereo geometry channels also gets each product's stereo range from its "
                    "right-eye partner beside it (NLF_... -> NRF_...), or is refused. "
                    "Writes OUT/<product>_hazard.npy, OUT/<product>_overlay.png and OUT/infer.json. "
                    + NOT_VALIDATED + ".")
    p.add_argument("--model", required=True, help="an .onnx exported with --with-encoder (its .json sidecar beside it)")
    p.add_argument("--pds", required=True, help="folder of PDS4 products: *.xml labels and their image files")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--rad-per-pixel", type=float, default=None,
                   help="the model's trained angular resolution (rad/px), when its sidecar lacks it")
    return p


def _windows(n: int, win: int) -> list[int]:
    """Start offsets of windows of `win` covering [0, n) (n >= win), the last one flush with the end."""
    if n <= win:
        return [0]
    starts = list(range(0, n - win, win)) + [n - win]
    return sorted(set(starts))


def hazard_of(image_HxW, run_batch, input_hw, *, range_HxW=None, run_window=None) -> tuple[np.ndarray, int]:
    """(hazard, number of windows) of an image of any size through a model taking input_hw windows.

    With `range_HxW` (stereo range, same size) each window is run alone by
    `run_window(y, x, image_tile, range_tile)` (its own rays); the range is NaN-padded."""
    h, w = image_HxW.shape
    H, W = input_hw
    pad = ((0, max(0, H - h)), (0, max(0, W - w)))
    padded = np.pad(image_HxW, pad, mode="edge")
    ph, pw = padded.shape
    boxes = [(y, x) for y in _windows(ph, H) for x in _windows(pw, W)]
    tiles = np.stack([padded[y:y + H, x:x + W] for y, x in boxes]).astype(np.float32)
    if range_HxW is None:
        haz = np.concatenate([run_batch(tiles[i:i + 8]) for i in range(0, len(tiles), 8)])
    else:
        rpad = np.pad(np.asarray(range_HxW, np.float32), pad, constant_values=np.nan)
        haz = np.stack([run_window(y, x, t, rpad[y:y + H, x:x + W]) for (y, x), t in zip(boxes, tiles)])
    acc, cnt = np.zeros((ph, pw), np.float64), np.zeros((ph, pw), np.float64)
    for (y, x), t in zip(boxes, haz):
        acc[y:y + H, x:x + W] += t
        cnt[y:y + H, x:x + W] += 1
    return (acc / cnt)[:h, :w].astype(np.float32), len(boxes)


def overlay(image_HxW, hazard_HxW, *, vmax: float) -> np.ndarray:
    """BGR uint8: the grey image beside the image under its hazard (OpenCV's inferno map)."""
    import cv2

    grey = np.clip(image_HxW * 255.0, 0, 255).astype(np.uint8)
    heat = cv2.applyColorMap(np.clip(hazard_HxW / vmax * 255.0, 0, 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    g3 = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    return np.concatenate([g3, cv2.addWeighted(g3, 0.5, heat, 0.5, 0.0)], axis=1)


def partner_label(label, labels) -> pathlib.Path | None:
    """The right-eye product beside a left-eye label (its name's eye letter L -> R), None when absent
    or when `label` is not a left-eye product."""
    name = pathlib.Path(label).name
    if len(name) < 2 or name[1].upper() != "L":
        return None
    want = (name[0] + ("R" if name[1] == "L" else "r") + name[2:]).lower()
    for other in labels:
        if other.parent == pathlib.Path(label).parent and other.name.lower() == want:
            return other
    return None


def _to_u8(image_HxW) -> np.ndarray:
    return np.clip(np.rint(np.asarray(image_HxW) * 255.0), 0, 255).astype(np.uint8)


def _window_model(model, x: int, y: int, width: int, height: int):
    """The camera of a window whose pixel (0, 0) is the image's (x, y) (may reach past the image's edge)."""
    import dataclasses

    return dataclasses.replace(model, H=model.H - x * model.A, V=model.V - y * model.A, width=width, height=height)


def stereo_of(left, right, factor):
    """(stereo range of the resampled left image, its resampled camera model): both products resampled by
    `factor`, then `input_pipeline.stereo.stereo_range` with its defaults (those of the features job)."""
    from input_pipeline import stereo
    from jtrav.realdata import geometry

    lm, rm = geometry.resampled_model(left.model, factor), geometry.resampled_model(right.model, factor)
    li, ri = (_to_u8(geometry.resample_to(p.image, factor=factor)) for p in (left, right))
    return stereo.stereo_range(li, ri, lm, rm), lm


def infer(model_path, pds_dir, out, *, rad_per_pixel=None, log=print) -> dict:
    import cv2

    from jtrav.realdata import geometry, pds
    from jtrav.serve.backends import OnnxBackend

    backend = OnnxBackend(model_path)
    side = backend.sidecar
    trained = rad_per_pixel if rad_per_pixel is not None else side.get("trained_rad_per_pixel")
    if trained is None:
        raise ValueError(f"{model_path}.json: field 'trained_rad_per_pixel' is null (the run's sols were not "
                         "at hand when it was exported); give --rad-per-pixel")
    hw_in = tuple(backend.input_hw)
    hw_trained = side.get("image_hw_trained") or hw_in
    target = float(trained) * float(hw_trained[1]) / float(hw_in[1])  # rad/px of the model's input pixels
    labels = pds.find_labels(pds_dir)
    partners = {}
    if backend.needs_range:
        partners = {lab: partner_label(lab, labels) for lab in labels}
        used = {v for v in partners.values() if v is not None}
        labels = [lab for lab in labels if lab not in used]
        for lab in labels:
            if partners[lab] is None:
                raise ValueError(f"{lab}: the model reads stereo geometry channels ({side.get('encoder')}) and "
                                 "needs the frame's stereo range, but this product's stereo partner (the "
                                 "right-eye label, NLF_... -> NRF_...) is not beside it")
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for label in labels:
        prod = pds.read_product(label)
        src = geometry.rad_per_pixel(prod.model)
        factor = src / target
        small = geometry.resample_to(prod.image, factor=factor)
        geo = None
        if backend.needs_range:
            from input_pipeline import geometry as channels

            right = pds.read_product(partners[label])
            rng_small, lm = stereo_of(prod, right, factor)
            q = np.array([1.0, 0.0, 0.0, 0.0]) if prod.pose is None else np.asarray(prod.pose.quaternion, np.float64)
            grid = tuple(side["grid"])
            k = int((side.get("geometry_samples") or {}).get("per_patch", channels.K))

            def run_window(y, x, tile, rtile, lm=lm, q=q, grid=grid, k=k):
                rays = channels.rays(_window_model(lm, x, y, hw_in[1], hw_in[0]), hw_in, grid, k)
                return backend(tile[None], rtile[None], q[None], rays=rays)[0]
            haz_small, n_win = hazard_of(small, backend, hw_in, range_HxW=rng_small, run_window=run_window)
            geo = {"partner": str(partners[label]), "range_valid": float(np.mean(np.isfinite(rng_small))),
                   "attitude": "label pose" if prod.pose is not None else "level (the label has no pose)",
                   "camera_frame": getattr(prod.model, "frame", None)}
        else:
            haz_small, n_win = hazard_of(small, backend, hw_in)
        haz = cv2.resize(haz_small, (prod.image.shape[1], prod.image.shape[0]), interpolation=cv2.INTER_LINEAR)
        np.save(out / f"{prod.product_id}_hazard.npy", haz)
        vmax = max(float(np.percentile(haz, 99)), 1e-6)
        cv2.imwrite(str(out / f"{prod.product_id}_overlay.png"), overlay(prod.image, haz, vmax=vmax))
        rows.append({"label": str(label), "image": str(prod.image_path), "product_id": prod.product_id,
                     "size_wh": [prod.image.shape[1], prod.image.shape[0]], "rad_per_pixel": src,
                     "factor": factor, "resampled_wh": [small.shape[1], small.shape[0]], "windows": n_win,
                     "hazard_mean": float(haz.mean()), "hazard_p99": vmax, "stereo": geo,
                     "pose": None if prod.pose is None else {
                         "position": prod.pose.position.tolist(), "quaternion": prod.pose.quaternion.tolist(),
                         "frame": prod.pose.frame, "reference": prod.pose.reference}})
        log(f"infer: {prod.product_id}: {prod.image.shape[1]} x {prod.image.shape[0]} at {src * 1e3:.3f} mrad/px "
            f"-> x{factor:.3f} = {small.shape[1]} x {small.shape[0]} at {target * 1e3:.3f} mrad/px, {n_win} "
            f"window(s); mean hazard {haz.mean():.3f}"
            + ("" if geo is None else f"; stereo from {pathlib.Path(geo['partner']).name}, "
               f"{geo['range_valid']:.0%} of pixels with range"))
    summary = {"validated": False, "note": NOT_VALIDATED, "model": str(model_path),
               "model_input_hw": list(hw_in), "target_rad_per_pixel": target, "products": rows}
    (out / "infer.json").write_text(json.dumps(summary, indent=2) + "\n")
    log(f"infer: {len(rows)} product(s) -> {out}; {NOT_VALIDATED}")
    return summary


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    existing_dir("--pds", args.pds)
    if not pathlib.Path(args.model).is_file():
        raise UsageError(f"--model {args.model}: no such file")
    if args.rad_per_pixel is not None and not args.rad_per_pixel > 0:
        raise UsageError(f"--rad-per-pixel {args.rad_per_pixel}: expected a positive number")
    try:
        infer(args.model, args.pds, args.out, rad_per_pixel=args.rad_per_pixel)
    except ValueError as e:
        print(f"launch.py infer: {e}", file=sys.stderr)
        return 1
    return 0
