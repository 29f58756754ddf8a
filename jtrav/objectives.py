"""Training objectives, picked by the config's name: `config.objective` (absent: "ours").

An objective is what stage 1 minimises and how its readout (the model's `head`) is fitted in
stage 2 on the calib sols with the decoder frozen. The `Objective` record in `OBJECTIVES` is the
one owner of what an objective is: its readout, the parts each stage trains (what a checkpoint
holds as trainable: `checkpoints.restore_params` asks it), its hyper-parameters' config block
and published defaults, whether it has quantiles. `get(config)` gives the record with its
stage-1 loss bound; `train` runs its two losses through the same sharded step, so a new
baseline is one function and one record here and one experiment config. `configure(c, name)`
sets the fields an objective needs on a config (its name, the readout the model must build,
its hyper-parameter block). docs/baselines.md says what each baseline adapts and where its
numbers come from.

| name | stage 1 (train sols) | readout (`head`, stage 2 on calib) | hazard |
| --- | --- | --- | --- |
| ours | (1-w_mask) L_rank + w_mask L_mask + lambda_MM L_MM | quantile head, pinball | max(q90-q10, q50) |
| vstrong | trajectory + mask contrastive, non-driven negatives | prototype of driven features | 1 - cos to it |
| sterling | VICReg(visual, proprio) + VICReg(view 1, view 2) | quantile head, pinball | max(q90-q10, q50) |
| castro | MSE of a sigmoid slip regressor | the regressor, MSE | the regressed slip |

The ablations are configs of `ours`: lambda_MM = 0 (`stage1.lambda_mm=0`) and no Rank-N-Contrast
(`stage1.w_rank=0`: L = 0.05 L_mask + L_MM).

Every loss runs per device on its shard (jtrav/parallel.py): per-example terms are global means
(`parallel.global_mean`), terms that couple examples gather them first (`parallel.gather`), so one,
two or four devices compute the same loss. Padded rows (masks false) change neither value nor
gradient.
"""

import dataclasses
import functools
from collections.abc import Callable
from typing import ClassVar

import jax
import jax.numpy as jnp
from jax import lax

from jtrav import losses
from jtrav.errors import ConfigError
from jtrav.models.decoder import l2_normalize, sample_features
from jtrav.parallel import example_index, gather, global_mean

DEFAULT = "ours"


@dataclasses.dataclass(frozen=True)
class Objective:
    """One objective, the one owner of what it is (`OBJECTIVES` holds one per name).

    readout: the model's head kind ('quantile' | 'prototype' | 'slip'); stage1_parts: the model
    parts stage 1 trains (stage 2 trains `STAGE2_PARTS`, the head, alone; `parts(stage)` gives
    either, which is the tree a checkpoint of that stage holds as trainable); stage1_fn(model,
    batch, keys_B, **hyper) and stage2_loss(model, batch, keys_B) -> terms with 'loss'; block: the
    config block its hyper-parameters `keys` (plus `optional` ones, with the value used when
    absent, and every key of `defaults`) are read from; defaults: the published hyper-parameters
    `configure` writes there; model: the model fields it needs, with the value `configure` sets.
    `get(config)` gives the record with `stage1_loss` bound to the config's hyper-parameters."""
    STAGE2_PARTS: ClassVar[tuple] = ("head",)

    name: str
    readout: str
    stage1_parts: tuple
    stage1_fn: Callable
    stage2_loss: Callable
    block: str | None = None
    keys: tuple = ()
    optional: dict = dataclasses.field(default_factory=dict)
    defaults: dict = dataclasses.field(default_factory=dict)
    model: dict = dataclasses.field(default_factory=dict)
    stage1_loss: Callable | None = None

    @property
    def has_quantiles(self) -> bool:
        """Whether the readout predicts (q10, q50, q90) (the single-valued ones give (h, h, h))."""
        return self.readout == "quantile"

    def parts(self, stage: str) -> tuple:
        """The model parts `stage` ('stage1' | 'stage2') trains; every other part is frozen."""
        if stage not in ("stage1", "stage2"):
            raise ValueError(f"stage: expected 'stage1' or 'stage2', got {stage!r}")
        return self.stage1_parts if stage == "stage1" else self.STAGE2_PARTS

    def hyper(self, config) -> dict:
        """The stage-1 loss's keyword arguments, read from the config's block."""
        if self.block is None:
            return {}
        block = config[self.block]
        out = {k: block[k] for k in (*self.keys, *self.defaults)}
        out.update({k: block.get(k, v) for k, v in self.optional.items()})
        return out


