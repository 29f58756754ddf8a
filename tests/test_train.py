"""Training end to end: the sharded step (1, 2, 4 devices vs an unsharded reference), learning on
learnable fake data (and not on permuted slips), the loop's NaN stop, the stage-2 freeze, the
unsafe-slip threshold's split, configs, the real `launch.py` path on the ci world (train smoke ->
evaluate, on the session's ci features, which tests/test_interrupt.py holds equal to what
`launch.py simulate` and `launch.py features` write), and a run killed with SIGKILL mid-way that, restarted with
the same command, ends exactly where an uninterrupted run ends.

The sharding check (4 host devices) and the learning check run in background subprocesses started
with the module, so their compiles overlap the ci world's; all use XLA:CPU optimisation level 0,
which roughly halves compile time and changes nothing the tests compare (every compared run uses
the same flags).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import FAST_XLA, ROOT
from jtrav import train as jt
from jtrav.configs import apply_overrides, load_config
from jtrav.errors import UsageError

SMOKE = str(ROOT / "experiments" / "smoke.py")


def _background(script, xla_flags):
    """Start a tests/ script in its own process (it needs its own XLA flags); kill it if unread."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS=xla_flags)
    proc = subprocess.Popen([sys.executable, str(ROOT / "tests" / script)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    yield proc
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


@pytest.fixture(scope="module", autouse=True)
def sharding_proc():
    yield from _background("sharding_check.py", f"--xla_force_host_platform_device_count=4 {FAST_XLA}")


@pytest.fixture(scope="module", autouse=True)
def learning_proc():
    yield from _background("learning_check.py", FAST_XLA)


def _results(proc):
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    return json.loads(stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def sharding_results(sharding_proc):
    return _results(sharding_proc)


@pytest.fixture(scope="module")
def learning_results(learning_proc):
    return _results(learning_proc)


def _env():
    # the training processes here compile identical programs: conftest's session compilation
    # cache (inherited through os.environ) makes only the first pay XLA:CPU's compile time
    return dict(os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS=FAST_XLA)


def _launch(env, *args, timeout=300):
    out = subprocess.run([sys.executable, "launch.py", *args], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=timeout)
    assert out.returncode == 0, (args, out.stdout[-2000:], out.stderr[-4000:])
    return out


@pytest.fixture(scope="module")
def ci(ci_features, tmp_path_factory):
    """The ci world's features (at ~native resolution: 8 x 11 patches of 14 px), one smoke run.

    The features are a copy of conftest's session `ci_features`: what `launch.py simulate --preset
    ci` then `launch.py features --image-size 112 154` write, byte for byte (tests/test_interrupt.py
    runs both jobs to the end and compares every file), so they are not made a second time here;
    the run is trained, and evaluated below, through launch.py."""
    root = tmp_path_factory.mktemp("e2e")
    env = _env()
    shutil.copytree(ci_features, root / "features")
    train_args = ["train", "--config", SMOKE, "--workdir", None, f"--config.data.dir={root / 'features'}",
                  "--no-progress"]
    run = root / "run_a"
    _launch(env, *[str(run) if a is None else a for a in train_args])
    return {"root": root, "env": env, "run": run, "train_args": train_args}


def test_smoke_train_then_evaluate_through_launch(ci):
    run = ci["run"]
    out = _launch(ci["env"], "evaluate", "--workdir", str(run), "--no-progress")
    m = json.loads((run / "metrics.json").read_text())
    for key in ("auroc", "ap", "precision", "recall", "f1", "max_f1", "spearman", "coverage", "threshold",
                "dense_spearman", "dense_auroc", "encoder", "data_dir"):
        assert key in m, key
    assert m["encoder"].startswith("texture") and m["n_track"] > 0 and m["n_neg"] >= 0
    # the ci world's test split holds both classes, so every protocol metric is a number
    assert 0 < m["n_track_unsafe"] < m["n_track"] + m["n_neg"], m
    for key in ("auroc", "ap", "max_f1"):
        assert isinstance(m[key], float) and 0.0 < m[key] <= 1.0, (key, m[key])
    run_json = json.loads((run / "run.json").read_text())
    assert m["slip_unsafe_threshold"] == run_json["slip_unsafe_threshold"]
    assert "AUROC" in out.stdout and "max-F1" in out.stdout
    for name in ("hazard_overlays.png", "roc_pr.png", "run.json", "config.json"):
        assert (run / name).is_file(), name
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert {"rank", "mask", "mm", "l2_grads", "l2_params", "l2_updates", "steps_per_s"} <= set(rows[0])
    assert {r["stage"] for r in rows} == {"stage1", "stage2"}


def test_evaluate_refuses_features_of_another_encoder(ci, tmp_path):
    from jtrav.evaluate import evaluate

    meta = json.loads((ci["root"] / "features" / "metadata.json").read_text())
    other = tmp_path / "other"
    other.mkdir()
    for f in (ci["root"] / "features").iterdir():
        if f.is_file():
            (other / f.name).symlink_to(f)
    (other / "metadata.json").unlink()
    meta["encoder"]["name"] = "dinov2_vitl14"
    (other / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(UsageError, match="dinov2_vitl14.*texture"):
        evaluate(ci["run"], other, progress=False, figures=False)
    # the job says so in one line (exit 2), as for a wrong flag
    proc = subprocess.run([sys.executable, "launch.py", "evaluate", "--workdir", str(ci["run"]), "--data", str(other),
                           "--no-progress", "--no-figures"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "dinov2_vitl14" in proc.stderr, proc.stderr


def _restore(run):
    from jtrav.checkpoints import restore_params
    from jtrav.models.traversability import init_params
    from jtrav.rundir import Run

    config = Run(run).config
    meta = json.loads((run / "run.json").read_text())
    _, template = init_params(config.model, feat_dim=meta["dim"], psd_dim=meta["num_freq"])
    return {stage: restore_params(run, stage, template=template, config=config) for stage in ("stage1", "stage2")}


def test_stage2_leaves_decoder_and_proprio_bit_identical_and_trains_the_head(ci):
    (p1, step1), (p2, step2) = _restore(ci["run"])["stage1"], _restore(ci["run"])["stage2"]
    assert step1 == 60 and step2 == 10
    for part in ("decoder", "proprio"):
        leaves1, leaves2 = jax.tree.leaves(p1[part]), jax.tree.leaves(p2[part])
        assert len(leaves1) == len(leaves2) > 0
        assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(leaves1, leaves2)), part
    # stage 1 carried the head frozen at its initial values; stage 2 moved every leaf of it
    moved = jax.tree.map(lambda a, b: not np.array_equal(np.asarray(a), np.asarray(b)), p1["head"], p2["head"])
    assert all(jax.tree.leaves(moved)), moved


def _stored_track_slip(features, split):
    from input_pipeline.pipeline import make_loader

    loader = make_loader(features, split, batch_size=1, seed=0, num_epochs=1, shuffle=False, shard_index=0,
                         shard_count=1, max_sizes="stored", num_threads=1, prefetch=1)
    return np.concatenate([b["track_slip"][b["track_mask"] & b["example_mask"][:, None]] for b in loader])


def test_unsafe_threshold_is_the_train_splits_p90_of_every_track_pixel(ci):
    run = json.loads((ci["run"] / "run.json").read_text())
    p90 = {split: float(np.quantile(_stored_track_slip(ci["root"] / "features", split), 0.9))
           for split in ("train", "calib", "test")}
    assert len(set(p90.values())) == 3, p90  # the splits differ, so the check below can tell them apart
    assert run["slip_unsafe_threshold"] == pytest.approx(p90["train"], rel=1e-6, abs=0), p90
    assert run["train_track_pixels"] == _stored_track_slip(ci["root"] / "features", "train").size


def test_slip_quantile_uses_valid_pixels_of_the_named_split_only():
    """Padded pixels and padded examples hold huge slips that must not count; other splits differ."""
    rng = np.random.default_rng(0)

    def batch(slip_lo, slip_hi):
        slip = rng.uniform(slip_lo, slip_hi, (3, 5)).astype(np.float32)
        track_mask = np.ones((3, 5), bool)
        track_mask[0, 3:] = False
        slip[0, 3:] = 50.0  # padded rows of a real example
        slip[2] = 90.0  # a padded example (its track rows look valid)
        return {"track_slip": slip, "track_mask": track_mask, "example_mask": np.array([True, True, False])}

    splits = {"train": [batch(0.0, 0.2) for _ in range(3)], "calib": [batch(0.5, 0.6)], "test": [batch(0.8, 0.9)]}

    class Stub:
        kind, dir = "stub", "stub-data"

        def loader(self, split, *, seed, num_epochs=None, shuffle=True):
            assert num_epochs == 1 and not shuffle  # one unshuffled pass
            return iter(splits[split])

    want = np.concatenate([np.concatenate([b["track_slip"][0, :3], b["track_slip"][1]]) for b in splits["train"]])
    got, n = jt.slip_quantile(Stub(), "train", 0.9)
    assert n == want.size == 24 and got == pytest.approx(np.quantile(want, 0.9), rel=1e-7)
    assert got < 0.2
    assert jt.slip_quantile(Stub(), "calib", 0.9)[0] > 0.5
    splits["empty"] = [dict(batch(0, 1), example_mask=np.zeros(3, bool))]
    with pytest.raises(ValueError, match="stub-data: split 'empty' has no track pixels"):
        jt.slip_quantile(Stub(), "empty")


def test_model_learns_slip_where_the_fake_data_makes_it_learnable(learning_results):
    """tests/learning_check.py: held-out AUROC of the hazard score (and of q50) against unsafe slip."""
    r = learning_results["learnable"]
    assert r["n_unsafe"] >= 20 and r["n_pixels"] - r["n_unsafe"] >= 20, r
    assert r["auroc"] >= 0.8 and r["auroc_q50"] >= 0.8, r


def test_model_trained_on_permuted_slips_learns_nothing_about_slip(learning_results):
    r = learning_results["permuted"]
    assert r["auroc"] <= 0.6 and r["auroc_q50"] <= 0.6, r


def test_sigkill_mid_run_then_same_command_matches_uninterrupted(ci):
    run = ci["root"] / "run_b"
    args = [sys.executable, "launch.py", *[str(run) if a is None else a for a in ci["train_args"]]]
    proc = subprocess.Popen(args, cwd=ROOT, env=ci["env"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpt = run / "checkpoints" / "stage1"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if ckpt.is_dir() and any(p.name.isdigit() and int(p.name) >= 20 for p in ckpt.iterdir()):
            break
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()[-3000:]
    assert not (run / "run.json").exists()  # it really died mid-way
    _launch(ci["env"], *args[2:])

    a, b = _restore(ci["run"]), _restore(run)
    for stage in ("stage1", "stage2"):
        assert a[stage][1] == b[stage][1]  # same final step
        same = jax.tree.map(lambda x, y: bool(np.array_equal(np.asarray(x), np.asarray(y))), a[stage][0], b[stage][0])
        assert all(jax.tree.leaves(same)), stage
    # The log was rewound to the checkpoint and redone: one row per (stage, step), same losses.
    rows = lambda r: [json.loads(x) for x in (r / "metrics.jsonl").read_text().splitlines()]
    ra, rb = rows(ci["run"]), rows(run)
    assert [(x["stage"], x["step"]) for x in rb] == [(x["stage"], x["step"]) for x in ra]
    np.testing.assert_array_equal([x["loss"] for x in rb], [x["loss"] for x in ra])


def test_one_two_four_devices_match_the_unsharded_reference(sharding_results):
    r = sharding_results
    assert r["n_devices"] == 4
    for n in (1, 2, 4):
        assert r[f"loss_vs_ref_{n}"] < 1e-5, (n, r[f"terms_{n}"])
        assert r[f"grad_vs_ref_{n}"] < 1e-5, n
        assert r[f"grad_vs_1_{n}"] < 1e-5, n
        assert all(np.isfinite(v) for v in r[f"terms_{n}"].values())


def test_train_step_compiles_once_and_learns(sharding_results):
    r = sharding_results
    assert r["compiles"] == 1
    assert r["step_count"] == 6
    assert r["params_changed"] > 1e-4
    assert r["step_losses"][-1] < r["step_losses"][0]
    for key in ("loss", "rank", "mask", "mm", "v2p", "p2v", "l2_grads", "l2_params", "l2_updates", "lr"):
        assert key in r["step_metric_keys"]


def _run_fake_stage(tmp_path, monkeypatch, *, log_every, ckpt_every, losses_by_step, steps=10):
    """The loop itself, with a stand-in step whose metrics at step s (the count after it) are
    losses_by_step.get(s, {}) over finite defaults. Returns (error or None, saved steps, logged steps)."""
    config = load_config(str(ROOT / "experiments" / "smoke.py") + ":fake")
    apply_overrides(config, [f"--config.ckpt_every={ckpt_every}", f"--config.log_every={log_every}",
                             f"--config.stage1.steps={steps}"])
    table = {k: np.full(steps + 2, 1.0, np.float32) for k in ("loss", "rank", "l2_grads")}
    for s, terms in losses_by_step.items():
        for k, v in terms.items():
            table[k][s] = v

    def fake_step(graphdef, loss_fn, tx, sched, mesh):
        def step(state, batch, rng):
            s = state["step"] + 1
            return {**state, "step": s}, {k: jnp.asarray(v)[s] for k, v in table.items()}
        return step

    monkeypatch.setattr(jt.ts, "make_train_step", fake_step)
    from jtrav.data import Source
    from jtrav.metric_writer import MetricWriter

    source = Source(config.data)
    writer = MetricWriter(tmp_path)
    error = None
    try:
        jt.run_stage("stage1", graphdef=None, params={"w": jnp.ones(3)}, frozen={}, loss_fn=None,
                     ocfg=config.stage1, loader=source.loader("train", seed=0), mesh=jt.parallel.make_mesh(1),
                     rng=jax.random.key(0), workdir=tmp_path, writer=writer, config=config, progress=False)
    except FloatingPointError as e:
        error = str(e)
    writer.close()
    saved = sorted(int(p.name) for p in (tmp_path / "checkpoints" / "stage1").iterdir() if p.name.isdigit())
    jsonl = tmp_path / "metrics.jsonl"
    rows = [json.loads(x) for x in jsonl.read_text().splitlines()] if jsonl.exists() else []
    return error, saved, rows


NAN, INF = float("nan"), float("inf")


def test_non_finite_metric_stops_the_run_naming_step_and_term(tmp_path, monkeypatch):
    """Read every step: the state of step 2 was good and is kept; nothing after it."""
    error, saved, rows = _run_fake_stage(tmp_path, monkeypatch, log_every=1, ckpt_every=2,
                                         losses_by_step={s: {"loss": NAN} for s in range(3, 12)})
    assert error is not None and "stage1: non-finite loss=nan at step 3" in error
    assert saved == [2]
    assert [r["step"] for r in rows] == [1, 2]


def test_a_transient_nan_between_reads_is_caught_before_any_checkpoint(tmp_path, monkeypatch):
    """Read every 5 steps, checkpoint every 4: a NaN at step 3 only (finite again at 4, where the
    checkpoint falls) must stop the run at the read of step 4 with nothing saved or logged."""
    error, saved, rows = _run_fake_stage(tmp_path, monkeypatch, log_every=5, ckpt_every=4,
                                         losses_by_step={3: {"loss": NAN}})
    assert error is not None and "stage1: non-finite loss=nan at step 3" in error
    assert saved == [] and rows == []


def test_the_first_bad_step_and_its_terms_are_named(tmp_path, monkeypatch):
    """loss NaN at 6, then rank inf at 7 too; the read at 8 names step 6 and loss only, and the
    checkpoint of step 4 (checked through 4) and the rows of 4 and 5 stay."""
    error, saved, rows = _run_fake_stage(tmp_path, monkeypatch, log_every=5, ckpt_every=4,
                                         losses_by_step={6: {"loss": NAN}, 7: {"loss": NAN, "rank": INF}})
    assert error is not None and "stage1: non-finite loss=nan at step 6;" in error and "rank" not in error
    assert saved == [4]
    assert [r["step"] for r in rows] == [4, 5]


def test_log_rows_are_window_means_of_every_step(tmp_path, monkeypatch):
    """With reads every 5 steps the logged loss is the mean over the window, not its last step."""
    error, _, rows = _run_fake_stage(tmp_path, monkeypatch, log_every=5, ckpt_every=100, steps=10,
                                     losses_by_step={s: {"loss": float(s)} for s in range(1, 11)})
    assert error is None
    assert [(r["step"], r["loss"]) for r in rows] == [(5, 3.0), (10, 8.0)]


def test_config_overrides_and_typos():
    config = load_config(str(ROOT / "experiments" / "default.py"))
    apply_overrides(config, ["--config.stage1.steps=7", "--config.model.ref_grid=(3, 5)",
                             "--config.data.dir", "somewhere", "--config.stage1.lr=1", "--config.eval.num_figures=0"])
    assert config.stage1.steps == 7 and config.model.ref_grid == (3, 5)
    assert config.data.dir == "somewhere" and config.stage1.lr == 1.0 and isinstance(config.stage1.lr, float)
    with pytest.raises(KeyError, match="stage1.stepz"):
        apply_overrides(config, ["--config.stage1.stepz=3"])
    with pytest.raises(ValueError, match="unrecognised"):
        apply_overrides(config, ["--steps=3"])
    with pytest.raises(FileNotFoundError):
        load_config("experiments/no_such.py")
