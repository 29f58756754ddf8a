"""jtrav/rundir.py, the one reader of a run folder and of a features folder: every missing or
damaged file is one DataError naming the file (and the field)."""

import json

import pytest

from jtrav.errors import DataError, MissingFileError
from jtrav.rundir import FeaturesDir, Run


def _run(tmp_path, **fields):
    doc = {"dim": 59, "num_freq": 297, "encoder": "texture-bank-v1+geom-v1", "data_dir": str(tmp_path / "feats"),
           "slip_unsafe_threshold": 0.08, "train_split": "train", **fields}
    (tmp_path / "run").mkdir(exist_ok=True)
    (tmp_path / "run" / "run.json").write_text(json.dumps(doc))
    return Run(tmp_path / "run")


def test_a_run_folder(tmp_path):
    with pytest.raises(MissingFileError, match="run.json: not a finished training run"):
        Run(tmp_path).info
    assert _run(tmp_path).info["dim"] == 59
    with pytest.raises(DataError, match="run.json: field 'dim' must be int"):
        _run(tmp_path, dim="59").info
    with pytest.raises(MissingFileError, match="config.json: the run's config is missing"):
        _run(tmp_path).config
    (tmp_path / "run" / "config.json").write_text(json.dumps({"model": {}, "stage1": {}, "stage2": {}, "data": {}}))
    with pytest.raises(DataError, match="config.json: field 'eval' is missing"):
        _run(tmp_path).config
    with pytest.raises(DataError, match="field 'data_dir' is 'fake'"):
        _run(tmp_path, data_dir="fake").raw_sols()
    # the features folder is named by data_dir alone: a run.json lacking another field still names it
    run = _run(tmp_path, dim=None)
    with pytest.raises(DataError, match="field 'dim'"):
        run.info
    assert run.features.path == tmp_path / "feats"
    with pytest.raises(DataError, match="field 'data_dir' is missing or not a path"):
        _run(tmp_path, data_dir=None).features


def test_a_features_folder_and_its_raw_sols(tmp_path):
    feats = FeaturesDir(tmp_path / "feats")
    assert not feats.exists() and feats.settings() == {}
    with pytest.raises(MissingFileError, match="metadata.json: missing"):
        feats.metadata
    (tmp_path / "feats").mkdir()
    (tmp_path / "feats" / "metadata.json").write_text(json.dumps({"encoder": {"name": "texture-bank-v1"}}))
    assert FeaturesDir(tmp_path / "feats").encoder["name"] == "texture-bank-v1"
    with pytest.raises(DataError, match="field splits"):
        FeaturesDir(tmp_path / "feats").splits
    (tmp_path / "feats" / "_settings.json").write_text(json.dumps({"settings": {"seed": 3}, "data": "world"}))
    with pytest.raises(MissingFileError, match="names the raw sols"):
        FeaturesDir(tmp_path / "feats").raw_sols()
    # a relative path that no longer resolves is found beside the features folder
    (tmp_path / "world").mkdir()
    (tmp_path / "world" / "manifest.json").write_text("{}")
    assert FeaturesDir(tmp_path / "feats").raw_sols() == tmp_path / "world"
    assert FeaturesDir(tmp_path / "feats").settings() == {"seed": 3}
    assert _run(tmp_path).raw_sols() == tmp_path / "world"
    (tmp_path / "feats" / "_settings.json").write_text("{")
    with pytest.raises(DataError, match="_settings.json: not valid JSON"):
        FeaturesDir(tmp_path / "feats").settings()
