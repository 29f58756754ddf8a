"""Score a trained run on a features dataset: hazard detection, slip ranking, quantile calibration,
each beside reference predictors and with 95% intervals over test sols. docs/evaluation.md explains
every number; this docstring is the contract.

Pixels. Every stored track ("driven") and rock-negative pixel of the test and calib sols is scored:
the loader reads each row axis at the largest stored size (`max_sizes` None), so no per-image cap
decides which pixels count (metrics.json `uncapped`). The model's hazard score is
traversability(q) = max(q90 - q10, q50).

Label sets (one block of rows each):
- `protocol` (the paper's row): unsafe = driven pixels with slip >= the *training split's* 90th
  percentile (fixed at training time, run.json `slip_unsafe_threshold`) plus every rock pixel;
  safe = the other driven pixels. AUROC, AP, precision / recall / F1 at the alarm threshold (the
  max-F1 threshold on the calib sols, never the test ones), max-F1.
- `slip`: driven pixels only, slip >= the cut against below it: AUROC, AP, and Spearman rho of
  q50 (the model) or the score (references) against slip, over pixels and over intervals (one
  value per interval: the mean score of its pixels against its slip; an interval is a segment of
  one example, i.e. one view of it).
- `rock_band`: rock pixels against driven pixels whose stereo range lies in the same band
  (config `eval.rock_band_m`, fixed before any run), so that image row or range cannot decide it.

Predictors: the model and `jtrav.references` (image row, range, brightness, contrast, the
per-terrain-class training-slip lookup, the noise-free slip at the pixel's own ground point =
pixel oracle, the noise-free interval slip = ceiling), scored on the
same pixels; a reference's direction and alarm threshold are chosen on the calib sols like the
model's. `paired` holds model minus the best trivial reference (highest test AUROC of row, range,
brightness, contrast) and model minus each truth reference (terrain lookup, pixel oracle, ceiling),
per set, on the same pixels and resamples.

Uncertainty: `jtrav.metrics.SolBootstrap` resamples the test sols with replacement (the pixels
keep their sol; seeded); every metric gets the 95% percentile interval (`ci_<metric>`).
Evaluation runs on one device (a forward pass over a few thousand images at most).
"""

import json
import pathlib
import warnings

import ml_collections
import numpy as np

from jtrav import metrics as jm
from jtrav import references as jr
from jtrav.data import Source, dump_json
from jtrav.errors import DataError, MissingFileError, UsageError
from jtrav.evaluate.predict import ROWS, eval_loader, predict_split
from jtrav.evaluate.scoring import (DEFAULT_EVAL, PROTOCOL_METRICS, RANK_METRICS, SETS, compute_metrics, evaluation_tables,
                                    hazard_labels, label_sets, pixel_table, protocol_scores)
from jtrav.evaluate.report import (format_holdout_table, format_seeds_table, format_table, holdout_row, json_safe,
                                   seed_stat, summarize_seeds, write_seeds)
from jtrav.rundir import FeaturesDir, Run
from input_pipeline import m2020
from input_pipeline import records, shard_reader
from jtrav import train as jtrain

__all__ = ["DEFAULT_EVAL", "PROTOCOL_METRICS", "RANK_METRICS", "ROWS", "SETS", "compute_metrics", "eval_loader",
           "eval_source", "evaluate", "evaluate_seeds", "evaluation_tables", "features_for_raw", "format_holdout_table",
           "format_seeds_table", "format_table", "hazard_labels", "holdout_row", "is_raw_dataset", "json_safe",
           "label_sets", "pixel_table", "predict_split", "protocol_scores", "seed_stat", "seed_workdir",
           "summarize_seeds", "train_class_table", "write_seeds"]


def seed_workdir(workdir, seed: int) -> pathlib.Path:
    """Seed 0 is the workdir itself (the one-seed run); seed k >= 1 lives in workdir/seed_k."""
    workdir = pathlib.Path(workdir)
    return workdir if seed == 0 else workdir / f"seed_{seed}"


