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

import functools
import json
import math
import pathlib
import warnings

import jax
import ml_collections
import numpy as np
from flax import nnx
from tqdm.auto import tqdm

from jtrav import metrics as jm
from jtrav import references as jr
from jtrav.data import Source, dump_json
from jtrav.errors import DataError, MissingFileError, UsageError
from jtrav.models.decoder import sample_features

ROWS = ("track", "neg", "dense")
SETS = ("protocol", "slip", "rock_band")
PROTOCOL_METRICS = ("auroc", "ap", "precision", "recall", "f1", "max_f1")
RANK_METRICS = ("auroc", "ap", "max_f1")
DEFAULT_EVAL = {"rock_band_m": (3.0, 5.0), "n_boot": 1000, "boot_seed": 0, "q50_bands": 5, "uncapped": True}


@functools.lru_cache(maxsize=8)
def _predict_fn(graphdef):
    """One compiled forward per model structure, shared by every split."""
    @jax.jit
    def predict(params, batch):
        model = nnx.merge(graphdef, params)
        fmap = model.decoder(batch["feats"])
        # (q10, q50, q90), or (h, h, h) for single-valued readouts (their hazard h >= 0, so
        # traversability(q) = h): every objective is scored by its own hazard
        return {k: model.readout_at(sample_features(fmap, batch[f"{k}_uv"], batch["image_hw"]))[1]
                for k in ROWS}
    return predict


def eval_loader(source, split, *, uncapped=True, max_sizes=None):
    """(loader, uncapped?) over one split, unshuffled: every stored row when the pipeline can."""
    if source.kind == "fake":
        return source.loader(split, seed=0, num_epochs=1, shuffle=False), True
    from input_pipeline import pipeline

    # uncapped: every row axis at its largest stored size (None), masks not scored
    sizes = {"track": None, "seg": None, "neg": None, "dense": None, "mask": 1} if uncapped else dict(max_sizes or {})
    loader = pipeline.make_loader(source.dir, split, batch_size=source.host_batch, seed=0, num_epochs=1,
                                  shuffle=False, max_sizes=sizes, num_threads=source.cfg.num_threads,
                                  prefetch=source.cfg.prefetch)
    return loader, bool(uncapped)


def predict_split(model, source, split, *, max_batches=None, keep_examples=0, progress=True,
                  uncapped=True, max_sizes=None):
    """Quantiles and the reference columns at every valid track / negative / dense pixel of a split,
    plus a few examples (every n-th batch's first row) kept whole for figures."""
    graphdef, params = nnx.split(model)
    predict = _predict_fn(graphdef)
    loader, res_uncapped = eval_loader(source, split, uncapped=uncapped, max_sizes=max_sizes)
    total = len(loader) if hasattr(loader, "__len__") else None
    keys = ("q_track", "slip", "track_sol", "track_frame", "track_seg", "track_row", "track_ref",
            "track_true_slip", "q_neg", "neg_sol", "neg_row", "neg_ref", "q_dense", "dense_slip")
    out = {k: [] for k in keys}
    kept = []
    for i, batch in enumerate(tqdm(loader, total=total, desc=f"evaluate {split}", disable=not progress)):
        if max_batches is not None and i >= max_batches:
            break
        q = jax.device_get(predict(params, batch))
        ex = batch["example_mask"]
        height_B = np.maximum(batch["image_hw"][:, 0].astype(np.float64), 1)
        for kind in ("track", "neg"):
            m = batch[f"{kind}_mask"] & ex[:, None]
            b_idx = np.nonzero(m)[0]
            out["q_track" if kind == "track" else "q_neg"].append(q[kind][m])
            out[f"{kind}_sol"].append(batch["sol_index"][b_idx])
            out[f"{kind}_row"].append(batch[f"{kind}_uv"][m][:, 1] / height_B[b_idx])
            if f"{kind}_ref" in batch:
                out[f"{kind}_ref"].append(batch[f"{kind}_ref"][m])
            if kind == "track":
                seg = batch["track_seg"][m]
                out["slip"].append(batch["track_slip"][m])
                out["track_frame"].append(batch["frame_index"][b_idx])
                out["track_seg"].append(seg)
                if "seg_true_slip" in batch:
                    out["track_true_slip"].append(batch["seg_true_slip"][b_idx, seg])
        d = batch["dense_mask"] & ex[:, None]
        out["q_dense"].append(q["dense"][d])
        out["dense_slip"].append(batch["dense_slip"][d])
        if keep_examples and ex[0]:
            kept.append({k: v[0] for k, v in batch.items()})
    res = {}
    for k, v in out.items():
        if v:
            res[k] = np.concatenate(v)
        elif k in ("track_ref", "neg_ref", "track_true_slip"):
            res[k] = None  # the dataset lacks the field
        else:
            res[k] = np.zeros((0, 3) if k.startswith("q_") else 0)
    res["uncapped"] = res_uncapped
    if keep_examples and kept:
        pick = np.unique(np.linspace(0, len(kept) - 1, keep_examples).round().astype(int))
        res["examples"] = [kept[j] for j in pick]
    return res


