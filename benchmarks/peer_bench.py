"""jtrav's jitted train step against the same model and losses written in PyTorch, in one run.

    pip install torch==2.13.0       # optional, for this benchmark only (CPU wheel; never a test
                                    # or runtime need of jtrav)
    python benchmarks/peer_bench.py [--shapes default paper] [--steps 5] [--repeat 3] [--no-compile] [--by-segment]

What a user who does not pick jtrav would train: the same decoder (in-projection, learned
positions interpolated from the reference grid, pre-LN blocks with the same width, depth, heads
and MLP ratio, out-projection, L2 normalisation), the same proprioception encoder, and the same
losses: stage 1's (1 - w_mask) L_rank + w_mask L_mask + lambda_MM L_MM (jtrav/objectives.py
`ours_loss`, jtrav/losses.py), and stage 2's pinball loss of the quantile head, decoder frozen
(`quantile_fit`). One step is forward, backward, global-norm clip and AdamW (weight decay on
matrices only, the warmup-cosine learning rate), as jtrav/train_step.py's.

The PyTorch L_rank is a port of jtrav's algorithm (rows sorted by slip once, each anchor's S_ij
found with a row-wise `torch.searchsorted` over the two monotone runs, denominators from prefix
and suffix cumsums of exp(l - row max)), differentiated by autograd. It takes the first pass of
jtrav's sum only: exact while a row's logits spread less than W = 40 (float32), always so for
unit features at temperature >= 0.05 (spread <= 2 / t); the check below asserts that no
denominator needed a second pass. Attention is `F.scaled_dot_product_attention` (the call a
PyTorch user makes); GELU is the tanh form and LayerNorm's epsilon 1e-6, as in Flax.

Before any timing, on the benchmark's own batch and with jtrav's initial weights copied into the
PyTorch model, the script checks that both compute the same thing: each of the four losses on
the same inputs (rank, mask, multimodal with its two directions, pinball), the whole stage-1
loss of the model, its gradient norm, and the stage-1 loss after two optimiser steps. It stops
if any differs by more than --tol (relative, default 1e-4; measured differences are printed).

Then, per shape set, the three steps are timed alternately in the same process, --repeat rounds
of --steps steps each (medians): jtrav (jax.jit, what `launch.py train` runs), PyTorch eager,
and PyTorch with `torch.compile` on the model + loss (AOTAutograd, Inductor's C++ backend on
CPU; skipped with a message if it fails here). Ratios are PyTorch time / jtrav time: > 1 means
jtrav's step is faster. --by-segment adds jtrav's step with L_rank by segment (the opt-in
config.stage1.rank_by_segment) as a fourth runner, on a batch whose track slips are their
segments' (for every runner; the PyTorch side keeps the general L_rank), and prints the PyTorch
steps against it too.
  default  the main job's shapes (experiments/default.py: width 128, depth 2, heads 4, batch 8,
           texture tokens 17 x 23 x 48, P = 384 track pixels, 96 negatives, 192 mask pixels)
  paper    the paper's decoder (width 320, depth 4, heads 5) on DINOv2 ViT-L/14 tokens
           37 x 37 x 1024, P = 2048, M = 256, Q = 1024, S = 8; batch 2 on CPU (--batch)
  smoke    CI's experiments/smoke.py shapes (quick check of this script)
The shape sets are benchmarks/train_bench.py's, on random batches from jtrav/fake_data.py.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from train_bench import shape_args, shape_sets  # noqa: E402

from jtrav import losses as jl  # noqa: E402
from jtrav import objectives, parallel  # noqa: E402
from jtrav import train_step as ts  # noqa: E402
from jtrav.fake_data import fake_batch  # noqa: E402
from jtrav.models.decoder import interp_matrix  # noqa: E402
from jtrav.models.traversability import init_params  # noqa: E402

try:
    import torch
    import torch.nn.functional as F
    from torch import nn
except ImportError:  # the module still imports (for --help); main() says how to get torch
    torch = None

NEG = float(np.finfo(np.float32).min / 8)  # jtrav's finite stand-in for -inf
W_FIRST_PASS = -math.log(np.finfo(np.float32).tiny) - 47.0  # jtrav.losses._window(float32)


# ----------------------------------------------------------------------------- the PyTorch model
if torch is not None:
    class Block(nn.Module):
        def __init__(self, width, heads, mlp_ratio):
            super().__init__()
            self.heads = heads
            self.ln1 = nn.LayerNorm(width, eps=1e-6)
            self.qkv = nn.Linear(width, 3 * width)
            self.proj = nn.Linear(width, width)
            self.ln2 = nn.LayerNorm(width, eps=1e-6)
            self.fc1 = nn.Linear(width, mlp_ratio * width)
            self.fc2 = nn.Linear(mlp_ratio * width, width)

        def forward(self, x):
            b, t, c = x.shape
            qkv = self.qkv(self.ln1(x)).reshape(b, t, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
            a = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])  # B x N x T x H
            x = x + self.proj(a.transpose(1, 2).reshape(b, t, c))
            return x + self.fc2(F.gelu(self.fc1(self.ln2(x)), approximate="tanh"))

    class Decoder(nn.Module):
        def __init__(self, in_dim, *, width, depth, heads, mlp_ratio, out_dim, ref_grid, grid):
            super().__init__()
            self.in_proj = nn.Linear(in_dim, width)
            self.pos = nn.Parameter(torch.zeros(*ref_grid, width))
            self.blocks = nn.ModuleList([Block(width, heads, mlp_ratio) for _ in range(depth)])
            self.ln_out = nn.LayerNorm(width, eps=1e-6)
            self.out_proj = nn.Linear(width, out_dim)
            # positions live on the reference grid; the token grid interpolates them (the same
            # separable bilinear weights as jtrav.models.decoder.resize_grid)
            self.register_buffer("wy", torch.from_numpy(np.array(interp_matrix(grid[0], ref_grid[0]))))
            self.register_buffer("wx", torch.from_numpy(np.array(interp_matrix(grid[1], ref_grid[1]))))

        def forward(self, feats):
            b, hp, wp, _ = feats.shape
            x = self.in_proj(feats.float())
            pos = self.pos
            if tuple(pos.shape[:2]) != (hp, wp):
                pos = torch.einsum("yh,hwc,xw->yxc", self.wy, pos, self.wx)
            x = (x + pos).reshape(b, hp * wp, -1)
            for blk in self.blocks:
                x = blk(x)
            return l2n(self.out_proj(self.ln_out(x)).reshape(b, hp, wp, -1))

    class MLP2(nn.Module):
        def __init__(self, i, h, o):
            super().__init__()
            self.fc1, self.fc2 = nn.Linear(i, h), nn.Linear(h, o)

        def forward(self, x):
            return self.fc2(F.gelu(self.fc1(x.float()), approximate="tanh"))

    class Model(nn.Module):
        def __init__(self, m, *, feat_dim, psd_dim, grid):
            super().__init__()
            self.decoder = Decoder(feat_dim, width=m["width"], depth=m["depth"], heads=m["heads"],
                                   mlp_ratio=m["mlp_ratio"], out_dim=m["out_dim"],
                                   ref_grid=tuple(m["ref_grid"]), grid=grid)
            self.proprio = MLP2(psd_dim, m["proprio_hidden"], m["out_dim"])
            self.head = MLP2(m["out_dim"], m["head_hidden"], 3)

        def quantiles(self, f):
            out = self.head(f)
            q50 = out[..., 1]
            return torch.stack([q50 - F.softplus(out[..., 0]), q50, q50 + F.softplus(out[..., 2])], -1)


def l2n(x, eps=1e-6):
    return x * torch.rsqrt((x * x).sum(-1, keepdim=True) + eps * eps)


def load_jtrav_params(model, pure):
    """Copy jtrav's parameters (Flax kernels are in x out; torch weights out x in)."""
    def lin(mod, d):
        mod.weight.copy_(torch.from_numpy(np.asarray(d["kernel"]).T.copy()))
        mod.bias.copy_(torch.from_numpy(np.asarray(d["bias"])))

    def ln(mod, d):
        mod.weight.copy_(torch.from_numpy(np.asarray(d["scale"])))
        mod.bias.copy_(torch.from_numpy(np.asarray(d["bias"])))

    with torch.no_grad():
        dec, d = model.decoder, pure["decoder"]
        lin(dec.in_proj, d["in_proj"])
        lin(dec.out_proj, d["out_proj"])
        ln(dec.ln_out, d["ln_out"])
        dec.pos.copy_(torch.from_numpy(np.asarray(d["pos"])))
        for i, blk in enumerate(dec.blocks):
            b = d["blocks"][i]
            for name in ("qkv", "proj", "fc1", "fc2"):
                lin(getattr(blk, name), b[name])
            ln(blk.ln1, b["ln1"])
            ln(blk.ln2, b["ln2"])
        for part in ("proprio", "head"):
            lin(getattr(model, part).fc1, pure[part]["fc1"])
            lin(getattr(model, part).fc2, pure[part]["fc2"])