# --------------------------------------------------------------------------------- helpers
def _neg_big(dtype=jnp.float32):
    # finite stand-in for -inf: exp() of it is 0 and logsumexp keeps finite gradients
    return jnp.asarray(jnp.finfo(dtype).min / 8, dtype)


def _valid(batch, kind):
    return batch[f"{kind}_mask"] & batch["example_mask"][:, None]


# --------------------------------------------------------------------------------- ours
def ours_loss(model, batch, keys_B, *, temperature, mm_logit_scale, w_mask, lambda_mm, w_rank=None,
              rank_by_segment=False):
    """L_train = w_rank L_rank + w_mask L_mask + lambda_MM L_MM on one device's shard.

    w_rank None: 1 - w_mask (the paper's L_pix = (1 - w) L_rank + w L_mask); 0 drops the ranking
    (the no-Rank-N-Contrast ablation). `temperature` divides the rank and mask logits
    (f_i . f_j / t); `mm_logit_scale` multiplies the multimodal ones (gamma f_i . z_s).
    rank_by_segment: L_rank by `losses.rank_loss_segments` (the same loss to float32 rounding,
    5-8x faster, for track pixels labelled with their interval's slip); an example whose track
    slips are not its segments' gets a NaN L_rank, which stops training naming the term."""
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
    if rank_by_segment:
        seg_B, slip_BxS = batch["track_seg"], batch["seg_slip"]

        def rank(f, s, n, fm, nm, seg, slip_S):
            own = jnp.take(slip_S, jnp.clip(seg, 0, slip_S.shape[0] - 1))
            loss = losses.rank_loss_segments(f, seg, slip_S, n, temperature=temperature, f_mask_P=fm, n_mask_M=nm)
            return jnp.where(jnp.any(fm & ((seg < 0) | (s != own))), jnp.nan, loss)
    mask = lambda e, n, em, nm: losses.mask_loss(e, n, temperature=temperature, f_mask_P=em,
                                                 n_mask_M=nm)
    skip_rank = w_rank is not None and float(w_rank) == 0.0  # the ablation: the O(P^2) term is not run
    if not skip_rank:
        extra = (seg_B, slip_BxS) if rank_by_segment else ()
        rank_B = jax.vmap(rank)(f_BxPxC, batch["track_slip"], n_BxMxC, t_BxP, n_BxM, *extra)
    mask_B = jax.vmap(mask)(e_BxQxC, n_BxMxC, e_BxQ, n_BxM)
    mask_ok_B = jnp.sum(e_BxQ, axis=1) >= 1
    if skip_rank:
        l_rank = jnp.zeros((), jnp.float32)
    else:
        rank_ok_B = jnp.sum(t_BxP, axis=1) >= 2
        l_rank = global_mean(jnp.sum(jnp.where(rank_ok_B, rank_B, 0.0)), jnp.sum(rank_ok_B))
    l_mask = global_mean(jnp.sum(jnp.where(mask_ok_B, mask_B, 0.0)), jnp.sum(mask_ok_B))
    l_pix = (1.0 - w_mask if w_rank is None else w_rank) * l_rank + w_mask * l_mask

    z_BxSxC = model.proprio(batch["seg_psd"])
    f_all, t_all, seg_all = gather(f_BxPxC), gather(t_BxP), gather(batch["track_seg"])
    z_all, zm_all = gather(z_BxSxC), gather(batch["seg_mask"] & ex_B[:, None])
    n_ex, n_pix, n_seg, c = f_all.shape[0], f_all.shape[1], z_all.shape[1], f_all.shape[2]
    seg_global = jnp.arange(n_ex, dtype=jnp.int32)[:, None] * n_seg + seg_all
    mm, v2p, p2v = losses.multimodal_loss(
        f_all.reshape(n_ex * n_pix, c), seg_global.reshape(-1), z_all.reshape(n_ex * n_seg, c),
        gamma=mm_logit_scale, f_mask_N=t_all.reshape(-1), z_mask_S=zm_all.reshape(-1))
    return {"loss": l_pix + lambda_mm * mm, "pix": l_pix, "rank": l_rank, "mask": l_mask,
            "mm": mm, "v2p": v2p, "p2v": p2v}