def hazard_labels(pred, slip_threshold):
    """(score_N, unsafe_N): driven pixels (unsafe if slip >= threshold), then every negative."""
    from jtrav.losses import traversability

    score = np.concatenate([np.asarray(traversability(pred["q_track"])),
                            np.asarray(traversability(pred["q_neg"]))])
    unsafe = np.concatenate([pred["slip"] >= slip_threshold, np.ones(len(pred["q_neg"]), bool)])
    return score, unsafe


def pixel_table(pred) -> dict:
    """Driven pixels then rock pixels of a prediction, one row each (the order of hazard_labels)."""
    nt, nn = len(pred["slip"]), len(pred["q_neg"])
    nan = np.full(nn, np.nan)
    ref = None
    if pred.get("track_ref") is not None and pred.get("neg_ref") is not None:
        ref = np.concatenate([pred["track_ref"], pred["neg_ref"]]).astype(np.float64)
    true = None if pred.get("track_true_slip") is None else np.r_[pred["track_true_slip"], nan]
    get = lambda k, n: pred[k] if pred.get(k) is not None else np.full(n, -1)
    return {"rock": np.r_[np.zeros(nt, bool), np.ones(nn, bool)],
            "q": np.concatenate([pred["q_track"], pred["q_neg"]]).astype(np.float64),
            "slip": np.r_[pred["slip"], nan], "sol": np.r_[get("track_sol", nt), get("neg_sol", nn)],
            "frame": np.r_[get("track_frame", nt), np.full(nn, -1)],
            "seg": np.r_[get("track_seg", nt), np.full(nn, -1)],
            "row": np.r_[get("track_row", nt), get("neg_row", nn)].astype(np.float64), "ref": ref,
            "true_slip": true}


def label_sets(pix, *, slip_threshold, rock_band_m):
    """{set: (rows_N bool, unsafe over those rows) or a reason it is unavailable}."""
    driven = ~pix["rock"]
    out = {"protocol": (np.ones(len(driven), bool), pix["rock"] | (pix["slip"] >= slip_threshold)),
           "slip": (driven, pix["slip"][driven] >= slip_threshold)}
    if pix["ref"] is None:
        out["rock_band"] = jr.NO_REF
    else:
        lo, hi = (float(v) for v in rock_band_m)
        r = pix["ref"][:, 0]
        rows = np.isfinite(r) & (r >= lo) & (r < hi)
        out["rock_band"] = (rows, pix["rock"][rows])
    return out


def _class_rows(pix, rows):
    return None if pix["ref"] is None else pix["ref"][rows, 3]


def _interval_index(pix, rows):
    """(interval of each driven row, first row of each interval) for views (sol, frame, segment)."""
    key = np.stack([pix["sol"][rows], pix["frame"][rows], pix["seg"][rows]], 1).astype(np.int64)
    span = key.max(0) - key.min(0) + 1 if len(key) else np.ones(3, np.int64)
    flat = ((key[:, 0] - key[:, 0].min()) * span[1] + key[:, 1] - key[:, 1].min()) * span[2] + key[:, 2] - key[:, 2].min() \
        if len(key) else np.zeros(0, np.int64)
    _, first, inv = np.unique(flat, return_index=True, return_inverse=True)
    return np.asarray(inv).ravel(), first


def _intervals(pix, rows, score_N, index):
    """(mean score, slip, sol) per interval view of the driven `rows` (`index` from _interval_index)."""
    inv, first = index
    mean = np.bincount(inv, weights=score_N) / np.bincount(inv)
    return mean, pix["slip"][rows][first], pix["sol"][rows][first]


def _row(name, set_name, values, boot_B, keys, **extra):
    row = {"set": set_name, "predictor": name, **extra}
    for j, k in enumerate(keys):
        row[k] = float(values[j])
        row[f"ci_{k}"] = list(jm.interval(boot_B[:, j]))
    return row


