"""Two-stage training: stage 1 the parts the objective trains (ours: decoder + proprio encoder),
stage 2 its readout head on the calib sols (`objectives.Objective.parts(stage)`).

`train(config, workdir)` runs both stages, each resumable from its Orbax checkpoints in
`workdir/checkpoints/stageN` (model and optimiser state, step, data-iterator position, config),
logs every `config.log_every` steps to TensorBoard and `metrics.jsonl`, and writes `run.json`
(encoder, data dir, the training split's 90th-percentile track slip, parameter counts) that
`evaluate` needs. Metrics are summed on the device and read every `log_every` steps, each read
checking every step since the previous one: a non-finite metric stops the run naming the first
bad step and the term, and no checkpoint is written before such a check covered it.
"""

import json
import logging
import pathlib
import time

import jax
import numpy as np
from flax import nnx
from tqdm.auto import tqdm

from jtrav import checkpoints, distributed, objectives, parallel
from jtrav import train_step as ts
from jtrav.data import Source, dump_json
from jtrav.errors import DataError
from jtrav.metric_writer import MetricWriter
from jtrav.models.traversability import init_params
from jtrav.rundir import Run

_log = logging.getLogger(__name__)


def check_window(stage, window):
    """Raise if any step of a fetched log window had a non-finite metric, naming the first one."""
    first = int(window["first_bad"])
    if first >= 0:
        bad = {k: float(v) for k, v in window["bad"].items() if not np.isfinite(v)}
        raise FloatingPointError(f"{stage}: non-finite {', '.join(f'{k}={v}' for k, v in bad.items())}"
                                 f" at step {first}; stopping (no checkpoint of this state is kept)")


def window_means(window):
    n = max(int(window["count"]), 1)
    return {k: float(v) / n for k, v in window["sum"].items()}


def run_stage(stage, *, graphdef, params, frozen, loss_fn, ocfg, loader, mesh, rng, workdir,
              writer, config, progress=True):
    """Train `params` for ocfg.steps steps, resuming from the stage's latest checkpoint.

    Metrics stay on the device, summed over a log window with a record of the first non-finite
    step; the host reads the window every `config.log_every` steps, at checkpoint steps and at
    the end, so a checkpoint is written only after a check that covered every step before it."""
    steps = int(ocfg.steps)
    tx, sched = ts.make_optimizer(ocfg, steps=steps)
    state = ts.init_state_on(mesh, tx, params, frozen)
    mngr = checkpoints.writing_manager(pathlib.Path(workdir) / "checkpoints" / stage, config)
    good = checkpoints.restore_newest_good(mngr, stage, state)  # damaged steps: skipped, and said so
    if good is not None:
        latest, state, data_state = good
        loader.set_state(data_state)
        writer.truncate(stage, latest)
        _log.info("%s: resumed from step %d", stage, latest)
    start = int(jax.device_get(state["step"]))
    cfg_json = json.loads(config.to_json_best_effort())
    train_step = ts.make_train_step(graphdef, loss_fn, tx, sched, mesh)
    step_fn = window = None
    t_window = time.perf_counter()
    bar = tqdm(total=steps, initial=start, desc=stage, disable=not progress, dynamic_ncols=True)
    try:
        for step in range(start, steps):
            batch = parallel.shard_batch(next(loader), mesh)
            data_state = loader.get_state()  # position after this step's batch
            if step_fn is None:  # the first batch fixes the metrics' structure
                step_fn, new_window = ts.make_logged_step(train_step, mesh, state, batch, rng)
                window = new_window()
            state, window = step_fn(state, window, batch, rng)
            done = step + 1
            save = mngr.should_save(done) or done == steps
            if done % config.log_every == 0 or save:
                host = jax.device_get(window)  # waits for this step: every step so far is checked
                check_window(stage, host)
                now = time.perf_counter()
                mean = window_means(host)
                mean["steps_per_s"] = int(host["count"]) / max(now - t_window, 1e-9)
                writer.write(stage, done, mean)
                bar.update(int(host["count"]))
                bar.set_postfix(loss=f"{mean['loss']:.4f}")
                window, t_window = new_window(), now
            if save:
                checkpoints.save(mngr, done, state=state, data=data_state, config=cfg_json, force=done == steps)
    finally:  # a failed run still completes the (good) saves in flight
        bar.close()
        mngr.wait_until_finished()
        mngr.close()
    final = jax.device_get(state)
    return final["params"], final["frozen"]


