"""`python launch.py export`: a trained run -> ONNX (decoder + readout, optionally the encoder too)."""

import argparse
import json
import sys

from jtrav.errors import UsageError, existing_dir


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python launch.py export",
        description="Traces the run's hazard readout with jax2onnx (dynamic batch) and writes OUT plus a "
                    "JSON sidecar OUT.json (input contract, encoder, normalisation, commit, training "
                    "angular resolution, metrics, measured onnxruntime-vs-JAX parity). Without "
                    "--with-encoder the model takes the encoder's patch features; with it, raw NavCam "
                    "images (what `launch.py serve` and `launch.py infer` need). A run trained on stereo "
                    "geometry channels (texture-bank-v1+geom-v1) also takes each frame's stereo range "
                    "(metres, NaN or <= 0: none) and its level rotation (docs/shipping.md).")
    p.add_argument("--workdir", required=True, help="a finished training run (launch.py train)")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument("--with-encoder", action="store_true",
                   help="include the frozen encoder (texture bank or DINOv2): the model takes raw images")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=None,
                   help="raw image size the model takes (default: the size of the run's training frames)")
    p.add_argument("--weights", default=None,
                   help="DINOv2 weights file, when the path recorded in the features metadata has moved")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    existing_dir("--workdir", args.workdir)
    if not args.out.endswith(".onnx"):
        raise UsageError(f"--out {args.out}: expected a path ending in .onnx")
    if args.image_size is not None and min(args.image_size) <= 0:
        raise UsageError(f"--image-size {args.image_size}: expected two positive integers")
    from jtrav.export import export_run

    try:
        side = export_run(args.workdir, args.out, with_encoder=args.with_encoder,
                          input_hw=args.image_size, weights=args.weights)
    except ValueError as e:
        print(f"launch.py export: {e}", file=sys.stderr)
        return 2
    par = side["parity"]
    real = "no real frames" if par["real"] is None else f"{par['real']:.2e} on {par['real_frames']} real frames"
    ins = ", ".join(f"{i['name']} {i['shape']}" + (" (optional)" if i.get("optional") else "")
                    for i in side.get("inputs", [side["input"]]))
    print(f"export: {args.out} ({ins} -> hazard "
          f"{side['output']['shape']}), encoder {side['encoder']}; onnxruntime vs JAX max abs "
          f"{par['random']:.2e} on random inputs, {real}")
    print(f"export: sidecar {args.out}.json: " + json.dumps({k: side[k] for k in ("input_hw", "grid", "objective",
                                                                                "commit")}))
    return 0
