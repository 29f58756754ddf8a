"""Every row of a tables config (experiments/paper_tables.py) x every seed, resumable, into one table.

Layout under the sweep's workdir W:

    W/data/...                       the --quick world and its features (the full sweep reads the
                                     main job's data/default/features and never copies it)
    W/jax_cache                      XLA's persistent compile cache, shared by every run
    W/runs/<row>/c<k>/seed_<s>/      one training run + its evaluation (metrics.json), done when
                                     sweep_done.json is there; an interrupted run resumes from its
                                     checkpoints (jtrav.train)
    W/runs/<row>/selection.json      which candidate configuration the calib sols chose

Fairness: every row gets the configurations its config lists (CANDIDATES, the same number per
objective); with more than one, each is trained on the first seed and scored on the calib sols
only (protocol AUROC: `calib_auroc`), and all seeds then use the best. The world and features are
one dataset for every row and seed. Seeds change the decoder's initialisation and the data
order, as in `launch.py --seeds`.

Each run is its own process (`python -m jtrav.sweep RUN_JSON`): a crash or kill loses that run's
progress since its last checkpoint only, and `--parallel K` runs K at once.
"""

import concurrent.futures
import json
import os
import pathlib
import subprocess
import sys
import time
import warnings

import numpy as np

from input_pipeline import DEFAULT_ENCODER, DEFAULT_GEOMETRY
from input_pipeline.features import build_features
from jtrav import evaluate as je
from jtrav import latents
from jtrav import metrics as jm
from jtrav import objectives  # the tables config imports it too: no extra cost
from jtrav import train as jt
from jtrav.configs import apply_overrides, load_config
from jtrav.errors import ConfigError, ConfigFileError, UsageError
from jtrav.files import git_commit
from jtrav.sim.presets import FEATURES_IMAGE_SIZE
from jtrav.sim.run import simulate
from jtrav.rundir import FeaturesDir

ROOT = pathlib.Path(__file__).resolve().parents[1]
DONE = "sweep_done.json"
TABLE_II = ("auroc", "ap", "precision", "recall", "f1")
TABLE_I = ("auroc", "ap", "spearman")
SLIP = ("auroc", "ap", "spearman", "spearman_intervals")
ROCK = ("auroc", "ap")


class RunFailed(RuntimeError):
    """A run of the sweep exited non-zero; its own log (named in the message) has the traceback."""


def parse_seeds(text: str) -> list[int]:
    """'0-4' -> [0, 1, 2, 3, 4]; '0,2,5' -> [0, 2, 5]; UsageError naming the flag otherwise."""
    out = []
    try:
        for part in str(text).split(","):
            lo, sep, hi = part.strip().partition("-")
            out.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    except ValueError:
        raise UsageError(f"--seeds {text!r}: expected a range such as 0-4 or a list such as 0,2,3") from None
    if not out or min(out) < 0 or len(set(out)) != len(out):
        raise UsageError(f"--seeds {text!r}: expected distinct seeds >= 0")
    return out


def load_tables(spec: str):
    """The tables module of a config file (ROWS, CANDIDATES, QUICK_CANDIDATES, get_config)."""
    import importlib.util

    file = pathlib.Path(spec)
    if not file.is_file():
        raise ConfigFileError(f"--config {spec}: no such file")
    mspec = importlib.util.spec_from_file_location(f"jtrav_tables_{file.stem}", file)
    module = importlib.util.module_from_spec(mspec)
    mspec.loader.exec_module(module)
    for name in ("ROWS", "CANDIDATES", "get_config"):
        if not hasattr(module, name):
            raise ConfigError(f"--config {spec}: a tables config must define {name}")
    return module


def run_dir(workdir, row, cand, seed) -> pathlib.Path:
    return pathlib.Path(workdir) / "runs" / row / f"c{cand}" / f"seed_{seed}"


def is_done(wd) -> bool:
    return (pathlib.Path(wd) / DONE).is_file()


