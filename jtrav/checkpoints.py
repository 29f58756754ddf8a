"""Training checkpoints: save with a digest, verify at restore, resume from the newest good one.

A checkpoint is one Orbax step folder, `workdir/checkpoints/<stage>/<step>/`, with four items:
`state` (model and optimiser arrays, TensorStore), `data` (the loader position), `config` (the
run's config) and `digest`, written with them: the SHA-256 of every array of `state` (its tree
path, shape and dtype too) and of the two JSON items. TensorStore keeps no checksum of the array
bytes it writes (a flipped byte restores as a wrong number or a decoding error), so the digest is
what proves a restored checkpoint is the one that was saved.

- `restore(mngr, step, ...)` restores a step and checks it against its digest; anything that does
  not match (or fails to decode) raises `CheckpointError` naming the stage, the step, the folder
  and the first array or item that differs.
- `restore_newest_good(mngr, stage, state)` (training resume) walks the steps newest first, skips
  every damaged one with a line saying so and moves it to `workdir/checkpoints/damaged/` (so the
  run can write that step again), and resumes from the newest good one (or starts afresh if none).
- `restore_params` (evaluation and inference, through `jtrav.train.load_model`) restores the
  stage's latest step into the tree the config's objective trains at that stage (`parts(stage)`)
  and refuses it if it is damaged: no older step is put in its place.
  naming the file and the field.
- A checkpoint written before digests existed has no `digest` item: it is restored with a warning
  that it could not be verified.
"""

from __future__ import annotations

import hashlib
import json
import logging
import pathlib
import shutil

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy, save_decision_policy

from jtrav import objectives
from jtrav import train_step as ts
from jtrav.errors import DataError, MissingFileError

_log = logging.getLogger(__name__)
DIGEST_FORMAT = "jtrav-checkpoint-digest"


class CheckpointError(DataError):
    """A checkpoint is damaged (or unreadable); the message names the stage, step and folder."""


def writing_manager(directory, config):
    """The writing manager of one stage's checkpoints (interval and retention from the config)."""
    options = ocp.CheckpointManagerOptions(
        save_decision_policy=save_decision_policy.FixedIntervalPolicy(config.ckpt_every),
        preservation_policy=preservation_policy.LatestN(config.keep_checkpoints),
        enable_async_checkpointing=True)
    return ocp.CheckpointManager(pathlib.Path(directory).absolute(), options=options)


# ---------------------------------------------------------------------------------- digests
def _plain(x):
    if jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key):
        return jax.random.key_data(x)
    return x


