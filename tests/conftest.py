import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
# Everything the tests read ships in the repository (tests/fixtures/README.md says where each file came from).
FIXTURES = ROOT / "tests" / "fixtures"
NAVCAM_JSON = FIXTURES / "m2020_navcam_left_sol629.json"
NAVCAM_LABEL = FIXTURES / "pds4" / "NLF_0629_0722782785_631ECM_N0301344NCAM00427_06_095J01.xml"


@pytest.fixture(scope="session")
def fixtures_dir() -> pathlib.Path:
    return FIXTURES


# A small synthetic world (the `ci` preset of jtrav/sim, seed 0), simulated once per test session
# with two worker processes. Tests that only read it share it; a test that corrupts or changes
# data must copy it first (`shutil.copytree(ci_world, tmp_path / "w")`).
CI_WORLD_SEED = 0


@pytest.fixture(scope="session")
def ci_world(tmp_path_factory) -> pathlib.Path:
    from jtrav.sim.run import simulate

    out = tmp_path_factory.mktemp("ci_world")
    simulate(out, "ci", seed=CI_WORLD_SEED, workers=2, progress=False)
    return out
