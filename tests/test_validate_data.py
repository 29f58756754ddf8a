import hashlib
import json
import shutil

import numpy as np
import pytest

from input_pipeline import m2020
from input_pipeline.validate import validate_dataset
from jtrav.jobs import validate_data
from jtrav import files


def _digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode() + p.read_bytes())
    return h.hexdigest()


def test_clean_world_passes(ci_world, capsys):
    problems, counts = validate_dataset(ci_world)
    assert problems == []
    assert [c["sol"] for c in counts] == ["sol_0000", "sol_0001", "sol_0002"]
    assert all(c["frames"] >= 2 and c["telemetry"] > 100 and c["truth"] for c in counts)
    assert validate_data.main([str(ci_world), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "sol_0001" in out and "0 problem(s)" in out


def _corrupt_telemetry(path, fn):
    tel = m2020.load_npz(path)
    fn(tel)
    files.write_npz(path, tel)


def _break_model(path):
    d = json.loads(path.read_text())
    d["default"]["left"]["A"] = [0.0, 0.0, 0.0]
    path.write_text(json.dumps(d))


def _nan(tel):
    tel["accel"][5, 1] = np.nan


def _backwards(tel):
    tel["time"][10] = tel["time"][9] - 0.01


CASES = {
    "missing image": (lambda w: (w / "sol_0001/images/left/000002.png").unlink(), "sol_0001",
                      "images/left/000002.png", "missing"),
    "truncated image": (lambda w: (w / "sol_0000/images/right/000001.png").write_bytes(
        (w / "sol_0000/images/right/000001.png").read_bytes()[:300]), "sol_0000", "images/right/000001.png", "unreadable"),
    "NaN telemetry": (lambda w: _corrupt_telemetry(w / "sol_0002/telemetry.npz", _nan), "sol_0002", "telemetry.npz",
                      "field 'accel'"),
    "time backwards": (lambda w: _corrupt_telemetry(w / "sol_0001/telemetry.npz", _backwards), "sol_0001", "telemetry.npz",
                       "field 'time': not strictly increasing"),
    "broken camera model": (lambda w: _break_model(w / "sol_0000/cameras.json"), "sol_0000", "cameras.json", "default.left"),
    "missing sol": (lambda w: shutil.rmtree(w / "sol_0002"), "sol_0002", "manifest.json", "folder sol_0002/ is missing"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_each_corruption_is_caught_and_nothing_is_modified(ci_world, tmp_path, case, capsys):
    damage, sol, file, words = CASES[case]
    w = tmp_path / "w"
    shutil.copytree(ci_world, w)
    damage(w)
    digest = _digest(w)
    problems, _ = validate_dataset(w)
    hits = [p for p in problems if p.sol == sol and p.file.endswith(file) and words in p.message]
    assert hits, [str(p) for p in problems]
    assert validate_data.main([str(w), "--quiet"]) == 1
    assert file in capsys.readouterr().err
    assert _digest(w) == digest