# --------------------------------------------------------------------------------- one run
def _run_one(job: dict) -> dict:
    """Train (resuming) and evaluate one run in this process; writes DONE last."""
    t0 = time.time()
    wd = pathlib.Path(job["workdir"])
    config = apply_overrides(load_config(job["config"]), [
        f"--config.data.dir={job['data']}", f"--config.seed={job['seed']}", *job["overrides"]])
    jt.train(config, wd, progress=False)
    t_train = time.time() - t0
    m = je.evaluate(wd, job["data"], out=wd, progress=False, figures=False, print_table=False)
    done = {"row": job["row"], "candidate": job["candidate"], "seed": job["seed"], "overrides": job["overrides"],
            "train_s": t_train, "total_s": time.time() - t0, "auroc": m.get("auroc")}
    if job.get("select"):
        done["calib_auroc"] = calib_auroc(wd)
    tmp = wd / (DONE + ".tmp")
    tmp.write_text(json.dumps(done, indent=2) + "\n")
    os.replace(tmp, wd / DONE)
    return done


def calib_auroc(wd) -> float:
    """Protocol AUROC of a run on its calib sols (the selection score: test sols never seen)."""
    model, run, config = jt.load_model(wd)
    source = je.eval_source(config, run, None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", jm.DegenerateMetricWarning)
        calib = je.predict_split(model, source, config.data.calib_split, progress=False)
        score, unsafe = je.hazard_labels(calib, float(run["slip_unsafe_threshold"]))
        return float(jm.hazard_metrics(score, unsafe, threshold=float(np.median(score)))["auroc"])


def run_env(job: dict, environ) -> dict:
    """The environment of one run's process. The runs of a sweep compile the same programs: one
    persistent compilation cache for all of them (the workdir's, unless the caller set one), every
    program cached however quick its compile (XLA:CPU compiles most in under a second)."""
    return {"JAX_COMPILATION_CACHE_DIR": str(job["jax_cache"]), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            **environ, "PYTHONPATH": str(ROOT)}


def _launch(job: dict, log) -> dict:
    wd = pathlib.Path(job["workdir"])
    wd.mkdir(parents=True, exist_ok=True)
    env = run_env(job, os.environ)
    t0 = time.time()
    log(f"start  {job['row']} c{job['candidate']} seed {job['seed']} -> {wd}")
    with open(wd / "sweep.log", "a") as out:
        rc = subprocess.run([sys.executable, "-m", "jtrav.sweep", json.dumps(job)], cwd=ROOT, env=env,
                            stdout=out, stderr=subprocess.STDOUT).returncode
    if rc != 0 or not is_done(wd):
        raise RunFailed(f"{wd}: run failed (exit {rc}); its log is {wd / 'sweep.log'}")
    done = json.loads((wd / DONE).read_text())
    log(f"done   {job['row']} c{job['candidate']} seed {job['seed']} in {time.time() - t0:.0f} s "
        f"(test protocol AUROC {done.get('auroc') or float('nan'):.3f})")
    return done


# --------------------------------------------------------------------------------- the sweep
def ensure_data(workdir, *, quick, data=None, workers=2, log=print) -> pathlib.Path:
    """The one features dataset of the sweep: --data, or the main job's data/default/features
    (made as the main job makes them when missing), or for --quick a ci world under W/data."""
    if data is not None:
        data = pathlib.Path(data)
        if not (data / "metadata.json").is_file():
            raise UsageError(f"--data {data}: not a features dataset (no metadata.json)")
        return data
    if quick:  # the texture bank alone: the plumbing at the smallest size
        world, feats, preset, geometry = pathlib.Path(workdir) / "data" / "ci", pathlib.Path(workdir) / "data" / "ci_features", "ci", None
    else:  # the main job's features, with its default encoder and geometry channels
        world, feats, preset, geometry = ROOT / "data" / "default", ROOT / "data" / "default" / "features", "default", DEFAULT_GEOMETRY
    if not (feats / "metadata.json").is_file():
        log(f"making the {preset!r} world and its features -> {feats}")
        simulate(world, preset, 0, workers=workers, progress=False)
        build_features(world, feats, encoder=DEFAULT_ENCODER, image_size=FEATURES_IMAGE_SIZE[preset], workers=workers,
                       progress=False, log=lambda *a, **k: None, geometry=geometry)
    return feats


def plan(tables, *, workdir, data, seeds, quick):
    """(selection jobs, {row: [job per seed]} given a chosen candidate) as plain dicts."""
    cands = getattr(tables, "QUICK_CANDIDATES", tables.CANDIDATES) if quick else tables.CANDIDATES
    n = {row: len(cands.get(row, [[]])) for row in tables.ROWS}
    if len(set(n.values())) != 1:
        raise ConfigError(f"{tables.__file__}: every row must try the same number of configurations "
                         f"(the hyper-parameter budget), got {n}")
    suffix = ",quick" if quick else ""

    def job(row, k, seed, select=False):
        return {"row": row, "candidate": k, "seed": seed, "overrides": list(cands[row][k]),
                "config": f"{tables.__file__}:{row}{suffix}", "data": str(data),
                "workdir": str(run_dir(workdir, row, k, seed)), "select": select,
                "jax_cache": str(pathlib.Path(workdir) / "jax_cache")}
    return cands, job


def _rows(tables, rows) -> list[str]:
    todo = list(rows or tables.ROWS)
    bad = [r for r in todo if r not in tables.ROWS]
    if bad:
        raise UsageError(f"--rows {bad[0]!r}: the config's rows are {', '.join(tables.ROWS)}")
    return todo


def choose(workdir, row, cands, first) -> dict:
    """The candidate the calib sols chose for `row` (the one candidate when there is one):
    {"candidate", "scores", "overrides"}, or with "note" when its selection runs have not all finished."""
    n = len(cands[row])
    if n == 1:
        return {"candidate": 0, "scores": None}
    if not all(is_done(run_dir(workdir, row, k, first)) for k in range(n)):
        return {"candidate": 0, "scores": None, "note": "selection not finished"}
    scores = [json.loads((run_dir(workdir, row, k, first) / DONE).read_text())["calib_auroc"] for k in range(n)]
    best = max(range(n), key=lambda k: scores[k])
    return {"candidate": best, "scores": scores, "overrides": cands[row][best]}


def run_sweep(tables, workdir, *, seeds, parallel=1, quick=False, data=None, out=None, rows=None, log=print,
              train=True) -> dict:
    """Every row x seed (skipping finished runs), then the tables; returns the results dict.
    train=False writes the tables of the runs finished so far and trains nothing."""
    workdir = pathlib.Path(workdir)
    todo_rows = _rows(tables, rows)
    workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    data = ensure_data(workdir, quick=quick, data=data, log=log)
    cands, job = plan(tables, workdir=workdir, data=data, seeds=seeds, quick=quick)
    trained = []

    def run_all(jobs):
        if not train:
            return
        pending = [j for j in jobs if not is_done(j["workdir"])]
        for j in jobs:
            if is_done(j["workdir"]):
                log(f"skip   {j['row']} c{j['candidate']} seed {j['seed']} (finished)")
        with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, int(parallel))) as pool:
            for done in pool.map(lambda j: _launch(j, log), pending):
                trained.append(done)

    # 1. selection: rows with several candidates train each on the first seed, scored on calib
    first = seeds[0]
    run_all([job(r, k, first, select=True) for r in todo_rows if len(cands[r]) > 1 for k in range(len(cands[r]))])
    chosen = {r: choose(workdir, r, cands, first) for r in todo_rows}
    for r, c in chosen.items():
        if c["scores"] is not None:
            (workdir / "runs" / r / "selection.json").write_text(json.dumps(c, indent=2) + "\n")
            log(f"select {r}: candidate {c['candidate']} {c['overrides']} (calib protocol AUROC {c['scores']})")
    # 2. every seed of every row with its chosen candidate, seed-major so that a partial sweep
    # has every row at the seeds it reached
    run_all([job(r, chosen[r]["candidate"], s) for s in seeds for r in todo_rows])
    res = collect(tables, workdir, rows=todo_rows, seeds=seeds, chosen=chosen, cands=cands, data=data,
                  quick=quick)
    res["sweep"]["wall_s_this_call"] = time.time() - t0
    res["sweep"]["runs_trained_this_call"] = len(trained)
    out = pathlib.Path(out) if out else ROOT / "docs"
    write(res, out, workdir=workdir, log=log)
    return res


