import atexit
import contextlib
import fcntl
import os
import pathlib
import shutil
import tempfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

# The tests compile many tiny XLA programs and run each for a few steps, so XLA's cheapest backend
# optimisation level (faster to compile, slower to run) is set for the whole session before JAX
# starts, and every subprocess a test starts inherits it. Flags a user set come after it and win.
FAST_XLA = "--xla_backend_optimization_level=0"
os.environ["XLA_FLAGS"] = f"{FAST_XLA} {os.environ.get('XLA_FLAGS', '')}".strip()
# One persistent XLA compilation cache for the jobs the tests start as subprocesses (they inherit
# it): many of them train, evaluate or export the same tiny models, so only the first compile of
# each program is paid. The test processes themselves do not use it (see pytest_configure): most
# of their many small programs are compiled once, in one process. The folder is made by the first
# process to import this file (under pytest-xdist the controller, whose workers inherit it) and
# removed by that process at exit; a cache folder the user set is used as it is. Entries are keyed
# by the program and the compiler's flags: a cached executable is the one a compile would give.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _XLA_CACHE = tempfile.mkdtemp(prefix="jtrav_tests_xla_cache_")
    atexit.register(shutil.rmtree, _XLA_CACHE, True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _XLA_CACHE
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")  # tiny programs too
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# Everything the tests read ships in the repository (tests/fixtures/README.md says where each file came from).
FIXTURES = ROOT / "tests" / "fixtures"
NAVCAM_JSON = FIXTURES / "m2020_navcam_left_sol629.json"
NAVCAM_LABEL = FIXTURES / "pds4" / "NLF_0629_0722782785_631ECM_N0301344NCAM00427_06_095J01.xml"


@pytest.fixture(scope="session")
def fixtures_dir() -> pathlib.Path:
    return FIXTURES


def shared_dir(tmp_path_factory, name, make):
    """A folder made once per test session by `make(folder)`, also under pytest-xdist.

    Without xdist this is a fresh `tmp_path_factory.mktemp(name)`. Under xdist every worker is its
    own session with its own base temp folder; they share that folder's parent, so the first worker
    to ask makes `name` there (holding a lock) and the others wait for it and read the same one.
    A marker file beside the folder (not inside it: tests compare folders file by file) says it
    is complete; a worker that died half-way leaves none, and the next one starts over."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        out = tmp_path_factory.mktemp(name)
        make(out)
        return out
    root = tmp_path_factory.getbasetemp().parent
    out, done = root / f"shared_{name}", root / f"shared_{name}.done"
    with open(root / f"shared_{name}.lock", "w") as lock, contextlib.ExitStack() as stack:
        fcntl.flock(lock, fcntl.LOCK_EX)
        stack.callback(fcntl.flock, lock, fcntl.LOCK_UN)
        if not done.exists():
            if out.exists():
                shutil.rmtree(out)
            out.mkdir()
            make(out)
            done.touch()
    return out


# A small synthetic world (the `ci` preset of jtrav/sim, seed 0), simulated once per test session
# with two worker processes. Tests that only read it share it; a test that corrupts or changes
# data must copy it first (`shutil.copytree(ci_world, tmp_path / "w")`).
CI_WORLD_SEED = 0


@pytest.fixture(scope="session")
def ci_world(tmp_path_factory) -> pathlib.Path:
    from jtrav.sim.run import simulate

    return shared_dir(tmp_path_factory, "ci_world",
                      lambda out: simulate(out, "ci", seed=CI_WORLD_SEED, workers=2, progress=False))


# The ci world's texture-bank features at ~native resolution (8 x 11 patches of 14 px), made once
# per session with two worker processes: what `launch.py features --data W --image-size 112 154
# --workers 2` and `launch.py sweep --quick` make of the ci world. Read-only: copy before changing.
CI_IMAGE_SIZE = (112, 154)  # written out, and checked against the preset's own (test_sweep.py)


@pytest.fixture(scope="session")
def ci_features(ci_world, tmp_path_factory) -> pathlib.Path:
    from input_pipeline.features import build_features

    def make(root):
        build_features(ci_world, root / "features", encoder="texture", image_size=CI_IMAGE_SIZE, workers=2,
                       progress=False, log=lambda *a, **k: None)

    return shared_dir(tmp_path_factory, "ci_features", make) / "features"


# One run of experiments/smoke.py trained on the ci features, made once per session for the tests
# that need a trained model on real features (inference, export, serving, drives, real-image
# scoring). Read-only: copy before changing anything.
@pytest.fixture(scope="session")
def ci_run(ci_world, ci_features, tmp_path_factory) -> dict:
    from jtrav.configs import apply_overrides, load_config
    from jtrav.train import train

    def make(root):
        config = apply_overrides(load_config(str(ROOT / "experiments" / "smoke.py")),
                                 [f"--config.data.dir={ci_features}"])
        train(config, root / "run", progress=False)

    root = shared_dir(tmp_path_factory, "ci_run", make)
    return {"world": ci_world, "features": ci_features, "run": root / "run"}


# Tests that take minutes on 2 cores, marked `slow` here in one place (by the module-scoped fixture
# that trains or the test's own name) rather than in each file. `.ci/run` and `python -m pytest`
# run them; `python -m pytest -m "not slow"` is the quick run (README).
SLOW_FIXTURES = {
    "test_sweep.py": {"swept"},         # launch.py sweep --quick: three trainings and evaluations
    "test_train.py": {"ci"},            # a smoke run trained and evaluated through launch.py
    "test_distributed.py": {"runs"},    # three multi-device / multi-process trainings
}
SLOW_TESTS = {
    "test_objectives.py": {"test_each_objective_trains_reloads_and_is_evaluated"},
    "test_interrupt.py": {"test_simulate_killed_midway_then_rerun_equals_uninterrupted",
                          "test_features_killed_midway_then_rerun_equals_uninterrupted"},
    "test_drive.py": {"test_drive_quick_geometry_and_oracle", "test_drive_learned_mode_with_a_trained_run"},
}


# Under pytest-xdist (`-n 2 --dist loadfile --no-loadscope-reorder`: each file runs whole on one
# worker, so module fixtures are made once) the files that take longest go first, so that neither
# worker is left with a long file at the end while the other idles (without --no-loadscope-reorder
# xdist hands out the files with the most tests first instead). Without xdist the order is pytest's.
LONG_FILES_FIRST = ["test_sweep.py", "test_train.py", "test_distributed.py", "test_objectives.py",
                    "test_interrupt.py", "test_drive.py", "test_export.py", "test_inference.py"]


def pytest_configure(config):
    import jax

    jax.config.update("jax_enable_compilation_cache", False)  # this process only; subprocesses read the env


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.path.name
        if (SLOW_FIXTURES.get(module, set()) & set(getattr(item, "fixturenames", ()))
                or getattr(item, "originalname", item.name) in SLOW_TESTS.get(module, set())):
            item.add_marker(pytest.mark.slow)
    if os.environ.get("PYTEST_XDIST_WORKER") is not None:
        rank = {name: i for i, name in enumerate(LONG_FILES_FIRST)}
        items.sort(key=lambda it: rank.get(it.path.name, len(rank)))  # stable: same order on every worker
