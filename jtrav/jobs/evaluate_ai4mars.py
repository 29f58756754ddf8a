"""`python launch.py evaluate-ai4mars`: a trained run's hazard against AI4Mars terrain labels."""

import argparse

from jtrav.errors import UsageError, existing_dir


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python launch.py evaluate-ai4mars",
        description="Reads an AI4Mars download as distributed (MISSION/images/edr, mxy, rng-30m; "
                    "MISSION/labels/train or labels/test/masked-gold-minK-100agree; release 0.6: the same "
                    "under MISSION/ncam/; it says which), resamples each image to "
                    "the run's trained angular resolution, runs the run's model on it and scores its hazard "
                    "on labelled, non-rover pixels within 30 m: AUROC and AP of sand + big rock vs soil + "
                    "bedrock, of sand and of big rock alone, mean hazard per class, each with 95% intervals "
                    "over images, beside the image row, brightness and local contrast. Writes metrics.json and "
                    "ai4mars_examples.png (docs/real_images.md). Crowd labels are terrain classes, not slip.")
    p.add_argument("--workdir", required=True, help="a finished training run (launch.py train)")
    p.add_argument("--data", required=True, help="the AI4Mars folder, e.g. ai4mars-dataset-merged-0.6 (or 0.1)")
    p.add_argument("--mission", default="msl", help="the mission folder to read (default msl; only msl is read)")
    p.add_argument("--labels", default="test-min3", choices=("test-min1", "test-min2", "test-min3", "train"),
                   help="label set: expert-checked test labels at 1/2/3 agreeing experts, or the crowd "
                        "training labels (default test-min3)")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="the first N labelled images only")
    p.add_argument("--max-pixels", type=int, default=5000, metavar="N",
                   help="scored pixels kept per image, a seeded sample (default 5000; 0: all)")
    p.add_argument("--n-boot", type=int, default=1000, help="bootstrap resamples of the images (default 1000)")
    p.add_argument("--weights", default=None, help="DINOv2 weights, when the run's recorded path has moved")
    p.add_argument("--out", default=None, help="output folder (default WORKDIR/eval_ai4mars_MISSION_LABELS)")
    p.add_argument("--no-figures", action="store_true", help="metrics only")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    existing_dir("--workdir", args.workdir)
    if args.limit is not None and args.limit < 1:
        raise UsageError(f"--limit {args.limit}: expected a positive number of images")
    if args.max_pixels < 0 or args.n_boot < 1:
        raise UsageError("--max-pixels must be >= 0 and --n-boot >= 1")
    from jtrav.realdata import geometry
    from jtrav.realdata.ai4mars import evaluate_ai4mars

    try:
        geometry.nominal(args.mission)
    except ValueError as e:
        raise UsageError(f"--mission {args.mission}: {e}") from None
    from jtrav.inference import Predictor

    predictor = Predictor.from_workdir(args.workdir, weights=args.weights)
    evaluate_ai4mars(args.workdir, args.data, predictor, mission=args.mission, labels=args.labels, limit=args.limit,
                     out=args.out, max_pixels_per_image=args.max_pixels or None, n_boot=args.n_boot,
                     num_figures=0 if args.no_figures else 4, progress=not args.no_progress)
    return 0