def _every_track_pixel(source, split):
    """One unshuffled pass over the whole split with every stored track row (nothing subsampled,
    and every host reads all of it, so all hosts agree on the threshold)."""
    if source.kind == "fake":  # whole global batches: every process gets the same threshold
        return source.loader(split, seed=0, num_epochs=1, shuffle=False, shard=(0, 1))
    if source.kind != "tfds":
        return source.loader(split, seed=0, num_epochs=1, shuffle=False)
    from input_pipeline.pipeline import make_loader

    return make_loader(source.dir, split, batch_size=source.host_batch, seed=0, num_epochs=1,
                       shuffle=False, shard_index=0, shard_count=1,
                       max_sizes={"track": None, "seg": None, "neg": 1, "mask": 1, "dense": 1},
                       num_threads=source.cfg.num_threads, prefetch=source.cfg.prefetch)


def slip_quantile(source, split, q=0.9, *, max_batches=None):
    """The q-quantile of the slip of every valid track pixel of `split`, and their count.

    `train` calls it on the training split only: the unsafe-slip threshold that evaluation
    applies to the test and calib sols is fixed by the sols the decoder was trained on."""
    slips = []
    for i, batch in enumerate(_every_track_pixel(source, split)):
        if max_batches is not None and i >= max_batches:
            break
        valid = batch["track_mask"] & batch["example_mask"][:, None]
        slips.append(np.asarray(batch["track_slip"])[valid])
    slips = np.concatenate(slips) if slips else np.zeros(0)
    if slips.size == 0:
        raise DataError(f"{source.dir}: split {split!r} has no track pixels")
    return float(np.quantile(slips, q)), int(slips.size)


def train(config, workdir, *, progress=True) -> dict:
    """Both stages; returns (and writes to workdir/run.json) what evaluation needs."""
    # the objective names stage 1's loss and the parts each stage trains (obj.parts(stage), the
    # layout checkpoints.restore_params restores) and stage 2's readout fit; a config it cannot
    # train is one ConfigError, before anything is written or built
    obj = objectives.get(config)
    part1, part2 = obj.parts("stage1"), obj.parts("stage2")
    source = Source(config.data)  # a bad data setting or dataset: one line, before anything is written
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    primary = distributed.is_primary()  # the one process that writes logs and JSON files
    progress = progress and primary
    if primary:
        (workdir / "config.json").write_text(config.to_json_best_effort(indent=2) + "\n")
    mesh = parallel.make_mesh(config.num_devices or None)
    graphdef, pure = init_params(config.model, feat_dim=source.dim, psd_dim=source.num_freq,
                                 seed=config.seed)
    n_decoder = sum(int(x.size) for x in jax.tree.leaves(pure["decoder"]))
    rng = jax.random.key(config.seed)
    writer = MetricWriter(workdir) if primary else distributed.NullWriter()
    print(f"train: encoder {source.encoder}, tokens {source.grid} x {source.dim}, "
          f"decoder {n_decoder:,} params, {mesh.devices.size} device(s), "
          f"global batch {config.data.batch_size}"
          + (f", {distributed.describe()}" if jax.process_count() > 1 else ""))
    try:
        s1 = config.stage1
        trained, _ = run_stage(
            "stage1", graphdef=graphdef, params={k: pure[k] for k in part1},
            frozen={k: v for k, v in pure.items() if k not in part1}, loss_fn=obj.stage1_loss, ocfg=s1,
            loader=source.loader(config.data.train_split, seed=config.seed), mesh=mesh,
            rng=jax.random.fold_in(rng, 1), workdir=workdir, writer=writer, config=config,
            progress=progress)
        pure.update(trained)
        head, _ = run_stage(
            "stage2", graphdef=graphdef, params={k: pure[k] for k in part2},
            frozen={k: v for k, v in pure.items() if k not in part2}, loss_fn=obj.stage2_loss,
            ocfg=config.stage2, loader=source.loader(config.data.calib_split, seed=config.seed + 1),
            mesh=mesh, rng=jax.random.fold_in(rng, 2), workdir=workdir, writer=writer,
            config=config, progress=progress)
        pure.update(head)
    finally:
        writer.close()
    p90, n_pix = slip_quantile(source, config.data.train_split, config.eval.unsafe_quantile)
    run = {**source.describe(), "objective": obj.name, "readout": obj.readout,
           "train_split": config.data.train_split,
           "calib_split": config.data.calib_split, "slip_unsafe_threshold": p90,
           "slip_unsafe_quantile": config.eval.unsafe_quantile, "train_track_pixels": n_pix,
           "decoder_params": n_decoder, "steps": {
               "stage1": int(config.stage1.steps), "stage2": int(config.stage2.steps)}}
    if primary:
        dump_json(workdir / "run.json", run)
    return run


def load_model(workdir):
    """The trained TravModel of a run (stage 2's checkpoint holds every part) and its run.json."""
    workdir = pathlib.Path(workdir)
    rd = Run(workdir)
    run, config = rd.info, rd.config  # a missing or damaged file: one line naming it
    graphdef, template = init_params(config.model, feat_dim=run["dim"], psd_dim=run["num_freq"])
    pure, _ = checkpoints.restore_params(workdir, "stage2", template=template, config=config)
    return nnx.merge(graphdef, pure), run, config
