"""The data-parallel train step: one `jax.jit` over a 1-D ('data',) mesh, per-device code in shard_map.

The step is objective-agnostic: it differentiates whatever loss `jtrav.objectives` built for the
stage (the mesh and collectives those losses use live in `jtrav/parallel.py`, whose docstring
says why N devices compute what one computes). Here: the optimiser, the train state, the step,
and the on-device log window.

- Each device differentiates its shard's loss; `lax.pmean` of the gradients over devices is the
  gradient of the global loss (per-example terms are global means, batch-coupling terms are
  computed on gathered arrays, see jtrav/parallel.py).
- Dropout draws one key per global example (fold_in(rng, example index)), so masks do not depend
  on how the batch is split.

The ranking set of the default objective is per example (the track pixels of one image with that
image's rock negatives): slips of one drive and one lighting are what the ranking should order,
it keeps the O(P^2) cost per image, and it needs no cross-device traffic. Only the multimodal loss
spans the batch.
"""

import functools

import jax
import jax.numpy as jnp
import optax
from flax import nnx
from jax import lax

from jtrav import parallel
from jtrav.parallel import AXIS



def make_optimizer(ocfg, *, steps):
    """AdamW, linear warmup then cosine decay; weight decay on matrices only; global-norm clip."""
    warmup = max(0, min(int(ocfg.warmup_steps), steps - 1))
    sched = optax.warmup_cosine_decay_schedule(0.0, ocfg.lr, warmup_steps=warmup,
                                               decay_steps=max(steps, warmup + 1),
                                               end_value=ocfg.lr * ocfg.final_lr_frac)
    decay = lambda params: jax.tree.map(lambda x: x.ndim >= 2, params)
    tx = optax.chain(optax.clip_by_global_norm(ocfg.grad_clip),
                     optax.adamw(sched, b1=ocfg.b1, b2=ocfg.b2, weight_decay=ocfg.weight_decay,
                                 mask=decay))
    return tx, sched


def init_state(tx, params, frozen):
    """Train state: step, the trainable params, the frozen params and the optimiser state."""
    return {"step": jnp.zeros((), jnp.int32), "params": params, "frozen": frozen,
            "opt": tx.init(params)}


def init_state_on(mesh, tx, params, frozen):
    """init_state compiled once and replicated over the mesh, in fresh buffers (the step donates
    its state, so the caller's arrays must not be aliased)."""
    fn = jax.jit(lambda p, f: init_state(tx, p, f), out_shardings=parallel.replicated(mesh))
    return fn(jax.tree.map(jnp.copy, params), jax.tree.map(jnp.copy, frozen))


def _grads(graphdef, loss_fn, state, batch, rng):
    """Per-device: fold the step into the rng, differentiate the local loss, pmean over devices."""
    rng = jax.random.fold_in(rng, state["step"])
    index_B = parallel.example_index(batch["example_mask"].shape[0])
    keys_B = jax.vmap(lambda i: jax.random.fold_in(rng, i))(index_B)
    params = state["params"]

    def loss(p):
        terms = loss_fn(nnx.merge(graphdef, {**p, **state["frozen"]}), batch, keys_B)
        return terms["loss"], terms

    grads, terms = jax.grad(loss, has_aux=True)(params)
    return lax.pmean(grads, AXIS), lax.pmean(terms, AXIS)


def make_grad_fn(graphdef, loss_fn, mesh):
    """(state, batch, rng) -> (grads, terms), sharded like the step: for tests and benchmarks."""
    fn = functools.partial(_grads, graphdef, loss_fn)
    return jax.jit(parallel.shard(fn, mesh), **parallel.shardings(mesh))


def make_train_step(graphdef, loss_fn, tx, sched, mesh, *, return_grads=False):
    """The pure step (state, batch, rng) -> (state, metrics), jitted once with donated state.

    return_grads: also put the averaged gradients in metrics["grads"] (tests, debugging)."""

    def step(state, batch, rng):
        grads, terms = _grads(graphdef, loss_fn, state, batch, rng)
        updates, opt = tx.update(grads, state["opt"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        metrics = {**terms, "l2_grads": optax.global_norm(grads),
                   "l2_params": optax.global_norm(params),
                   "l2_updates": optax.global_norm(updates), "lr": sched(state["step"])}
        if return_grads:
            metrics["grads"] = grads
        return {"step": state["step"] + 1, "params": params, "frozen": state["frozen"],
                "opt": opt}, metrics

    return jax.jit(parallel.shard(step, mesh), donate_argnums=(0,), **parallel.shardings(mesh))


def empty_window(metrics):
    """A log window for the scalar metrics `metrics` (arrays or ShapeDtypeStructs), kept on device.

    sum: per-metric sums over the window's steps; count: its steps; first_bad: the step count
    after the first step with a non-finite metric (-1: every step finite); bad: that step's
    metrics (so the host can name the terms)."""
    for k, v in metrics.items():
        if getattr(v, "shape", ()) != ():
            raise ValueError(f"the log window takes scalar metrics; {k!r} has shape {v.shape}")
    zeros = {k: jnp.zeros((), jnp.float32) for k in metrics}
    return {"sum": zeros, "count": jnp.zeros((), jnp.int32),
            "first_bad": jnp.full((), -1, jnp.int32), "bad": dict(zeros)}


def accumulate(window, metrics, *, step):
    """The window with one more step's metrics; `step` is the step count after that step."""
    m = {k: v.astype(jnp.float32) for k, v in metrics.items()}
    finite = jnp.all(jnp.stack([jnp.isfinite(v) for v in m.values()]))
    first = ~finite & (window["first_bad"] < 0)
    return {"sum": {k: window["sum"][k] + v for k, v in m.items()},
            "count": window["count"] + 1,
            "first_bad": jnp.where(first, step.astype(jnp.int32), window["first_bad"]),
            "bad": {k: jnp.where(first, v, window["bad"][k]) for k, v in m.items()}}


def make_logged_step(step_fn, mesh, state, batch, rng):
    """(state, window, batch, rng) -> (state, window): `step_fn` then `accumulate` of its metrics,
    in one jit with state and window donated, and () -> a fresh window on the mesh.

    The host reads the window every few steps instead of every step's metrics, so steps queue
    on the device back to back; the window still records whether every step was finite.
    state, batch, rng: examples (arrays or ShapeDtypeStructs) fixing the metrics' structure."""
    shapes = jax.eval_shape(step_fn, state, batch, rng)[1]

    def logged(state, window, batch, rng):
        state, metrics = step_fn(state, batch, rng)
        return state, accumulate(window, metrics, step=state["step"])

    rep, data = parallel.replicated(mesh), parallel.batch_sharding(mesh)
    step = jax.jit(logged, donate_argnums=(0, 1), in_shardings=(rep, rep, data, rep),
                   out_shardings=(rep, rep))
    return step, jax.jit(lambda: empty_window(shapes), out_shardings=rep)
