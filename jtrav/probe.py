"""What the stored features carry: linear and small non-linear probes of slip and terrain class.

`python launch.py probe --data D` (jtrav/jobs/probe.py) asks of a features dataset whether its
frozen encoder tokens hold slip at all, before any decoder is trained on them. docs/evaluation.md
("What the features carry") explains the table; this docstring is the contract.

Reading (`read_split`). One unshuffled pass over a split with every stored track and dense row
(`input_pipeline.pipeline.make_loader`, row axes at their stored maxima, as jtrav/evaluate/predict.py
reads). The tokens at a pixel are `jtrav.models.decoder.sample_features(feats, uv, image_hw)` of
the stored tokens (float16 read as float32): bilinear on the patch grid, then L2-normalised,
exactly as the decoder samples its own feature map. Each split keeps a uniform random subsample of
at most `max_rows[split]` track pixels and as many dense pixels: every pixel of the pass draws a
key from a generator seeded by (seed, split), and the smallest keys stay (the same pixels on
every run). Every train track pixel's slip is kept for the cut.

The cut. Unsafe = slip >= the 90th percentile of the train split's track-pixel slip over every
stored pixel (np.quantile, as `jtrav.train.slip_quantile` computes run.json
`slip_unsafe_threshold`); calib and test never move it.

Targets (`TARGETS`): at track pixels, `track_unsafe` (slip >= the cut: AUROC, AP) and
`track_slip` (Spearman rho of the regression prediction against slip); at dense-truth pixels
(synthetic sols: every visible point with the noise-free slip the rover would feel there),
`dense_unsafe` (AUROC, AP at the same cut) and `dense_slip` (Spearman); at track pixels with a
truth class, `class` (the truth terrain class, `track_ref` column `truth_class`; accuracy,
balanced accuracy).

Inputs (`INPUT_SETS`): `features` (the sampled tokens); for reading them, `truth_class` (one-hot
of the truth class, one more column for "no truth class") and `truth_class+slope` (plus
`pixel_pitch_deg`, the rover's body pitch standing at the pixel's ground point heading from the
image position; NaN filled with the train median plus a missing-value column). Truth inputs are
track-only and are not probes of `class` (their input is the target). Every input set of a target
is scored on the same pixels.

Probes (`PROBES`, scikit-learn, inputs standardised on train): `linear` (logistic regression /
ridge), `mlp` (one hidden layer of 64, adam, at most 100 epochs, stopping when the training loss
stalls: early stopping on accuracy would stop at once on a 10% positive target) and `hgb`
(histogram gradient boosting, 100 rounds, early stopping on a slice of train). Each is fitted on train once per configuration of its small grid
(`GRIDS`), the configuration with the best calib score is kept (AUROC, Spearman, balanced
accuracy), and that one model is scored on test. Regression probes fit a standardised target.

`pixel_oracle`: the dataset's `pixel_slip` column (the noise-free vehicle-scale slip at the
pixel's ground point) used as the score itself, no fitting, on the track targets. A pixel without
a value gets the calib median (counted in `filled`).

Unavailable rows are kept with the reason, never an error: real data (no truth class, no dense
rows: class and dense targets and the truth inputs), datasets made before a `track_ref` column
existed (`truth_class+slope` and `pixel_oracle` need `pixel_pitch_deg` / `pixel_slip`), a target
with one class on train, calib or test.
"""

from __future__ import annotations

import json
import math
import pathlib
import time
import warnings

import numpy as np

from jtrav.errors import DataError
from jtrav.rundir import FeaturesDir
from input_pipeline import pipeline
from input_pipeline import records
from jtrav.metrics import spearman
from jtrav.models.decoder import sample_features