def evaluation_tables(test, calib, *, slip_threshold, threshold, ecfg=None, class_table=None, prior=None,
                      class_names=None) -> dict:
    """The reference, slip-only, range-band, bootstrap and calibration entries of metrics.json."""
    from jtrav.losses import traversability

    ecfg = {**DEFAULT_EVAL, **dict(ecfg or {})}
    prior_rows = {(r["set"], r["predictor"]): r for r in (prior or {}).get("rows", []) or []}
    tp = pixel_table(test)
    cp = pixel_table(calib) if calib is not None and len(calib["slip"]) else None
    boot = jm.SolBootstrap(tp["sol"], n_boot=int(ecfg["n_boot"]), seed=int(ecfg["boot_seed"]))
    band = tuple(float(v) for v in ecfg["rock_band_m"])

    def scores(pix):
        s, missing = jr.raw_scores(pix, class_table=class_table)
        return {"model": np.asarray(traversability(pix["q"]), np.float64), **s}, missing

    t_scores, missing = scores(tp)
    c_scores = scores(cp)[0] if cp is not None else None
    fills = {k: jr.fill_value((c_scores or t_scores)[k]) for k in t_scores if k != "model"}
    t_sets = label_sets(tp, slip_threshold=slip_threshold, rock_band_m=band)
    c_sets = label_sets(cp, slip_threshold=slip_threshold, rock_band_m=band) if cp is not None else {}

    rows, results, unavailable, index = [], {}, dict(missing), None
    for set_name in SETS:
        spec = t_sets[set_name]
        if isinstance(spec, str):
            unavailable[f"{set_name} (all predictors)"] = spec
            continue
        sel, unsafe = spec
        csel = c_sets.get(set_name)
        for name, raw in t_scores.items():
            if name in jr.SLIP_ONLY and tp["rock"][sel].any():
                continue  # a slip: rocks have no interval and are not driven
            s, n_filled = (raw[sel], 0) if name == "model" else jr.filled(raw[sel], fills[name])
            sign, thr, how = 1, None, "default"  # default: no calib sols and no earlier run: high = unsafe
            c_ok = not isinstance(csel, str) and csel is not None and c_scores is not None
            if c_ok:
                cs = c_scores[name][csel[0]] if name == "model" else jr.filled(c_scores[name][csel[0]], fills[name])[0]
            if name in jr.ORIENTED:
                if c_ok and 0 < csel[1].sum() < csel[1].size:
                    sign, how = jr.orientation(cs, csel[1]), "calib"
                elif (set_name, name) in prior_rows:
                    sign, how = int(prior_rows[(set_name, name)].get("sign", 1)), "run"
            if set_name == "protocol":
                if name == "model":
                    thr = threshold
                elif c_ok and csel[1].any():
                    thr, how = jm.threshold_for_max_f1(sign * cs, csel[1]), "calib"
                elif prior_rows.get((set_name, name), {}).get("threshold") is not None:
                    thr, how = float(prior_rows[(set_name, name)]["threshold"]), "run"
            ranked = jm.Ranked(sign * s, unsafe, threshold=thr)
            boot_BxK = boot.ranked(ranked, tp["sol"][sel])
            results[(set_name, name)] = boot_BxK
            keys = PROTOCOL_METRICS if set_name == "protocol" else RANK_METRICS
            idx = [jm.RANKED_KEYS.index(k) for k in keys]
            extra = {"sign": sign, "n": int(sel.sum()), "n_unsafe": int(unsafe.sum()), "filled": n_filled,
                     "direction_from": how if name in jr.ORIENTED else "fixed"}
            if set_name == "protocol":
                extra["threshold"] = thr
            row = _row(name, set_name, ranked.stats()[idx], boot_BxK[:, idx], keys, **extra)
            if set_name == "slip":
                rank_score = tp["q"][sel, 1] if name == "model" else sign * s
                pair = jm.RankedPair(rank_score, tp["slip"][sel])
                sp_boot = boot.spearman(pair, tp["sol"][sel])
                if index is None:
                    index = _interval_index(tp, sel)
                imean, islip, isol = _intervals(tp, sel, rank_score, index)
                ipair = jm.RankedPair(imean, islip)
                ip_boot = boot.spearman(ipair, isol)
                results[(set_name, name, "spearman")] = np.stack([sp_boot, ip_boot], 1)
                row.update(spearman=pair.rho(), ci_spearman=list(jm.interval(sp_boot)),
                           spearman_intervals=ipair.rho(), ci_spearman_intervals=list(jm.interval(ip_boot)),
                           n_intervals=int(len(imean)))
            rows.append(row)
    paired = _paired(rows, results)
    out = {"rows": rows, "paired": paired, "references_unavailable": unavailable, "rock_band_m": list(band),
           "bootstrap": {"n_boot": boot.n_boot, "seed": boot.seed, "level": 0.95, "distinct": boot.n_distinct,
                         "test_sols": [int(s) for s in boot.sols]},
           "reference_fill": fills, "class_table": class_table}
    out.update(_by_class_and_calibration(tp, t_scores["model"], slip_threshold=slip_threshold,
                                         n_bands=int(ecfg["q50_bands"]), class_names=class_names))
    return out


