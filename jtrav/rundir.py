"""A training run's folder and a features dataset's folder, each read in one place.

`Run(W)`: what `launch.py train` wrote into W (run.json: the features dataset, its encoder and
dimensions, the slip cut; config.json: the experiment's config; checkpoints/). `FeaturesDir(D)`:
what `launch.py features` wrote into D (metadata.json: encoder, grid, splits, sols; _settings.json:
the build's settings and the raw sols it read). Every caller that needs one of these files goes
through here, so a missing or damaged file is always the same one-line error naming the file and
the field (`jtrav.errors.DataError`; `MissingFileError` when it is not there).
"""

from __future__ import annotations

import functools
import pathlib

from jtrav.errors import DataError, MissingFileError, read_json


class FeaturesDir:
    """A features dataset (docs/dataset.md)."""

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self.metadata_file = self.path / "metadata.json"
        self.settings_file = self.path / "_settings.json"

    def exists(self) -> bool:
        return self.metadata_file.is_file()

    @functools.cached_property
    def metadata(self) -> dict:
        """metadata.json, checked to be an object."""
        if not self.metadata_file.is_file():
            raise MissingFileError(f"{self.metadata_file}: missing (not a features dataset, or one whose writing "
                                   "did not finish); make one with `python launch.py features`")
        meta = read_json(self.metadata_file, "features metadata")
        if not isinstance(meta, dict):
            raise DataError(f"{self.metadata_file}: expected a JSON object, got {type(meta).__name__}")
        return meta

    def check_splits(self) -> dict:
        """metadata.json `splits` (split -> sol names); DataError naming the file and field when it is
        not an object."""
        splits = self.metadata.get("splits")
        if not isinstance(splits, dict):
            raise DataError(f"{self.metadata_file}: field splits: expected an object split -> sol names, got {splits!r}")
        return splits

    @property
    def splits(self) -> dict:
        """metadata.json `splits`: split -> sol names (checked)."""
        return self.check_splits()

    @property
    def encoder(self) -> dict:
        """metadata.json `encoder` (name, image_size, weights, geometry...)."""
        enc = self.metadata.get("encoder")
        if not isinstance(enc, dict) or not isinstance(enc.get("name"), str):
            raise DataError(f"{self.metadata_file}: field 'encoder' missing or malformed ({enc!r})")
        return enc

    @functools.cached_property
    def build(self) -> dict:
        """_settings.json: {"fingerprint", "settings", "data"} of the build that wrote the folder."""
        doc = read_json(self.settings_file, "features settings")
        if not isinstance(doc, dict):
            raise DataError(f"{self.settings_file}: expected a JSON object, got {type(doc).__name__}")
        return doc

    def settings(self) -> dict:
        """The build's `input_pipeline.features.Settings` fields as saved ({} when _settings.json is missing)."""
        if not self.settings_file.is_file():
            return {}
        s = self.build.get("settings") or {}
        if not isinstance(s, dict):
            raise DataError(f"{self.settings_file}: field 'settings' is not an object")
        return s

    def raw_sols(self) -> pathlib.Path:
        """The folder of raw sols the features were made from (its manifest.json must be there). A
        relative path that no longer resolves is looked for beside the features folder's parent."""
        data = self.build.get("data")
        if not data:
            raise DataError(f"{self.settings_file}: field 'data' is missing")
        raw = pathlib.Path(data)
        if not raw.is_absolute() and not raw.exists():
            raw = self.path.parent / raw.name
        if not (raw / "manifest.json").is_file():
            raise MissingFileError(f"{self.settings_file}: names the raw sols {raw}, but {raw / 'manifest.json'} "
                                   "is missing")
        return raw


class Run:
    """A training run's folder (docs/architecture.md, "Training")."""

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self.run_file = self.path / "run.json"
        self.config_file = self.path / "config.json"

    def exists(self) -> bool:
        return self.run_file.is_file()

    def drive_params(self, hazard: str = "hazard"):
        """The run's own ENav parameter file for a learned hazard kind (`launch.py drive --learned-hazard`):
        enav_params.json for the readout's hazard, enav_params.<kind>.json for another."""
        return self.path / ("enav_params.json" if hazard == "hazard" else f"enav_params.{hazard}.json")

    @functools.cached_property
    def _doc(self) -> dict:
        if not self.run_file.is_file():
            raise MissingFileError(f"{self.run_file}: not a finished training run (no run.json)")
        run = read_json(self.run_file, "run.json")
        if not isinstance(run, dict):
            raise DataError(f"{self.run_file}: expected a JSON object, got {type(run).__name__}")
        return run

    @functools.cached_property
    def info(self) -> dict:
        """run.json, with the fields evaluation reads checked."""
        run = self._doc
        for key, kind in (("dim", int), ("num_freq", int), ("encoder", str), ("data_dir", str),
                          ("slip_unsafe_threshold", (int, float)), ("train_split", str)):
            if key not in run:
                raise DataError(f"{self.run_file}: field {key!r} is missing")
            if not isinstance(run[key], kind) or isinstance(run[key], bool):
                raise DataError(f"{self.run_file}: field {key!r} must be {getattr(kind, '__name__', 'a number')}, "
                                f"got {run[key]!r}")
        return run

    @functools.cached_property
    def config(self):
        """config.json as a ConfigDict."""
        import ml_collections

        if not self.config_file.is_file():
            raise MissingFileError(f"{self.config_file}: the run's config is missing")
        d = read_json(self.config_file, "run config")
        if not isinstance(d, dict):
            raise DataError(f"{self.config_file}: expected a JSON object, got {type(d).__name__}")
        for key in ("model", "stage1", "stage2", "data", "eval"):
            if not isinstance(d.get(key), dict):
                raise DataError(f"{self.config_file}: field {key!r} is missing or not an object")
        return ml_collections.ConfigDict(d)

    @property
    def features(self) -> FeaturesDir:
        """The features dataset the run was trained on (run.json `data_dir`; only this field is read, so
        a run.json that lacks another of `info`'s fields still names its features)."""
        data = self._doc.get("data_dir")
        if not isinstance(data, str) or not data:
            raise DataError(f"{self.run_file}: field 'data_dir' is missing or not a path (got {data!r})")
        return FeaturesDir(data)

    def raw_sols(self) -> pathlib.Path:
        """The raw sols behind the run's features (for the training camera and frames)."""
        data = self._doc.get("data_dir")  # only this field is needed here
        if not data or str(data) == "fake":
            raise DataError(f"{self.run_file}: field 'data_dir' is {data!r}: the run was not trained on camera "
                            "frames, so its camera is unknown")
        return FeaturesDir(data).raw_sols()
