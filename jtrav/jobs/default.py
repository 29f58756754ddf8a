"""`python launch.py` (no arguments): the method end to end on the default synthetic world.

simulate (cached in data/default) -> features with the texture-bank stand-in encoder and the stereo
geometry channels (cached in data/default/features; `--geometry none` or `--encoder texture-v2` use
their own folder) -> stage 1 + stage 2 training (runs/default, resumable) -> evaluation
(runs/default/metrics.json, figures) -> the metrics table.

`--seeds N` trains and scores training seeds 0..N-1 (decoder init and data order; the world and
its features are shared): seed 0 is runs/default itself (the one-seed run), seed k the folder
runs/default/seed_k; runs/default/metrics_seeds.json holds the mean and std of every metric.
`--holdout-region R` (or `all`: each region in turn) makes features of the same world with every
sol of R in the test split (`features --holdout-region`, cached in data/default/features_holdout_R)
and trains runs/default/holdout_R; `all` ends with one table row per held-out region
(runs/default/metrics_holdout.json).
"""

import argparse
import json
import pathlib
import time

from input_pipeline import DEFAULT_ENCODER, DEFAULT_GEOMETRY
from jtrav.errors import UsageError
from jtrav.sim.presets import FEATURES_IMAGE_SIZE, PRESETS

