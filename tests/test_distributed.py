"""Several processes, one run: the host-count-free sampler, and 2 processes (gloo, 127.0.0.1) training
what 1 process trains.

The end-to-end check runs `launch.py train` on experiments/smoke.py with a tiny features dataset:
- A: 1 process with 2 CPU devices;  B: 2 processes with 1 CPU device each (gloo collectives);
- B's final parameters, log rows and run.json equal A's bit for bit: the same global batch is split
  over the same two devices, every device computes the same thing, and the only cross-device sum
  (the pmean of 2 operands) is exact whatever the order of its operands;
- B's checkpoints restore in this (1) process, digests verified, and a 1-process run resumed from
  B's mid-stage-1 checkpoint (loader state written by 2 processes) ends where A ends.
"""

import json
import os
import shutil
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from conftest import FAST_XLA, ROOT
from input_pipeline import pipeline
from jtrav import checkpoints, distributed
from jtrav.errors import UsageError
from jtrav.rundir import Run
from jtrav.fake_data import FakeLoader
from jtrav.models.traversability import init_params
from test_pipeline import GRID, DIM, NF, write_tiny

STEPS = ["--config.stage1.steps=6", "--config.stage2.steps=2", "--config.ckpt_every=3",
         "--config.log_every=3", "--config.data.num_threads=1", "--config.data.prefetch=1"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """13 train, 6 calib, 3 test examples with rows above the smoke caps (so rows get subsampled)."""
    out = write_tiny(tmp_path_factory.mktemp("tiny_dist"), {"train": [5, 0, 8], "calib": [6], "test": [3]})
    (out / "metadata.json").write_text(json.dumps({"grid": list(GRID), "dim": DIM, "F": NF,
                                                   "encoder": {"name": "test"}}))
    return out


# ------------------------------------------------------------------------------ the sampler
def _batches(data, n_hosts, *, batch, num_epochs, max_sizes=None, **kw):
    loaders = [pipeline.make_loader(data, "train", batch_size=batch // n_hosts, seed=4, num_epochs=num_epochs,
                                    shard_index=h, shard_count=n_hosts, num_threads=1, prefetch=1,
                                    max_sizes=max_sizes or {"track": 8, "seg": 2, "neg": 4, "mask": 8},
                                    **kw) for h in range(n_hosts)]
    return loaders


def _concat(host_batches):
    return {k: np.concatenate([b[k] for b in host_batches]) for k in host_batches[0]}


@pytest.mark.parametrize("n_hosts", [2, 4])
def test_host_batches_concatenate_to_the_one_host_batch(tiny, n_hosts):
    """Rows, order, padding and row subsampling: N hosts read exactly what 1 host reads."""
    one, = _batches(tiny, 1, batch=4, num_epochs=3)
    hosts = _batches(tiny, n_hosts, batch=4, num_epochs=3)
    assert len(one) == len(hosts[0]) == 10  # ceil(3 * 13 / 4), the last global batch padded
    for i, want in enumerate(one):
        got = _concat([next(h) for h in hosts])
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=f"global batch {i}, key {k}")
    for h in hosts:
        with pytest.raises(StopIteration):
            next(h)


def test_loader_state_resumes_on_another_host_count(tiny):
    kw = dict(batch=4, num_epochs=None)
    hosts = _batches(tiny, 2, **kw)
    for _ in range(5):
        for h in hosts:
            next(h)
    states = [json.loads(json.dumps(h.get_state())) for h in hosts]
    assert states[0] == states[1]  # one state for the run, whichever process writes it
    ref, = _batches(tiny, 1, **kw)
    want = [next(ref) for _ in range(9)][5:]
    one, = _batches(tiny, 1, **kw)
    one.set_state(states[0])
    for i, w in enumerate(want):
        got = next(one)
        for k in w:
            np.testing.assert_array_equal(got[k], w[k], err_msg=f"batch {5 + i} key {k}")
    other, = _batches(tiny, 1, batch=8, num_epochs=None)
    with pytest.raises(ValueError, match="global_batch"):
        other.set_state(states[0])


def test_fake_loader_hosts_slice_one_global_batch():
    shapes = dict(grid=(2, 3), dim=4, psd_dim=3, image_hw=(8, 12), P=5, S=2, M=3, Q=4, R=6)
    want = next(FakeLoader(seed=3, batch_size=6, **shapes))
    got = _concat([next(FakeLoader(seed=3, batch_size=2, shard_index=h, shard_count=3, **shapes))
                   for h in range(3)])
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