def array_digests(tree) -> dict[str, dict]:
    """{tree path: {shape, dtype, sha256}} of every array leaf of `tree` (one device-to-host copy)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    host = jax.device_get([_plain(x) for _, x in leaves])
    out = {}
    for (path, _), a in zip(leaves, host):
        a = np.ascontiguousarray(np.asarray(a))
        out[jax.tree_util.keystr(path)] = {"shape": list(a.shape), "dtype": str(a.dtype),
                                           "sha256": hashlib.sha256(memoryview(a).cast("B")).hexdigest()}
    return out


def json_digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def make_digest(state, *, data, config) -> dict:
    return {"format": DIGEST_FORMAT, "version": 1, "arrays": array_digests(state),
            "data": json_digest(data), "config": json_digest(config)}


def save(mngr, step: int, *, state, data, config, force: bool = False) -> bool:
    """Save `state` (arrays), `data` (loader state) and `config` (JSON) at `step`, with their digest."""
    digest = make_digest(state, data=data, config=config)
    return mngr.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(state), data=ocp.args.JsonSave(data), config=ocp.args.JsonSave(config),
        digest=ocp.args.JsonSave(digest)), force=force)


# ---------------------------------------------------------------------------------- restoring
def _name(stage, step, folder) -> str:
    return f"checkpoint {stage} step {step} ({folder})"


def step_folder(mngr, step: int) -> pathlib.Path:
    return pathlib.Path(str(mngr.directory)) / str(step)


def check(stage: str, step: int, folder, *, state, digest, data=None, config=None) -> None:
    """Raise CheckpointError unless the restored items match the digest saved with them."""
    where = _name(stage, step, folder)
    if not isinstance(digest, dict) or digest.get("format") != DIGEST_FORMAT or not isinstance(digest.get("arrays"), dict):
        raise CheckpointError(f"{where}: its digest item is malformed; the checkpoint is damaged")
    want, got = digest["arrays"], array_digests(state)
    if set(want) != set(got):
        missing = sorted(set(want) ^ set(got))[:3]
        raise CheckpointError(f"{where}: arrays differ from the digest's list (e.g. {missing}); the checkpoint is damaged")
    for key, w in want.items():
        g = got[key]
        if g != w:
            raise CheckpointError(f"{where}: array {key} (shape {tuple(g['shape'])}, {g['dtype']}) does not match "
                                  f"the digest written at save (sha256 {g['sha256'][:12]}..., written "
                                  f"{str(w.get('sha256'))[:12]}...); the checkpoint is damaged")
    for item, value in (("data", data), ("config", config)):
        if value is not None and json_digest(value) != digest.get(item):
            raise CheckpointError(f"{where}: item '{item}' does not match the digest written at save; "
                                  "the checkpoint is damaged")


def restore(mngr, step: int, *, stage: str, abstract_state, with_data: bool = True):
    """(state, data or None) of `step`, verified against its digest; CheckpointError if damaged."""
    folder = step_folder(mngr, step)
    has_digest = (folder / "digest").is_dir()
    items = {"state": ocp.args.StandardRestore(abstract_state)}
    if with_data:
        items["data"] = ocp.args.JsonRestore()
    if has_digest:
        items["digest"] = ocp.args.JsonRestore()
        if with_data and (folder / "config").is_dir():
            items["config"] = ocp.args.JsonRestore()
    try:
        restored = mngr.restore(step, args=ocp.args.Composite(**items))
    except Exception as e:  # TensorStore / JSON decoding errors name neither the run nor the step
        msg = " ".join(str(e).split())
        raise CheckpointError(f"{_name(stage, step, folder)}: unreadable ({type(e).__name__}: "
                              f"{msg[:240]}); the checkpoint is damaged") from e
    data = restored["data"] if with_data else None
    if has_digest:
        check(stage, step, folder, state=restored["state"], digest=restored["digest"], data=data,
              config=restored["config"] if "config" in items else None)
    else:
        _log.warning("%s: written without a digest (an older version): restored unverified", _name(stage, step, folder))
        print(f"warning: {_name(stage, step, folder)} has no digest (written by an older version): not verified")
    return restored["state"], data


def _move_aside(folder: pathlib.Path, stage: str, step: int) -> pathlib.Path:
    """Move a damaged step folder out of the manager's sight (kept for inspection). In a
    multi-process run the first process moves it and every process waits for that."""
    dest_root = folder.parent.parent / "damaged"
    dest, k = dest_root / f"{stage}_step{step}", 1
    if jax.process_index() == 0:
        dest_root.mkdir(parents=True, exist_ok=True)
        while dest.exists():
            dest, k = dest_root / f"{stage}_step{step}_{k}", k + 1
        shutil.move(str(folder), str(dest))
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"jtrav checkpoint {stage} {step} moved aside")
    return dest


def restore_newest_good(mngr, stage: str, state, *, log=print):
    """(step, state, data) of the newest checkpoint that verifies, or None when there is none.

    Damaged steps newer than it are reported with `log`, moved to `checkpoints/damaged/` and
    forgotten by `mngr`, so training redoes those steps and saves them again."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
    skipped = False
    for step in sorted(mngr.all_steps(), reverse=True):
        try:
            restored, data = restore(mngr, step, stage=stage, abstract_state=abstract)
        except CheckpointError as e:
            dest = _move_aside(step_folder(mngr, step), stage, step)
            log(f"train: {e}: skipped (moved to {dest})")
            skipped = True
            continue
        if skipped:
            mngr.reload()
            log(f"train: {stage}: resuming from checkpoint step {step}, the newest that verifies")
        return step, restored, data
    if skipped:
        mngr.reload()
        log(f"train: {stage}: no checkpoint verifies; starting the stage from step 0")
    return None


def restore_params(workdir, stage, *, template, config):
    """All params (trainable and frozen) of a stage's latest checkpoint, and its step; refused
    (CheckpointError naming stage and step) when that checkpoint does not match its digest.

    `template` is the model's pure param dict, which fixes the tree the checkpoint restores into;
    which of its parts were trainable at `stage` is the config's objective's word."""
    parts = objectives.of(config).parts(stage)
    directory = pathlib.Path(workdir).absolute() / "checkpoints" / stage
    if not directory.is_dir():
        raise MissingFileError(f"{directory}: no checkpoint (train the run first)")
    mngr = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(create=False))
    try:
        step = mngr.latest_step()
        if step is None:
            raise MissingFileError(f"{directory}: no checkpoint (train the run first)")
        tx, _ = ts.make_optimizer(config[stage], steps=int(config[stage].steps))
        trainable = {k: v for k, v in template.items() if k in parts}
        frozen = {k: v for k, v in template.items() if k not in parts}
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
                                jax.eval_shape(lambda: ts.init_state(tx, trainable, frozen)))
        state, _ = restore(mngr, step, stage=stage, abstract_state=abstract, with_data=False)
    finally:
        mngr.close()
    return {**state["frozen"], **state["params"]}, step