# ----------------------------------------------------------------------------- the PyTorch losses
def sample_features(fmap, uv, hw):
    """jtrav.models.decoder.sample_features: bilinear at raw pixels, edge-clamped, L2-normalised."""
    b, hp, wp, c = fmap.shape
    hw = hw.float()

    def lerp(g, n):
        g = g.clamp(0.0, n - 1.0)
        i0 = torch.floor(g).clamp(0, max(n - 2, 0)).long()
        return i0, (i0 + 1).clamp(max=n - 1), (g - i0).clamp(0.0, 1.0)

    x0, x1, tx = lerp((uv[..., 0] + 0.5) * (wp / hw[:, 1:2]) - 0.5, wp)
    y0, y1, ty = lerp((uv[..., 1] + 0.5) * (hp / hw[:, 0:1]) - 0.5, hp)
    flat = fmap.reshape(b, hp * wp, c)

    def take(iy, ix):
        return torch.gather(flat, 1, (iy * wp + ix)[..., None].expand(-1, -1, c))

    tx, ty = tx[..., None], ty[..., None]
    f = ((1 - ty) * ((1 - tx) * take(y0, x0) + tx * take(y0, x1))
         + ty * ((1 - tx) * take(y1, x0) + tx * take(y1, x1)))
    return l2n(f)


