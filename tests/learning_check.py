"""Run by tests/test_train.py in a subprocess: does the model learn slip where slip is learnable?

A tiny model is trained with the project's two stages (stage1_loss, then stage2_loss with the
decoder frozen, through the real train step) on fake batches whose slip is a function of the
features at the pixel (jtrav/fake_data.py), then held-out fake batches (seeds never trained on)
are scored: AUROC of the hazard score traversability(q), and of q50, against the project's unsafe
rule (slip >= the 90th percentile of the training batches' track slip). The control trains the
same way on batches whose slips are permuted across pixels, and is scored on the same held-out
batches with their true slips. Prints one JSON line.
"""

import functools
import json
import sys

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx
from sklearn.metrics import roc_auc_score

from jtrav import objectives, parallel
from jtrav import train_step as ts
from jtrav.fake_data import fake_batch
from jtrav.losses import traversability
from jtrav.models.traversability import init_params

STEPS1, STEPS2, BATCH, HELD_OUT = 120, 60, 8, 4
SEEDS = {"train": 0, "calib": 1, "held_out": 2}


def optimizer(steps):
    ocfg = ml_collections.ConfigDict(dict(lr=1e-2, warmup_steps=2, final_lr_frac=0.1, grad_clip=1.0,
                                          b1=0.9, b2=0.999, weight_decay=0.0))
    return ts.make_optimizer(ocfg, steps=steps)


def batches(split, n, *, shuffle_slip=False):
    return [fake_batch(np.random.default_rng([SEEDS[split], i]), batch_size=BATCH, shuffle_slip=shuffle_slip)
            for i in range(n)]


def valid(b):
    return b["track_mask"] & b["example_mask"][:, None]


def main():
    mcfg = ml_collections.ConfigDict(dict(width=32, depth=1, heads=2, mlp_ratio=2, out_dim=16, ref_grid=(6, 8),
                                          dropout=0.0, dtype="float32", proprio_hidden=16, head_hidden=32))
    graphdef, pure = init_params(mcfg, feat_dim=32, psd_dim=16, seed=0)
    mesh = parallel.make_mesh(1)
    tx1, sched1 = optimizer(STEPS1)
    tx2, sched2 = optimizer(STEPS2)
    loss1 = functools.partial(objectives.ours_loss, temperature=0.1, mm_logit_scale=10.0, w_mask=0.05, lambda_mm=1.0)
    step1 = ts.make_train_step(graphdef, loss1, tx1, sched1, mesh)  # compiled once, used by both runs
    step2 = ts.make_train_step(graphdef, objectives.quantile_fit, tx2, sched2, mesh)
    rng = jax.random.key(0)
    held_out = batches("held_out", HELD_OUT)
    slip_held = np.concatenate([b["track_slip"][valid(b)] for b in held_out])

    def fit_and_score(shuffle_slip):
        train = batches("train", STEPS1, shuffle_slip=shuffle_slip)
        state = ts.init_state_on(mesh, tx1, {k: pure[k] for k in ("decoder", "proprio")}, {"head": pure["head"]})
        for b in train:
            state, m1 = step1(state, parallel.shard_batch(b, mesh), rng)
        s1 = jax.device_get(state)
        state = ts.init_state_on(mesh, tx2, {"head": pure["head"]}, s1["params"])
        for b in batches("calib", STEPS2, shuffle_slip=shuffle_slip):
            state, m2 = step2(state, parallel.shard_batch(b, mesh), rng)
        s2 = jax.device_get(state)
        model = nnx.merge(graphdef, {**s2["frozen"], **s2["params"]})
        q = np.concatenate([np.asarray(model.quantiles_at(jnp.asarray(b["feats"]), jnp.asarray(b["track_uv"]),
                                                          jnp.asarray(b["image_hw"])))[valid(b)] for b in held_out])
        cut = float(np.quantile(np.concatenate([b["track_slip"][valid(b)] for b in train]), 0.9))
        unsafe = slip_held >= cut
        return {"auroc": float(roc_auc_score(unsafe, np.asarray(traversability(q)))),
                "auroc_q50": float(roc_auc_score(unsafe, q[:, 1])), "unsafe_cut": cut,
                "n_pixels": int(unsafe.size), "n_unsafe": int(unsafe.sum()),
                "stage1_loss": float(m1["loss"]), "pinball": float(m2["loss"])}

    print(json.dumps({"learnable": fit_and_score(False), "permuted": fit_and_score(True)}))


if __name__ == "__main__":
    sys.exit(main())