def protocol_scores(test, m) -> dict:
    """{predictor: (score_N oriented so high = unsafe, unsafe_N, alarm threshold or None)} on the test
    protocol pixels, for the ROC / PR figure; from the predictions and the metrics' rows."""
    from jtrav.losses import traversability

    pix = pixel_table(test)
    sel, unsafe = label_sets(pix, slip_threshold=m["slip_unsafe_threshold"], rock_band_m=(0, 1))["protocol"]
    raw, _ = jr.raw_scores(pix, class_table=m.get("class_table"))
    raw["model"] = np.asarray(traversability(pix["q"]), np.float64)
    out = {}
    for r in m.get("rows", []):
        if r["set"] != "protocol" or r["predictor"] not in raw:
            continue
        s = raw[r["predictor"]]
        if r["predictor"] != "model":
            s = jr.filled(s, (m.get("reference_fill") or {}).get(r["predictor"], 0.0))[0]
        out[r["predictor"]] = (r.get("sign", 1) * s[sel], unsafe, r.get("threshold"))
    return out


def _paired(rows, results) -> list:
    """Model minus the best trivial reference and minus each truth reference, on the same pixels and resamples."""
    out = []
    for set_name in SETS:
        mine = {r["predictor"]: r for r in rows if r["set"] == set_name}
        if "model" not in mine:
            continue
        trivial = [n for n in jr.TRIVIAL if n in mine and math.isfinite(mine[n]["auroc"])]
        against = []
        if trivial:
            against.append(("best_trivial", max(trivial, key=lambda n: mine[n]["auroc"])))
        for ref in ("terrain_lookup", "pixel_oracle", "ceiling"):
            if ref in mine:
                against.append((ref, ref))
        keys = ["auroc", "ap"] + (["spearman", "spearman_intervals"] if set_name == "slip" else [])
        for role, name in against:
            for k in keys:
                if k.startswith("spearman"):
                    j = 0 if k == "spearman" else 1
                    d = results[(set_name, "model", "spearman")][:, j] - results[(set_name, name, "spearman")][:, j]
                else:
                    j = jm.RANKED_KEYS.index(k)
                    d = results[(set_name, "model")][:, j] - results[(set_name, name)][:, j]
                out.append({"set": set_name, "against": role, "predictor": name, "metric": k,
                            "diff": mine["model"][k] - mine[name][k], "ci": list(jm.interval(d))})
    return out


def _by_class_and_calibration(tp, model_score, *, slip_threshold, n_bands, class_names):
    """Slip-only AUROC per truth class; coverage of [q10, q90] and of q50 per q50 band and per class."""
    driven = ~tp["rock"]
    q, slip = tp["q"][driven], tp["slip"][driven]
    cls = _class_rows(tp, driven)
    name = lambda c: class_names[c] if class_names and 0 <= c < len(class_names) else str(c)
    by_class, calib_class = [], []
    if cls is not None and np.any(cls >= 0):
        for c in np.unique(cls[cls >= 0]).astype(int):
            m = cls == c
            unsafe = slip[m] >= slip_threshold
            a = jm.Ranked(model_score[driven][m], unsafe).stats()
            by_class.append({"class": int(c), "name": name(c), "n": int(m.sum()), "n_unsafe": int(unsafe.sum()),
                             "auroc": float(a[0]), "ap": float(a[1])})
            calib_class.append({"class": int(c), "name": name(c), "n": int(m.sum()),
                                "coverage_q10_q90": _quiet(jm.quantile_coverage, q[m], slip[m]),
                                "coverage_q50": _quiet(jm.median_coverage, q[m], slip[m])})
    bands = []
    if len(q):
        edges = np.unique(np.quantile(q[:, 1], np.linspace(0, 1, n_bands + 1)))
        idx = np.clip(np.searchsorted(edges, q[:, 1], side="right") - 1, 0, max(len(edges) - 2, 0))
        for b in range(max(len(edges) - 1, 1)):
            m = idx == b
            if m.any():
                bands.append({"q50_lo": float(edges[b]), "q50_hi": float(edges[min(b + 1, len(edges) - 1)]),
                              "n": int(m.sum()), "mean_q50": float(q[m, 1].mean()), "mean_slip": float(slip[m].mean()),
                              "coverage_q10_q90": _quiet(jm.quantile_coverage, q[m], slip[m]),
                              "coverage_q50": _quiet(jm.median_coverage, q[m], slip[m])})
    return {"slip_auroc_by_class": by_class,
            "calibration": {"coverage_q50": _quiet(jm.median_coverage, q, slip) if len(q) else None,
                            "by_q50_band": bands, "by_class": calib_class}}