def job_commands(tables, workdir, *, seeds, quick=False, data=None, rows=None, log=print) -> tuple[list[str], list[str]]:
    """(one shell command per run still to do, rows waiting for their candidate selection).

    A plain job list for a SLURM array or any scheduler (`launch.py sweep --emit-jobs FILE`): each
    line trains and scores one run as `run_sweep` would (`python -m jtrav.sweep RUN_JSON`, its log
    appended to the run's sweep.log) and may run on any machine that sees WORKDIR and the data.
    Finished runs are left out. A row with several candidates lists its selection runs until they
    are all done; its seed runs come in a later call, once the calib sols have chosen."""
    import shlex

    workdir = pathlib.Path(workdir).absolute()
    todo_rows = _rows(tables, rows)
    data = ensure_data(workdir, quick=quick, data=data, log=log)
    cands, job = plan(tables, workdir=workdir, data=pathlib.Path(data).absolute(), seeds=seeds, quick=quick)
    jobs, waiting = [], []
    for r in todo_rows:
        c = choose(workdir, r, cands, seeds[0])
        if "note" in c:  # its selection runs first; the seeds once the calib sols have chosen
            jobs += [job(r, k, seeds[0], select=True) for k in range(len(cands[r]))]
            waiting.append(r)
        else:
            jobs += [job(r, c["candidate"], s) for s in seeds]
    env = (f"PYTHONPATH={shlex.quote(str(ROOT))} JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 "
           f"JAX_COMPILATION_CACHE_DIR={shlex.quote(str(workdir / 'jax_cache'))}")
    lines = []
    for j in jobs:
        if is_done(j["workdir"]):
            continue
        wd = shlex.quote(j["workdir"])
        lines.append(f"mkdir -p {wd} && cd {shlex.quote(str(ROOT))} && {env} {shlex.quote(sys.executable)} "
                     f"-m jtrav.sweep {shlex.quote(json.dumps(j, sort_keys=True))} >> {wd}/sweep.log 2>&1")
    return lines, waiting