def quantile_fit(model, batch, keys_B, *, quantiles=(0.1, 0.5, 0.9)):
    """Pinball loss of the quantile head on track pixels' slip; the decoder is frozen."""
    del keys_B  # the frozen decoder runs deterministically
    fmap = lax.stop_gradient(model.decoder(batch["feats"]))
    q_BxPx3 = model.head(sample_features(fmap, batch["track_uv"], batch["image_hw"]))
    v_N = (batch["track_mask"] & batch["example_mask"][:, None]).reshape(-1)
    q_Nx3, y_N = q_BxPx3.reshape(-1, 3), batch["track_slip"].reshape(-1)
    n = jnp.sum(v_N)
    pin = losses.pinball_loss(q_Nx3, y_N, quantiles=quantiles, mask_N=v_N)
    inside_N = (y_N >= q_Nx3[:, 0]) & (y_N <= q_Nx3[:, 2]) & v_N
    return {"loss": global_mean(pin * n, n), "coverage": global_mean(jnp.sum(inside_N), n),
            "q50": global_mean(jnp.sum(jnp.where(v_N, q_Nx3[:, 1], 0.0)), n)}


# --------------------------------------------------------------------------------- V-STRONG
def pair_nce(f_PxD, n_MxD, *, temperature, f_mask_P, n_mask_M):
    """Mean over valid ordered pairs i != j of -log(e^{l_ij} / (e^{l_ij} + sum_m e^{l_im})).

    l = f . f' / temperature; every other valid row is a positive of each anchor, the valid rows
    of n its negatives. Fewer than 2 valid rows, or no valid negative: 0."""
    f_PxD = jnp.where(f_mask_P[:, None], f_PxD.astype(jnp.float32), 0.0)
    n_MxD = jnp.where(n_mask_M[:, None], n_MxD.astype(jnp.float32), 0.0)
    l_PxP = f_PxD @ f_PxD.T / temperature
    ln_PxM = jnp.where(n_mask_M[None, :], f_PxD @ n_MxD.T / temperature, _neg_big())
    lse_P = jax.nn.logsumexp(ln_PxM, axis=1)
    pair_PxP = f_mask_P[:, None] & f_mask_P[None, :] & ~jnp.eye(f_PxD.shape[0], dtype=bool)
    term_PxP = jax.nn.softplus(lse_P[:, None] - l_PxP)  # = -l_ij + log(e^l_ij + sum_m e^l_im)
    any_neg = jnp.any(n_mask_M)
    total = jnp.sum(jnp.where(pair_PxP & any_neg, term_PxP, 0.0))
    return total / jnp.maximum(jnp.sum(pair_PxP), 1)


