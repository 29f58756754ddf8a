"""Run by tests/test_train.py in a subprocess with 4 host devices (XLA_FLAGS set by the caller).

Checks that the sharded train step over 1, 2 and 4 devices gives the loss terms and gradients of
a plain, unsharded reference written straight from the loss definitions (one example at a time),
then takes real train steps on 4 devices. Prints one JSON line of results.
"""

import functools
import json
import sys

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from jtrav import losses
from jtrav import objectives, parallel
from jtrav import train_step as ts
from jtrav.fake_data import fake_batch
from jtrav.models.decoder import sample_features
from jtrav.models.traversability import init_params

HP = dict(temperature=0.2, mm_logit_scale=5.0, w_mask=0.05, lambda_mm=1.0)


def reference_terms(graphdef, params, frozen, batch, rng, step):
    """Stage-1 terms for the whole batch on one device, example by example."""
    model = nnx.merge(graphdef, {**params, **frozen})
    rng = jax.random.fold_in(rng, step)
    B = batch["feats"].shape[0]
    keys = jnp.stack([jax.random.fold_in(rng, i) for i in range(B)])
    fmap = model.decoder(batch["feats"], keys_B=keys)
    hw, ex = batch["image_hw"], batch["example_mask"]
    f = sample_features(fmap, batch["track_uv"], hw)
    n = sample_features(fmap, batch["neg_uv"], hw)
    e = sample_features(fmap, batch["mask_uv"], hw)
    ranks, masks = [], []
    for b in range(B):
        tm, nm, em = (batch["track_mask"][b] & ex[b], batch["neg_mask"][b] & ex[b],
                      batch["mask_mask"][b] & ex[b])
        if int(tm.sum()) >= 2:
            ranks.append(losses.rank_loss(f[b], batch["track_slip"][b], n[b], temperature=HP["temperature"],
                                          f_mask_P=tm, n_mask_M=nm))
        if int(em.sum()) >= 1:
            masks.append(losses.mask_loss(e[b], n[b], temperature=HP["temperature"], f_mask_P=em, n_mask_M=nm))
    rank, mask = jnp.mean(jnp.stack(ranks)), jnp.mean(jnp.stack(masks))
    z = model.proprio(batch["seg_psd"])
    S = z.shape[1]
    seg = (np.arange(B)[:, None] * S + batch["track_seg"]).reshape(-1)
    mm, _, _ = losses.multimodal_loss(
        f.reshape(-1, f.shape[-1]), jnp.asarray(seg, jnp.int32), z.reshape(-1, z.shape[-1]), gamma=HP["mm_logit_scale"],
        f_mask_N=(batch["track_mask"] & ex[:, None]).reshape(-1),
        z_mask_S=(batch["seg_mask"] & ex[:, None]).reshape(-1))
    pix = (1 - HP["w_mask"]) * rank + HP["w_mask"] * mask
    return {"loss": pix + HP["lambda_mm"] * mm, "rank": rank, "mask": mask, "mm": mm}


def rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12))


def main():
    mcfg = ml_collections.ConfigDict(dict(width=32, depth=1, heads=2, mlp_ratio=2, out_dim=16, ref_grid=(4, 4),
                                          dropout=0.1, dtype="float32", proprio_hidden=16, head_hidden=16))
    ocfg = ml_collections.ConfigDict(dict(steps=10, lr=1e-2, warmup_steps=1, final_lr_frac=0.1, grad_clip=1.0,
                                          b1=0.9, b2=0.999, weight_decay=1e-4))
    graphdef, pure = init_params(mcfg, feat_dim=32, psd_dim=16, seed=0)
    params, frozen = {k: pure[k] for k in ("decoder", "proprio")}, {"head": pure["head"]}
    batch = fake_batch(np.random.default_rng(0), batch_size=8)
    batch["example_mask"][-1] = False  # a padding row must not count
    rng = jax.random.key(3)
    loss_fn = functools.partial(objectives.ours_loss, **HP)
    tx, sched = ts.make_optimizer(ocfg, steps=ocfg.steps)
    out = {"n_devices": jax.device_count()}

    # The batch is closed over (host constants), so the reference may branch on its masks.
    ref_fn = lambda p: reference_terms(graphdef, p, frozen, batch, rng, 0)
    ref_grads, ref = jax.jit(jax.grad(lambda p: (ref_fn(p)["loss"], ref_fn(p)), has_aux=True))(params)
    grads_by_n = {}

    def compare(n, grads, terms):
        grads_by_n[n] = grads
        out[f"terms_{n}"] = {k: float(v) for k, v in terms.items()}
        out[f"loss_vs_ref_{n}"] = max(rel_err(terms[k], ref[k]) for k in ref)
        out[f"grad_vs_ref_{n}"] = max(jax.tree.leaves(jax.tree.map(rel_err, grads, ref_grads)))
        out[f"grad_vs_1_{n}"] = max(jax.tree.leaves(jax.tree.map(rel_err, grads, grads_by_n[1])))

    for n in (1, 2):
        mesh = parallel.make_mesh(n)
        state = ts.init_state_on(mesh, tx, params, frozen)
        compare(n, *ts.make_grad_fn(graphdef, loss_fn, mesh)(state, parallel.shard_batch(batch, mesh), rng))

    # 4 devices: the real step (its first call's gradients are compared too), compiled once,
    # donated state, the loss going down on one repeated batch.
    mesh = parallel.make_mesh(4)
    step = ts.make_train_step(graphdef, loss_fn, tx, sched, mesh, return_grads=True)
    state = ts.init_state_on(mesh, tx, params, frozen)
    sharded = parallel.shard_batch(batch, mesh)
    first_params = jax.device_get(state["params"])
    losses_seen = []
    for i in range(6):
        state, metrics = step(state, sharded, rng)
        if i == 0:
            compare(4, metrics["grads"], {k: v for k, v in metrics.items() if k in ref})
        losses_seen.append(float(metrics["loss"]))
    metrics.pop("grads")
    out["step_losses"] = losses_seen
    out["step_metric_keys"] = sorted(metrics)
    out["step_count"] = int(state["step"])
    out["compiles"] = int(step._cache_size())
    out["params_changed"] = rel_err(jax.device_get(state["params"])["decoder"]["out_proj"]["kernel"],
                                    first_params["decoder"]["out_proj"]["kernel"])
    print(json.dumps(out))


if __name__ == "__main__":
    sys.exit(main())