def _neg_lse(f, n, nm, t):
    return torch.logsumexp(torch.where(nm[:, None, :], f @ n.transpose(1, 2) / t, NEG), -1)


def rank_loss(f, s, n, fm, nm, *, t, check=None):
    """Batched (B x P x P) Rank-N-Contrast, jtrav's algorithm (module docstring), autograd."""
    B, P, _ = f.shape
    f = torch.where(fm[..., None], f, 0.0)
    n = torch.where(nm[..., None], n, 0.0)
    s = torch.where(fm, s, 0.0)
    order = torch.argsort(torch.where(fm, s, math.inf), dim=1, stable=True)
    f = torch.gather(f, 1, order[..., None].expand_as(f))
    s, fm = torch.gather(s, 1, order), torch.gather(fm, 1, order)
    eye = torch.eye(P, dtype=torch.bool, device=f.device)
    pair = fm[:, :, None] & fm[:, None, :] & ~eye
    l = torch.where(pair, f @ f.transpose(1, 2) / t, NEG)
    lse_neg = _neg_lse(f, n, nm, t) if n.shape[1] else torch.full((B, P), NEG)
    d = (s[:, :, None] - s[:, None, :]).abs()
    q, i = torch.arange(P)[None, None, :], torch.arange(P)[None, :, None]
    left = torch.where(q <= i, -d, math.inf)
    right = torch.where(fm[:, None, :], torch.where(q >= i, d, -math.inf), math.inf)
    a = torch.searchsorted(left.contiguous(), (-d).contiguous(), right=True)
    b = torch.searchsorted(right.contiguous(), d.contiguous(), right=False)
    m = l.amax(-1, keepdim=True).detach()
    e = torch.exp(l - m)
    pre = torch.cumsum(e, -1)
    suf = torch.flip(torch.cumsum(torch.flip(e, (-1,)), -1), (-1,))
    lin = (torch.where(a > 0, torch.gather(pre, -1, (a - 1).clamp(0, P - 1)), 0.0)
           + torch.where(b < P, torch.gather(suf, -1, b.clamp(0, P - 1)), 0.0))
    if check is not None:  # jtrav would take a second pass for these: the port would be wrong
        check.append(int((pair & (lin < math.exp(-W_FIRST_PASS))).sum()))
    log_den = torch.logaddexp(torch.log(lin.clamp_min(float(np.finfo(np.float32).tiny))) + m, lse_neg[..., None])
    total = torch.where(pair, log_den - l, 0.0).sum((1, 2))
    nv = fm.sum(1).float()
    return total / (nv * (nv - 1)).clamp_min(1)


def mask_loss(e, n, em, nm, *, t):
    e = torch.where(em[..., None], e, 0.0)
    n = torch.where(nm[..., None], n, 0.0)
    nv = em.sum(1).float()
    others = e.sum(1, keepdim=True) - e
    term = -(e * others).sum(-1) / t / (nv - 1).clamp_min(1)[:, None]
    if n.shape[1]:
        term = term + torch.where(nm.any(1)[:, None], _neg_lse(e, n, nm, t), 0.0)
    return torch.where(em, term, 0.0).sum(1) / nv.clamp_min(1)


