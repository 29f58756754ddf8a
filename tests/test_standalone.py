"""The repository stands alone: nothing in it reads files from beside the checkout, and the
fixture-dependent tests pass from a bare copy of it in an empty folder."""

import os
import pathlib
import re
import shutil
import subprocess
import sys

from conftest import FIXTURES, ROOT

THIS = pathlib.Path(__file__).resolve()
# A path out of the checkout into the team's notes folder, however it is spelled in code or prose.
OUTSIDE = re.compile(rb"\.\./shared\b|\bshared/(fixtures|ARCHITECTURE|STYLE|MARS_FACTS)|\bARCHITECTURE\.md|"
                     rb"""(parent|parents\[\d\])\s*/\s*["']shared["']|["']/work/""")


# Outputs and caches a checkout may hold beside its files (as in .gitignore).
IGNORED_TOP = {"data", "runs", "build", ".ci/venv"}
IGNORED_ANY = {".git", "__pycache__", ".pytest_cache"}


def _ignored(rel: pathlib.PurePath) -> bool:
    return (rel.parts[0] in IGNORED_TOP or "/".join(rel.parts[:2]) in IGNORED_TOP or bool(IGNORED_ANY & set(rel.parts))
            or rel.suffix == ".pyc" or any(x.endswith(".egg-info") for x in rel.parts))


def _project_files() -> list[pathlib.Path]:
    """What a commit of this tree would hold: tracked files plus untracked ones git does not ignore
    (so that work in progress is checked too), minus files deleted from the tree. Outside a git
    checkout (CI runs the suite in a bare copy) every file but outputs and caches."""
    if (ROOT / ".git").exists():
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, check=True, timeout=30).stdout
        files = [ROOT / os.fsdecode(f) for f in out.split(b"\0") if f]
    else:
        files = [f for f in ROOT.rglob("*") if not _ignored(f.relative_to(ROOT))]
    return sorted({f for f in files if f.is_file()})


def test_nothing_refers_outside_the_checkout():
    hits = []
    for f in _project_files():
        if f.resolve() == THIS:
            continue
        for n, line in enumerate(f.read_bytes().splitlines(), 1):
            if OUTSIDE.search(line):
                hits.append(f"{f.relative_to(ROOT)}:{n}: {line.decode(errors='replace').strip()[:120]}")
    assert not hits, "files that read or point outside the repository:\n" + "\n".join(hits)


def test_the_pattern_catches_the_old_spellings():
    # the spellings are split in two literals so that a plain grep of the tree does not list this file
    for bad in (b'SHARED = ROOT.parent / "shared"', b"see ../" b"shared/ARCHITECTURE.md",
                b'label = "shared/' b'fixtures/pds4/NLF.xml"', b"(as ARCHITECTURE.md)", b"HERE.parents[1] / 'shared'",
                b'open("/work/x")'):
        assert OUTSIDE.search(bad), bad
    assert not OUTSIDE.search(b"one compiled program shared by every split")
    assert not OUTSIDE.search(b"contracts in docs/architecture.md")


def test_package_data_is_the_fixture():
    """The simulator's NavCam (package data, what an installed jtrav reads) is the test fixture."""
    assert (ROOT / "jtrav/sim/data/m2020_navcam_left_sol629.json").read_bytes() == \
        (FIXTURES / "m2020_navcam_left_sol629.json").read_bytes()
    assert '"jtrav.sim" = ["data/*.json"]' in (ROOT / "pyproject.toml").read_text()


def test_fixture_tests_pass_from_a_bare_copy(tmp_path):
    copy = tmp_path / "jtrav"
    for f in _project_files():
        dest = copy / f.relative_to(ROOT)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, dest)
    assert not (copy.parent / "shared").exists()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTEST_ADDOPTS")}
    where = subprocess.run([sys.executable, "-c", "import jtrav.deploy.cahvore as m; print(m.__file__)"],
                           cwd=copy, env=env, capture_output=True, text=True, timeout=60)
    assert pathlib.Path(where.stdout.strip()).is_relative_to(copy), where  # the copy's code, not ours
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "tests/test_cahvore.py", "tests/test_frames.py"],
                         cwd=copy, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert " passed" in out.stdout and "error" not in out.stdout.splitlines()[-1]