SPLITS = ("train", "calib", "test")
UNSAFE_QUANTILE = 0.9
INPUT_SETS = ("features", "truth_class", "truth_class+slope")
PROBES = ("linear", "mlp", "hgb")
ORACLE = "pixel_oracle"
TARGETS = {
    "track_unsafe": {"rows": "track", "kind": "binary", "metrics": ("auroc", "ap"),
                     "what": "track pixels: slip >= the cut"},
    "track_slip": {"rows": "track", "kind": "regression", "metrics": ("spearman",),
                   "what": "track pixels: slip (Spearman of the prediction)"},
    "dense_unsafe": {"rows": "dense", "kind": "binary", "metrics": ("auroc", "ap"),
                     "what": "dense-truth pixels: noise-free slip >= the cut"},
    "dense_slip": {"rows": "dense", "kind": "regression", "metrics": ("spearman",),
                   "what": "dense-truth pixels: noise-free slip (Spearman)"},
    "class": {"rows": "track", "kind": "multiclass", "metrics": ("accuracy", "balanced_accuracy"),
              "what": "track pixels with a truth class: the class"},
}
SELECT_BY = {"binary": "auroc", "regression": "spearman", "multiclass": "balanced_accuracy"}
GRIDS = {
    "linear": {"binary": [{"C": c} for c in (0.01, 0.1, 1.0)],
               "multiclass": [{"C": c} for c in (0.01, 0.1, 1.0)],
               "regression": [{"alpha": a} for a in (1.0, 100.0, 10000.0)]},
    "mlp": {k: [{"alpha": a} for a in (1e-4, 1e-2)] for k in ("binary", "multiclass", "regression")},
    "hgb": {"binary": [{"max_leaf_nodes": n} for n in (15, 63)], "regression": [{"max_leaf_nodes": n} for n in (15, 63)],
            "multiclass": [{"max_leaf_nodes": 15}]},  # one tree per class a round: one configuration
}
DEFAULT_MAX_ROWS = {"train": 20000, "calib": 10000, "test": 20000}
READ_SIZES = {"track": None, "seg": None, "neg": 1, "dense": None, "mask": 1}
REAL_DATA = "real data: no truth (no truth class, no dense rows)"


# ------------------------------------------------------------------------------------- reading
def _ref_columns(metadata: dict, n_cols: int, meta_file) -> list[str]:
    names = metadata.get("ref_columns")
    if names is None:  # older datasets: the columns of that time, by count
        names = list(records.REF_COLUMNS[:n_cols])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise DataError(f"{meta_file}: field ref_columns: expected a list of names, got {names!r}")
    if len(names) != n_cols:
        raise DataError(f"{meta_file}: field ref_columns names {len(names)} columns but track_ref has {n_cols}")
    return list(names)


def read_metadata(data_dir) -> dict:
    """metadata.json of a features dataset with its splits (`jtrav.rundir.FeaturesDir`); DataError
    naming the file and field when it is unusable."""
    feats = FeaturesDir(data_dir)
    feats.check_splits()          # the probe reads every split
    return feats.metadata


def encoder_name(meta: dict) -> str:
    enc = meta.get("encoder", "unknown")
    return str(enc.get("name", "unknown")) if isinstance(enc, dict) else str(enc)


class _Reservoir:
    """The `cap` rows with the smallest keys of everything added (a uniform subsample), in stream order."""

    def __init__(self, cap: int):
        self.cap, self.parts, self.n = int(cap), [], 0

    def add(self, key_N, cols: dict):
        order = np.arange(self.n, self.n + len(key_N))
        self.n += len(key_N)
        self.parts.append({"_key": key_N, "_order": order, **cols})
        if sum(len(p["_key"]) for p in self.parts) > 2 * self.cap:
            self.parts = [self._take()]

    def _take(self) -> dict:
        if not self.parts:
            return {}
        cat = {k: np.concatenate([p[k] for p in self.parts]) for k in self.parts[0]}
        if len(cat["_key"]) > self.cap:
            keep = np.argpartition(cat["_key"], self.cap - 1)[:self.cap]
            cat = {k: v[keep] for k, v in cat.items()}
        srt = np.argsort(cat["_order"], kind="stable")
        return {k: v[srt] for k, v in cat.items()}

    def result(self) -> dict:
        out = self._take()
        return {k: v for k, v in out.items() if not k.startswith("_")}


def _sampler():
    import jax
    import jax.numpy as jnp


    @jax.jit
    def sample(feats, uv, hw):
        return sample_features(feats.astype(jnp.float32), uv, hw)
    return sample


def parse_channels(spec: str | None, dim: int):
    """Token channels `--channels` names ("A:B" slices and single indices, comma-separated; None = all)."""
    if spec is None:
        return None
    out = []
    for part in spec.split(","):
        part = part.strip()
        try:
            if ":" in part:
                lo, hi = (int(v) if v.strip() else d for v, d in zip(part.split(":", 1), (0, dim)))
                if not 0 <= lo < hi <= dim:
                    raise ValueError(f"--channels {spec}: slice {part} is not within [0, {dim}] (the tokens have D = {dim})")
                out += list(range(lo, hi))
            else:
                out.append(int(part))
        except ValueError as e:
            if str(e).startswith("--channels"):
                raise
            raise ValueError(f"--channels {spec}: expected indices and A:B slices, comma-separated") from None
    if not out or any(not 0 <= c < dim for c in out) or len(set(out)) != len(out):
        raise ValueError(f"--channels {spec}: expected distinct channels in [0, {dim}) (the tokens have D = {dim})")
    return out


