"""`python launch.py` (no arguments): the method end to end on the default synthetic world.

simulate (cached in data/default) -> features with the texture-bank stand-in encoder (cached in
data/default/features) -> stage 1 + stage 2 training (runs/default, resumable) -> evaluation
(runs/default/metrics.json, figures) -> the metrics table.
"""

import argparse
import pathlib
import sys
import time

from jtrav.errors import UsageError
from jtrav.sim.presets import PRESETS

ROOT = pathlib.Path(__file__).resolve().parents[2]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python launch.py default",
        description="The main job: simulate the default world, make texture-encoder features, train "
                    "both stages, evaluate, write figures and runs/default/metrics.json, and print the "
                    "metrics table. Every step is cached or resumed: a rerun redoes only what is missing. "
                    "`python launch.py` with no arguments runs this with the defaults below.",
        epilog="Config overrides (--config.KEY=VALUE) after the flags go to the training config.")
    p.add_argument("--preset", choices=PRESETS, default="default", help="world preset of `simulate` (default: default)")
    p.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    p.add_argument("--data", default=None, help="world folder (default: data/<preset> in the repository)")
    p.add_argument("--workdir", default=None, help="run folder (default: runs/<preset> in the repository)")
    p.add_argument("--config", default=str(ROOT / "experiments" / "default.py"),
                   help="training config (default: experiments/default.py)")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=(238, 322),
                   help="size the texture encoder resizes each frame to (default 238 322: ~the default "
                        "world's native 240 x 320, 17 x 23 patches of 14 px)")
    p.add_argument("--workers", type=int, default=2, help="processes for simulate and features (default 2)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: list[str]) -> int:
    args, overrides = parser().parse_known_args(argv)
    if args.workers < 1:
        raise UsageError(f"--workers {args.workers}: expected an int >= 1")
    if any(v <= 0 or v % 14 for v in args.image_size):
        raise UsageError(f"--image-size {args.image_size[0]} {args.image_size[1]}: expected two positive "
                         "multiples of 14 (the encoder's patch size)")
    data = pathlib.Path(args.data) if args.data else ROOT / "data" / args.preset
    workdir = pathlib.Path(args.workdir) if args.workdir else ROOT / "runs" / args.preset
    features = data / "features"
    progress = not args.no_progress
    t0 = time.time()

    def stamp(msg):
        print(f"[{time.time() - t0:6.1f} s] {msg}", flush=True)

    from jtrav.configs import apply_overrides, load_config

    try:
        config = apply_overrides(load_config(args.config), [f"--config.data.dir={features}", *overrides])
    except (KeyError, ValueError, FileNotFoundError) as e:
        print(f"default: {e}", file=sys.stderr)
        return 2

    stamp(f"1/4 simulate the {args.preset!r} world -> {data}")
    from jtrav.sim.run import simulate

    sim = simulate(data, args.preset, args.seed, workers=args.workers, progress=progress)
    stamp(f"    {sim['simulated']} sols simulated, {sim['reused']} reused")

    stamp(f"2/4 features (texture-bank stand-in encoder) -> {features}")
    from input_pipeline.features import build_features

    build_features(data, features, encoder="texture", image_size=tuple(args.image_size), workers=args.workers,
                   progress=progress)

    stamp(f"3/4 train stage 1 + stage 2 -> {workdir}")
    from jtrav.train import train

    train(config, workdir, progress=progress)

    stamp("4/4 evaluate on the test sols")
    from jtrav.evaluate import evaluate, format_table

    m = evaluate(workdir, features, out=workdir, progress=progress, print_table=False)
    stamp(f"done: {workdir / 'metrics.json'}, figures {workdir / 'hazard_overlays.png'}, "
          f"{workdir / 'roc_pr.png'}")
    print(format_table(m))
    return 0
