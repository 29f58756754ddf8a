"""From predictions to metrics: the label sets, the reference predictors beside the model, the
calib rule for each predictor's direction and alarm threshold (`choose_direction`), the
bootstrap over test sols and the paired differences (the contract is `jtrav.evaluate`'s docstring)."""

import math
import warnings

import numpy as np

from jtrav import metrics as jm
from jtrav import references as jr
from jtrav.errors import DataError
from jtrav.losses import traversability


SETS = ("protocol", "slip", "rock_band")
PROTOCOL_METRICS = ("auroc", "ap", "precision", "recall", "f1", "max_f1")
RANK_METRICS = ("auroc", "ap", "max_f1")
DEFAULT_EVAL = {"rock_band_m": (3.0, 5.0), "n_boot": 1000, "boot_seed": 0, "q50_bands": 5, "uncapped": True}


def hazard_labels(pred, slip_threshold):
    """(score_N, unsafe_N): driven pixels (unsafe if slip >= threshold), then every negative."""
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


def choose_direction(name, set_name, calib, prior_row, *, model_threshold):
    """The calib rule for one predictor in one label set: (sign, alarm threshold, where they came from).

    `calib`: (scores, unsafe) on the calib sols, or None without them; `prior_row`: this predictor's
    row in an earlier run's metrics.json (used only without calib sols), or None. A reference whose
    direction is not fixed (`references.ORIENTED`) takes the sign that makes high = unsafe on calib;
    in the protocol set every reference takes the max-F1 threshold on calib, and the model the
    threshold the caller chose for it (`model_threshold`, also on calib). Without either: high =
    unsafe and no threshold ("default")."""
    sign, thr, how = 1, None, "default"
    if name in jr.ORIENTED:
        if calib is not None and 0 < calib[1].sum() < calib[1].size:
            sign, how = jr.orientation(*calib), "calib"
        elif prior_row is not None:
            sign, how = int(prior_row.get("sign", 1)), "run"
    if set_name == "protocol":
        if name == "model":
            thr = model_threshold
        elif calib is not None and calib[1].any():
            thr, how = jm.threshold_for_max_f1(sign * calib[0], calib[1]), "calib"
        elif (prior_row or {}).get("threshold") is not None:
            thr, how = float(prior_row["threshold"]), "run"
    return sign, thr, how


def evaluation_tables(test, calib, *, slip_threshold, threshold, ecfg=None, class_table=None, prior=None,
                      class_names=None) -> dict:
    """The reference, slip-only, range-band, bootstrap and calibration entries of metrics.json."""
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
            calib_pair = None
            if not isinstance(csel, str) and csel is not None and c_scores is not None:
                cs = c_scores[name][csel[0]] if name == "model" else jr.filled(c_scores[name][csel[0]], fills[name])[0]
                calib_pair = (cs, csel[1])
            sign, thr, how = choose_direction(name, set_name, calib_pair, prior_rows.get((set_name, name)),
                                              model_threshold=threshold)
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