def read_split(data_dir, split: str, *, max_rows: int, seed: int = 0, batch_size: int = 8,
               progress: bool = True, num_threads: int = 2, channels=None) -> dict:
    """Sampled tokens and targets of a uniform subsample of a split's track and dense pixels.

    `channels`: token channels kept before sampling (None: all), so the L2 norm is over those.

    Returns {"track": {feats N x D, slip, ref N x C, sol, uv}, "dense": {feats, slip, sol, uv},
    "stored": {"track": n, "dense": n}, "examples", "sols", "all_slip" (every track pixel's slip)}."""
    from tqdm.auto import tqdm


    loader = pipeline.make_loader(data_dir, split, batch_size=batch_size, seed=0, num_epochs=1, shuffle=False,
                                  shard_index=0, shard_count=1, max_sizes=dict(READ_SIZES),
                                  num_threads=num_threads, prefetch=2)
    sample = _sampler()
    rng = np.random.default_rng((int(seed), SPLITS.index(split) if split in SPLITS else 99))
    res = {"track": _Reservoir(max_rows), "dense": _Reservoir(max_rows)}
    all_slip, sols, n_examples = [], set(), 0
    has_ref = "track_ref" in loader.features
    n_cols = int(loader.features["track_ref"].shape[1]) if has_ref else 0
    for batch in tqdm(loader, total=len(loader), desc=f"probe: read {split}", disable=not progress, leave=False):
        ex = batch["example_mask"]
        n_examples += int(ex.sum())
        sols.update(int(s) for s in batch["sol_index"][ex])
        for kind in ("track", "dense"):
            m = batch[f"{kind}_mask"] & ex[:, None]
            n = int(m.sum())
            if kind == "track":
                all_slip.append(batch["track_slip"][m].astype(np.float64))
            if n == 0:
                continue
            key = rng.random(n)
            feats = batch["feats"] if channels is None else batch["feats"][..., channels]
            f = np.asarray(sample(feats, batch[f"{kind}_uv"], batch["image_hw"]))[m]
            cols = {"feats": f, "slip": batch[f"{kind}_slip"][m].astype(np.float64),
                    "sol": batch["sol_index"][np.nonzero(m)[0]].astype(np.int64),
                    "uv": batch[f"{kind}_uv"][m].astype(np.float32)}
            if kind == "track":
                cols["ref"] = (batch["track_ref"][m].astype(np.float64) if has_ref
                               else np.zeros((n, 0)))
            res[kind].add(key, cols)
    out = {"stored": {k: r.n for k, r in res.items()}, "examples": n_examples, "sols": len(sols),
           "all_slip": np.concatenate(all_slip) if all_slip else np.zeros(0), "ref_cols": n_cols,
           "dim": int(loader.dim) if channels is None else len(channels)}
    for kind, r in res.items():
        rows = r.result()
        if not rows:
            rows = {"feats": np.zeros((0, out["dim"]), np.float32), "slip": np.zeros(0), "sol": np.zeros(0, np.int64),
                    "uv": np.zeros((0, 2), np.float32)}
            if kind == "track":
                rows["ref"] = np.zeros((0, n_cols))
        out[kind] = rows
    return out


# ------------------------------------------------------------------------------------- probing
def _estimator(probe: str, kind: str, params: dict, seed: int):
    from sklearn.compose import TransformedTargetRegressor
    from sklearn.ensemble import HistGradientBoostingClassifier, HistGradientBoostingRegressor
    from sklearn.linear_model import LogisticRegression, Ridge
    from sklearn.neural_network import MLPClassifier, MLPRegressor
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    reg = kind == "regression"
    if probe == "linear":
        est = Ridge(**params) if reg else LogisticRegression(max_iter=1000, **params)
    elif probe == "mlp":
        est = (MLPRegressor if reg else MLPClassifier)(hidden_layer_sizes=(64,), max_iter=100, random_state=seed,
                                                        **params)
    elif probe == "hgb":
        est = (HistGradientBoostingRegressor if reg else HistGradientBoostingClassifier)(
            learning_rate=0.1, max_iter=100, early_stopping=True, random_state=seed, **params)
    else:
        raise ValueError(f"unknown probe {probe!r} (known: {PROBES})")
    if reg:
        est = TransformedTargetRegressor(regressor=est, transformer=StandardScaler())
    return make_pipeline(StandardScaler(), est)