def multimodal_loss(f, seg, z, fmask, zmask, *, gamma):
    N, S = f.shape[0], z.shape[0]
    in_range = (seg >= 0) & (seg < S)
    seg = seg.clamp(0, S - 1)
    pv = fmask & in_range & zmask[seg]
    f = torch.where(pv[:, None], f, 0.0)
    z = torch.where(zmask[:, None], z, 0.0)
    l = gamma * (f @ z.T)
    row = torch.log_softmax(torch.where(zmask[None, :], l, NEG), 1)
    v2p_n = torch.gather(row, 1, seg[:, None])[:, 0]
    n_pix = pv.sum().float()
    v2p = -torch.where(pv, v2p_n, 0.0).sum() / n_pix.clamp_min(1)
    col = torch.log_softmax(torch.where(pv[:, None], l, NEG), 0)
    p2v_n = torch.gather(col, 1, seg[:, None])[:, 0]
    sums = torch.zeros(S).index_add(0, seg, torch.where(pv, p2v_n, 0.0))
    counts = torch.zeros(S).index_add(0, seg, pv.float())
    kplus = counts > 0
    per_seg = torch.where(kplus, sums / counts.clamp_min(1), 0.0)
    p2v = -per_seg.sum() / kplus.sum().clamp_min(1).float()
    return (v2p + p2v) / 2, v2p, p2v


def pinball_loss(q, y, valid, quantiles=(0.1, 0.5, 0.9)):
    q = torch.where(valid[:, None], q, 0.0)
    y = torch.where(valid, y, 0.0)
    tau = torch.tensor(quantiles)
    u = y[:, None] - q
    rho = torch.maximum(tau * u, (tau - 1) * u).sum(1)
    return torch.where(valid, rho, 0.0).sum() / valid.sum().clamp_min(1).float()


def stage1_loss(model, b, *, temperature, mm_logit_scale, w_mask, lambda_mm, check=None):
    """jtrav.objectives.ours_loss on one device."""
    ex, hw = b["example_mask"], b["image_hw"]
    fmap = model.decoder(b["feats"])
    f = sample_features(fmap, b["track_uv"], hw)
    n = sample_features(fmap, b["neg_uv"], hw)
    e = sample_features(fmap, b["mask_uv"], hw)
    t_m, n_m, e_m = (b["track_mask"] & ex[:, None], b["neg_mask"] & ex[:, None], b["mask_mask"] & ex[:, None])
    rank_b = rank_loss(f, b["track_slip"], n, t_m, n_m, t=temperature, check=check)
    mask_b = mask_loss(e, n, e_m, n_m, t=temperature)
    rank_ok, mask_ok = t_m.sum(1) >= 2, e_m.sum(1) >= 1
    l_rank = torch.where(rank_ok, rank_b, 0.0).sum() / rank_ok.sum().clamp_min(1).float()
    l_mask = torch.where(mask_ok, mask_b, 0.0).sum() / mask_ok.sum().clamp_min(1).float()
    l_pix = (1.0 - w_mask) * l_rank + w_mask * l_mask
    z = l2n(model.proprio(b["seg_psd"]))
    B, S, c = z.shape
    seg_global = torch.arange(B, dtype=b["track_seg"].dtype)[:, None] * S + b["track_seg"]
    mm, v2p, p2v = multimodal_loss(f.reshape(-1, c), seg_global.reshape(-1), z.reshape(B * S, c),
                                   t_m.reshape(-1), (b["seg_mask"] & ex[:, None]).reshape(-1), gamma=mm_logit_scale)
    return {"loss": l_pix + lambda_mm * mm, "pix": l_pix, "rank": l_rank, "mask": l_mask, "mm": mm,
            "v2p": v2p, "p2v": p2v}


def stage2_loss(model, b):
    """jtrav.objectives.quantile_fit: pinball of the quantile head, decoder frozen."""
    with torch.no_grad():
        fmap = model.decoder(b["feats"])
        f = sample_features(fmap, b["track_uv"], b["image_hw"])
    q = model.quantiles(f).reshape(-1, 3)
    v = (b["track_mask"] & b["example_mask"][:, None]).reshape(-1)
    return {"loss": pinball_loss(q, b["track_slip"].reshape(-1), v)}


# ----------------------------------------------------------------------------- steps
class TorchStep:
    """zero_grad, loss, backward, clip_grad_norm_, AdamW (decay on >= 2-d params), schedule."""

    def __init__(self, model, params, loss_fn, ocfg, sched, *, compile_):
        self.model, self.params = model, list(params)
        decay = [p for p in self.params if p.ndim >= 2]
        no_decay = [p for p in self.params if p.ndim < 2]
        self.opt = torch.optim.AdamW([{"params": decay, "weight_decay": ocfg.weight_decay},
                                      {"params": no_decay, "weight_decay": 0.0}],
                                     lr=0.0, betas=(ocfg.b1, ocfg.b2), eps=1e-8)
        # the learning rates of jtrav's schedule, read once (no JAX call inside the timed step)
        self.clip, self.k = float(ocfg.grad_clip), 0
        self.lrs = np.asarray(jax.vmap(sched)(jnp.arange(1000)), np.float64)
        self.loss_fn = torch.compile(loss_fn) if compile_ else loss_fn

    def __call__(self, batch):
        for g in self.opt.param_groups:
            g["lr"] = float(self.lrs[self.k % len(self.lrs)])
        self.opt.zero_grad(set_to_none=True)
        loss = self.loss_fn(self.model, batch)["loss"]
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(self.params, self.clip)
        self.opt.step()
        self.k += 1
        return loss, gnorm