# --------------------------------------------------------------------------------- the tables
def _where(path) -> str | None:
    """A path relative to the checkout, or only its last two parts when it lies outside (results
    files ship in the repository and must not point outside it)."""
    if path is None:
        return None
    p = pathlib.Path(path).resolve()
    try:
        return str(p.relative_to(ROOT))
    except ValueError:
        return "(outside the checkout)/" + "/".join(p.parts[-2:])


def _world(data) -> dict:
    """Preset and seed of the world the features were made from (its simulation.json), if found."""
    try:
        raw = FeaturesDir(data).raw_sols()
        sim = json.loads((raw / "simulation.json").read_text())
        return {"preset": sim.get("preset"), "seed": sim.get("seed"), "dir": _where(raw)}
    except (OSError, KeyError, ValueError, TypeError):
        return {"preset": None, "seed": None, "dir": None}


def _stat(values, ci=None) -> dict:
    """evaluate's seed statistics of one metric, with the first seed's interval over test sols."""
    return {**je.seed_stat(values), "ci_first_seed": ci}


def _find(m, set_name, predictor):
    return next((r for r in m.get("rows", []) or [] if r["set"] == set_name and r["predictor"] == predictor), {})


def collect(tables, workdir, *, rows, seeds, chosen, cands, data, quick) -> dict:
    """Per row: mean, std (ddof 1) over its finished seeds and the first seed's 95% interval over
    test sols, of the Table I / II protocol metrics and the slip-only metrics; the references."""
    out_rows, first_m = [], None
    for r in rows:
        objective, _, in_tables, label = tables.ROWS[r]
        k = chosen[r]["candidate"]
        ms, done_seeds, times = [], [], []
        for s in seeds:
            wd = run_dir(workdir, r, k, s)
            if is_done(wd):
                ms.append(json.loads((wd / "metrics.json").read_text()))
                done_seeds.append(s)
                times.append(json.loads((wd / DONE).read_text()).get("total_s"))
        entry = {"row": r, "label": label, "objective": objective, "tables": list(in_tables), "seeds": done_seeds,
                 "candidate": k, "overrides": list(cands[r][k]), "n_candidates": len(cands[r]),
                 "calib_selection_scores": chosen[r].get("scores"), "run_s": times}
        if ms:
            first_m = first_m or ms[0]
            for set_name, keys in (("protocol", sorted(set(TABLE_II) | {"max_f1"})), ("slip", SLIP),
                                   ("rock_band", ROCK)):
                entry[set_name] = {key: _stat([_find(m, set_name, "model").get(key) for m in ms],
                                              _find(ms[0], set_name, "model").get(f"ci_{key}")) for key in keys}
            entry["calibration_q10_q90"] = (_stat([m.get("coverage") for m in ms])
                                            if objectives.lookup(objective).has_quantiles else None)
        out_rows.append(entry)
    refs = []
    if first_m is not None:
        names = [x["predictor"] for x in first_m.get("rows", []) if x["set"] == "slip" and x["predictor"] != "model"]
        for name in names:
            ref = {"row": name, "label": f"reference: {name}", "tables": ["I", "II"], "seeds": [],
                   "protocol": {key: _stat([_find(first_m, "protocol", name).get(key)],
                                           _find(first_m, "protocol", name).get(f"ci_{key}")) for key in TABLE_II},
                   "slip": {key: _stat([_find(first_m, "slip", name).get(key)],
                                       _find(first_m, "slip", name).get(f"ci_{key}")) for key in SLIP},
                   "rock_band": {key: _stat([_find(first_m, "rock_band", name).get(key)],
                                            _find(first_m, "rock_band", name).get(f"ci_{key}")) for key in ROCK}}
            refs.append(ref)
    meta = {"encoder": (first_m or {}).get("encoder"), "data_dir": _where(data), "world": _world(data),
            "commit": git_commit(ROOT, short=True), "quick": bool(quick), "seeds_requested": list(seeds),
            "slip_unsafe_threshold": (first_m or {}).get("slip_unsafe_threshold"),
            "test_sols": ((first_m or {}).get("bootstrap") or {}).get("test_sols"),
            "n_boot": ((first_m or {}).get("bootstrap") or {}).get("n_boot"),
            "config": str(pathlib.Path(tables.__file__).relative_to(ROOT)) if str(tables.__file__).startswith(str(ROOT))
            else str(tables.__file__)}
    return {"sweep": meta, "rows": out_rows, "references": refs, "paper": getattr(tables, "PAPER", None),
            "probes": probe_rows(data)}