def _score(model, kind, X):
    if kind == "binary":
        return model.predict_proba(X)[:, 1]
    return model.predict(X)


def metrics_of(kind: str, y, s) -> dict:
    """The target's metrics of scores / predictions `s` against truth `y` (NaN where undefined)."""
    from sklearn.metrics import accuracy_score, average_precision_score, balanced_accuracy_score, roc_auc_score


    y, s = np.asarray(y), np.asarray(s)
    if kind == "binary":
        if len(np.unique(y)) < 2:
            return {"auroc": math.nan, "ap": math.nan}
        return {"auroc": float(roc_auc_score(y, s)), "ap": float(average_precision_score(y, s))}
    if kind == "regression":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return {"spearman": spearman(s, y)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {"accuracy": float(accuracy_score(y, s)), "balanced_accuracy": float(balanced_accuracy_score(y, s))}


def fit_probe(probe: str, kind: str, X: dict, y: dict, *, seed: int = 0, grid=None, threads: int | None = 1) -> dict:
    """Fit every configuration on train, keep the best on calib, score it on test.

    `threads`: OpenMP / BLAS threads of a fit (1 by default: on a shared machine boosting's
    OpenMP threads spin against other processes and run several times slower than one thread)."""
    from threadpoolctl import threadpool_limits

    grid = GRIDS[probe][kind] if grid is None else grid
    sel = SELECT_BY[kind]
    tried, best = [], None
    for params in grid:
        t0 = time.time()
        model = _estimator(probe, kind, params, seed)
        with warnings.catch_warnings(), threadpool_limits(threads):
            warnings.simplefilter("ignore")  # convergence warnings of the small grids
            model.fit(X["train"], y["train"])
        cal = metrics_of(kind, y["calib"], _score(model, kind, X["calib"]))
        tried.append({"params": params, "calib": cal, "seconds": round(time.time() - t0, 2)})
        v = cal[sel]
        if best is None or (np.isfinite(v) and (not np.isfinite(best[0]) or v > best[0])):
            best = (v, params, model, cal)
    _, params, model, cal = best
    return {"chosen": params, "selected_by": f"calib {sel}", "calib": cal,
            "test": metrics_of(kind, y["test"], _score(model, kind, X["test"])), "grid": tried}


def _onehot(c_N, n_classes):
    c = np.asarray(c_N).round().astype(np.int64)
    out = np.zeros((len(c), n_classes + 1))
    ok = (c >= 0) & (c < n_classes)
    out[np.nonzero(ok)[0], c[ok]] = 1.0
    out[~ok, n_classes] = 1.0  # no truth class at this pixel
    return out


def _col(names, name):
    return names.index(name) if name in names else None


def build_inputs(data: dict, ref_names: list[str]) -> tuple[dict, dict]:
    """({input set: {split: X} | None}, {input set: reason when unavailable}) over the track rows."""
    inputs = {"features": {s: data[s]["track"]["feats"] for s in SPLITS}}
    missing = {}
    ic, ip = _col(ref_names, "truth_class"), _col(ref_names, "pixel_pitch_deg")
    if ic is None:
        missing["truth_class"] = missing["truth_class+slope"] = (
            f"the dataset's track_ref has no truth_class column (columns: {', '.join(ref_names) or 'none'})")
    elif not np.any(data["train"]["track"]["ref"][:, ic] >= 0):
        missing["truth_class"] = missing["truth_class+slope"] = REAL_DATA
    else:
        k = int(max(np.nanmax(data[s]["track"]["ref"][:, ic], initial=-1) for s in SPLITS)) + 1
        inputs["truth_class"] = {s: _onehot(data[s]["track"]["ref"][:, ic], k) for s in SPLITS}
        if ip is None:
            missing["truth_class+slope"] = (
                f"the dataset has {len(ref_names)} track_ref columns ({', '.join(ref_names)}): made before "
                "pixel_pitch_deg existed; remake the features")
        else:
            pitch = {s: data[s]["track"]["ref"][:, ip] for s in SPLITS}
            if not np.any(np.isfinite(pitch["train"])):
                missing["truth_class+slope"] = "no train pixel has a pixel_pitch_deg value"
            else:
                med = float(np.nanmedian(pitch["train"]))
                inputs["truth_class+slope"] = {
                    s: np.column_stack([inputs["truth_class"][s], np.where(np.isfinite(p), p, med),
                                        (~np.isfinite(p)).astype(np.float64)]) for s, p in pitch.items()}
    for name in INPUT_SETS:
        if name in missing:
            inputs[name] = None
    return inputs, missing


def targets_of(data: dict, cut: float, ref_names: list[str]) -> tuple[dict, dict]:
    """({target: {split: (rows bool over that row kind, y)}}, {target: reason when unavailable})."""
    out, missing = {}, {}
    for s in SPLITS:
        tr, de = data[s]["track"], data[s]["dense"]
        out.setdefault("track_unsafe", {})[s] = (np.ones(len(tr["slip"]), bool), (tr["slip"] >= cut).astype(int))
        out.setdefault("track_slip", {})[s] = (np.ones(len(tr["slip"]), bool), tr["slip"])
        out.setdefault("dense_unsafe", {})[s] = (np.ones(len(de["slip"]), bool), (de["slip"] >= cut).astype(int))
        out.setdefault("dense_slip", {})[s] = (np.ones(len(de["slip"]), bool), de["slip"])
    ic = _col(ref_names, "truth_class")
    if ic is None:
        missing["class"] = f"the dataset's track_ref has no truth_class column (columns: {', '.join(ref_names) or 'none'})"
    else:
        out["class"] = {}
        for s in SPLITS:
            c = data[s]["track"]["ref"][:, ic]
            rows = np.isfinite(c) & (c >= 0)
            out["class"][s] = (rows, c[rows].round().astype(int))
        if not out["class"]["train"][0].any():
            missing["class"] = REAL_DATA
    if not any(len(data[s]["dense"]["slip"]) for s in SPLITS):
        missing["dense_unsafe"] = missing["dense_slip"] = REAL_DATA
    for t, spec in TARGETS.items():
        if t in missing:
            continue
        for s in SPLITS:
            rows, y = out[t][s]
            if len(y) == 0:
                missing[t] = f"no {spec['rows']} pixel with this target in the {s} split"
                break
            if spec["kind"] != "regression" and len(np.unique(y)) < 2:
                missing[t] = f"one class only in the {s} split ({int(np.unique(y)[0])}: {len(y)} px)"
                break
    for t in missing:
        out.pop(t, None)
    return out, missing


def _oracle(data, targets, ref_names):
    ix = _col(ref_names, "pixel_slip")
    rows = []
    for t in TARGETS:
        row = {"input": ORACLE, "probe": "-", "target": t, "available": False, "reason": None}
        if TARGETS[t]["rows"] != "track" or TARGETS[t]["kind"] == "multiclass":
            row["reason"] = "the pixel oracle is a slip score at track pixels"
        elif t not in targets:
            row["reason"] = "target unavailable"
        elif ix is None:
            row["reason"] = (f"the dataset has {len(ref_names)} track_ref columns ({', '.join(ref_names)}): made "
                             "before pixel_slip existed; remake the features")
        else:
            col = {s: data[s]["track"]["ref"][:, ix] for s in SPLITS}
            if not np.any(np.isfinite(col["calib"])):
                row["reason"] = "no calib pixel has a pixel_slip value (real data)"
            else:
                med = float(np.nanmedian(col["calib"]))
                kind = TARGETS[t]["kind"]
                row.update(available=True, filled={s: int((~np.isfinite(c)).sum()) for s, c in col.items()},
                           n={s: int(len(col[s])) for s in SPLITS},
                           calib=metrics_of(kind, targets[t]["calib"][1], np.where(np.isfinite(col["calib"]), col["calib"], med)),
                           test=metrics_of(kind, targets[t]["test"][1], np.where(np.isfinite(col["test"]), col["test"], med)))
        rows.append(row)
    return rows


def run_probes(data: dict, *, cut: float, ref_names: list[str], seed: int = 0, probes=PROBES,
               input_sets=INPUT_SETS, progress: bool = True, grids=None) -> dict:
    """Every (input set, probe, target) row. `data[split]` as `read_split` returns (track rows with
    `feats`, `slip`, `ref`; dense rows with `feats`, `slip`)."""
    from tqdm.auto import tqdm

    inputs, in_missing = build_inputs(data, ref_names)
    targets, t_missing = targets_of(data, cut, ref_names)
    jobs = [(i, p, t) for i in input_sets for p in probes for t in TARGETS]
    results = []
    for inp, probe, t in tqdm(jobs, desc="probe: fit", disable=not progress, leave=False):
        spec = TARGETS[t]
        row = {"input": inp, "probe": probe, "target": t, "available": False, "reason": None}
        if t in t_missing:
            row["reason"] = t_missing[t]
        elif inp != "features" and spec["rows"] == "dense":
            row["reason"] = "dense rows carry no truth class or slope"
        elif inp != "features" and t == "class":
            row["reason"] = "the input is the target"
        elif inputs.get(inp) is None:
            row["reason"] = in_missing.get(inp, "unavailable")
        else:
            if spec["rows"] == "dense":
                X = {s: data[s]["dense"]["feats"] for s in SPLITS}
            else:
                X = {s: inputs[inp][s][targets[t][s][0]] for s in SPLITS}
            y = {s: targets[t][s][1] for s in SPLITS}
            t0 = time.time()
            fit = fit_probe(probe, spec["kind"], X, y, seed=seed, grid=(grids or {}).get(probe, {}).get(spec["kind"]))
            row.update(available=True, n={s: int(len(y[s])) for s in SPLITS}, dim=int(X["train"].shape[1]),
                       seconds=round(time.time() - t0, 2), **fit)
            if spec["kind"] == "binary":
                row["positives"] = {s: int(np.sum(y[s])) for s in SPLITS}
        results.append(row)
    results += _oracle(data, targets, ref_names)
    return {"results": results, "inputs": {i: {"available": i not in in_missing, "reason": in_missing.get(i)}
                                           for i in INPUT_SETS},
            "targets": {t: {**{k: (list(v) if isinstance(v, tuple) else v) for k, v in spec.items()},
                            "available": t not in t_missing, "reason": t_missing.get(t)}
                        for t, spec in TARGETS.items()}}


# ------------------------------------------------------------------------------------- the job
def slip_cut(all_train_slip) -> float:
    s = np.asarray(all_train_slip, np.float64)
    if s.size == 0:
        raise ValueError("the train split has no track pixels")
    return float(np.quantile(s, UNSAFE_QUANTILE))


def probe(data_dir, *, out=None, max_rows=None, seed: int = 0, probes=PROBES, progress: bool = True,
          batch_size: int = 8, channels=None) -> dict:
    """Read the three splits of a features dataset, run every probe, write probe.json, return it."""
    t_start = time.time()
    data_dir = pathlib.Path(data_dir)
    meta = read_metadata(data_dir)
    max_rows = {**DEFAULT_MAX_ROWS, **(max_rows or {})}
    for s in SPLITS:
        if not meta["splits"].get(s):
            raise DataError(f"{data_dir / 'metadata.json'}: field splits: the {s!r} split has no sols "
                            f"(the probes fit on train, choose on calib, score on test)")
    data = {}
    for s in SPLITS:
        data[s] = read_split(data_dir, s, max_rows=max_rows[s], seed=seed, batch_size=batch_size, progress=progress,
                             channels=channels)
    n_cols = data["train"]["ref_cols"]
    ref_names = _ref_columns(meta, n_cols, data_dir / "metadata.json") if n_cols else []
    cut = slip_cut(data["train"]["all_slip"])
    res = run_probes(data, cut=cut, ref_names=ref_names, seed=seed, probes=probes, progress=progress)
    synthetic = bool(res["targets"]["class"]["available"] or res["targets"]["dense_slip"]["available"])
    doc = {
        "data": str(data_dir), "encoder": encoder_name(meta), "encoder_metadata": meta.get("encoder"),
        "grid": meta.get("grid"), "dim": data["train"]["dim"], "ref_columns": ref_names,
        "channels": None if channels is None else list(channels),
        "synthetic": synthetic, "note": None if synthetic else REAL_DATA + ": class and dense targets and the truth inputs are unavailable",
        "slip_cut": cut, "slip_cut_rule": f"{UNSAFE_QUANTILE:g} quantile of every stored train track pixel's slip",
        "slip_cut_pixels": int(data["train"]["all_slip"].size),
        "seed": int(seed), "max_rows": max_rows, "probes": list(probes), "grids": GRIDS, "input_sets": list(INPUT_SETS),
        "sizes": {s: {"examples": data[s]["examples"], "sols": data[s]["sols"],
                      "track": {"stored": data[s]["stored"]["track"], "used": int(len(data[s]["track"]["slip"]))},
                      "dense": {"stored": data[s]["stored"]["dense"], "used": int(len(data[s]["dense"]["slip"]))}}
                  for s in SPLITS},
        **res,
    }
    doc["seconds"] = round(time.time() - t_start, 1)
    out = data_dir / "probe.json" if out is None else pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(_json_safe(doc), indent=2, sort_keys=True) + "\n")
    tmp.replace(out)
    doc["out"] = str(out)
    return doc