def evaluate_seeds(workdir, seeds: int, data_dir=None, *, progress=True, figures=True, print_table=True) -> dict:
    """Evaluate seed_workdir(workdir, k) for k < seeds; writes workdir/metrics_seeds.json
    (metrics_seeds_<data folder name>.json for another dataset)."""
    name = "metrics_seeds.json" if data_dir is None else f"metrics_seeds_{pathlib.Path(str(data_dir)).name}.json"
    if data_dir is not None and data_dir != "fake" and is_raw_dataset(data_dir):
        # the seeds share their features settings: encode the raw sols once, under seed 0's run
        data_dir = features_for_raw(workdir, Run(workdir).info, data_dir, progress=progress)
    per = []
    for k in range(int(seeds)):
        wd = seed_workdir(workdir, k)
        per.append(evaluate(wd, data_dir, progress=progress, figures=figures and k == 0, print_table=False))
    return write_seeds(workdir, per, print_table=print_table, name=name)


def _eval_config(config) -> dict:
    e = config.eval.to_dict() if hasattr(config.eval, "to_dict") else dict(config.eval)
    return {**DEFAULT_EVAL, **{k: e[k] for k in DEFAULT_EVAL if k in e}}


def eval_source(config, run, data_dir):
    dcfg = ml_collections.ConfigDict(config.data.to_dict())
    dcfg.batch_size = int(config.eval.batch_size)
    if "max_sizes" in config.eval:
        dcfg.max_sizes = config.eval.max_sizes.to_dict()
    if data_dir is None:
        data_dir = run["data_dir"]
    if data_dir == "fake":
        dcfg.source = "fake"
    else:
        dcfg.source, dcfg.dir = "tfds", str(data_dir)
    source = Source(dcfg)
    if source.encoder != run["encoder"] or int(source.dim) != int(run["dim"]):
        raise UsageError(f"{data_dir}: features made with encoder {source.encoder!r} (D={source.dim}), "
                         f"but the run in question was trained on {run['encoder']!r} (D={run['dim']}); "
                         f"make features with the run's encoder (`launch.py features --encoder ...`)")
    return source


def train_class_table(source, split) -> dict | None:
    """Mean training slip per truth class over the stored track pixels of `split` (no features read)."""
    if source.kind == "fake":
        return None

    try:
        _, info = records.open_split(source.dir, split)
    except ValueError:
        return None
    if "track_ref" not in info.features:
        return None
    paths, _ = records.shard_paths(source.dir, info, split)
    cls, slip = [], []
    for p, n in zip(paths, info.splits[split].shard_lengths):
        reader = shard_reader.ShardReader(p, n, info.features)
        for i in range(n):
            ex = reader.small(i)
            cls.append(ex["track_ref"][:, 3])
            slip.append(ex["track_slip"])
        reader.close()
    if not cls:
        return None
    return jr.class_slip_table(np.concatenate(cls), np.concatenate(slip)) or None


def _class_names(source) -> list | None:
    """Terrain class names of the raw sols the features came from (synthetic truth), if found."""
    try:
        for sol in m2020.open_dataset(FeaturesDir(str(source.dir)).raw_sols()).sols:
            if sol.truth is not None:
                return list(sol.truth.class_names) or None
    except Exception:  # names are cosmetic: indices serve when the sols are not at hand
        return None
    return None


def is_raw_dataset(path) -> bool:
    p = pathlib.Path(str(path))
    return (p / "manifest.json").is_file() and not (p / "dataset_info.json").is_file()


def features_for_raw(workdir, run, data_dir, *, progress=True) -> pathlib.Path:
    """Features of a folder of raw sols made with the run's own encoder, image size and label settings,
    cached under workdir/eval_features/<folder name> (the sols' folder may be read-only)."""
    from input_pipeline.features import build_features

    feats = FeaturesDir(run["data_dir"])
    if not feats.exists():
        raise MissingFileError(f"{feats.metadata_file}: the run's own features are gone, so their encoder settings "
                               "are unknown; make features of the new sols with `launch.py features`")
    settings = dict(feats.metadata.get("settings") or {})
    if not settings.get("encoder"):
        raise DataError(f"{feats.metadata_file}: field 'settings.encoder' is missing")
    out = pathlib.Path(workdir) / "eval_features" / pathlib.Path(str(data_dir)).resolve().name
    kw = {k: settings.pop(k) for k in ("encoder", "weights", "image_size", "split_seed", "seed") if k in settings}
    if kw.get("image_size") is not None:
        kw["image_size"] = tuple(kw["image_size"])
    build_features(data_dir, out, progress=progress, **kw, **settings)
    return out


