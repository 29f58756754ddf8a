"""Objectives picked by name (jtrav/objectives.py) and their readouts.

Each objective's stage-1 loss is finite on fake batches, its gradient reaches exactly the parts it
trains, and a padded row (example or pixel) changes neither value nor gradient; VICReg and the
pairwise contrastive term match slow NumPy loops written from their definitions; every readout's
hazard image traces under jit, and a run of each objective trains, reloads (`load_model`) and is
scored by `evaluate`.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from conftest import ROOT
from jtrav import objectives, parallel
from jtrav import train_step as ts
from jtrav.fake_data import fake_batch
from jtrav.models.traversability import init_params

NAMES = ("ours", "vstrong", "sterling", "castro")


def _config(name, **over):
    from jtrav.configs import load_config

    c = load_config(str(ROOT / "experiments" / "smoke.py") + ":fake")
    c.unlock()
    objectives.configure(c, name)
    for k, v in over.items():
        node, *path = k.split(".")
        target = c[node]
        for p in path[:-1]:
            target = target[p]
        target[path[-1]] = v
    return c


def _batch(seed=0, pairs=True):
    b = fake_batch(np.random.default_rng(seed), batch_size=4)
    b["example_mask"][:] = True
    if pairs:  # examples 0 and 1 see the same intervals of one sol (STERLING's two views)
        b["sol_index"][:2] = 0
        b["seg_psd"][1] = b["seg_psd"][0]
        b["seg_mask"][1] = b["seg_mask"][0]
    return b


_COMPILED = {}


def _grads(c, batch, stage):
    """(grads, terms, model parts) of one stage's loss on `batch`; one compile per (objective, stage,
    config) for the whole module (the batches share their shapes)."""
    key = (c.to_json(), stage)
    if key not in _COMPILED:
        obj = objectives.get(c)
        graphdef, pure = init_params(c.model, feat_dim=32, psd_dim=16, seed=0)
        parts = obj.stage1_parts if stage == 1 else ("head",)
        params = {k: v for k, v in pure.items() if k in parts}
        frozen = {k: v for k, v in pure.items() if k not in parts}
        mesh = parallel.make_mesh(1)
        tx, _ = ts.make_optimizer(c.stage1, steps=10)
        state = ts.init_state_on(mesh, tx, params, frozen)
        fn = ts.make_grad_fn(graphdef, obj.stage1_loss if stage == 1 else obj.stage2_loss, mesh)
        _COMPILED[key] = (fn, state, mesh, set(pure))
    fn, state, mesh, all_parts = _COMPILED[key]
    grads, terms = fn(state, parallel.shard_batch(batch, mesh), jax.random.key(0))
    return jax.device_get(grads), {k: float(v) for k, v in terms.items()}, all_parts


def _norms(grads):
    return {k: float(np.sqrt(sum(np.sum(np.square(x)) for x in jax.tree.leaves(v)))) for k, v in grads.items()}


@pytest.mark.parametrize("name", NAMES)
def test_stage1_loss_is_finite_and_its_gradient_reaches_the_parts_it_trains(name):
    c = _config(name)
    grads, terms, all_parts = _grads(c, _batch(), 1)
    assert all(math.isfinite(v) for v in terms.values()), terms
    norms = _norms(grads)
    assert set(norms) == set(objectives.get(c).stage1_parts)
    assert all(n > 0 for n in norms.values()), norms  # every trained part is used by the loss
    if name == "sterling":
        assert terms["vpt_pairs"] >= 2 and terms["vpt"] > 0  # the two views were matched
        assert "projector" in all_parts
    if name == "vstrong":
        assert terms["random_negatives"] > 0


def test_rank_by_segment_gives_ours_the_same_loss_and_refuses_other_slips():
    batch = _batch()
    own = np.take_along_axis(batch["seg_slip"], batch["track_seg"], axis=1)
    batch["track_slip"] = own.astype(np.float32)           # each pixel labelled with its interval's slip
    _, plain, _ = _grads(_config("ours"), batch, 1)
    _, fast, _ = _grads(_config("ours", **{"stage1.rank_by_segment": True}), batch, 1)
    for k in ("loss", "rank", "mask", "mm"):
        assert fast[k] == pytest.approx(plain[k], rel=1e-5), k
    valid = np.flatnonzero(batch["track_mask"][0])
    batch["track_slip"][0, valid[0]] += 0.01               # one valid pixel off its segment's slip
    _, off, _ = _grads(_config("ours", **{"stage1.rank_by_segment": True}), batch, 1)
    assert math.isnan(off["rank"]) and math.isnan(off["loss"])


@pytest.mark.parametrize("name", NAMES)
def test_stage2_fits_the_head_alone(name):
    grads, terms, _ = _grads(_config(name), _batch(), 2)
    assert set(grads) == {"head"}
    assert all(math.isfinite(v) for v in terms.values())
    assert _norms(grads)["head"] > 0


@pytest.mark.parametrize("name", NAMES)
def test_a_padded_example_or_pixel_changes_neither_loss_nor_gradient(name):
    c = _config(name)
    base = _batch()
    base["example_mask"][-1] = False
    g0, t0, _ = _grads(c, base, 1)
    junk = {k: v.copy() for k, v in base.items()}
    rng = np.random.default_rng(9)
    junk["feats"][-1] = (100 * rng.normal(size=junk["feats"][-1].shape)).astype(junk["feats"].dtype)
    junk["track_slip"][-1] = rng.uniform(size=junk["track_slip"][-1].shape)
    junk["seg_psd"][-1] = junk["seg_psd"][0]  # would pair with example 0 if it counted
    junk["sol_index"][-1] = junk["sol_index"][0]
    pad = ~junk["track_mask"][0]
    if pad.any():  # padded pixel rows of a valid example
        junk["track_uv"][0][pad] = 3.0
        junk["track_slip"][0][pad] = 0.99
    g1, t1, _ = _grads(c, junk, 1)
    for k in t0:
        np.testing.assert_allclose(t1[k], t0[k], rtol=1e-5, atol=1e-6, err_msg=k)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), g1, g0)


def test_an_unpadded_change_does_change_the_loss():
    # the control of the padding test: the same edit on a valid example moves every objective
    for name in NAMES:
        c = _config(name)
        base = _batch()
        _, t0, _ = _grads(c, base, 1)
        moved = {k: v.copy() for k, v in base.items()}
        moved["feats"][0] = (3 * np.random.default_rng(1).normal(size=moved["feats"][0].shape)).astype(moved["feats"].dtype)
        _, t1, _ = _grads(c, moved, 1)
        assert abs(t1["loss"] - t0["loss"]) > 1e-6, name


# --------------------------------------------------------------------------------- references
def _vicreg_numpy(a, b, m, *, sim, std, cov, eps):
    a, b = np.asarray(a, np.float64)[m], np.asarray(b, np.float64)[m]
    n, d = a.shape
    inv = sum((a[i, k] - b[i, k]) ** 2 for i in range(n) for k in range(d)) / (n * d)

    def var_cov(z):
        mu = [sum(z[i, k] for i in range(n)) / n for k in range(d)]
        c = [[sum((z[i, k] - mu[k]) * (z[i, l] - mu[l]) for i in range(n)) / (n - 1) for l in range(d)]
             for k in range(d)]
        v = sum(max(0.0, 1.0 - math.sqrt(c[k][k] + eps)) for k in range(d)) / d
        off = sum(c[k][l] ** 2 for k in range(d) for l in range(d) if k != l) / d
        return v, off

    va, ca = var_cov(a)
    vb, cb = var_cov(b)
    return sim * inv + std * (va + vb) + cov * (ca + cb), (inv, va + vb, ca + cb)


def test_vicreg_matches_a_numpy_loop_and_ignores_padded_rows():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(12, 5)) * 0.3, rng.normal(size=(12, 5)) * 2.0
    m = np.ones(12, bool)
    m[[3, 10]] = False
    a[3], b[10] = np.nan, 1e6  # padded rows hold garbage
    hp = dict(sim=25.0, std=25.0, cov=1.0, eps=1e-4)
    ref, (inv, var, cv) = _vicreg_numpy(a, b, m, **hp)
    got = objectives.vicreg_terms(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32), jnp.asarray(m), eps=1e-4)
    np.testing.assert_allclose([float(x) for x in got], [inv, var, cv], rtol=1e-4)
    total = objectives.vicreg(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32), jnp.asarray(m), **hp)
    np.testing.assert_allclose(float(total), ref, rtol=1e-4)
    assert var > 0 and cv > 0  # a (std 0.3) is below the floor of 1: the variance term is live
    g = jax.grad(lambda x: objectives.vicreg(x, jnp.asarray(b, jnp.float32), jnp.asarray(m), **hp))(
        jnp.asarray(a, jnp.float32))
    assert np.all(np.isfinite(np.asarray(g))) and not np.any(np.asarray(g)[3])


def test_pair_nce_matches_a_numpy_loop():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(7, 4))
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    n = rng.normal(size=(5, 4))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    fm, nm = np.array([1, 1, 1, 0, 1, 1, 1], bool), np.array([1, 0, 1, 1, 1], bool)
    t = 0.2
    terms = []
    for i in np.nonzero(fm)[0]:
        neg = sum(math.exp(f[i] @ n[m] / t) for m in np.nonzero(nm)[0])
        for j in np.nonzero(fm)[0]:
            if i != j:
                pos = math.exp(f[i] @ f[j] / t)
                terms.append(-math.log(pos / (pos + neg)))
    got = objectives.pair_nce(jnp.asarray(f, jnp.float32), jnp.asarray(n, jnp.float32), temperature=t,
                              f_mask_P=jnp.asarray(fm), n_mask_M=jnp.asarray(nm))
    np.testing.assert_allclose(float(got), np.mean(terms), rtol=1e-5)
    none = objectives.pair_nce(jnp.asarray(f, jnp.float32), jnp.asarray(n, jnp.float32), temperature=t,
                               f_mask_P=jnp.asarray(fm), n_mask_M=jnp.zeros(5, bool))
    assert float(none) == 0.0


def test_same_interval_partner_needs_same_sol_other_image_and_an_informative_spectrum():
    psd = np.array([[1, 2, 3], [1, 2, 3], [1, 2, 3], [4, 4, 4], [4, 4, 4], [5, 6, 7]], np.float32)
    sol = np.array([0, 0, 1, 0, 0, 0])
    ex = np.array([0, 1, 2, 0, 1, 0])
    partner, has = objectives.same_interval_partner(jnp.asarray(sol), jnp.asarray(ex), jnp.asarray(psd),
                                                    jnp.ones(6, bool))
    assert list(np.asarray(has)) == [True, True, False, False, False, False]
    assert list(np.asarray(partner)[:2]) == [1, 0]


# --------------------------------------------------------------------------------- readouts
@pytest.mark.parametrize("name", NAMES)
def test_hazard_image_is_the_objectives_readout_and_traces_under_jit(name):
    c = _config(name)
    graphdef, pure = init_params(c.model, feat_dim=32, psd_dim=16, seed=0)
    feats = jnp.asarray(np.random.default_rng(0).normal(size=(2, 6, 8, 32)), jnp.float32)
    haz, q = jax.jit(lambda p, f: nnx.merge(graphdef, p).hazard_image(f, (12, 16)))(pure, feats)
    assert haz.shape == (2, 12, 16) and q.shape == (2, 12, 16, 3)
    from jtrav.losses import traversability

    # evaluation scores traversability(q): for every readout that is its hazard
    np.testing.assert_allclose(np.asarray(traversability(q)), np.asarray(haz), atol=1e-6)
    model = nnx.merge(graphdef, pure)
    assert model.readout == objectives.OBJECTIVES[name].readout
    if name == "castro":
        assert np.all((np.asarray(haz) > 0) & (np.asarray(haz) < 1))
    if name == "vstrong":  # at p = 0 every pixel scores 1; at p = f a pixel of feature f scores 0
        np.testing.assert_allclose(np.asarray(haz), 1.0, atol=1e-6)
        f = np.zeros(64, np.float32)
        f[3] = 1.0
        pure["head"]["prototype"] = jnp.asarray(2 * f)
        h = nnx.merge(graphdef, pure).readout_at(jnp.asarray(f)[None])[0]
        np.testing.assert_allclose(np.asarray(h), 0.0, atol=1e-6)


def test_unknown_objective_and_mismatched_readout_are_one_clear_error():
    c = _config("ours")
    c.objective = "nope"
    with pytest.raises(ValueError, match="config.objective: unknown objective 'nope'"):
        objectives.get(c)
    c = _config("castro")
    c.model.readout = "quantile"
    with pytest.raises(ValueError, match="config.model.readout"):
        objectives.get(c)


@pytest.mark.parametrize("name", ("vstrong", "sterling", "castro"))
def test_each_objective_trains_reloads_and_is_evaluated(name, tmp_path):
    from jtrav.evaluate import evaluate
    from jtrav.train import load_model, train

    c = _config(name)
    c.stage1.steps, c.stage1.warmup_steps, c.stage2.steps, c.stage2.warmup_steps = 4, 1, 3, 1
    c.log_every, c.ckpt_every = 2, 2
    c.eval.n_boot = 50
    c.lock()
    run = train(c, tmp_path / name, progress=False)
    assert run["objective"] == name and run["readout"] == objectives.OBJECTIVES[name].readout
    model, run2, config = load_model(tmp_path / name)
    assert model.readout == objectives.OBJECTIVES[name].readout and config.objective == name
    m = evaluate(tmp_path / name, "fake", progress=False, figures=False, print_table=False)
    assert 0.0 <= m["auroc"] <= 1.0


@pytest.mark.parametrize("name", NAMES)
def test_stage1_checkpoint_of_every_objective_restores_leaf_for_leaf(name, tmp_path):
    """A stage-1 checkpoint (the parts the objective trains, the rest frozen) restores through
    `checkpoints.restore_params` into the tree that was saved, every leaf equal: the trained parts
    per stage come from the objective, not from a copy that holds for `ours` alone."""
    from jtrav import checkpoints

    c = _config(name)
    graphdef, pure = init_params(c.model, feat_dim=32, psd_dim=16, seed=0)
    parts = objectives.get(c).stage1_parts
    rng = np.random.default_rng(1)
    saved = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape), x.dtype), pure)
    tx, _ = ts.make_optimizer(c.stage1, steps=int(c.stage1.steps))
    state = ts.init_state(tx, {k: v for k, v in saved.items() if k in parts},
                          {k: v for k, v in saved.items() if k not in parts})
    mngr = checkpoints.writing_manager(tmp_path / "checkpoints" / "stage1", c)
    checkpoints.save(mngr, 3, state=state, data={"epoch": 0}, config={"objective": name}, force=True)
    mngr.wait_until_finished()
    mngr.close()
    got, step = checkpoints.restore_params(tmp_path, "stage1", template=pure, config=c)
    assert step == 3 and set(got) == set(saved)
    want = jax.tree_util.tree_flatten_with_path(saved)[0]
    assert len(jax.tree.leaves(got)) == len(want)
    for (path, a), b in zip(want, jax.tree.leaves(got)):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a), err_msg=jax.tree_util.keystr(path))