def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return None if not np.isfinite(obj) else float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _f(v, nd=3):
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{nd}f}"


def format_table(doc: dict) -> str:
    """The printed table: one line per (input set, probe), the test metrics of every target."""
    cols = [(t, m) for t, spec in TARGETS.items() for m in spec["metrics"]]
    short = {"track_unsafe": "track>=cut", "track_slip": "track slip", "dense_unsafe": "dense>=cut",
             "dense_slip": "dense slip", "class": "class"}
    mshort = {"auroc": "AUROC", "ap": "AP", "spearman": "rho", "accuracy": "acc", "balanced_accuracy": "bal.acc"}
    sz = doc["sizes"]
    ch = "" if doc.get("channels") is None else f" of channels {doc.get('channels_spec') or doc['channels']}"
    lines = [f"probes of {doc['data']} (encoder {doc['encoder']}, D {doc['dim']}{ch}): fit on train, "
             f"hyper-parameters on calib, scores on test; seed {doc['seed']}",
             f"unsafe: slip >= {doc['slip_cut']:.4f} (train p{UNSAFE_QUANTILE * 100:g} over "
             f"{doc['slip_cut_pixels']} track px)"]
    for s in SPLITS:
        lines.append(f"  {s:5s}: {sz[s]['sols']} sols, {sz[s]['examples']} examples; track px "
                     f"{sz[s]['track']['used']} of {sz[s]['track']['stored']}, dense px "
                     f"{sz[s]['dense']['used']} of {sz[s]['dense']['stored']}")
    for t, spec in doc["targets"].items():
        n = next((r["n"] for r in doc["results"] if r["target"] == t and r["available"]), None)
        pos = next((r.get("positives") for r in doc["results"] if r["target"] == t and r.get("positives")), None)
        desc = f"  {t:12s} {spec['what']}"
        if n:
            desc += f"; n train/calib/test {n['train']}/{n['calib']}/{n['test']}"
        if pos:
            desc += f", unsafe {pos['train']}/{pos['calib']}/{pos['test']}"
        if not spec["available"]:
            desc += f"; unavailable: {spec['reason']}"
        lines.append(desc)
    if doc.get("note"):
        lines.append(f"note: {doc['note']}")
    head = f"  {'input':18s} {'probe':6s} " + " ".join(f"{short[t] + ' ' + mshort[m]:>17s}" for t, m in cols)
    lines += ["test scores:", head]
    by = {(r["input"], r["probe"], r["target"]): r for r in doc["results"]}
    reasons = {}
    for inp, probe in [(i, p) for i in doc["input_sets"] for p in doc["probes"]] + [(ORACLE, "-")]:
        cells = []
        for t, m in cols:
            r = by.get((inp, probe, t))
            if r is None or not r["available"]:
                cells.append("n/a")
                if r is not None and r.get("reason") and doc["targets"][t]["available"]:
                    reasons.setdefault(r["reason"], set()).add(f"{inp}/{t}")
            else:
                cells.append(_f(r["test"].get(m)))
        lines.append(f"  {inp:18s} {probe:6s} " + " ".join(f"{c:>17s}" for c in cells))
    for reason, where in reasons.items():
        lines.append(f"  n/a ({', '.join(sorted(where))}): {reason}")
    undefined = sorted({f"{r['input']}/{r['probe']}/{r['target']}" for r in doc["results"] if r["available"]
                        and any(not (isinstance(v, float) and np.isfinite(v)) for v in r["test"].values())})
    if undefined:
        lines.append(f"  n/a ({', '.join(undefined)}): the metric is undefined on test (a constant prediction, "
                     "or one class only)")
    return "\n".join(lines)