def evaluate(workdir, data_dir=None, *, out=None, progress=True, figures=True, print_table=True,
             split=None) -> dict:
    """Evaluate the run in `workdir` on `data_dir` (default: its own dataset; a features dataset, or
    a folder of raw sols whose features are then made with the run's encoder); writes metrics.json
    (and figures) into `out` (default: the workdir for its own data, else workdir/eval_<name>)."""
    workdir = pathlib.Path(workdir)
    model, run, config = jtrain.load_model(workdir)
    name = None if data_dir is None else pathlib.Path(str(data_dir)).name
    if data_dir is not None and data_dir != "fake" and is_raw_dataset(data_dir):
        data_dir = features_for_raw(workdir, run, data_dir, progress=progress)
    source = eval_source(config, run, data_dir)
    own = data_dir is None or pathlib.Path(str(data_dir)).resolve() == pathlib.Path(run["data_dir"]).resolve()
    test_split, calib_split = split or config.data.test_split, config.data.calib_split
    if split and split != config.data.test_split:   # another split scored: never over the run's own metrics
        out = pathlib.Path(out) if out else workdir / (f"eval_{split}" if own else f"eval_{name}_{split}")
    else:
        out = pathlib.Path(out) if out else workdir if own else workdir / f"eval_{name}"
    out.mkdir(parents=True, exist_ok=True)
    splits = source.metadata.get("splits") or {}
    has = lambda s: source.kind == "fake" or bool(splits.get(s))
    if not has(test_split):
        raise UsageError(f"{source.dir}: no sols in split {test_split!r} to evaluate on")
    ecfg = _eval_config(config)
    caps = config.eval.max_sizes.to_dict() if "max_sizes" in config.eval else None
    n_fig = int(config.eval.num_figures) if figures else 0
    prior_file = workdir / "metrics.json"
    prior = json.loads(prior_file.read_text()) if prior_file.is_file() and test_split == config.data.test_split else None
    # the class lookup is the run's own training split, whatever dataset is scored
    run_source = source if own else eval_source(config, run, None) if pathlib.Path(run["data_dir"]).is_dir() else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", jm.DegenerateMetricWarning)
        kw = dict(progress=progress, uncapped=bool(ecfg["uncapped"]), max_sizes=caps)
        test = predict_split(model, source, test_split, keep_examples=n_fig, **kw)
        calib = predict_split(model, source, calib_split, **kw) if has(calib_split) else None
        m = compute_metrics(test, calib, slip_threshold=float(run["slip_unsafe_threshold"]),
                            fallback_threshold=(prior or {}).get("threshold"), ecfg=ecfg, prior=prior,
                            class_table=train_class_table(run_source, run["train_split"]) if run_source else None,
                            class_names=_class_names(source))
    m.update(encoder=source.encoder, data_dir=str(source.dir), split=test_split, workdir=str(workdir),
             seed=int(config.seed))
    m = json_safe(m)
    dump_json(out / "metrics.json", m)
    if n_fig:
        from jtrav import figures as jf

        curves = protocol_scores(test, m)
        jf.roc_pr(out / "roc_pr.png", curves, title=f"{source.encoder}, protocol labels, test sols")
        row = next((r for r in m.get("rows", []) if r["set"] == "protocol" and r["predictor"] == "row"), None)
        jf.hazard_overlays(out / "hazard_overlays.png", model, test.get("examples", []), source,
                           width=int(config.eval.hazard_width), slip_threshold=float(run["slip_unsafe_threshold"]),
                           alarm_threshold=float(m["threshold"]), row_prior=row,
                           model_auroc=m.get("auroc"))
    if print_table:
        print(format_table(m))
    return m
