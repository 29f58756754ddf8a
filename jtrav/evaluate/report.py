"""What a person reads: metrics.json made JSON-safe, the printed table, and the summaries over
training seeds and held-out regions."""

import math
import pathlib

import numpy as np

from jtrav.data import dump_json
from jtrav.evaluate.scoring import PROTOCOL_METRICS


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
