"""Damaged artefacts are named, never used (docs/reliability.md).

Each test damages one file of the ci world, its features or its smoke run (copies of the session
fixtures of conftest) - truncated, bit-flipped, a field of the wrong type, a missing key - and
checks that the reader stops with a `DataError` (one line from launch.py, exit status 1) whose
message names the file (and the record, step or field), or that the documented rule applies: a
damaged newest training checkpoint is skipped, said so, and training resumes from the newest good
one; a damaged sol or features marker means "not finished" and the sol is made again.
"""

import io
import json
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from jtrav.rundir import Run
from input_pipeline import m2020
from input_pipeline.m2020 import DataError

import launch


# --------------------------------------------------------------------------------- injecting faults
def truncate(path: pathlib.Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def flip(path: pathlib.Path, *, at: float = 0.5, n: int = 16) -> None:
    """Invert n bytes from the fraction `at` of the file (a burst of bit flips)."""
    data = bytearray(path.read_bytes())
    i = min(int(len(data) * at), len(data) - n)
    data[i:i + n] = bytes(b ^ 0xFF for b in data[i:i + n])
    path.write_bytes(bytes(data))


def edit_json(path: pathlib.Path, fn) -> None:
    """Rewrite a JSON file after `fn` changed its document in place."""
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


def edit_npz(path: pathlib.Path, fn) -> None:
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    fn(d)
    buf = io.BytesIO()
    np.savez(buf, **d)
    path.write_bytes(buf.getvalue())


def names_file(err: BaseException, path: pathlib.Path) -> bool:
    return str(path) in str(err)


def one_line_data_error(err: BaseException) -> bool:
    """launch.py prints this error as one line with exit status 1 (bad data, not a bug)."""
    return isinstance(err, DataError) and launch._input_error_status(err, []) == 1


@pytest.fixture
def world(ci_world, tmp_path):
    dst = tmp_path / "world"
    shutil.copytree(ci_world, dst)
    return dst


# --------------------------------------------------------------------------------- raw sols
def _telemetry(root):
    return m2020.open_dataset(root).sols[0].telemetry


def _cameras(root):
    return m2020.open_dataset(root).sols[0].cameras


def _frames(root):
    return m2020.open_dataset(root).sols[0].frames


def _manifest(root):
    return m2020.open_dataset(root)


def _del(key):
    return lambda d: d.pop(key)


RAW_FAULTS = {
    # telemetry .npz: zip of .npy members, deflated
    "telemetry-truncated": ("sol_0000/telemetry.npz", lambda p: truncate(p), _telemetry),
    "telemetry-bitflip": ("sol_0000/telemetry.npz", lambda p: flip(p, at=0.3), _telemetry),  # zip CRC-32 sees it
    # here the deflate stream breaks before any CRC is checked (zlib.error, a traceback before)
    "telemetry-bitflip-deflate": ("sol_0000/telemetry.npz", lambda p: flip(p, at=0.4), _telemetry),
    "telemetry-wrong-type": ("sol_0000/telemetry.npz",
                             lambda p: edit_npz(p, lambda d: d.update(time=d["time"].astype(str))), _telemetry),
    "telemetry-missing-key": ("sol_0000/telemetry.npz", lambda p: edit_npz(p, _del("slip")), _telemetry),
    # camera-model JSON
    "cameras-truncated": ("sol_0000/cameras.json", lambda p: truncate(p), _cameras),
    "cameras-bitflip": ("sol_0000/cameras.json", lambda p: flip(p, n=2), _cameras),
    "cameras-wrong-type": ("sol_0000/cameras.json",
                           lambda p: edit_json(p, lambda d: d["default"]["left"].update(C="abc")), _cameras),
    "cameras-missing-key": ("sol_0000/cameras.json", lambda p: edit_json(p, lambda d: d["default"]["left"].pop("A")),
                            _cameras),
    # frames.json
    "frames-truncated": ("sol_0000/frames.json", lambda p: truncate(p), _frames),
    "frames-bitflip": ("sol_0000/frames.json", lambda p: flip(p, n=2), _frames),
    "frames-wrong-type": ("sol_0000/frames.json", lambda p: edit_json(p, lambda d: d.__setitem__(0, 7)), _frames),
    "frames-missing-key": ("sol_0000/frames.json", lambda p: edit_json(p, lambda d: d[1].pop("time")), _frames),
    # manifest
    "manifest-truncated": ("manifest.json", lambda p: truncate(p), _manifest),
    "manifest-bitflip": ("manifest.json", lambda p: flip(p, n=2), _manifest),
    "manifest-wrong-type": ("manifest.json", lambda p: edit_json(p, lambda d: d.update(sols="sol_0000")), _manifest),
    "manifest-missing-key": ("manifest.json", lambda p: edit_json(p, _del("format_version")), _manifest),
}


@pytest.mark.parametrize("fault", sorted(RAW_FAULTS))
def test_damaged_sol_file_is_named(world, fault):
    rel, inject, read = RAW_FAULTS[fault]
    inject(world / rel)
    with pytest.raises(Exception) as err:
        read(world)
    assert one_line_data_error(err.value), repr(err.value)
    assert names_file(err.value, world / rel), str(err.value)


def test_bitflipped_telemetry_through_features_is_one_line(world, tmp_path):
    flip(world / "sol_0000" / "telemetry.npz", at=0.4)  # a broken deflate stream (zlib.error)
    out = subprocess.run([sys.executable, "launch.py", "features", "--data", str(world), "--out", str(tmp_path / "f"),
                          "--image-size", "112", "154", "--no-progress"], cwd=ROOT, capture_output=True, text=True,
                         timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.returncode == 1, out.stderr[-2000:]
    lines = [ln for ln in out.stderr.splitlines() if ln.startswith("launch.py features:")]
    assert len(lines) == 1 and str(world / "sol_0000" / "telemetry.npz") in lines[0], out.stderr[-2000:]
    assert "Traceback" not in out.stderr


def test_damaged_done_json_means_the_sol_is_simulated_again(world, capsys):
    from jtrav.sim import world as sim_world

    truncate(world / "sol_0001" / "done.json")
    assert sim_world.load_done(world, 0) is not None
    assert sim_world.load_done(world, 1) is None
    assert str(world / "sol_0001" / "done.json") in capsys.readouterr().out


def test_damaged_simulation_json_is_named(world):
    from jtrav.sim.run import simulate

    truncate(world / "simulation.json")
    with pytest.raises(ValueError, match=str(world / "simulation.json")):
        simulate(world, "ci", seed=0, workers=1, progress=False)


# --------------------------------------------------------------------------------- features
@pytest.fixture
def features(ci_run, tmp_path):
    dst = tmp_path / "features"
    shutil.copytree(ci_run["features"], dst)
    return dst


def _read_all(data_dir, split="test"):
    from input_pipeline import pipeline

    loader = pipeline.make_loader(data_dir, split, batch_size=2, seed=0, num_epochs=1, shard_index=0, shard_count=1,
                                  num_threads=2, prefetch=2)
    return sum(int(b["example_mask"].sum()) for b in loader)


def _shard(features, split="test"):
    shards = sorted(features.glob(f"jtrav_features-{split}.array_record-*-of-*"))
    return [s for s in shards if not s.name.endswith(".json")][0]


@pytest.mark.parametrize("where", [0.5, 0.9])
def test_bitflipped_shard_is_named_never_read(features, where):
    """The issue's reproduction: 4 KB flipped inside a test shard (the middle, and near the end)."""
    shard = _shard(features)
    flip(shard, at=where, n=4096)
    with pytest.raises(Exception) as err:
        _read_all(features)
    assert one_line_data_error(err.value), repr(err.value)
    assert names_file(err.value, shard), str(err.value)


def test_one_flipped_feature_byte_is_caught(features):
    """A single byte inside a record's patch features: only a digest of the bytes can see it."""
    from input_pipeline import records, shard_reader

    _, info = records.open_split(features, "test")
    shard = _shard(features)
    reader = shard_reader.ShardReader(str(shard), info.splits["test"].shard_lengths[0], info.features)
    _, c, n = reader.index()[1][2]["feats"]
    phys = shard_reader._physical(c + n // 2)
    reader.close()
    data = bytearray(shard.read_bytes())
    data[phys] ^= 0x01
    shard.write_bytes(bytes(data))
    with pytest.raises(Exception) as err:
        _read_all(features)
    assert one_line_data_error(err.value), repr(err.value)
    assert names_file(err.value, shard) and "record 1" in str(err.value), str(err.value)


def test_truncated_shard_is_named(features):
    shard = _shard(features)
    truncate(shard, 0.6)
    with pytest.raises(Exception) as err:
        _read_all(features)
    assert one_line_data_error(err.value), repr(err.value)
    assert names_file(err.value, shard), str(err.value)


def test_damaged_shard_digest_is_named(features):
    from input_pipeline import shard_reader

    digest = pathlib.Path(shard_reader.digest_path(_shard(features)))
    assert digest.is_file()  # features writes one beside every shard
    flip(digest, at=0.6, n=1)
    with pytest.raises(Exception) as err:
        _read_all(features)
    assert one_line_data_error(err.value), repr(err.value)
    assert names_file(err.value, digest), str(err.value)


def _source(data_dir):
    from jtrav.configs import load_config
    from jtrav.data import Source

    cfg = load_config(str(ROOT / "experiments" / "smoke.py"))
    cfg.data.dir = str(data_dir)
    return Source(cfg.data)


FEATURE_META_FAULTS = {
    "metadata-truncated": ("metadata.json", truncate, _source),
    "metadata-wrong-type": ("metadata.json", lambda p: edit_json(p, lambda d: d.update(dim="wide")), _source),
    "metadata-missing-key": ("metadata.json", lambda p: edit_json(p, _del("grid")), _source),
    "dataset-info-truncated": ("dataset_info.json", truncate, _read_all),
    "dataset-info-bitflip": ("dataset_info.json", lambda p: flip(p, at=0.3, n=2), _read_all),
    "dataset-info-wrong-type": ("dataset_info.json", lambda p: edit_json(p, lambda d: d.update(splits="test")),
                                _read_all),
    "features-json-truncated": ("features.json", truncate, _read_all),
}


@pytest.mark.parametrize("fault", sorted(FEATURE_META_FAULTS))
def test_damaged_features_metadata_is_named(features, fault):
    rel, inject, read = FEATURE_META_FAULTS[fault]
    inject(features / rel)
    with pytest.raises(Exception) as err:
        read(features)
    assert one_line_data_error(err.value), repr(err.value)
    assert names_file(err.value, features / rel) or names_file(err.value, features / "dataset_info.json"), str(err.value)


def test_damaged_features_marker_means_the_sol_is_made_again(features, capsys):
    from input_pipeline import features as jf

    settings = jf.Settings(**json.loads((features / "_settings.json").read_text())["settings"])
    marker = sorted((features / "_sols").glob("*.json"))[0]
    job = {"sol": marker.stem, "split": json.loads(marker.read_text())["split"], "shard": 0, "n_shards": 1}
    truncate(marker)
    assert jf._done(features, job, settings) is None
    assert str(marker) in capsys.readouterr().out


# --------------------------------------------------------------------------------- a run
@pytest.fixture
def run(ci_run, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(ci_run["run"], dst)
    return dst


def _largest_state_file(step_dir: pathlib.Path) -> pathlib.Path:
    files = [p for p in (step_dir / "state").rglob("*") if p.is_file() and p.parent.name == "d"]
    return max(files, key=lambda p: p.stat().st_size)


def _steps(run, stage):
    return sorted(int(p.name) for p in (run / "checkpoints" / stage).iterdir() if p.name.isdigit())


def _load(workdir):
    from jtrav.train import load_model

    return load_model(workdir)


RUN_FAULTS = {
    "run-json-truncated": ("run.json", truncate),
    "run-json-wrong-type": ("run.json", lambda p: edit_json(p, lambda d: d.update(dim="wide"))),
    "run-json-missing-key": ("run.json", lambda p: edit_json(p, _del("num_freq"))),
    "config-json-truncated": ("config.json", truncate),
    "config-json-wrong-type": ("config.json", lambda p: edit_json(p, lambda d: d.update(model=[1, 2]))),
    "config-json-missing-key": ("config.json", lambda p: edit_json(p, _del("stage2"))),
}


@pytest.mark.parametrize("fault", sorted(RUN_FAULTS))
def test_damaged_run_file_is_named(run, fault):
    rel, inject = RUN_FAULTS[fault]
    inject(run / rel)
    with pytest.raises(Exception) as err:
        _load(run)
    assert one_line_data_error(err.value), repr(err.value)
    assert names_file(err.value, run / rel), str(err.value)


@pytest.mark.parametrize("fault", ["bitflip", "truncated"])
def test_damaged_checkpoint_is_refused_by_evaluate(run, fault):
    step = _steps(run, "stage2")[-1]
    target = _largest_state_file(run / "checkpoints" / "stage2" / str(step))
    flip(target, n=64) if fault == "bitflip" else truncate(target, 0.7)
    with pytest.raises(Exception) as err:
        _load(run)
    assert one_line_data_error(err.value), repr(err.value)
    msg = str(err.value)
    assert f"stage2 step {step}" in msg and str(run / "checkpoints" / "stage2" / str(step)) in msg, msg


def test_evaluate_job_names_the_damaged_checkpoint(run):
    step = _steps(run, "stage2")[-1]
    flip(_largest_state_file(run / "checkpoints" / "stage2" / str(step)), n=64)
    metrics = run / "metrics.json"
    before = metrics.read_bytes() if metrics.exists() else None
    out = subprocess.run([sys.executable, "launch.py", "evaluate", "--workdir", str(run), "--no-progress",
                          "--no-figures"], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.returncode != 0 and "Traceback" not in out.stderr, out.stderr[-3000:]
    assert f"stage2 step {step}" in out.stderr and "damaged" in out.stderr, out.stderr[-3000:]
    assert (metrics.read_bytes() if metrics.exists() else None) == before  # nothing was scored


def test_train_resumes_from_the_newest_good_checkpoint(ci_run, run, capsys):
    """The newest stage-1 checkpoint is damaged: train says so, resumes from the one before, and ends
    where the undamaged run ended (stage 1's final params bit for bit)."""
    import jax

    from jtrav import checkpoints
    from jtrav.train import train

    steps = _steps(run, "stage1")
    assert len(steps) >= 2, steps
    flip(_largest_state_file(run / "checkpoints" / "stage1" / str(steps[-1])), n=64)
    config = Run(run).config
    train(config, run, progress=False)
    out = capsys.readouterr().out
    assert f"stage1 step {steps[-1]}" in out and "skipped" in out, out
    assert f"resuming from checkpoint step {steps[-2]}" in out, out
    assert (run / "checkpoints" / "damaged" / f"stage1_step{steps[-1]}").is_dir()
    from jtrav.models.traversability import init_params

    run_json = json.loads((run / "run.json").read_text())
    _, template = init_params(config.model, feat_dim=run_json["dim"], psd_dim=run_json["num_freq"])
    got, step = checkpoints.restore_params(run, "stage1", template=template, config=config)
    want, _ = checkpoints.restore_params(ci_run["run"], "stage1", template=template, config=config)
    assert step == steps[-1]
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(got)[0], jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=jax.tree_util.keystr(path))