# ------------------------------------------------------------------------------ flags and environment
def test_cluster_env_needs_several_processes():
    assert distributed.cluster_env({}) is None
    assert distributed.cluster_env({"SLURM_JOB_ID": "7", "SLURM_PROCID": "0", "SLURM_NTASKS": "1"}) is None
    assert distributed.cluster_env({"SLURM_JOB_ID": "7", "SLURM_PROCID": "1", "SLURM_NTASKS": "4"}) == "SLURM"
    assert distributed.cluster_env({"TPU_WORKER_HOSTNAMES": "t0"}) is None
    assert distributed.cluster_env({"TPU_WORKER_HOSTNAMES": "t0,t1,t2,t3"}) == "Cloud TPU"
    assert distributed.cluster_env({"JAX_COORDINATOR_ADDRESS": "h:1234"}) == "JAX_COORDINATOR_ADDRESS"


@pytest.mark.parametrize("kw, match", [
    (dict(coordinator="127.0.0.1:1234", num_processes=2), "--process-id missing"),
    (dict(coordinator="127.0.0.1", num_processes=2, process_id=0), "expected HOST:PORT"),
    (dict(coordinator="h:1234", num_processes=2, process_id=2), r"--process-id 2: expected an integer in \[0, 2\)"),
    (dict(coordinator="auto", num_processes=2), "drop --num-processes"),
])
def test_bad_distributed_flags_are_usage_errors(kw, match):
    with pytest.raises(UsageError, match=match):
        distributed.initialize(**kw)