ROOT = pathlib.Path(__file__).resolve().parents[2]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python launch.py default",
        description="The main job: simulate the default world, make texture-encoder features with stereo "
                    "geometry channels, train "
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
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=FEATURES_IMAGE_SIZE["default"],
                   help="size the texture encoder resizes each frame to (default {} {}: ~the default world's native "
                        "240 x 320, 17 x 23 patches of 14 px)".format(*FEATURES_IMAGE_SIZE["default"]))
    p.add_argument("--encoder", choices=("texture", "texture-v2"), default=DEFAULT_ENCODER,
                   help=f"stand-in encoder of the features (default {DEFAULT_ENCODER}; docs/encoders.md)")
    p.add_argument("--geometry", choices=("none", "geom-v1"), default=DEFAULT_GEOMETRY,
                   help=f"stereo geometry channels appended to the tokens (default {DEFAULT_GEOMETRY}, chosen on "
                        "calib numbers: docs/encoders.md); another choice than the default makes its features in "
                        "DATA/features_<encoder>_<geometry>")
    p.add_argument("--workers", type=int, default=2, help="processes for simulate and features (default 2)")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="train and score training seeds 0..N-1 (decoder init, data order; the world fixed): seed 0 "
                        "in WORKDIR, seed k in WORKDIR/seed_k, mean and std in WORKDIR/metrics_seeds.json "
                        "(default 1; each seed is another ~2-8 min of training on 2 CPU cores)")
    p.add_argument("--holdout-region", default=None, metavar="REGION|all",
                   help="test on every sol of REGION, train on the others (the same world; features in "
                        "DATA/features_holdout_REGION, run in WORKDIR/holdout_REGION); 'all' does each region in "
                        "turn and prints one row each; each is a features + train of its own")
    p.add_argument("--yes", action="store_true",
                   help="with --preset full: start it (the paper's scale: days of CPU and ~300 GB; see "
                        "`launch.py simulate --preset full` for the projection)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


MINUTES_PER_SEED = (2, 8)  # training + evaluation of one seed on 2 shared CPU cores: 2.5 min quiet, 8 min busy


def _features(data, out, args, progress, holdout_region=None):
    from input_pipeline.features import build_features

    build_features(data, out, encoder=args.encoder, image_size=tuple(args.image_size), workers=args.workers,
                   holdout_region=holdout_region, progress=progress,
                   geometry=None if args.geometry == "none" else args.geometry)


def features_folder(data: pathlib.Path, args) -> pathlib.Path:
    """DATA/features for the default encoder and geometry, DATA/features_<encoder>_<geometry> otherwise."""
    if (args.encoder, args.geometry) == (DEFAULT_ENCODER, DEFAULT_GEOMETRY):
        return data / "features"
    return data / f"features_{args.encoder}_{args.geometry}"


def _train_and_score(config_file, overrides, features, workdir, seeds, stamp, progress):
    """Seeds 0..seeds-1 of one features dataset; returns the metrics of each."""
    from jtrav.configs import apply_overrides, load_config
    from jtrav.evaluate import evaluate, seed_workdir
    from jtrav.train import train

    per = []
    for k in range(seeds):
        wd = seed_workdir(workdir, k)
        config = apply_overrides(load_config(config_file), [f"--config.data.dir={features}", *overrides,
                                                             *([f"--config.seed={k}"] if seeds > 1 else [])])
        stamp(f"3/4 train stage 1 + stage 2 (seed {config.seed}) -> {wd}")
        train(config, wd, progress=progress)
        stamp(f"4/4 evaluate seed {config.seed} on the test sols")
        per.append(evaluate(wd, features, out=wd, progress=progress, figures=k == 0, print_table=False))
    return per


def main(argv: list[str]) -> int:
    args, overrides = parser().parse_known_args(argv)
    data = pathlib.Path(args.data) if args.data else ROOT / "data" / args.preset
    workdir = pathlib.Path(args.workdir) if args.workdir else ROOT / "runs" / args.preset
    features = features_folder(data, args)
    progress = not args.no_progress
    t0 = time.time()

    def stamp(msg):
        print(f"[{time.time() - t0:6.1f} s] {msg}", flush=True)

    from jtrav.configs import apply_overrides, load_config

    if args.preset == "full" and not args.yes:
        raise UsageError("--preset full simulates the paper's 500-sol world (days of CPU, ~300 GB); "
                         "`launch.py simulate --preset full` prints the projection; add --yes to start")
    if args.seeds < 1:
        raise UsageError(f"--seeds {args.seeds}: --seeds must be >= 1")
    # fail on a bad config before the long steps (ConfigError, a UsageError: one line, exit 2)
    apply_overrides(load_config(args.config), [f"--config.data.dir={features}", *overrides])
    if args.seeds > 1:
        lo, hi = MINUTES_PER_SEED
        print(f"default: --seeds {args.seeds} trains {args.seeds} models, ~{lo}-{hi} min each on 2 CPU cores: "
              f"about {args.seeds * lo}-{args.seeds * hi} min after the world and features", flush=True)

    from jtrav import evaluate as je
    from jtrav.sim.run import simulate

    stamp(f"1/4 simulate the {args.preset!r} world -> {data}")
    sim = simulate(data, args.preset, args.seed, workers=args.workers, progress=progress)
    stamp(f"    {sim['simulated']} sols simulated, {sim['reused']} reused")
    from jtrav.sim.realism import format_split_counts

    print(format_split_counts(sim["split_counts"]), flush=True)
    if args.holdout_region is None:
        what = args.encoder + ("" if args.geometry == "none" else f" + {args.geometry} stereo geometry channels")
        stamp(f"2/4 features ({what}) -> {features}")
        _features(data, features, args, progress)
        per = _train_and_score(args.config, overrides, features, workdir, args.seeds, stamp, progress)
        stamp(f"done: {workdir / 'metrics.json'}, figures {workdir / 'hazard_overlays.png'}, "
              f"{workdir / 'roc_pr.png'}")
        print(je.format_table(per[0]))
        if args.seeds > 1:
            je.write_seeds(workdir, per)
        return 0
    from input_pipeline import m2020

    regions = sorted({s.region for s in m2020.open_dataset(data).sols if s.region})
    todo = regions if args.holdout_region == "all" else [args.holdout_region]
    bad = [r for r in todo if r not in regions]
    if bad:
        raise UsageError(f"--holdout-region {bad[0]!r}: the world's regions are {regions}")
    rows = []
    for region in todo:
        # the same world, split again: the sols do not depend on their split
        feats, wd = features.parent / f"{features.name}_holdout_{region}", workdir / f"holdout_{region}"
        stamp(f"2/4 features with region {region!r} as the test split -> {feats}")
        _features(data, feats, args, progress, holdout_region=region)
        per = _train_and_score(args.config, overrides, feats, wd, args.seeds, stamp, progress)
        if args.seeds > 1:
            je.write_seeds(wd, per, print_table=False)
        rows.append(je.holdout_row(region, per[0]))
    out = workdir / "metrics_holdout.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(je.json_safe(rows), indent=2) + "\n")
    stamp(f"done: {out}")
    print(je.format_holdout_table(rows))
    return 0
