"""The data-parallel train step: one `jax.jit` over a 1-D ('data',) mesh, per-device code in shard_map.

Exactness across device counts (N devices compute what one computes):
- Per-example terms (rank, mask, pinball) are means over the *global* batch: each device returns
  N * (its local sum) / (global count, a psum), so `lax.pmean` over devices gives the global mean,
  and the pmean of the per-device gradients is the gradient of that mean.
- The multimodal loss couples every pixel with every segment of the batch. Its keys (z_s, the
  segment ids made global, their masks) are all-gathered, and so are the pixel features and masks,
  because the pixel-to-proprio direction normalises each segment's softmax over all pixels of the
  batch. Every device then computes the same global loss; the all-gather's transpose
  (psum_scatter) returns N copies of each local cotangent, which the pmean divides away.
- Dropout draws one key per global example (fold_in(rng, example index)), so masks do not depend
  on how the batch is split.

The ranking set is per example (the track pixels of one image with that image's rock negatives):
slips of one drive and one lighting are what the ranking should order, it keeps the O(P^2) cost
per image, and it needs no cross-device traffic. Only the multimodal loss spans the batch.
"""

import functools

import jax
import jax.numpy as jnp
import optax
from flax import nnx
from jax import lax
from jax.sharding import NamedSharding, PartitionSpec as P

from jtrav import losses
from jtrav.models.decoder import sample_features

AXIS = "data"


def make_mesh(num_devices=None):
    n = num_devices or jax.device_count()
    return jax.make_mesh((n,), (AXIS,), devices=jax.devices()[:n])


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


def _global_mean(sum_local, count_local):
    """N * local sum / global count: its pmean over devices is the mean over the global batch."""
    count = lax.psum(count_local.astype(jnp.float32), AXIS)
    return lax.axis_size(AXIS) * sum_local / jnp.maximum(count, 1.0)


def _gather(x):
    return lax.all_gather(x, AXIS, axis=0, tiled=True)


def stage1_loss(model, batch, keys_B, *, temperature, mm_logit_scale, w_mask, lambda_mm):
    """L_train = (1 - w_mask) L_rank + w_mask L_mask + lambda_MM L_MM on one device's shard.

    `temperature` divides the rank and mask logits (f_i . f_j / t); `mm_logit_scale` multiplies
    the multimodal ones (gamma f_i . z_s, i.e. 1 / temperature of L_MM)."""
    ex_B, hw = batch["example_mask"], batch["image_hw"]
    fmap = model.decoder(batch["feats"], keys_B=keys_B)
    f_BxPxC = sample_features(fmap, batch["track_uv"], hw)
    n_BxMxC = sample_features(fmap, batch["neg_uv"], hw)
    e_BxQxC = sample_features(fmap, batch["mask_uv"], hw)
    t_BxP = batch["track_mask"] & ex_B[:, None]
    n_BxM = batch["neg_mask"] & ex_B[:, None]
    e_BxQ = batch["mask_mask"] & ex_B[:, None]

    rank = lambda f, s, n, fm, nm: losses.rank_loss(f, s, n, temperature=temperature,
                                                    f_mask_P=fm, n_mask_M=nm)
    mask = lambda e, n, em, nm: losses.mask_loss(e, n, temperature=temperature, f_mask_P=em,
                                                 n_mask_M=nm)
    rank_B = jax.vmap(rank)(f_BxPxC, batch["track_slip"], n_BxMxC, t_BxP, n_BxM)
    mask_B = jax.vmap(mask)(e_BxQxC, n_BxMxC, e_BxQ, n_BxM)
    rank_ok_B = jnp.sum(t_BxP, axis=1) >= 2
    mask_ok_B = jnp.sum(e_BxQ, axis=1) >= 1
    l_rank = _global_mean(jnp.sum(jnp.where(rank_ok_B, rank_B, 0.0)), jnp.sum(rank_ok_B))
    l_mask = _global_mean(jnp.sum(jnp.where(mask_ok_B, mask_B, 0.0)), jnp.sum(mask_ok_B))
    l_pix = (1.0 - w_mask) * l_rank + w_mask * l_mask

    z_BxSxC = model.proprio(batch["seg_psd"])
    f_all, t_all, seg_all = _gather(f_BxPxC), _gather(t_BxP), _gather(batch["track_seg"])
    z_all, zm_all = _gather(z_BxSxC), _gather(batch["seg_mask"] & ex_B[:, None])
    n_ex, n_pix, n_seg, c = f_all.shape[0], f_all.shape[1], z_all.shape[1], f_all.shape[2]
    seg_global = jnp.arange(n_ex, dtype=jnp.int32)[:, None] * n_seg + seg_all
    mm, v2p, p2v = losses.multimodal_loss(
        f_all.reshape(n_ex * n_pix, c), seg_global.reshape(-1), z_all.reshape(n_ex * n_seg, c),
        gamma=mm_logit_scale, f_mask_N=t_all.reshape(-1), z_mask_S=zm_all.reshape(-1))
    return {"loss": l_pix + lambda_mm * mm, "pix": l_pix, "rank": l_rank, "mask": l_mask,
            "mm": mm, "v2p": v2p, "p2v": p2v}