def test_launch_names_the_missing_flag():
    out = subprocess.run([sys.executable, "launch.py", "train", "--config", "experiments/smoke.py:fake",
                          "--workdir", "unused", "--coordinator", "127.0.0.1:1234"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert out.returncode == 2 and "--num-processes, --process-id missing" in out.stderr, out.stderr[-500:]


# ------------------------------------------------------------------------------ 2 processes vs 1
def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train(workdir, data, env_extra, *extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu", **env_extra)
    cmd = [sys.executable, "launch.py", "train", "--config", "experiments/smoke.py", "--workdir", str(workdir),
           f"--config.data.dir={data}", "--no-progress", *STEPS, *extra]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait(*procs):
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, (o[-1000:], e[-3000:])
    return [o for o, _ in outs]


@pytest.fixture(scope="module")
def runs(tiny, tmp_path_factory):
    root = tmp_path_factory.mktemp("dist_runs")
    # every process here compiles into conftest's session compilation cache (through os.environ)
    two_devices = dict(XLA_FLAGS=f"--xla_force_host_platform_device_count=2 {FAST_XLA}")
    port = _free_port()
    one = _train(root / "A", tiny, two_devices)
    two = [_train(root / "B", tiny, dict(XLA_FLAGS=FAST_XLA), "--coordinator", f"127.0.0.1:{port}",
                  "--num-processes", "2", "--process-id", str(i)) for i in range(2)]
    out_b = _wait(one, *two)[1:]
    # C: B's checkpoints cut back to stage 1 step 3, resumed by 1 process (A's programs: cached)
    shutil.copytree(root / "B", root / "C")
    shutil.rmtree(root / "C" / "checkpoints" / "stage1" / "6")
    shutil.rmtree(root / "C" / "checkpoints" / "stage2")
    (root / "C" / "run.json").unlink()
    log = root / "C" / "metrics.jsonl"  # as the run left it when stopped after stage 1 step 3
    log.write_text("".join(line + "\n" for line in log.read_text().splitlines()
                           if json.loads(line)["stage"] == "stage1" and json.loads(line)["step"] <= 3))
    _wait(_train(root / "C", tiny, two_devices))
    return {"root": root, "out_b": out_b}


def _params(workdir):
    config, run = Run(workdir).config, Run(workdir).info
    _, template = init_params(config.model, feat_dim=run["dim"], psd_dim=run["num_freq"])
    params, step = checkpoints.restore_params(workdir, "stage2", template=template, config=config)
    return jax.tree.map(np.asarray, params), step


def _rows(workdir):
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in rows]


def _assert_same_params(a, b):
    same = jax.tree.map(lambda x, y: np.array_equal(x, y), a, b)
    bad = [jax.tree_util.keystr(p) for p, ok in jax.tree_util.tree_flatten_with_path(same)[0] if not ok]
    assert not bad, f"params differ: {bad[:5]}"


def test_two_processes_end_with_the_parameters_of_one(runs):
    root = runs["root"]
    assert all("process 0 of 2" in o or "process 1 of 2" in o for o in runs["out_b"])
    (pa, sa), (pb, sb) = _params(root / "A"), _params(root / "B")  # B: saved by 2, restored by 1, verified
    assert sa == sb == 2
    _assert_same_params(pa, pb)
    assert _rows(root / "A") == _rows(root / "B") and len(_rows(root / "B")) == 3  # logged once, not twice
    assert json.loads((root / "A" / "run.json").read_text()) == json.loads((root / "B" / "run.json").read_text())
    assert sorted(p.name for p in (root / "B" / "checkpoints" / "stage1").iterdir() if p.name.isdigit()) == ["3", "6"]


def test_a_two_process_checkpoint_resumes_in_one_process(runs):
    root = runs["root"]
    pa, _ = _params(root / "A")
    pc, _ = _params(root / "C")
    _assert_same_params(pa, pc)
    assert _rows(root / "C") == _rows(root / "A")


# ------------------------------------------------------------------------------ sweeps as job lists
def _emitted(path):
    lines = path.read_text().splitlines()
    jobs = []
    for line in lines:
        words = __import__("shlex").split(line)
        i = words.index("-m")
        assert words[i + 1] == "jtrav.sweep"
        jobs.append(json.loads(words[i + 2]))
    return lines, jobs


def test_sweep_emit_jobs_lists_selection_then_seed_runs(tiny, tmp_path, capsys):
    from jtrav import sweep
    from jtrav.jobs import sweep as job

    argv = ["--config", str(ROOT / "experiments" / "paper_tables.py"), "--workdir", str(tmp_path / "W"),
            "--quick", "--rows", "ours,castro", "--seeds", "0-2", "--data", str(tiny),
            "--emit-jobs", str(tmp_path / "jobs.txt")]
    assert job.main(argv) == 0
    assert "choosing among candidates" in capsys.readouterr().out
    _, jobs = _emitted(tmp_path / "jobs.txt")
    # --quick gives every row 2 candidates: first only the selection runs (first seed, each candidate)
    assert [(j["row"], j["candidate"], j["seed"], j["select"]) for j in jobs] == [
        ("ours", 0, 0, True), ("ours", 1, 0, True), ("castro", 0, 0, True), ("castro", 1, 0, True)]
    assert not (tmp_path / "W" / "runs").exists()  # nothing trained
    # the selection runs finish (as `python -m jtrav.sweep` would mark them): candidate 1 wins "ours",
    # 0 wins "castro"; then the seed runs of each chosen candidate, less those already done
    for row, scores in (("ours", [0.5, 0.7]), ("castro", [0.8, 0.6])):
        for k, score in enumerate(scores):
            wd = sweep.run_dir(tmp_path / "W", row, k, 0)
            wd.mkdir(parents=True)
            (wd / sweep.DONE).write_text(json.dumps({"calib_auroc": score}))
    assert job.main(argv) == 0
    lines, jobs = _emitted(tmp_path / "jobs.txt")
    assert [(j["row"], j["candidate"], j["seed"]) for j in jobs] == [
        ("ours", 1, 1), ("ours", 1, 2), ("castro", 0, 1), ("castro", 0, 2)]
    assert all(j["data"] == str(tiny) and j["overrides"] == (["--config.stage1.lr=3e-3"] if j["row"] == "ours" else [])
               for j in jobs)
    assert all(line.endswith("sweep.log 2>&1") and str(tmp_path / "W" / "jax_cache") in line for line in lines)


def test_auto_without_a_cluster_is_a_usage_error():
    env = {k: v for k, v in os.environ.items() if distributed.cluster_env({k: v}) is None}
    code = ("import sys; from jtrav import distributed; from jtrav.errors import UsageError\n"
            "try:\n    distributed.initialize(coordinator='auto')\n"
            "except UsageError as e:\n    print(e); sys.exit(3)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env=dict(env, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu"))
    assert out.returncode == 3 and "--coordinator auto: JAX found no cluster here" in out.stdout, out.stderr[-800:]