def _quiet(fn, *a):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", jm.DegenerateMetricWarning)
        return fn(*a)


def compute_metrics(test, calib, *, slip_threshold, fallback_threshold=None, ecfg=None, class_table=None,
                    prior=None, class_names=None) -> dict:
    """The metrics.json numbers from predictions on the test and calib splits.

    The alarm threshold is chosen on `calib` only (test predictions cannot move it);
    `fallback_threshold` (an earlier evaluation's) serves when there is no calib split.
    `slip_threshold` must be the training split's cut (run.json), never one of these splits'.
    """
    from jtrav.losses import traversability

    if calib is not None and calib["slip"].size:
        threshold = jm.threshold_for_max_f1(*hazard_labels(calib, slip_threshold))
        source = "calib"
    elif fallback_threshold is not None:
        threshold, source = float(fallback_threshold), "run"
    else:
        raise DataError("no calib sols to choose the alarm threshold on, and no earlier threshold")
    score, unsafe = hazard_labels(test, slip_threshold)
    m = jm.hazard_metrics(score, unsafe, threshold=threshold)
    m["spearman"] = jm.spearman(test["q_track"][:, 1], test["slip"])
    m["coverage"] = jm.quantile_coverage(test["q_track"], test["slip"])
    m.update(threshold=threshold, threshold_source=source, slip_unsafe_threshold=slip_threshold,
             n_track=int(test["slip"].size), n_track_unsafe=int(np.sum(test["slip"] >= slip_threshold)),
             n_neg=int(len(test["q_neg"])), n_dense=int(test["dense_slip"].size),
             uncapped=bool(test.get("uncapped", False) and (calib is None or calib.get("uncapped", False))))
    if test["dense_slip"].size:
        dense_unsafe = test["dense_slip"] >= slip_threshold
        dense = jm.hazard_metrics(np.asarray(traversability(test["q_dense"])), dense_unsafe,
                                  threshold=threshold)
        m.update(dense_spearman=jm.spearman(test["q_dense"][:, 1], test["dense_slip"]),
                 dense_auroc=dense["auroc"], dense_ap=dense["ap"], dense_f1=dense["f1"],
                 dense_coverage=jm.quantile_coverage(test["q_dense"], test["dense_slip"]))
    if test["slip"].size:
        m.update(evaluation_tables(test, calib, slip_threshold=slip_threshold, threshold=threshold, ecfg=ecfg,
                                   class_table=class_table, prior=prior, class_names=class_names))
    return m


def json_safe(v):
    """NaN / inf -> None, NumPy scalars -> Python, recursively (metrics.json is strict JSON)."""
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


# --------------------------------------------------------------------------------- the table
def _f(v, ci=None, w=5):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        s = "n/a"
    else:
        s = f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}"
    if ci is not None:
        lo, hi = ci if ci else (None, None)
        if lo is None or hi is None or not all(math.isfinite(x) for x in (lo, hi)):
            s += " [n/a]"
        else:
            s += f" [{lo:.2f},{hi:.2f}]"
    return s


def _pname(r):
    sign = "" if r.get("direction_from") == "fixed" else (" (+)" if r.get("sign", 1) > 0 else " (-)")
    return f"{r['predictor']}{sign}"


