import re
import subprocess
import sys

from conftest import ROOT
from jtrav.jobs import JOBS


def _launch(*args):
    return subprocess.run([sys.executable, "launch.py", *args], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_help_lists_every_job():
    out = _launch("--help")
    assert out.returncode == 0, out.stderr
    for name in JOBS:
        assert name in out.stdout


def test_unknown_job_fails_with_usage():
    out = _launch("no-such-job")
    assert out.returncode == 2
    assert "unknown job" in out.stderr


def test_every_job_has_help():
    for name in JOBS:
        out = _launch(name, "--help")
        assert out.returncode == 0, (name, out.stderr)
        assert "usage" in out.stdout.lower(), name


# ---------------------------------------------------------------- bad input: one line, no traceback
def _one_line(out, status):
    assert out.returncode == status, (out.returncode, out.stderr)
    assert "Traceback" not in out.stderr, out.stderr
    lines = [x for x in out.stderr.splitlines() if x.strip()]
    assert len(lines) == 1, out.stderr
    return lines[0]


def test_missing_data_folder_is_one_line_and_writes_nothing(tmp_path):
    out = _launch("features", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "X"))
    line = _one_line(out, 2)
    assert line == f"launch.py features: --data {tmp_path / 'missing'}: no such folder"
    assert not (tmp_path / "X").exists()


def test_bad_features_flags(tmp_path):
    for flags, want in [(["--image-size", "100", "100"], "--image-size 100 100: expected two positive multiples of 14"),
                        (["--encoder", "dinov2"], "--encoder dinov2 needs --weights PATH"),
                        (["--encoder", "dinov2", "--weights", str(tmp_path / "w.pth")], "w.pth: no such file"),
                        (["--workers", "0"], "--workers 0: expected an int >= 1")]:
        out = _launch("features", "--data", str(tmp_path), "--out", str(tmp_path / "X"), *flags)
        assert want in _one_line(out, 2), flags


def test_bad_config_value_names_key_value_and_type(tmp_path):
    out = _launch("train", "--config", "experiments/smoke.py", "--workdir", str(tmp_path / "w"),
                  "--config.stage1.lr=abc")
    assert _one_line(out, 2).endswith("train: --config.stage1.lr=abc: expected a float, got 'abc'")
    out = _launch("train", "--config", "experiments/smoke.py", "--workdir", str(tmp_path / "w"), "--config.stage1.lrr=1")
    assert "--config.stage1.lrr: the config has no field 'lrr' (did you mean 'lr'?)" in _one_line(out, 2)
    assert not (tmp_path / "w").exists()


def test_argparse_errors_stay_usage_errors(tmp_path):
    out = _launch("simulate", "--out", str(tmp_path), "--workers", "abc")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "argument --workers: invalid int value: 'abc'" in out.stderr and "usage:" in out.stderr
    out = _launch("validate-data", str(tmp_path), "--bogus")
    assert out.returncode == 2 and "unrecognized arguments: --bogus" in out.stderr


