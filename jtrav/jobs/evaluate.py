"""`python launch.py evaluate`: score a trained run on a features dataset (its own or another)."""

import argparse

from jtrav.errors import UsageError, existing_dir, existing_path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python launch.py evaluate",
        description="Scores every stored pixel of the test sols. The paper's protocol (unsafe = slip >= the "
                    "training split's 90th percentile, plus rock pixels; alarm threshold = max-F1 on the calib "
                    "sols): AUROC, AP, precision, recall, F1, max-F1; slip only (high- vs low-slip driven "
                    "pixels: AUROC, AP, Spearman over pixels and intervals); rocks vs driven ground in one "
                    "range band; quantile calibration. Each beside reference predictors (image row, range, "
                    "brightness, contrast, terrain-class lookup, interval ceiling) with 95% intervals over "
                    "test sols (docs/evaluation.md). Writes metrics.json, hazard_overlays.png and roc_pr.png, "
                    "and prints the table.")
    p.add_argument("--workdir", required=True, help="a finished training run (launch.py train)")
    p.add_argument("--data", default=None,
                   help="features dataset (launch.py features) made with the run's encoder, or a folder of "
                        "raw sols (M2020 format) whose features are then made with the run's encoder and "
                        "settings, cached in WORKDIR/eval_features/<name> (default: the run's own dataset)")
    p.add_argument("--seeds", type=int, default=None, metavar="N",
                   help="also score the runs of training seeds 1..N-1 (WORKDIR/seed_K; seed 0 is WORKDIR) and "
                        "write WORKDIR/metrics_seeds.json with the mean and std of every metric")
    p.add_argument("--out", default=None,
                   help="where metrics.json and figures go (default: the workdir for the run's own "
                        "data, else WORKDIR/eval_<data folder name>)")
    p.add_argument("--split", default=None, metavar="SPLIT",
                   help="score this split instead of the config's test split, e.g. calib for choices made on "
                        "calib numbers (its alarm threshold is then chosen on that same split; default: the "
                        "test split; output in WORKDIR/eval_SPLIT unless --out)")
    p.add_argument("--no-figures", action="store_true", help="metrics only")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    from jtrav.evaluate import evaluate, evaluate_seeds

    if args.split is not None and args.seeds is not None:
        raise UsageError("--split and --seeds: score one split of one run at a time")
    if args.seeds is not None and (args.seeds < 1 or args.out):
        raise UsageError(f"--seeds {args.seeds}: --seeds needs N >= 1 and no --out (each seed writes into its own run)")
    existing_dir("--workdir", args.workdir)
    if args.data is not None and args.data != "fake":
        existing_path("--data", args.data)
    if args.seeds:
        evaluate_seeds(args.workdir, args.seeds, args.data, progress=not args.no_progress,
                       figures=not args.no_figures)
    else:
        evaluate(args.workdir, args.data, out=args.out, progress=not args.no_progress,
                 figures=not args.no_figures, split=args.split)
    return 0