def format_table(m) -> str:
    """The metrics table: protocol rows (model, references), slip-only rows, range-band rock rows,
    paired differences, calibration; each with its 95% interval over test sols."""
    lines = [f"metrics ({m['encoder']} encoder, {m['data_dir']}, split {m['split']}: "
             f"{m['n_track']} driven px, {m['n_track_unsafe']} high-slip, {m['n_neg']} rock px"
             f"{'' if m.get('uncapped') else '; per-image caps applied'})"]
    rows = m.get("rows") or []
    if not rows:  # an old metrics.json, or no driven pixel
        lines.append(f"  AUROC {_f(m.get('auroc'))}  AP {_f(m.get('ap'))}  max-F1 {_f(m.get('max_f1'))}")
        return "\n".join(lines)
    bs = m.get("bootstrap", {})
    cut = m["slip_unsafe_threshold"]
    lines.append(f"[lo,hi]: 95% interval over {len(bs.get('test_sols', []))} test sols "
                 f"({bs.get('n_boot')} resamples, {bs.get('distinct')} distinct); (+)/(-): a reference's "
                 "direction, chosen on calib")
    by = lambda s: [r for r in rows if r["set"] == s]
    lines.append(f"protocol: unsafe = driven slip >= {cut:.4f} (training p90) or rock; alarm threshold on calib")
    lines.append(f"  {'predictor':<19}{'AUROC':<20}{'AP':<20}{'P@thr':<7}{'R@thr':<7}{'F1@thr':<20}max-F1")
    for r in by("protocol"):
        lines.append(f"  {_pname(r):<19}{_f(r['auroc'], r['ci_auroc']):<20}{_f(r['ap'], r['ci_ap']):<20}"
                     f"{_f(r['precision']):<7}{_f(r['recall']):<7}{_f(r['f1'], r['ci_f1']):<20}"
                     f"{_f(r['max_f1'], r['ci_max_f1'])}")
    s = by("slip")
    if s:
        lines.append(f"slip only: driven pixels, slip >= {cut:.4f} ({s[0]['n_unsafe']}) vs below "
                     f"({s[0]['n'] - s[0]['n_unsafe']}); Spearman of q50 (model) / score vs slip")
        lines.append(f"  {'predictor':<19}{'AUROC':<20}{'AP':<20}{'Spearman px':<22}"
                     f"Spearman intervals ({s[0]['n_intervals']})")
        for r in s:
            lines.append(f"  {_pname(r):<19}{_f(r['auroc'], r['ci_auroc']):<20}{_f(r['ap'], r['ci_ap']):<20}"
                         f"{_f(r['spearman'], r['ci_spearman']):<22}"
                         f"{_f(r['spearman_intervals'], r['ci_spearman_intervals'])}")
    b = by("rock_band")
    lo, hi = m.get("rock_band_m", (None, None))
    if b:
        lines.append(f"rocks ({b[0]['n_unsafe']} px) vs driven ground ({b[0]['n'] - b[0]['n_unsafe']} px) "
                     f"at {lo:g}-{hi:g} m stereo range")
        lines.append(f"  {'predictor':<19}{'AUROC':<20}AP")
        for r in b:
            lines.append(f"  {_pname(r):<19}{_f(r['auroc'], r['ci_auroc']):<20}{_f(r['ap'], r['ci_ap'])}")
    groups = {}
    for p in m.get("paired", []):
        groups.setdefault((p["set"], p["against"], p["predictor"]), []).append(p)
    if groups:
        lines.append("paired differences, model minus (same pixels, same resamples):")
    for (set_name, role, name), ps in groups.items():
        who = f"best trivial = {name}" if role == "best_trivial" else role
        cells = [f"{p['metric']} {p['diff']:+.3f} [{_f(p['ci'][0])},{_f(p['ci'][1])}]"
                 for p in ps if p["diff"] is not None]
        lines.append(f"  {set_name:<9} {who:<24} " + ", ".join(cells))
    for k, why in (m.get("references_unavailable") or {}).items():
        lines.append(f"  n/a {k}: {why}")
    cal = m.get("calibration") or {}
    lines.append(f"calibration on driven pixels: slip in [q10, q90] {_f(m.get('coverage'))} (target 0.8), "
                 f"slip <= q50 {_f(cal.get('coverage_q50'))} (target 0.5)")
    if cal.get("by_q50_band"):
        lines.append("  by q50 band: " + "; ".join(
            f"[{x['q50_lo']:.3f},{x['q50_hi']:.3f}] {_f(x['coverage_q10_q90'])}/{_f(x['coverage_q50'])}"
            for x in cal["by_q50_band"]))
    if cal.get("by_class"):
        auc = {x["class"]: x for x in m.get("slip_auroc_by_class", [])}
        lines.append("  by terrain class (coverage [q10,q90] / <= q50, slip-only AUROC): " + "; ".join(
            f"{x['name']} {_f(x['coverage_q10_q90'])}/{_f(x['coverage_q50'])}, {_f(auc[x['class']]['auroc'])}"
            for x in cal["by_class"]))
    if m.get("dense_auroc") is not None or m.get("dense_spearman") is not None:
        lines.append(f"dense truth (synthetic): AUROC {_f(m.get('dense_auroc'))}, AP {_f(m.get('dense_ap'))}, "
                     f"Spearman {_f(m.get('dense_spearman'))}")
    lines.append(f"alarm threshold {_f(m.get('threshold'))} ({m.get('threshold_source')}); "
                 f"unsafe slip >= {cut:.4f}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------- seeds
def seed_workdir(workdir, seed: int) -> pathlib.Path:
    """Seed 0 is the workdir itself (the one-seed run); seed k >= 1 lives in workdir/seed_k."""
    workdir = pathlib.Path(workdir)
    return workdir if seed == 0 else workdir / f"seed_{seed}"


def _numeric(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, bool) or k.startswith("ci_") or k in ("sign", "n", "n_unsafe", "filled", "n_intervals"):
            continue
        if isinstance(v, (int, float)) and v is not None:
            out[prefix + k] = float(v)
    return out


def seed_stat(values) -> dict:
    """Mean and std (ddof 1) of one metric over seeds, None / NaN values left out: {mean, std, n, values}."""
    v = np.array([np.nan if x is None else float(x) for x in values], np.float64)
    f = v[np.isfinite(v)]
    return {"mean": float(f.mean()) if f.size else None, "std": float(f.std(ddof=1)) if f.size > 1 else None,
            "n": int(f.size), "values": [None if not np.isfinite(x) else float(x) for x in v]}


def summarize_seeds(per_seed: list[dict]) -> dict:
    """Mean and std (ddof 1) over seeds of every metric: top-level, per table row, per paired difference."""
    def agg(dicts):
        return {k: seed_stat([d.get(k) for d in dicts]) for k in sorted({k for d in dicts for k in d})}

    top = agg([_numeric({k: v for k, v in m.items() if k not in ("rows", "paired")}) for m in per_seed])
    names = []
    for m in per_seed:
        for r in m.get("rows", []) or []:
            if (r["set"], r["predictor"]) not in names:
                names.append((r["set"], r["predictor"]))
    rows = []
    for s, p in names:
        found = [next((r for r in m.get("rows", []) or [] if (r["set"], r["predictor"]) == (s, p)), {})
                 for m in per_seed]
        rows.append({"set": s, "predictor": p, **agg([_numeric(r) for r in found])})
    paired = {}
    for m in per_seed:
        for x in m.get("paired", []) or []:
            paired.setdefault(f"{x['set']}/{x['against']}/{x['metric']}", []).append(
                {"diff": x["diff"], "lo": x["ci"][0], "hi": x["ci"][1]})
    return {"n_seeds": len(per_seed), "metrics": top, "rows": rows,
            "paired": {k: agg(v) for k, v in paired.items()},
            "best_trivial": {m.get("workdir", str(i)): [f"{x['set']}:{x['predictor']}" for x in m.get("paired", [])
                                                         if x["against"] == "best_trivial" and x["metric"] == "auroc"]
                             for i, m in enumerate(per_seed)}}


def format_seeds_table(s: dict) -> str:
    lines = [f"{s['n_seeds']} seeds (decoder init and data order; the world and its features fixed): mean +- std"]
    ms = lambda d: "n/a" if d.get("mean") is None else (
        f"{d['mean']:.3f}" + ("" if d.get("std") is None else f" +- {d['std']:.3f}"))
    for set_name, keys in (("protocol", PROTOCOL_METRICS), ("slip", ("auroc", "ap", "spearman", "spearman_intervals")),
                           ("rock_band", ("auroc", "ap"))):
        rows = [r for r in s["rows"] if r["set"] == set_name]
        if not rows:
            continue
        lines.append(f"{set_name + ':':<18}" + "  ".join(f"{k:<16}" for k in keys))
        for r in rows:
            lines.append(f"  {r['predictor']:<16}" + "  ".join(f"{ms(r.get(k, {})):<16}" for k in keys))
    for k, v in s["paired"].items():
        lines.append(f"  model - {k}: {ms(v['diff'])}")
    return "\n".join(lines)


def evaluate_seeds(workdir, seeds: int, data_dir=None, *, progress=True, figures=True, print_table=True) -> dict:
    """Evaluate seed_workdir(workdir, k) for k < seeds; writes workdir/metrics_seeds.json
    (metrics_seeds_<data folder name>.json for another dataset)."""
    name = "metrics_seeds.json" if data_dir is None else f"metrics_seeds_{pathlib.Path(str(data_dir)).name}.json"
    if data_dir is not None and data_dir != "fake" and is_raw_dataset(data_dir):
        # the seeds share their features settings: encode the raw sols once, under seed 0's run
        run_file = pathlib.Path(workdir) / "run.json"
        if not run_file.is_file():
            raise MissingFileError(f"{run_file}: not a finished training run (no run.json)")
        data_dir = features_for_raw(workdir, json.loads(run_file.read_text()), data_dir, progress=progress)
    per = []
    for k in range(int(seeds)):
        wd = seed_workdir(workdir, k)
        per.append(evaluate(wd, data_dir, progress=progress, figures=figures and k == 0, print_table=False))
    return write_seeds(workdir, per, print_table=print_table, name=name)


def write_seeds(workdir, per_seed, *, print_table=True, name="metrics_seeds.json") -> dict:
    s = json_safe(summarize_seeds(per_seed))
    s["workdirs"] = [m.get("workdir") for m in per_seed]
    dump_json(pathlib.Path(workdir) / name, s)
    if print_table:
        print(format_seeds_table(s))
    return s


def holdout_row(region: str, m: dict) -> dict:
    """One row of the region hold-out table from a run's metrics.json."""
    get = lambda s, p: next((r for r in m.get("rows", []) if r["set"] == s and r["predictor"] == p), {})
    best = next((p for p in m.get("paired", []) if p["set"] == "protocol" and p["against"] == "best_trivial"
                 and p["metric"] == "auroc"), None)
    return {"region": region, "auroc": m.get("auroc"), "ci_auroc": get("protocol", "model").get("ci_auroc"),
            "ap": m.get("ap"), "max_f1": m.get("max_f1"), "slip_auroc": get("slip", "model").get("auroc"),
            "ci_slip_auroc": get("slip", "model").get("ci_auroc"), "spearman": m.get("spearman"),
            "best_trivial": None if best is None else best["predictor"],
            "best_trivial_auroc": None if best is None else get("protocol", best["predictor"]).get("auroc"),
            "model_minus_best_auroc": None if best is None else best["diff"],
            "ci_model_minus_best_auroc": None if best is None else best["ci"],
            "n_test_sols": len((m.get("bootstrap") or {}).get("test_sols", []))}


def format_holdout_table(rows: list) -> str:
    lines = ["region hold-out (train on the other regions, test on this one): protocol AUROC [95%], AP, "
             "slip-only AUROC, Spearman, model - best trivial AUROC [95%]",
             f"  {'test region':<16}{'sols':<6}{'AUROC':<20}{'AP':<8}{'slip AUROC':<12}{'Spearman':<10}"
             "model - best trivial"]
    for r in rows:
        d = r["model_minus_best_auroc"]
        ci = r["ci_model_minus_best_auroc"] or [None, None]
        best = "n/a" if d is None else f"{d:+.3f} [{_f(ci[0])},{_f(ci[1])}] vs {r['best_trivial']}"
        lines.append(f"  {r['region']:<16}{r['n_test_sols']:<6}{_f(r['auroc'], r['ci_auroc']):<20}{_f(r['ap']):<8}"
                     f"{_f(r['slip_auroc']):<12}{_f(r['spearman']):<10}{best}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------- plumbing
def _eval_config(config) -> dict:
    e = config.eval.to_dict() if hasattr(config.eval, "to_dict") else dict(config.eval)
    return {**DEFAULT_EVAL, **{k: e[k] for k in DEFAULT_EVAL if k in e}}


def _eval_source(config, run, data_dir):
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
    from input_pipeline import records, shard_reader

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
        from input_pipeline import m2020

        settings = pathlib.Path(str(source.dir)) / "_settings.json"
        data = pathlib.Path(json.loads(settings.read_text())["data"])
        for sol in m2020.open_dataset(data).sols:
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

    meta_file = pathlib.Path(run["data_dir"]) / "metadata.json"
    if not meta_file.is_file():
        raise MissingFileError(f"{meta_file}: the run's own features are gone, so their encoder settings "
                                "are unknown; make features of the new sols with `launch.py features`")
    settings = dict(json.loads(meta_file.read_text()).get("settings") or {})
    if not settings.get("encoder"):
        raise DataError(f"{meta_file}: field 'settings.encoder' is missing")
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
    from jtrav.train import load_model

    workdir = pathlib.Path(workdir)
    model, run, config = load_model(workdir)
    name = None if data_dir is None else pathlib.Path(str(data_dir)).name
    if data_dir is not None and data_dir != "fake" and is_raw_dataset(data_dir):
        data_dir = features_for_raw(workdir, run, data_dir, progress=progress)
    source = _eval_source(config, run, data_dir)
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
    run_source = source if own else _eval_source(config, run, None) if pathlib.Path(run["data_dir"]).is_dir() else None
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
