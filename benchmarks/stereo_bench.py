"""Stereo range against the simulator's truth range, by range band, and its time per image pair.

    python launch.py simulate --out /tmp/stereo/ci --preset ci --seed 0
    python benchmarks/stereo_bench.py /tmp/stereo/ci [--max-frames N] [--option KEY=VALUE ...]
    python benchmarks/stereo_bench.py /tmp/stereo/hi --simulate ci --sols 1 --camera-bin 4 --bits 12

Runs `input_pipeline.stereo.stereo_range` on every frame of every sol of a synthetic dataset
(options as keyword arguments, e.g. `--option block_size=7 --option mode=hh`), pools all pixels,
and prints the `stereo.quality` table against `truth/range` and the time per pair (median over
the pairs after the first, which also builds the cached rectification maps; reading the PNGs is
not timed), as wall-clock and as CPU time of the process (all threads: the better figure on a
busy machine). `--threads N` sets OpenCV's thread count.

`--simulate PRESET` first writes the dataset (if the folder does not exist yet) with that preset's
world and, optionally, another camera (`--camera-bin`, `--bits`; a bin of 4 also takes the full
preset's render step floor of 2 pixels): e.g. the full preset's 1280 x 960 12-bit camera on the
CI terrain, which renders in about a minute.
"""

import argparse
import ast
import pathlib
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from input_pipeline import m2020, stereo  # noqa: E402


def _option(text):
    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"--option must be KEY=VALUE, got {text!r}")
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key, value      # a bare word, e.g. mode=hh


def simulate(out, preset, *, sols, camera_bin, bits):
    """The preset's world with another camera; the simulator's config is changed for this call only."""
    from jtrav.sim import run

    orig = run.resolve_config

    def config(p, n=None):
        cfg = orig(p, n)
        if camera_bin is not None:
            cfg.camera.bin = int(camera_bin)
            if camera_bin <= 4:
                cfg.render.step_floor_px = 2.0     # as the full preset at bin 4
        if bits is not None:
            cfg.camera.bits = int(bits)
        return cfg

    run.resolve_config = config
    try:
        run.simulate(out, preset, seed=0, sols=sols, workers=1, progress=False)
    finally:
        run.resolve_config = orig


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=pathlib.Path, help="a synthetic dataset folder (launch.py simulate --out)")
    ap.add_argument("--max-frames", type=int, default=None, help="stop after this many pairs")
    ap.add_argument("--option", type=_option, action="append", default=[], help="KEY=VALUE for stereo_range")
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's choice)")
    ap.add_argument("--simulate", choices=("ci", "default", "full"), default=None,
                    help="first simulate this preset (seed 0) into DATA if DATA does not exist")
    ap.add_argument("--sols", type=int, default=None, help="with --simulate: number of sols")
    ap.add_argument("--camera-bin", type=int, default=None, help="with --simulate: NavCam binning (4: 1280 x 960)")
    ap.add_argument("--bits", type=int, choices=(8, 12), default=None, help="with --simulate: image bits")
    args = ap.parse_args(argv)
    if args.simulate is not None and not args.data.exists():
        simulate(args.data, args.simulate, sols=args.sols, camera_bin=args.camera_bin, bits=args.bits)
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    opts = dict(args.option)
    ds = m2020.open_dataset(args.data)
    ranges, truths, seconds, cpu = [], [], [], []
    shape = None
    for sol in ds.sols:
        if sol.truth is None:
            sys.exit(f"{args.data}: sol {sol.name} has no truth/ (stereo_bench needs a synthetic dataset)")
        for fr in sol.frames:
            if args.max_frames is not None and len(seconds) >= args.max_frames:
                break
            left, right = fr.load_left(), fr.load_right()
            t0, c0 = time.perf_counter(), time.process_time()
            r = stereo.stereo_range(left, right, fr.left_model, fr.right_model, **opts)
            seconds.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            ranges.append(r)
            truths.append(fr.load_range())
            shape = left.shape
    if not seconds:
        sys.exit(f"{args.data}: no frames")
    rect = stereo.rectify_models(fr.left_model, fr.right_model, **{k: opts[k] for k in ("scale", "max_angle_deg")
                                                                    if k in opts})
    params = stereo.sgbm_settings(rect.left.width, rect.focal_px, rect.baseline_m,
                                  **{k: v for k, v in opts.items() if k in stereo.SGBM_KEYS})
    later, later_cpu = seconds[1:] or seconds, cpu[1:] or cpu
    print(f"{args.data}: {len(seconds)} pairs of {shape[1]} x {shape[0]}; rectified {rect.left.width} x "
          f"{rect.left.height}, f {rect.focal_px:.1f} px, baseline {rect.baseline_m:.4f} m; options {opts or 'default'}")
    print("SGBM: " + ", ".join(f"{k}={v}" for k, v in params.items()))
    print(f"time per pair: median {np.median(later):.4f} s wall, {np.median(later_cpu):.4f} s CPU (all threads; "
          f"OpenCV threads {cv2.getNumThreads()}); first pair {seconds[0]:.4f} s wall (builds the maps)")
    print(stereo.format_quality(stereo.quality(np.stack(ranges), np.stack(truths))))


if __name__ == "__main__":
    main()