def random_non_driven(keys_B, image_hw_Bx2, driven_uv_BxKx2, driven_mask_BxK, *, n, min_px):
    """n uniform pixels per image (seeded by its key) and whether each lies farther than min_px
    from every driven (track or mask) pixel: (uv_Bxnx2, valid_Bxn)."""
    def one(key, hw, duv_Kx2, dm_K):
        u_nx2 = jax.random.uniform(jax.random.fold_in(key, 0x5eed), (n, 2))
        uv_nx2 = u_nx2 * (hw[::-1].astype(jnp.float32) - 1.0)  # (sample, line) = (x, y)
        d2_nxK = jnp.sum((uv_nx2[:, None, :] - duv_Kx2[None, :, :]) ** 2, axis=-1)
        d2_n = jnp.min(jnp.where(dm_K[None, :], d2_nxK, jnp.inf), axis=1)
        return uv_nx2, d2_n > min_px ** 2
    return jax.vmap(one)(keys_B, image_hw_Bx2, driven_uv_BxKx2, driven_mask_BxK)


def vstrong_loss(model, batch, keys_B, *, temperature, w_traj, w_mask, n_random, min_px):
    """V-STRONG's two contrastive terms on one shard: trajectory (track pixels are each other's
    positives) and mask (the mask-expanded pixels are), with non-driven pixels (the rock
    negatives and n_random random pixels away from the driven ones) as negatives."""
    hw = batch["image_hw"]
    fmap = model.decoder(batch["feats"], keys_B=keys_B)
    t_BxP, e_BxQ, n_BxM = _valid(batch, "track"), _valid(batch, "mask"), _valid(batch, "neg")
    driven_uv = jnp.concatenate([batch["track_uv"], batch["mask_uv"]], axis=1)
    driven_m = jnp.concatenate([t_BxP, e_BxQ], axis=1)
    r_uv, r_BxR = random_non_driven(keys_B, hw, driven_uv, driven_m, n=int(n_random),
                                   min_px=float(min_px))
    r_BxR = r_BxR & batch["example_mask"][:, None]
    f_BxPxC = sample_features(fmap, batch["track_uv"], hw)
    e_BxQxC = sample_features(fmap, batch["mask_uv"], hw)
    neg_BxKxC = sample_features(fmap, jnp.concatenate([batch["neg_uv"], r_uv], axis=1), hw)
    neg_BxK = jnp.concatenate([n_BxM, r_BxR], axis=1)
    nce = functools.partial(pair_nce, temperature=temperature)
    traj_B = jax.vmap(lambda f, n, fm, nm: nce(f, n, f_mask_P=fm, n_mask_M=nm))(f_BxPxC, neg_BxKxC, t_BxP, neg_BxK)
    mask_B = jax.vmap(lambda f, n, fm, nm: nce(f, n, f_mask_P=fm, n_mask_M=nm))(e_BxQxC, neg_BxKxC, e_BxQ, neg_BxK)
    has_neg_B = jnp.any(neg_BxK, axis=1)
    traj_ok = (jnp.sum(t_BxP, axis=1) >= 2) & has_neg_B
    mask_ok = (jnp.sum(e_BxQ, axis=1) >= 2) & has_neg_B
    l_traj = global_mean(jnp.sum(jnp.where(traj_ok, traj_B, 0.0)), jnp.sum(traj_ok))
    l_mask = global_mean(jnp.sum(jnp.where(mask_ok, mask_B, 0.0)), jnp.sum(mask_ok))
    n_rand = global_mean(jnp.sum(r_BxR).astype(jnp.float32), jnp.sum(batch["example_mask"]))
    return {"loss": w_traj * l_traj + w_mask * l_mask, "traj": l_traj, "mask": l_mask,
            "random_negatives": n_rand}