def test_debug_env_shows_the_traceback(tmp_path):
    import os

    env = {**os.environ, "JTRAV_DEBUG": "1"}
    out = subprocess.run([sys.executable, "launch.py", "features", "--data", str(tmp_path / "missing"), "--out",
                          str(tmp_path / "X")], cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 1 and "Traceback" in out.stderr and "UsageError: --data" in out.stderr


def test_only_input_errors_become_one_liners(tmp_path):
    """The rule launch.py applies: bad input gets a status; anything else (a bug) keeps its traceback."""
    import launch
    from input_pipeline.m2020 import DataError
    from jtrav.errors import ConfigError, UsageError

    named = tmp_path / "data"
    argv = ["--data", str(named), f"--out={tmp_path / 'out'}"]
    assert launch._input_error_status(UsageError("--x 1: bad"), argv) == 2
    assert launch._input_error_status(ConfigError("--config.a=b: expected an int, got 'b'"), argv) == 2
    assert launch._input_error_status(DataError(f"{named}/manifest.json: missing manifest"), argv) == 1
    # a missing file the user named, or one inside a named folder (OS-raised or project-raised)
    assert launch._input_error_status(FileNotFoundError(2, "No such file", str(named)), argv) == 1
    assert launch._input_error_status(FileNotFoundError(f"{tmp_path / 'out'}/run.json: no run.json"), argv) == 1
    assert launch._input_error_status(FileNotFoundError("config.data.dir: /x/metadata.json not found"), argv) == 1
    wrapped = RuntimeError("features: sol s failed")
    wrapped.__cause__ = DataError("s/frames.json: field 'time' is not finite")
    assert launch._input_error_status(wrapped, argv) == 1
    # not input: a file the user never named, numerics, a generic ValueError or KeyError
    assert launch._input_error_status(FileNotFoundError(2, "No such file", str(ROOT / "jtrav" / "x.json")), argv) is None
    assert launch._input_error_status(FileNotFoundError("/elsewhere/a.json: missing"), argv) is None
    assert launch._input_error_status(ValueError("operands could not be broadcast"), argv) is None
    assert launch._input_error_status(KeyError("track"), argv) is None
    assert launch._input_error_status(ZeroDivisionError(), argv) is None


def test_main_job_full_preset_needs_yes(tmp_path):
    out = _launch("default", "--preset", "full", "--data", str(tmp_path / "d"), "--workdir", str(tmp_path / "w"))
    assert out.returncode == 2 and "add --yes to start" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "d").exists() and not (tmp_path / "w").exists()


def test_data_error_and_json_reader_have_one_home(tmp_path):
    """DataError and the JSON reader live in jtrav.errors; the sol reader's names are the same
    objects, and launch.py tells a DataError from a bug without the sol reader imported."""
    import pytest

    import launch
    from input_pipeline import m2020
    from jtrav import errors

    assert m2020.DataError is errors.DataError and not hasattr(m2020, "_json")  # one JSON reader
    (tmp_path / "ok.json").write_text('{"a": 1}')
    (tmp_path / "bad.json").write_text("{")
    assert errors.read_json(tmp_path / "ok.json") == {"a": 1}
    with pytest.raises(errors.DataError, match=r"bad.json: not valid JSON"):
        errors.read_json(tmp_path / "bad.json")
    with pytest.raises(errors.DataError, match=r"none.json: missing run config"):
        errors.read_json(tmp_path / "none.json", "run config")
    assert launch._input_error_status(errors.DataError("x.json: field 'a' is missing"), []) == 1
    src = (ROOT / "launch.py").read_text()
    assert "sys.modules" not in src and "m2020" not in src


