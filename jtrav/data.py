"""Where training and evaluation get batches: a features dataset (the real pipeline) or fake batches.

`config.data.source = "tfds"` streams `input_pipeline.pipeline.make_loader` batches from
`config.data.dir`; `"fake"` makes random batches of the same format (jtrav/fake_data.py), for
tests and benchmarks only: every output of such a run says encoder "fake".
"""

import json
import pathlib

import jax

from jtrav.errors import ConfigError, DataError, MissingFileError
from jtrav.rundir import FeaturesDir
from jtrav.fake_data import FakeLoader


class Source:
    """Batches of one dataset, sized for this host (global batch / process count)."""

    def __init__(self, dcfg):
        self.cfg = dcfg
        self.kind = dcfg.source
        n_proc = jax.process_count()
        if dcfg.batch_size % n_proc:
            raise ConfigError(f"config.data.batch_size {dcfg.batch_size} is not divisible by the "
                              f"{n_proc} processes")
        self.host_batch = dcfg.batch_size // n_proc
        if self.kind == "fake":
            fk = dcfg.fake
            self.dir, self.grid, self.dim, self.num_freq = "fake", tuple(fk.grid), fk.dim, fk.psd_dim
            self.metadata = {"encoder": {"name": "fake"}, "sols": [], "splits": {}}
        elif self.kind == "tfds":
            self.dir = str(dcfg.dir)
            feats = FeaturesDir(self.dir)
            meta_file = feats.metadata_file
            if not feats.exists():
                raise MissingFileError(f"config.data.dir: {meta_file} not found (make it with "
                                       f"`python launch.py features`)")
            # from the metadata, not a loader: a dataset to evaluate on may lack some splits
            self.metadata = feats.metadata  # damaged: a DataError naming the file
            try:
                self.grid = tuple(int(v) for v in self.metadata["grid"])
                self.dim, self.num_freq = int(self.metadata["dim"]), int(self.metadata["F"])
            except (KeyError, TypeError, ValueError) as e:
                raise DataError(f"{meta_file}: field grid, dim or F missing or malformed ({e})") from e
        else:
            raise ConfigError(f"config.data.source must be 'tfds' or 'fake', got {self.kind!r}")

    @property
    def encoder(self) -> str:
        enc = self.metadata.get("encoder", "unknown")
        return enc.get("name", "unknown") if isinstance(enc, dict) else str(enc)

    def loader(self, split, *, seed, num_epochs=None, shuffle=True, shard=None):
        """An iterator of host batches with get_state()/set_state(); num_epochs None = endless.

        shard: (index, count) of the global batch's host slice to read; default this process's
        (jax.process_index(), process_count()); (0, 1) reads whole global batches."""
        index, count = (jax.process_index(), jax.process_count()) if shard is None else shard
        host_batch = self.cfg.batch_size // count
        if self.kind == "fake":
            fk = self.cfg.fake
            shapes = dict(grid=tuple(fk.grid), dim=fk.dim, psd_dim=fk.psd_dim,
                          image_hw=tuple(fk.image_hw), **{k: v for k, v in fk.sizes.items()})
            salt = {"train": 0, "calib": 1, "test": 2}.get(split, 3)
            it = FakeLoader(seed=seed * 10 + salt, batch_size=host_batch, shard_index=index,
                            shard_count=count, **shapes)
            return it if num_epochs is None else _Take(it, fk.batches_per_epoch * num_epochs)
        from input_pipeline.pipeline import make_loader

        return make_loader(self.dir, split, batch_size=host_batch, seed=seed,
                           num_epochs=num_epochs, shuffle=shuffle, shard_index=index, shard_count=count,
                           max_sizes=dict(self.cfg.max_sizes), num_threads=self.cfg.num_threads,
                           prefetch=self.cfg.prefetch)

    def describe(self) -> dict:
        return {"data_dir": self.dir, "encoder": self.encoder, "grid": list(self.grid),
                "dim": int(self.dim), "num_freq": int(self.num_freq)}


class _Take:
    """The first n batches of an endless fake loader."""

    def __init__(self, it, n):
        self.it, self.n = it, n

    def __len__(self):
        return self.n

    def __iter__(self):
        return self

    def __next__(self):
        if self.it.index >= self.n:
            raise StopIteration
        return next(self.it)

    def get_state(self):
        return self.it.get_state()

    def set_state(self, state):
        self.it.set_state(state)


def dump_json(path, obj) -> None:
    path = pathlib.Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