def prototype_fit(model, batch, keys_B):
    """Mean squared distance of the frozen decoder's track-pixel features to the prototype: its
    minimiser is their mean, so the optimiser estimates the driven-feature prototype."""
    del keys_B
    fmap = lax.stop_gradient(model.decoder(batch["feats"]))
    f_BxPxC = sample_features(fmap, batch["track_uv"], batch["image_hw"])
    v_BxP = _valid(batch, "track")
    d2_BxP = jnp.sum((f_BxPxC - model.head.prototype[...]) ** 2, axis=-1)
    n = jnp.sum(v_BxP)
    h_BxP = model.head(f_BxPxC)
    return {"loss": global_mean(jnp.sum(jnp.where(v_BxP, d2_BxP, 0.0)), n),
            "hazard_driven": global_mean(jnp.sum(jnp.where(v_BxP, h_BxP, 0.0)), n)}


# --------------------------------------------------------------------------------- STERLING
def vicreg_terms(a_NxD, b_NxD, mask_N, *, eps=1e-4):
    """VICReg's (invariance, variance, covariance) over the valid rows of two embeddings.

    invariance: mean squared difference per element; variance: sum over a and b of the mean over
    dimensions of relu(1 - sqrt(var_d + eps)) (unbiased variance, std floor 1); covariance: sum
    over a and b of the squared off-diagonal covariances divided by D (Bardes et al. 2022)."""
    m_N = mask_N.astype(jnp.float32)
    n = jnp.sum(m_N)
    d = a_NxD.shape[-1]
    a_NxD = jnp.where(mask_N[:, None], a_NxD.astype(jnp.float32), 0.0)
    b_NxD = jnp.where(mask_N[:, None], b_NxD.astype(jnp.float32), 0.0)
    inv = jnp.sum((a_NxD - b_NxD) ** 2) / jnp.maximum(n * d, 1.0)

    def var_cov(z_NxD):
        zc_NxD = (z_NxD - jnp.sum(z_NxD, axis=0) / jnp.maximum(n, 1.0)) * m_N[:, None]
        cov_DxD = zc_NxD.T @ zc_NxD / jnp.maximum(n - 1.0, 1.0)
        var_D = jnp.diagonal(cov_DxD)
        std_term = jnp.mean(jax.nn.relu(1.0 - jnp.sqrt(var_D + eps)))
        off = jnp.sum(cov_DxD ** 2) - jnp.sum(var_D ** 2)
        return std_term, off / d

    va, ca = var_cov(a_NxD)
    vb, cb = var_cov(b_NxD)
    return inv, va + vb, ca + cb


def vicreg(a_NxD, b_NxD, mask_N, *, sim, std, cov, eps=1e-4):
    inv, var, covar = vicreg_terms(a_NxD, b_NxD, mask_N, eps=eps)
    return sim * inv + std * var + cov * covar


def interval_views(f_BxPxC, seg_BxP, valid_BxP, num_seg):
    """Mean feature of each (example, segment)'s track pixels, L2-normalised, and whether it has
    any: the image's view of that interval's terrain. (B x S x C, B x S)."""
    one_BxPxS = (seg_BxP[..., None] == jnp.arange(num_seg)) & valid_BxP[..., None]
    w_BxPxS = one_BxPxS.astype(jnp.float32)
    cnt_BxS = jnp.sum(w_BxPxS, axis=1)
    f_BxPxC = jnp.where(valid_BxP[..., None], f_BxPxC.astype(jnp.float32), 0.0)
    v_BxSxC = jnp.einsum("bps,bpc->bsc", w_BxPxS, f_BxPxC) / jnp.maximum(cnt_BxS, 1.0)[..., None]
    return l2_normalize(v_BxSxC), cnt_BxS > 0


def same_interval_partner(sol_N, ex_N, psd_NxF, valid_N):
    """For each row (an interval seen in one image), a row of another image of the same sol with
    the identical spectrum (the same interval seen from elsewhere), and whether one exists.
    Constant spectra (intervals too short for one) never match."""
    informative_N = jnp.any(psd_NxF != psd_NxF[:, :1], axis=1) & valid_N
    same_NxN = ((sol_N[:, None] == sol_N[None, :]) & (ex_N[:, None] != ex_N[None, :])
                & informative_N[:, None] & informative_N[None, :]
                & jnp.all(psd_NxF[:, None, :] == psd_NxF[None, :, :], axis=-1))
    return jnp.argmax(same_NxN, axis=1), jnp.any(same_NxN, axis=1)