def stage2_loss(model, batch, keys_B, *, quantiles=(0.1, 0.5, 0.9)):
    """Pinball loss of the quantile head on track pixels' slip; the decoder is frozen."""
    del keys_B  # the frozen decoder runs deterministically
    fmap = lax.stop_gradient(model.decoder(batch["feats"]))
    q_BxPx3 = model.head(sample_features(fmap, batch["track_uv"], batch["image_hw"]))
    v_N = (batch["track_mask"] & batch["example_mask"][:, None]).reshape(-1)
    q_Nx3, y_N = q_BxPx3.reshape(-1, 3), batch["track_slip"].reshape(-1)
    n = jnp.sum(v_N)
    pin = losses.pinball_loss(q_Nx3, y_N, quantiles=quantiles, mask_N=v_N)
    inside_N = (y_N >= q_Nx3[:, 0]) & (y_N <= q_Nx3[:, 2]) & v_N
    return {"loss": _global_mean(pin * n, n), "coverage": _global_mean(jnp.sum(inside_N), n),
            "q50": _global_mean(jnp.sum(jnp.where(v_N, q_Nx3[:, 1], 0.0)), n)}


def init_state(tx, params, frozen):
    """Train state: step, the trainable params, the frozen params and the optimiser state."""
    return {"step": jnp.zeros((), jnp.int32), "params": params, "frozen": frozen,
            "opt": tx.init(params)}


def init_state_on(mesh, tx, params, frozen):
    """init_state compiled once and replicated over the mesh, in fresh buffers (the step donates
    its state, so the caller's arrays must not be aliased)."""
    fn = jax.jit(lambda p, f: init_state(tx, p, f), out_shardings=NamedSharding(mesh, P()))
    return fn(jax.tree.map(jnp.copy, params), jax.tree.map(jnp.copy, frozen))


def _grads(graphdef, loss_fn, state, batch, rng):
    """Per-device: fold the step into the rng, differentiate the local loss, pmean over devices."""
    rng = jax.random.fold_in(rng, state["step"])
    n_local = batch["example_mask"].shape[0]
    index_B = lax.axis_index(AXIS) * n_local + jnp.arange(n_local)
    keys_B = jax.vmap(lambda i: jax.random.fold_in(rng, i))(index_B)
    params = state["params"]

    def loss(p):
        terms = loss_fn(nnx.merge(graphdef, {**p, **state["frozen"]}), batch, keys_B)
        return terms["loss"], terms

    grads, terms = jax.grad(loss, has_aux=True)(params)
    return lax.pmean(grads, AXIS), lax.pmean(terms, AXIS)


def _shard(fn, mesh):
    # check_vma=False: gradients of the replicated params stay per-device (no implicit psum), so
    # the average is the explicit pmean, and loss code may use loops whose carries start
    # replicated (lax.fori_loop from jnp.zeros), which the varying-axes type check rejects.
    return jax.shard_map(fn, mesh=mesh, in_specs=(P(), P(AXIS), P()), out_specs=(P(), P()),
                         check_vma=False)


def _shardings(mesh):
    # Explicit, so the state a step returns has the very sharding it takes (P() rather than an
    # equivalent P(None, ...)) and the next call hits the same compiled executable.
    rep, data = NamedSharding(mesh, P()), NamedSharding(mesh, P(AXIS))
    return dict(in_shardings=(rep, data, rep), out_shardings=(rep, rep))


def make_grad_fn(graphdef, loss_fn, mesh):
    """(state, batch, rng) -> (grads, terms), sharded like the step: for tests and benchmarks."""
    fn = functools.partial(_grads, graphdef, loss_fn)
    return jax.jit(_shard(fn, mesh), **_shardings(mesh))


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

    return jax.jit(_shard(step, mesh), donate_argnums=(0,), **_shardings(mesh))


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

    rep, data = NamedSharding(mesh, P()), NamedSharding(mesh, P(AXIS))
    step = jax.jit(logged, donate_argnums=(0, 1), in_shardings=(rep, rep, data, rep),
                   out_shardings=(rep, rep))
    return step, jax.jit(lambda: empty_window(shapes), out_shardings=rep)


def replicate(tree, mesh):
    return jax.device_put(tree, NamedSharding(mesh, P()))


def shard_batch(batch, mesh):
    """Host batch -> global arrays split over 'data' (the batch size must divide by the devices)."""
    n = mesh.devices.size
    b = batch["example_mask"].shape[0]
    if b % n:
        raise ValueError(f"batch size {b} is not divisible by the {n} devices of the mesh")
    return jax.device_put(dict(batch), NamedSharding(mesh, P(AXIS)))