def probe_rows(data) -> dict | None:
    """The probes of the sweep's features (`launch.py probe` writes FEATURES/probe.json), as reference
    rows: per input set and probe, the test track and dense-truth numbers; None without probe.json."""
    path = pathlib.Path(data) / "probe.json"
    if not path.is_file():
        return None
    doc = json.loads(path.read_text())
    rows = {}
    for r in doc.get("results", []):
        if not r.get("available") or not r.get("test"):
            continue
        row = rows.setdefault((r["input"], r["probe"]), {"input": r["input"], "probe": r["probe"]})
        for metric, value in r["test"].items():
            row[f"{r['target']}_{metric}"] = value
    return {"file": _where(path), "encoder": doc.get("encoder"), "sizes": doc.get("sizes"), "rows": list(rows.values())}


def _fmt(stat, with_ci=True) -> str:
    if not stat or stat.get("mean") is None:
        return "n/a"
    s = f"{stat['mean']:.3f}"
    if stat.get("std") is not None:
        s += f" ± {stat['std']:.3f}"
    ci = stat.get("ci_first_seed")
    if with_ci and ci and None not in ci:
        s += f" [{ci[0]:.2f}, {ci[1]:.2f}]"
    return s


def orderings(res) -> list[dict]:
    """Per metric of the paper's table: the rows both report, in the paper's order and in ours (means
    over seeds), and how many pairs of rows the two put in the same order."""
    means = (res.get("paper") or {}).get("means") or {}
    ours = {}
    for r in res["rows"]:
        for metric in ("auroc", "ap", "precision", "recall", "f1", "spearman"):
            stat = (r.get("slip" if metric == "spearman" else "protocol") or {}).get(metric) or {}
            if stat.get("mean") is not None:
                ours.setdefault(metric, {})[r["row"]] = stat["mean"]
    out = []
    for metric in (res.get("paper") or {}).get("columns", []):
        both = [k for k in means if metric in means[k] and k in ours.get(metric, {})]
        if len(both) < 2:
            continue
        pairs = [(a, b) for i, a in enumerate(both) for b in both[i + 1:]]
        agree = sum((means[a][metric] - means[b][metric]) * (ours[metric][a] - ours[metric][b]) > 0 for a, b in pairs)
        out.append({"metric": metric, "paper": sorted(both, key=lambda k: -means[k][metric]),
                    "ours": sorted(both, key=lambda k: -ours[metric][k]), "agree": int(agree), "pairs": len(pairs)})
    return out