def sterling_loss(model, batch, keys_B, *, sim, std, cov, eps, w_vpt):
    """STERLING on the gathered batch: w_vpt VICReg(view, other view of the same interval)
    + (1 - w_vpt) VICReg(view, proprio), both through the shared projector.

    A view is the mean decoder feature of an interval's track pixels in one image (normalised);
    the proprio side is the interval's PSD embedding. The viewpoint pairs are the batch's images
    of one sol that share an interval; with fewer than 2 such rows the term is 0 (logged as
    `vpt_pairs`)."""
    ex_B, hw = batch["example_mask"], batch["image_hw"]
    fmap = model.decoder(batch["feats"], keys_B=keys_B)
    f_BxPxC = sample_features(fmap, batch["track_uv"], hw)
    t_BxP = _valid(batch, "track")
    n_seg = batch["seg_psd"].shape[1]
    v_BxSxC, has_BxS = interval_views(f_BxPxC, batch["track_seg"], t_BxP, n_seg)
    z_BxSxC = model.proprio(batch["seg_psd"])
    ok_BxS = has_BxS & batch["seg_mask"] & ex_B[:, None]
    ex_id_B = example_index(ex_B.shape[0])
    v, z, ok = gather(v_BxSxC), gather(z_BxSxC), gather(ok_BxS)
    psd, sol, ex_id = gather(batch["seg_psd"]), gather(batch["sol_index"]), gather(ex_id_B)
    n_all, c = v.shape[0] * n_seg, v.shape[-1]
    v_N, z_N, ok_N = v.reshape(n_all, c), z.reshape(n_all, c), ok.reshape(n_all)
    sol_N, ex_N = jnp.repeat(sol, n_seg), jnp.repeat(ex_id, n_seg)
    zv_N, zi_N = model.projector(v_N), model.projector(z_N)
    hp = dict(sim=sim, std=std, cov=cov, eps=eps)
    l_vi = vicreg(zv_N, zi_N, ok_N, **hp)
    partner_N, paired_N = same_interval_partner(sol_N, ex_N, psd.reshape(n_all, -1), ok_N)
    n_pairs = jnp.sum(paired_N)
    l_vpt = jnp.where(n_pairs >= 2, vicreg(zv_N, zv_N[partner_N], paired_N, **hp), 0.0)
    return {"loss": w_vpt * l_vpt + (1.0 - w_vpt) * l_vi, "vi": l_vi, "vpt": l_vpt,
            "vpt_pairs": n_pairs.astype(jnp.float32), "views": jnp.sum(ok_N).astype(jnp.float32)}


# --------------------------------------------------------------------------------- Castro et al.
def _slip_mse(model, fmap, batch):
    pred_BxP = model.head(sample_features(fmap, batch["track_uv"], batch["image_hw"]))
    v_BxP = _valid(batch, "track")
    se = jnp.where(v_BxP, (pred_BxP - batch["track_slip"]) ** 2, 0.0)
    return {"loss": global_mean(jnp.sum(se), jnp.sum(v_BxP)),
            "pred_mean": global_mean(jnp.sum(jnp.where(v_BxP, pred_BxP, 0.0)), jnp.sum(v_BxP))}


def castro_loss(model, batch, keys_B):
    """MSE between the sigmoid slip regressor's output at each track pixel and its slip."""
    return _slip_mse(model, model.decoder(batch["feats"], keys_B=keys_B), batch)


def slip_fit(model, batch, keys_B):
    """The same MSE with the decoder frozen (the regressor refitted on the calib sols)."""
    del keys_B
    return _slip_mse(model, lax.stop_gradient(model.decoder(batch["feats"])), batch)


