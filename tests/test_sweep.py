"""`launch.py sweep --quick` end to end on a ci world: rows x seeds, the calib-only choice between
candidate configurations, results.md / results.json written where --out says, and resume (a
second call trains nothing); the latent figure from a finished run; bad flags.

One row (`ours`, 2 quick candidates) and 2 seeds keep it to three tiny trainings (~1 min each on
2 busy cores, mostly XLA compiles).
"""

import json
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT

CONFIG = str(ROOT / "experiments" / "paper_tables.py")


def _sweep(workdir, out, *extra):
    proc = subprocess.run([sys.executable, "launch.py", "sweep", "--config", CONFIG, "--workdir", str(workdir),
                           "--quick", "--rows", "ours", "--seeds", "0-1", "--out", str(out), *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    return proc.stdout


@pytest.fixture(scope="module")
def swept(ci_features, tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    # --quick makes the ci world (seed 0) and its texture features at 112 x 154 under W/data when
    # they are missing, by the calls conftest's session `ci_features` was made with: a copy of those
    # is put there first, so the sweep finds its dataset made (ensure_data) and trains on it
    shutil.copytree(ci_features, root / "w" / "data" / "ci_features")
    first = _sweep(root / "w", root / "out")
    return {"root": root, "first": first}


def test_every_candidate_then_every_seed_is_trained_and_the_tables_are_written(swept):
    out, w = swept["root"] / "out", swept["root"] / "w"
    assert swept["first"].count("sweep: start") == 3  # 2 candidates on seed 0, then seed 1 of the chosen one
    res = json.loads((out / "results.json").read_text())
    row = next(r for r in res["rows"] if r["row"] == "ours")
    assert row["seeds"] == [0, 1] and row["n_candidates"] == 2
    scores = row["calib_selection_scores"]
    assert row["candidate"] == max(range(2), key=lambda k: scores[k])  # the calib sols chose
    sel = json.loads((w / "runs" / "ours" / "selection.json").read_text())
    assert sel["candidate"] == row["candidate"]
    for key in ("auroc", "ap", "precision", "recall", "f1"):
        stat = row["protocol"][key]
        assert stat["n"] == 2 and stat["std"] is not None and len(stat["ci_first_seed"]) == 2
        per_seed = [json.loads((w / "runs" / "ours" / f"c{row['candidate']}" / f"seed_{s}" / "metrics.json")
                               .read_text())["rows"] for s in (0, 1)]
        vals = [next(x for x in rows if x["set"] == "protocol" and x["predictor"] == "model")[key] for rows in per_seed]
        assert stat["values"] == pytest.approx(vals)
    assert row["slip"]["spearman"]["n"] == 2
    refs = {r["row"] for r in res["references"]}
    assert {"row", "range", "brightness", "contrast"} <= refs
    assert res["sweep"]["world"]["preset"] == "ci" and res["sweep"]["encoder"] and res["sweep"]["commit"]
    md = (out / "results.md").read_text()
    assert "Table II" in md and "Table I" in md and "reference: row" in md and res["sweep"]["commit"] in md


def test_a_second_call_trains_nothing_and_keeps_a_hand_written_analysis(swept):
    from jtrav.sweep import ANALYSIS_MARK

    out = swept["root"] / "out"
    md = out / "results.md"
    md.write_text(md.read_text() + "Hand-written analysis.\n")
    again = _sweep(swept["root"] / "w", out)
    assert "sweep: start" not in again and again.count("sweep: skip") == 4  # 2 candidates, then 2 seeds
    text = md.read_text()
    assert text.count(ANALYSIS_MARK) == 1 and text.endswith("Hand-written analysis.\n")
    (out / "results.json").unlink()
    report = _sweep(swept["root"] / "w", out, "--no-train")  # tables of what is finished, nothing run
    assert "sweep: start" not in report and "sweep: skip" not in report
    assert json.loads((out / "results.json").read_text())["rows"][0]["seeds"] == [0, 1]


def test_latent_figure_from_a_finished_run(swept, tmp_path):
    from jtrav import latents
    from jtrav.sweep import run_dir

    f, s = latents.track_features(run_dir(swept["root"] / "w", "ours", 0, 0), max_pixels=300)
    assert f.shape[0] == s.shape[0] > 10 and f.shape[1] == 64
    path = latents.figure(tmp_path / "lat.png", [("a", f, s), ("b", f[::-1], s[::-1])])
    assert path.stat().st_size > 10_000


def test_bad_flags_are_one_line(tmp_path):
    for args, msg in ((["--seeds", "x"], "--seeds 'x'"), (["--rows", "nope"], "--rows 'nope'")):
        proc = subprocess.run([sys.executable, "launch.py", "sweep", "--config", CONFIG, "--workdir", str(tmp_path / "w"),
                               "--data", str(ROOT / "nope"), *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and msg in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
        assert not (tmp_path / "w").exists()  # nothing is made before the flags are checked


def test_calibration_is_tabled_for_the_objectives_with_quantiles(tmp_path):
    """`collect` asks each row's objective whether it has quantiles (no name branches): ours and
    STERLING get their [q10, q90] coverage, V-STRONG and Castro none."""
    import types

    from jtrav import sweep

    rows = {"ours": "ours", "sterling": "sterling", "vstrong": "vstrong", "castro": "castro"}
    tables = types.SimpleNamespace(ROWS={r: (o, {}, ("II",), r) for r, o in rows.items()},
                                   __file__=str(ROOT / "experiments" / "paper_tables.py"))
    for r in rows:
        wd = sweep.run_dir(tmp_path, r, 0, 0)
        wd.mkdir(parents=True)
        (wd / "metrics.json").write_text(json.dumps({"coverage": 0.75, "rows": []}))
        (wd / sweep.DONE).write_text(json.dumps({"total_s": 1.0}))
    res = sweep.collect(tables, tmp_path, rows=list(rows), seeds=[0], chosen={r: {"candidate": 0} for r in rows},
                        cands={r: [[]] for r in rows}, data=tmp_path / "nope", quick=True)
    cal = {e["row"]: e["calibration_q10_q90"] for e in res["rows"]}
    assert cal["vstrong"] is None and cal["castro"] is None
    assert cal["ours"]["mean"] == cal["sterling"]["mean"] == 0.75


def test_the_paper_table_and_its_orderings_against_ours():
    """The paper's rows are printed in a table of their own, and each metric's ordering of the rows
    is compared with ours pair by pair (a reversed pair counts as disagreement)."""
    from experiments import paper_tables
    from jtrav import sweep

    def row(key, auroc, rho):
        return {"row": key, "label": paper_tables.ROWS[key][3], "protocol": {"auroc": {"mean": auroc}},
                "slip": {"spearman": {"mean": rho}}}

    # paper: ours 0.874 > castro 0.816 > vstrong 0.645 on AUROC; here castro is put first
    res = {"rows": [row("ours", 0.80, 0.5), row("castro", 0.85, None), row("vstrong", 0.70, 0.1)],
           "paper": paper_tables.PAPER}
    order = {o["metric"]: o for o in sweep.orderings(res)}
    assert order["auroc"]["paper"] == ["ours", "castro", "vstrong"]
    assert order["auroc"]["ours"] == ["castro", "ours", "vstrong"]
    assert (order["auroc"]["agree"], order["auroc"]["pairs"]) == (2, 3)
    assert "spearman" not in order  # the paper gives rho for ours only among these rows
    res["rows"].append(row("ours_no_mm", 0.75, 0.6))  # paper: 0.316 below ours' 0.721; here above
    order = {o["metric"]: o for o in sweep.orderings(res)}
    assert (order["spearman"]["agree"], order["spearman"]["pairs"]) == (0, 1)
    res["sweep"] = {"world": {}, "quick": False, "encoder": "e", "data_dir": "d", "commit": "c",
                    "seeds_requested": [0], "slip_unsafe_threshold": 0.1, "test_sols": [], "n_boot": 10}
    res["references"] = []
    for r in res["rows"]:
        r.update(seeds=[0], tables=["I", "II"], calib_selection_scores=None, n_candidates=1, overrides=[], run_s=[])
    res["probes"] = {"file": "f/probe.json", "encoder": "e", "rows": [
        {"input": "features", "probe": "hgb", "track_unsafe_auroc": 0.75, "track_slip_spearman": 0.46}]}
    md = sweep.format_markdown(res)
    assert "| features | hgb | 0.750 | 0.460 | n/a | n/a |" in md
    assert "| ours (full: L_rank + L_mask + L_MM) | 0.874 ± 0.003 |" in md and "| auroc | ours > castro > ours_no_mm > vstrong | castro > ours > ours_no_mm > vstrong | 5 of 6 |" in md


def test_probe_rows_from_the_features_probe_file(tmp_path):
    from jtrav import sweep

    assert sweep.probe_rows(tmp_path) is None
    doc = {"encoder": "e", "sizes": {}, "results": [
        {"input": "features", "probe": "hgb", "target": "track_unsafe", "available": True, "test": {"auroc": 0.7, "ap": 0.2}},
        {"input": "features", "probe": "hgb", "target": "track_slip", "available": True, "test": {"spearman": 0.4}},
        {"input": "truth_class", "probe": "hgb", "target": "dense_slip", "available": False, "test": None}]}
    (tmp_path / "probe.json").write_text(json.dumps(doc))
    rows = sweep.probe_rows(tmp_path)["rows"]
    assert rows == [{"input": "features", "probe": "hgb", "track_unsafe_auroc": 0.7, "track_unsafe_ap": 0.2,
                     "track_slip_spearman": 0.4}]


def test_the_sweep_makes_the_main_jobs_features(tmp_path, monkeypatch):
    """One owner: the full sweep's missing dataset is made with the main job's encoder, geometry
    channels and image size, and the ci size the tests' features use is the preset's."""
    from conftest import CI_IMAGE_SIZE
    from input_pipeline import features
    from jtrav import sweep
    from jtrav.jobs import default
    from jtrav.sim import run
    from jtrav.sim.presets import FEATURES_IMAGE_SIZE

    calls = []
    monkeypatch.setattr(sweep, "simulate", lambda world, preset, seed, **k: calls.append(("sim", world, preset, seed)))
    monkeypatch.setattr(sweep, "build_features", lambda world, out, **k: calls.append(("features", out, k)))
    assert sweep.simulate.__module__ != run.__name__ and features.build_features is not sweep.build_features
    monkeypatch.setattr(sweep, "ROOT", tmp_path)
    assert sweep.ensure_data(tmp_path / "w", quick=False, log=lambda *a: None) == tmp_path / "data" / "default" / "features"
    (_, world, preset, seed), (_, out, k) = calls
    args = default.parser().parse_args([])
    assert (preset, seed, world) == (args.preset, args.seed, tmp_path / "data" / "default")
    assert out == default.features_folder(world, args)
    assert (k["encoder"], k["geometry"], tuple(k["image_size"])) == (args.encoder, args.geometry, tuple(args.image_size))
    assert tuple(args.image_size) == FEATURES_IMAGE_SIZE["default"] and CI_IMAGE_SIZE == FEATURES_IMAGE_SIZE["ci"]


def test_the_calib_choice_is_made_in_one_place_for_the_sweep_and_its_job_list(tmp_path):
    """`choose` picks the candidate with the best calib AUROC once its selection runs have all
    finished; `run_sweep` and `--emit-jobs` (job_commands) both go through it."""
    import inspect
    import types

    from jtrav import sweep

    cands = {"a": [[], ["--config.stage1.lr=3e-3"]], "b": [[]]}
    assert sweep.choose(tmp_path, "b", cands, 0) == {"candidate": 0, "scores": None}
    assert sweep.choose(tmp_path, "a", cands, 0)["note"] == "selection not finished"
    for k, auroc in enumerate((0.61, 0.72)):
        wd = sweep.run_dir(tmp_path, "a", k, 0)
        wd.mkdir(parents=True)
        (wd / sweep.DONE).write_text(json.dumps({"calib_auroc": auroc}))
    assert sweep.choose(tmp_path, "a", cands, 0) == {"candidate": 1, "scores": [0.61, 0.72],
                                                      "overrides": ["--config.stage1.lr=3e-3"]}
    # the job list now has the chosen candidate's seeds, less seed 0, which its selection run was
    tables = types.SimpleNamespace(ROWS={"a": ("ours", {}, ("II",), "a")}, CANDIDATES=cands,
                                   __file__=str(ROOT / "experiments" / "paper_tables.py"))
    (tmp_path / "feats").mkdir()
    (tmp_path / "feats" / "metadata.json").write_text("{}")
    lines, waiting = sweep.job_commands(tables, tmp_path, seeds=[0, 1], data=tmp_path / "feats", log=lambda *a: None)
    assert waiting == [] and len(lines) == 1 and "runs/a/c1/seed_1" in lines[0] and '"candidate": 1' in lines[0]
    assert "choose(" in inspect.getsource(sweep.run_sweep)


def test_a_run_process_gets_the_sweeps_cache_unless_the_caller_set_one():
    from jtrav import sweep

    job = {"jax_cache": "/w/jax_cache"}
    env = sweep.run_env(job, {"PYTHONPATH": "/elsewhere", "HOME": "/h"})      # a PYTHONPATH of the caller's is replaced
    assert env["PYTHONPATH"] == str(ROOT) and env["HOME"] == "/h"
    assert env["JAX_COMPILATION_CACHE_DIR"] == "/w/jax_cache" and env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] == "0"
    mine = sweep.run_env(job, {"JAX_COMPILATION_CACHE_DIR": "/mine", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "2"})
    assert mine["JAX_COMPILATION_CACHE_DIR"] == "/mine" and mine["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] == "2"