ANALYSIS_MARK = "<!-- analysis: text below this line is kept when the sweep rewrites this file -->"


def format_markdown(res, *, figure=None, keep="") -> str:
    m = res["sweep"]
    w = m["world"]
    lines = ["# The paper's tables on the synthetic benchmark", "",
             "Written by `python launch.py sweep --config experiments/paper_tables.py` "
             f"({'--quick: the tiny ci world, a few steps; plumbing, not results' if m['quick'] else 'the full sweep'}). "
             f"Encoder `{m['encoder']}`, world preset `{w.get('preset')}` (seed {w.get('seed')}), features "
             f"`{m['data_dir']}`, commit `{m['commit']}`, seeds requested {m['seeds_requested']}; "
             f"unsafe slip >= {m['slip_unsafe_threshold'] if m['slip_unsafe_threshold'] is None else round(m['slip_unsafe_threshold'], 4)} "
             f"(training p90), {len(m['test_sols'] or [])} test sols.", "",
             "Each cell: mean ± std over the seeds that finished (ddof 1), then [the first seed's 95% interval over "
             f"test sols, {m['n_boot']} resamples]. Reference predictors do not train, so they have one value. "
             "docs/evaluation.md defines every metric; docs/baselines.md every row.", ""]

    def table(title, set_name, keys, which):
        lines.extend([f"## {title}", "", "| row | seeds | " + " | ".join(keys) + " |",
                      "| --- | --- | " + " | ".join("---" for _ in keys) + " |"])
        for r in res["rows"] + res["references"]:
            if (which and which not in r.get("tables", [])) or set_name not in r:
                continue
            if all((r[set_name].get(k) or {}).get("mean") is None for k in keys):
                continue  # e.g. the ceiling: a slip, undefined on rocks
            lines.append(f"| {r['label']} | {len(r['seeds']) or '-'} | "
                         + " | ".join(_fmt(r[set_name].get(k)) for k in keys) + " |")
        lines.append("")

    table("Table II: baselines (protocol: unsafe = high-slip driven pixels or rocks; P/R/F1 at the calib threshold)",
          "protocol", list(TABLE_II), "II")
    lines.extend(["## Table I: ablations", "", "| row | seeds | protocol auroc | protocol ap | spearman (q50 or hazard vs slip) |",
                  "| --- | --- | --- | --- | --- |"])
    for r in res["rows"] + res["references"]:
        if "I" not in r.get("tables", []) or "protocol" not in r or r["protocol"]["auroc"].get("mean") is None:
            continue
        lines.append(f"| {r['label']} | {len(r['seeds']) or '-'} | {_fmt(r['protocol'].get('auroc'))} | "
                     f"{_fmt(r['protocol'].get('ap'))} | {_fmt(r['slip'].get('spearman'))} |")
    lines.append("")
    table("Slip only (driven pixels: high slip against the rest; Spearman over pixels and over intervals)",
          "slip", list(SLIP), None)
    probes = res.get("probes")
    if probes and probes.get("rows"):
        cols = (("track_unsafe_auroc", "track slip >= cut AUROC"), ("track_slip_spearman", "track Spearman"),
                ("dense_unsafe_auroc", "dense AUROC"), ("dense_slip_spearman", "dense Spearman"))
        lines.extend(["### What the same tokens carry (probes, references)", "",
                      f"`python launch.py probe` on the sweep's features (`{probes['file']}`, encoder "
                      f"`{probes.get('encoder')}`): probes fitted on train pixels, chosen on calib, scored on sampled "
                      "test pixels (not every pixel, so beside the rows above, not equal to them); docs/evaluation.md "
                      "says how to read them.", "",
                      "| input | probe | " + " | ".join(c[1] for c in cols) + " |",
                      "| --- | --- | " + " | ".join("---" for _ in cols) + " |"])
        for r in probes["rows"]:
            cells = ["n/a" if r.get(k) is None else f"{r[k]:.3f}" for k, _ in cols]
            lines.append(f"| {r['input']} | {r['probe']} | " + " | ".join(cells) + " |")
        lines.append("")
    table("Rocks against driven ground at the same stereo range (rock_band)", "rock_band", list(ROCK), None)
    lines.extend(["## Hyper-parameter selection", "",
                  "Every objective tried the same number of configurations, chosen on the calib sols only "
                  "(protocol AUROC of the first seed):", ""])
    for r in res["rows"]:
        sel = "" if r["calib_selection_scores"] is None else f", calib AUROC of the candidates {['%.3f' % x for x in r['calib_selection_scores']]}"
        lines.append(f"- {r['row']}: {r['n_candidates']} configuration(s), chose {r['overrides'] or 'the published one'}{sel}; "
                     f"run times {[round(t) for t in r['run_s'] if t is not None]} s")
    lines.append("")
    paper = res.get("paper") or {}
    lines.extend(["## The paper's own results (a separate table: only orderings are compared)", ""])
    labels = {r["row"]: r["label"] for r in res["rows"]}
    if paper.get("source"):
        lines.extend([f"From {paper['source']}.", ""])
    if paper.get("rows"):
        lines.extend(["| row | " + " | ".join(paper["columns"]) + " |", "| --- | " + " | ".join("---" for _ in paper["columns"]) + " |"])
        lines.extend(f"| {labels.get(k, k)} | " + " | ".join(str(v) for v in vals) + " |" for k, vals in paper["rows"].items())
        lines.append("")
    if paper.get("note"):
        lines.extend([paper["note"], ""])
    order = orderings(res)
    if order:
        lines.extend(["Orderings, the paper's against ours (means over seeds; a pair of rows agrees when both put them "
                      "in the same order):", "", "| metric | paper | ours | pairs in the same order |",
                      "| --- | --- | --- | --- |"])
        lines.extend(f"| {o['metric']} | {' > '.join(o['paper'])} | {' > '.join(o['ours'])} | "
                     f"{o['agree']} of {o['pairs']} |" for o in order)
        lines.append("")
    if figure:
        lines.extend(["## Latent features (like the paper's Fig. 5)", "", f"![latents]({figure})", "",
                      "PCA and t-SNE of held-out (test sol) track-pixel decoder features, coloured by slip, "
                      "for the full method and for lambda_MM = 0 (first seed of each; `jtrav/latents.py`).", ""])
    lines.append(ANALYSIS_MARK)
    return "\n".join(lines) + "\n" + keep