# --------------------------------------------------------------------------------- registry
def _record(name, readout, stage1_parts, stage1_fn, stage2_loss, *, block=None, keys=(), optional=None,
            defaults=None, model=None):
    return Objective(name, readout, tuple(stage1_parts), stage1_fn, stage2_loss, block=block, keys=tuple(keys),
                     optional=dict(optional or {}), defaults=dict(defaults or {}), model=dict(model or {}))


# The one owner of what each objective is: its readout, the parts each stage trains, where its
# hyper-parameters live in the config and each baseline's published defaults (docs/baselines.md
# gives the sources); ours takes its hyper-parameters from the experiment's `stage1` block.
OBJECTIVES = {o.name: o for o in (
    _record("ours", "quantile", ("decoder", "proprio"), ours_loss, quantile_fit, block="stage1",
            keys=("temperature", "mm_logit_scale", "w_mask", "lambda_mm"),
            optional={"w_rank": None, "rank_by_segment": False}),
    _record("vstrong", "prototype", ("decoder",), vstrong_loss, prototype_fit, block="vstrong",
            defaults=dict(temperature=0.1, w_traj=1.0, w_mask=1.0, n_random=64, min_px=8.0)),
    _record("sterling", "quantile", ("decoder", "proprio", "projector"), sterling_loss, quantile_fit,
            block="sterling", defaults=dict(sim=25.0, std=25.0, cov=1.0, eps=1e-4, w_vpt=0.5),
            model={"projector_hidden": 64}),
    _record("castro", "slip", ("decoder", "head"), castro_loss, slip_fit),
)}
MODEL_FIELDS = {"projector_hidden": 0}  # model fields an objective may need; the rest build without them


def name_of(config) -> str:
    return str(config.get("objective", DEFAULT))


def lookup(name) -> Objective:
    """The record of objective `name` (ConfigError naming the known ones for any other)."""
    if name not in OBJECTIVES:
        raise ConfigError(f"config.objective: unknown objective {name!r} (known: {', '.join(OBJECTIVES)})")
    return OBJECTIVES[name]


def of(config) -> Objective:
    """The record of the objective a config (or a run's saved config) names; nothing is checked
    but the name, so older runs' configs restore as they were written."""
    return lookup(name_of(config))


def get(config) -> Objective:
    """The objective `config.objective` names with its stage-1 loss bound to the config's
    hyper-parameters; one clear error (ConfigError) for an unknown name, a model whose readout is
    not the objective's or a model field the objective needs left unset."""
    obj = of(config)
    readout = str(config.model.get("readout", "quantile"))
    if readout != obj.readout:
        raise ConfigError(f"config.model.readout: objective {obj.name!r} reads out by {obj.readout!r}, "
                          f"the model builds {readout!r} (use objectives.configure)")
    for key in obj.model:
        if not int(config.model.get(key, 0)):
            raise ConfigError(f"config.model.{key}: objective {obj.name!r} needs it (> 0)")
    return dataclasses.replace(obj, stage1_loss=functools.partial(obj.stage1_fn, **obj.hyper(config)))


def configure(c, name, **hyper):
    """Set objective `name` on an (unlocked) config: c.objective, c.model.readout and the model
    fields it needs, and its hyper-parameters (its defaults, then `hyper`) in its config block."""
    obj = lookup(name)
    c.objective = name
    c.model.readout = obj.readout
    h = {**obj.defaults, **hyper}
    for key, default in {**MODEL_FIELDS, **obj.model}.items():
        c.model[key] = int(h.pop(key, default))
    if h and obj.block is None:
        raise ConfigError(f"objective {name!r} has no hyper-parameters (got {', '.join(sorted(h))})")
    if obj.block == "stage1":  # ours: the experiment's stage1 block, overridden key by key
        for k, v in h.items():
            c.stage1[k] = v
    elif obj.block is not None:
        c[obj.block] = h
    return c