# ---------------------------------------------------------------- one error pattern in the jobs
def test_a_genuine_internal_value_error_keeps_its_traceback(tmp_path, monkeypatch):
    """A ValueError from inside a job (a bug, not an input check) is never turned into a one-liner."""
    import pytest

    import launch

    def planted(*a, **k):
        raise ValueError("planted internal bug")

    from jtrav import sweep
    from jtrav import train as jtrain
    from jtrav.sim import run

    monkeypatch.setattr(run, "simulate", planted)
    monkeypatch.setattr(jtrain, "train", planted)
    monkeypatch.setattr(sweep, "run_sweep", planted)
    for argv in (["simulate", "--preset", "ci", "--out", str(tmp_path / "w")],
                 ["train", "--config", "experiments/smoke.py:fake", "--workdir", str(tmp_path / "r")],
                 ["sweep", "--config", "experiments/paper_tables.py", "--workdir", str(tmp_path / "s")]):
        with pytest.raises(ValueError, match="planted internal bug"):
            launch.main(argv)
    code = ("import sys, launch; from jtrav.sim import run\n"
            "def planted(*a, **k): raise ValueError('planted internal bug')\n"
            "run.simulate = planted\n"
            f"sys.exit(launch.main(['simulate', '--preset', 'ci', '--out', {str(tmp_path / 'w')!r}]))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and "Traceback" in out.stderr and "ValueError: planted internal bug" in out.stderr


def test_config_values_are_checked_against_their_ranges(tmp_path):
    import pytest

    from jtrav.configs import apply_overrides, load_config
    from jtrav.errors import ConfigError

    out = _launch("train", "--config", "experiments/smoke.py", "--workdir", str(tmp_path / "w"), "--config.stage1.lr=-1")
    assert _one_line(out, 2) == "launch.py train: --config.stage1.lr=-1.0: expected a number > 0"
    assert not (tmp_path / "w").exists()
    for override, want in (("stage2.steps=0", ">= 1"), ("stage1.temperature=0", "> 0"), ("stage1.w_mask=1.5", "in [0, 1]"),
                           ("data.batch_size=0", ">= 1"), ("eval.unsafe_quantile=1.0", "in (0, 1)"),
                           ("stage1.weight_decay=-0.1", ">= 0"), ("model.width=0", ">= 1")):
        with pytest.raises(ConfigError, match=rf"--config\.{override.split('=')[0]}=.*expected a number {re.escape(want)}"):
            apply_overrides(load_config("experiments/smoke.py"), [f"--config.{override}"])
    apply_overrides(load_config("experiments/smoke.py"), ["--config.stage1.lr=0.5", "--config.stage1.w_mask=1"])


def test_serve_without_the_models_sidecar_is_one_line(tmp_path):
    model = tmp_path / "m.onnx"
    model.write_bytes(b"not checked before the sidecar")
    out = _launch("serve", "--model", str(model), "--port", "0")
    line = _one_line(out, 1)
    assert line.startswith("launch.py serve: ") and f"{model}.json: missing sidecar" in line


def test_simulate_tells_a_damaged_folder_from_another_world(tmp_path):
    out = tmp_path / "w"
    out.mkdir()
    (out / "simulation.json").write_text("{")
    assert "simulation.json: unreadable" in _one_line(_launch("simulate", "--preset", "ci", "--out", str(out)), 1)
    (out / "simulation.json").write_text('{"preset": "default", "seed": 3}')
    line = _one_line(_launch("simulate", "--preset", "ci", "--out", str(out)), 2)
    assert line.startswith(f"launch.py simulate: --out {out} holds another world")


def test_train_refuses_a_config_it_cannot_train_in_one_line(tmp_path):
    """A readout that is not the objective's, or an unknown data source: one line, exit 2, no workdir."""
    for config, override, want in (
            ("experiments/paper_tables.py:castro,quick", "--config.model.readout=quantile",
             "config.model.readout: objective 'castro' reads out by 'slip', the model builds 'quantile'"),
            ("experiments/smoke.py:fake", "--config.data.source=xyz", "config.data.source must be 'tfds' or 'fake', got 'xyz'")):
        out = _launch("train", "--config", config, "--workdir", str(tmp_path / "w"), override)
        assert want in _one_line(out, 2), override
        assert not (tmp_path / "w").exists()


def test_default_job_features_folder_follows_the_encoder_choice(tmp_path):
    """The default encoder and geometry use DATA/features; any other choice its own folder, so a
    cached dataset of one choice is never refused (or reused) by another."""
    from jtrav.jobs import default

    p = default.parser()
    base = p.parse_args([])
    assert (base.encoder, base.geometry) == (default.DEFAULT_ENCODER, default.DEFAULT_GEOMETRY)
    assert default.features_folder(tmp_path, base) == tmp_path / "features"
    other = "none" if default.DEFAULT_GEOMETRY != "none" else "geom-v1"
    a = p.parse_args(["--geometry", other])
    assert default.features_folder(tmp_path, a) == tmp_path / f"features_{default.DEFAULT_ENCODER}_{other}"
    b = p.parse_args(["--encoder", "texture-v2" if default.DEFAULT_ENCODER != "texture-v2" else "texture"])
    assert default.features_folder(tmp_path, b) != default.features_folder(tmp_path, base)