LATENT_ROWS = (("ours", "full method"), ("ours_no_mm", "lambda_MM = 0"))


def latent_figure(res, workdir, out):
    """latents.png (and latents.json) in `out` from the first finished seed of each of LATENT_ROWS,
    like the paper's Fig. 5; its file name, or None when a row has no finished run."""
    runs = []
    by_row = {r["row"]: r for r in res["rows"]}
    for row, title in LATENT_ROWS:
        r = by_row.get(row)
        if not r or not r["seeds"]:
            return None
        f, s = latents.track_features(run_dir(workdir, row, r["candidate"], r["seeds"][0]))
        runs.append((f"{title} (seed {r['seeds'][0]})", f, s))
    name = "latents.png"
    latents.figure(pathlib.Path(out) / name, runs)
    stats = {title: {"n": int(len(s)), "pca_slip_spearman": latents.pc_slip(f, s)} for title, f, s in runs}
    (pathlib.Path(out) / "latents.json").write_text(json.dumps(stats, indent=2) + "\n")
    return name


def write(res, out, *, workdir, log=print):
    """results.json and results.md (and the latent figure) into `out`; a hand-written analysis below
    ANALYSIS_MARK in an existing results.md is kept."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md = out / "results.md"
    keep = ""
    if md.is_file() and ANALYSIS_MARK in md.read_text():
        keep = md.read_text().split(ANALYSIS_MARK, 1)[1].lstrip("\n")
    figure = latent_figure(res, workdir, out)
    (out / "results.json").write_text(json.dumps(res, indent=2, allow_nan=False) + "\n")
    md.write_text(format_markdown(res, figure=figure, keep=keep))
    log(f"wrote {out / 'results.md'} and {out / 'results.json'}")


if __name__ == "__main__":
    _run_one(json.loads(sys.argv[1]))