def to_torch(batch):
    return {k: torch.from_numpy(np.ascontiguousarray(v)) if v.dtype != np.float16
            else torch.from_numpy(v.astype(np.float32)) for k, v in batch.items()}


def to_long(tb):
    tb = dict(tb)
    tb["track_seg"] = tb["track_seg"].long()
    return tb


def rel(a, b):
    a, b = float(a.detach() if hasattr(a, "detach") else a), float(b)
    return abs(a - b) / max(abs(b), 1e-6)


def check_equal(name, s, cfg, pure, graphdef, batch_np, tol, log):
    """Every loss and the stage-1 loss, gradient and loss after two steps, jtrav vs PyTorch."""
    s1 = cfg.stage1
    kw = dict(temperature=s1.temperature, mm_logit_scale=s1.mm_logit_scale, w_mask=s1.w_mask, lambda_mm=s1.lambda_mm)
    worst = {}
    rng = np.random.default_rng(7)
    B, P, M, D = 3, min(s["sizes"]["P"], 512), s["sizes"]["M"], 64

    def unit(*shape):
        x = rng.normal(size=shape).astype(np.float32)
        return x / np.linalg.norm(x, axis=-1, keepdims=True)

    f, n = unit(B, P, D), unit(B, M, D)
    sl = np.round(rng.uniform(size=(B, P)) * 50).astype(np.float32) / 50  # with ties
    fm = np.arange(P)[None] < np.array([[P], [P - 5], [1]])
    nm = np.arange(M)[None] < np.array([[M], [M // 2], [0]])
    t = float(s1.temperature)
    j = jax.vmap(lambda a, b_, c, d, e: jl.rank_loss(a, b_, c, temperature=t, f_mask_P=d, n_mask_M=e))(f, sl, n, fm, nm)
    chk = []
    p = rank_loss(*map(torch.from_numpy, (f, sl, n, fm, nm)), t=t, check=chk)
    assert sum(chk) == 0, f"{name}: {sum(chk)} rank denominators need jtrav's second pass"
    worst["rank"] = max(rel(x, y) for x, y in zip(p, np.asarray(j)))
    j = jax.vmap(lambda a, c, d, e: jl.mask_loss(a, c, temperature=t, f_mask_P=d, n_mask_M=e))(f, n, fm, nm)
    p = mask_loss(*map(torch.from_numpy, (f, n, fm, nm)), t=t)
    worst["mask"] = max(rel(x, y) for x, y in zip(p, np.asarray(j)))
    N, S = B * P, 24
    seg = rng.integers(-1, S, N).astype(np.int32)
    z, zm = unit(S, D), rng.random(S) < 0.8
    j = jl.multimodal_loss(f.reshape(N, D), seg, z, gamma=s1.mm_logit_scale, f_mask_N=fm.reshape(-1), z_mask_S=zm)
    p = multimodal_loss(torch.from_numpy(f.reshape(N, D)), torch.from_numpy(seg).long(), torch.from_numpy(z),
                        torch.from_numpy(fm.reshape(-1)), torch.from_numpy(zm), gamma=s1.mm_logit_scale)
    worst["mm"] = max(rel(x, y) for x, y in zip(p, j))
    q = np.sort(rng.normal(size=(N, 3)).astype(np.float32), axis=1)
    y = rng.uniform(size=N).astype(np.float32)
    j = jl.pinball_loss(q, y, mask_N=fm.reshape(-1))
    p = pinball_loss(torch.from_numpy(q), torch.from_numpy(y), torch.from_numpy(fm.reshape(-1)))
    worst["pinball"] = rel(p, j)

    # the whole stage-1 loss of the model on the benchmark batch, its gradient norm, two steps
    model = Model(s["model"], feat_dim=s["dim"], psd_dim=s["psd"], grid=s["grid"])
    load_jtrav_params(model, pure)
    tb = to_long(to_torch(batch_np))
    chk = []
    pt = stage1_loss(model, tb, check=chk, **kw)
    assert sum(chk) == 0, f"{name}: {sum(chk)} rank denominators need jtrav's second pass"
    mesh = parallel.make_mesh(1)
    loss_fn = functools.partial(objectives.ours_loss, **kw)
    grad_fn = ts.make_grad_fn(graphdef, loss_fn, mesh)
    tx, sched = ts.make_optimizer(s1, steps=1000)
    state = ts.init_state_on(mesh, tx, {k: pure[k] for k in ("decoder", "proprio")}, {"head": pure["head"]})
    jb = parallel.shard_batch(batch_np, mesh)
    grads, terms = grad_fn(state, jb, jax.random.key(0))
    for k in ("rank", "mask", "mm", "v2p", "p2v", "loss"):
        worst[f"stage1 {k}"] = rel(pt[k], terms[k])
    params = [p for n_, p in model.named_parameters() if not n_.startswith("head.")]
    g = torch.autograd.grad(pt["loss"], params)
    gn_t = float(torch.sqrt(sum((x * x).sum() for x in g)))
    import optax
    worst["stage1 |grad|"] = rel(gn_t, optax.global_norm(grads))
    loss0 = float(terms["loss"])
    step = ts.make_train_step(graphdef, loss_fn, tx, sched, mesh)
    for _ in range(2):
        state, _ = step(state, jb, jax.random.key(0))
    tstep = TorchStep(model, params, lambda m_, b_: stage1_loss(m_, b_, **kw), s1, sched, compile_=False)
    for _ in range(2):
        tstep(tb)
    _, terms = grad_fn(state, jb, jax.random.key(0))
    with torch.no_grad():
        pt = stage1_loss(model, tb, **kw)
    worst["stage1 loss after 2 steps"] = rel(pt["loss"], terms["loss"])
    log(f"{name}: PyTorch vs jtrav, relative difference: "
        + ", ".join(f"{k} {v:.1e}" for k, v in worst.items())
        + f" (jtrav's stage-1 loss {loss0:.6f} before the two steps, {float(terms['loss']):.6f} after)")
    bad = {k: v for k, v in worst.items() if not v <= tol}
    if bad:
        raise SystemExit(f"{name}: PyTorch and jtrav differ beyond {tol}: {bad}")


def bench(name, s, cfg, *, steps, repeat, compile_, tol, log, by_segment=False):
    dtype = "float32"
    mcfg = ml_collections.ConfigDict(dict(s["model"], dtype=dtype))
    graphdef, pure = init_params(mcfg, feat_dim=s["dim"], psd_dim=s["psd"], seed=0)
    batch_np = fake_batch(np.random.default_rng(0), batch_size=s["batch"], grid=s["grid"], dim=s["dim"],
                          psd_dim=s["psd"], image_hw=s["image_hw"], feats_dtype=np.float16, **s["sizes"])
    batch_np["example_mask"][:] = True
    if by_segment:  # every runner's track pixels carry their interval's slip, as the features job writes them
        batch_np["track_slip"] = np.take_along_axis(batch_np["seg_slip"], batch_np["track_seg"], axis=1).astype(np.float32)
    check_equal(name, s, cfg, pure, graphdef, batch_np, tol, log)

    s1, s2 = cfg.stage1, cfg.stage2
    kw = dict(temperature=s1.temperature, mm_logit_scale=s1.mm_logit_scale, w_mask=s1.w_mask, lambda_mm=s1.lambda_mm)
    mesh = parallel.make_mesh(1)
    rng = jax.random.key(0)
    runners = {}

    # jtrav: stage 1 and stage 2 steps as train.py builds them
    tx1, sched1 = ts.make_optimizer(s1, steps=1000)
    st1 = ts.init_state_on(mesh, tx1, {k: pure[k] for k in ("decoder", "proprio")}, {"head": pure["head"]})
    step1 = ts.make_train_step(graphdef, functools.partial(objectives.ours_loss, **kw), tx1, sched1, mesh)
    tx2, sched2 = ts.make_optimizer(s2, steps=1000)
    st2 = ts.init_state_on(mesh, tx2, {"head": pure["head"]}, {k: pure[k] for k in ("decoder", "proprio")})
    step2 = ts.make_train_step(graphdef, objectives.quantile_fit, tx2, sched2, mesh)
    jb = parallel.shard_batch(batch_np, mesh)
    box = {"s1": st1, "s2": st2}

    def jtrav1():
        box["s1"], m = step1(box["s1"], jb, rng)
        jax.block_until_ready(m)

    def jtrav2():
        box["s2"], m = step2(box["s2"], jb, rng)
        jax.block_until_ready(m)

    runners["jtrav"] = (jtrav1, jtrav2)
    if by_segment:  # the same step with L_rank by segment (config.stage1.rank_by_segment)
        step1s = ts.make_train_step(graphdef, functools.partial(objectives.ours_loss, rank_by_segment=True, **kw),
                                    tx1, sched1, mesh)
        box["s1s"] = ts.init_state_on(mesh, tx1, {k: pure[k] for k in ("decoder", "proprio")}, {"head": pure["head"]})

        def jtrav1s():
            box["s1s"], m = step1s(box["s1s"], jb, rng)
            jax.block_until_ready(m)

        runners["jtrav by segment"] = (jtrav1s, jtrav2)
    tb = to_long(to_torch(batch_np))
    modes = ["eager"] + (["compile"] if compile_ else [])
    for mode in modes:
        model = Model(s["model"], feat_dim=s["dim"], psd_dim=s["psd"], grid=s["grid"])
        load_jtrav_params(model, pure)
        p1 = [p for n_, p in model.named_parameters() if not n_.startswith("head.")]
        t1 = TorchStep(model, p1, lambda m_, b_: stage1_loss(m_, b_, **kw), s1, sched1, compile_=mode == "compile")
        t2 = TorchStep(model, list(model.head.parameters()), stage2_loss, s2, sched2, compile_=mode == "compile")
        runners[f"torch {mode}"] = (functools.partial(t1, tb), functools.partial(t2, tb))

    compile_s = {}
    for k, fns in list(runners.items()):  # compile (jit / torch.compile) and warm up
        t = time.perf_counter()
        try:
            for fn in fns:
                fn()
                fn()
        except Exception as e:  # noqa: BLE001 (torch.compile may not work on this machine)
            log(f"{name}: {k} failed, left out: {type(e).__name__}: {str(e).splitlines()[0][:200]}")
            del runners[k]
            continue
        compile_s[k] = time.perf_counter() - t
    times = {k: ([], []) for k in runners}
    for _ in range(repeat):
        for k, fns in runners.items():
            for st, fn in enumerate(fns):
                for _ in range(steps):
                    t = time.perf_counter()
                    fn()
                    times[k][st].append(time.perf_counter() - t)
    med = {k: tuple(float(np.median(v)) for v in ts_) for k, ts_ in times.items()}
    return med, compile_s


def breakdown(name, s, cfg, *, steps, log):
    """jtrav's stage-1 step at these shapes in parts, each its own jit (forward + gradient):
    decoder, sampling + rank, mask, multimodal (with the proprio encoder), and the whole step;
    XLA's FLOP count of each, and the share of the step's time each takes."""
    from flax import nnx

    from jtrav.models.decoder import sample_features as jsample

    mcfg = ml_collections.ConfigDict(dict(s["model"], dtype="float32"))
    graphdef, pure = init_params(mcfg, feat_dim=s["dim"], psd_dim=s["psd"], seed=0)
    b = fake_batch(np.random.default_rng(0), batch_size=s["batch"], grid=s["grid"], dim=s["dim"], psd_dim=s["psd"],
                   image_hw=s["image_hw"], feats_dtype=np.float16, **s["sizes"])
    b["example_mask"][:] = True
    b = {k: jnp.asarray(v) for k, v in b.items()}
    s1 = cfg.stage1
    t = float(s1.temperature)
    model = nnx.merge(graphdef, pure)
    fmap = model.decoder(b["feats"])
    f, n, e = (jsample(fmap, b[k], b["image_hw"]) for k in ("track_uv", "neg_uv", "mask_uv"))
    tm, nm, em = b["track_mask"], b["neg_mask"], b["mask_mask"]

    def dec(p):
        return jnp.sum(nnx.merge(graphdef, {**pure, "decoder": p}).decoder(b["feats"]) * fmap)

    def rank(f):
        return jnp.sum(jax.vmap(lambda a, s_, c, d, e_: jl.rank_loss(a, s_, c, temperature=t, f_mask_P=d, n_mask_M=e_))(
            f, b["track_slip"], n, tm, nm))

    def mask(e):
        return jnp.sum(jax.vmap(lambda a, c, d, e_: jl.mask_loss(a, c, temperature=t, f_mask_P=d, n_mask_M=e_))(e, n, em, nm))

    def mm(args):
        f, p = args
        z = nnx.merge(graphdef, {**pure, "proprio": p}).proprio(b["seg_psd"])
        B, S, c = z.shape
        seg = jnp.arange(B, dtype=jnp.int32)[:, None] * S + b["track_seg"]
        return jl.multimodal_loss(f.reshape(-1, c), seg.reshape(-1), z.reshape(B * S, c), gamma=s1.mm_logit_scale,
                                  f_mask_N=tm.reshape(-1), z_mask_S=b["seg_mask"].reshape(-1))[0]

    kw = dict(temperature=s1.temperature, mm_logit_scale=s1.mm_logit_scale, w_mask=s1.w_mask, lambda_mm=s1.lambda_mm)
    mesh = parallel.make_mesh(1)
    tx, sched = ts.make_optimizer(s1, steps=1000)
    state = ts.init_state_on(mesh, tx, {k: pure[k] for k in ("decoder", "proprio")}, {"head": pure["head"]})
    step = ts.make_train_step(graphdef, functools.partial(objectives.ours_loss, **kw), tx, sched, mesh)
    jb = parallel.shard_batch({k: np.asarray(v) for k, v in b.items()}, mesh)
    box = {"state": state}

    def run_step():
        box["state"], m = step(box["state"], jb, jax.random.key(0))
        return m

    parts = {"decoder fwd+bwd": (jax.jit(jax.grad(dec)), (pure["decoder"],)),
             "rank fwd+bwd": (jax.jit(jax.grad(rank)), (f,)),
             "mask fwd+bwd": (jax.jit(jax.grad(mask)), (e,)),
             "multimodal+proprio fwd+bwd": (jax.jit(jax.grad(mm)), ((f, pure["proprio"]),))}
    res = {}
    for k, (fn, args) in parts.items():
        c = fn.lower(*args).compile()
        cost = c.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        jax.block_until_ready(c(*args))
        ts_ = []
        for _ in range(steps):
            t0 = time.perf_counter()
            jax.block_until_ready(c(*args))
            ts_.append(time.perf_counter() - t0)
        res[k] = (float(np.median(ts_)), float(cost.get("flops", float("nan"))))
    jax.block_until_ready(run_step())
    ts_ = []
    for _ in range(steps):
        t0 = time.perf_counter()
        jax.block_until_ready(run_step())
        ts_.append(time.perf_counter() - t0)
    cost = step.lower(box["state"], jb, jax.random.key(0)).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    total = float(np.median(ts_))
    log(f"{name}: jtrav's stage-1 step in parts (each its own jit; median of {steps}; load {os.getloadavg()[0]:.2f})")
    for k, (dt, fl) in res.items():
        log(f"  {k:28s} {dt * 1e3:9.1f} ms  {100 * dt / total:5.1f}% of the step  {fl / 1e9:8.2f} GFLOP  "
            f"{fl / dt / 1e9:7.1f} GFLOP/s")
    rest = total - sum(dt for dt, _ in res.values())
    log(f"  {'whole step':28s} {total * 1e3:9.1f} ms  100.0%              {float(cost.get('flops', 0)) / 1e9:8.2f} GFLOP  "
        f"{float(cost.get('flops', 0)) / total / 1e9:7.1f} GFLOP/s")
    log(f"  {'rest (sampling, AdamW, ...)':28s} {rest * 1e3:9.1f} ms  {100 * rest / total:5.1f}%")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    shape_args(ap)
    ap.add_argument("--steps", type=int, default=5, help="timed steps per round")
    ap.add_argument("--repeat", type=int, default=3, help="rounds, the runners alternating")
    ap.add_argument("--no-compile", action="store_true", help="leave torch.compile out")
    ap.add_argument("--tol", type=float, default=1e-4, help="largest relative difference accepted by the check")
    ap.add_argument("--by-segment", action="store_true",
                    help="also time jtrav's step with L_rank by segment (config.stage1.rank_by_segment); every "
                         "runner then gets track slips that are their segments' (the PyTorch side keeps the general L_rank)")
    ap.add_argument("--breakdown", action="store_true",
                    help="only jtrav's stage-1 step in parts (decoder, rank, mask, multimodal), no PyTorch")
    args = ap.parse_args(argv)
    if args.breakdown:
        sets, cfg = shape_sets(args.batch)
        for name in args.shapes:
            breakdown(name, sets[name], cfg, steps=args.steps, log=lambda *a: print(*a, flush=True))
        return 0
    if torch is None:
        raise SystemExit("peer_bench needs PyTorch, an optional benchmark dependency: pip install torch==2.13.0")
    if jax.default_backend() != "cpu":
        raise SystemExit("peer_bench compares on CPU (the PyTorch side runs on the CPU)")
    log = lambda *a: print(*a, flush=True)  # noqa: E731
    log(f"jax {jax.__version__} ({jax.default_backend()}), torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    sets, cfg = shape_sets(args.batch)
    rows = []
    for name in args.shapes:
        med, comp = bench(name, sets[name], cfg, steps=args.steps, repeat=args.repeat,
                          compile_=not args.no_compile, tol=args.tol, log=log, by_segment=args.by_segment)
        rows.append((name, med, comp))
        j1, j2 = med["jtrav"]
        for k, (a, b) in med.items():
            log(f"{name:8s} {k:16s} stage1 {a * 1e3:9.1f} ms  x{a / j1:5.2f}   stage2 {b * 1e3:8.1f} ms  x{b / j2:5.2f}"
                f"   (first two steps {comp[k]:.1f} s)")
        if "jtrav by segment" in med:
            js = med["jtrav by segment"][0]
            log(f"{name:8s} stage 1 against jtrav by segment: " + ", ".join(
                f"{k} x{a / js:.2f}" for k, (a, _) in med.items() if k.startswith("torch")))
    log(f"load {os.getloadavg()[0]:.2f}. Ratios: PyTorch step time / jtrav step time (> 1: jtrav faster).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
