"""Time and memory of jtrav.losses.rank_loss (value + grad, jitted) beside O(P^3) formulations.

    python benchmarks/loss_bench.py [--sizes 256 512 1024 2048 4096] [--dim 64] [--negatives 64]
                                    [--temperature 0.1] [--layout random|half-circle]
    python benchmarks/loss_bench.py --parts [--sizes 384 2048]

--parts times rank_loss's pieces at each P instead (one jit each, best of --repeat): one row-wise
searchsorted (the value and the gradient take four), one P x P cumsum and one P x P gather,
beside the whole value + grad, and prints the four searchsorteds' share of it.

Measured in one run, for each P, of one jitted `jax.value_and_grad` call w.r.t. features and
negatives (median of --repeat calls after a warm-up; compile time excluded):
  rank_loss      the library: rows sorted by slip once, searchsorted into each anchor's two
                 monotone distance runs, prefix/suffix sums, hand-written VJP. O(P^2 log P).
  row-sort       the same equation by sorting every anchor's row by distance, a reverse
                 cumulative sum and searchsorted, differentiated by autodiff. O(P^2 log P).
  cubic          the mask formulation written straight from the equation: for every (i, j) a
                 mask over k of |s_i - s_k| >= |s_i - s_j|, all P^3 entries at once. Skipped
                 where XLA's compiled memory estimate exceeds --max-gb.
  cubic-blocked  the same P^3 arithmetic over blocks of anchors (lax.map, rematerialised in the
                 backward pass), so memory stays O(block P^2).
Either cubic one is skipped where the time predicted from its previous size (x (P/P_prev)^3)
exceeds --max-seconds.
Memory is XLA's compiled estimate (`.lower().compile().memory_analysis()`: temporaries +
arguments + outputs). Every baseline's value and gradient are checked against rank_loss.
Features are random unit vectors (--layout random: a row's logits spread ~1/t at D = 64) or
unit vectors whose angle follows slip over half a circle, plus noise (--layout half-circle:
they spread up to 2/t, near the most passes rank_loss takes). The baselines sum in
linear space after one shift per row, as rank_loss's first pass does, with no further pass: where
a spread passes ~87 (float32) they drop the terms that underflow, which shows in rel.diff (as
their error) unless larger terms, such as the negatives', dominate those denominators.
"""

from __future__ import annotations

import argparse
import functools
import os
import resource
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from jtrav import losses  # noqa: E402


def rank_loss_rowsort(f_PxD, s_P, n_MxD, *, temperature):
    """Sort each anchor's row by distance; S_ij is then a suffix, found by searchsorted."""
    P = f_PxD.shape[0]
    l_PxP = (f_PxD @ f_PxD.T) / temperature
    off_PxP = ~jnp.eye(P, dtype=bool)
    d_PxP = jnp.where(off_PxP, jnp.abs(s_P[:, None] - s_P[None, :]), -1.0)  # self sorts first
    l_masked = jnp.where(off_PxP, l_PxP, -1e30)
    d_sorted, l_sorted = lax.sort((d_PxP, l_masked), dimension=1, num_keys=1)
    m_Px1 = lax.stop_gradient(jnp.max(l_sorted, axis=1, keepdims=True))
    suffix = jnp.flip(jnp.cumsum(jnp.flip(jnp.exp(l_sorted - m_Px1), 1), axis=1), 1)
    start = jax.vmap(lambda a: jnp.searchsorted(a, a, side="left"))(d_sorted)
    log_den = jnp.log(jnp.take_along_axis(suffix, start, axis=1)) + m_Px1
    lse_neg_P = jax.nn.logsumexp(f_PxD @ n_MxD.T / temperature, axis=1)
    log_den = jnp.logaddexp(log_den, lse_neg_P[:, None])
    total = jnp.sum(jnp.where(d_sorted >= 0, log_den, 0)) - jnp.sum(jnp.where(off_PxP, l_PxP, 0))
    return total / (P * (P - 1))


def _cubic_rows(l_bxP, d_bxP, lneg_bxM, off_bxP):
    """Sum over anchors b and j != b of -log(e^{l_bj} / den_bj), den from a b x P x P mask."""
    in_S_bxPxP = (d_bxP[:, None, :] >= d_bxP[:, :, None]) & off_bxP[:, None, :]
    m_bx1 = lax.stop_gradient(jnp.maximum(
        jnp.max(jnp.where(off_bxP, l_bxP, -1e30), axis=1, keepdims=True),
        jnp.max(lneg_bxM, axis=1, keepdims=True)))
    e_bxP = jnp.where(off_bxP, jnp.exp(l_bxP - m_bx1), 0)
    den_bxP = (jnp.sum(jnp.where(in_S_bxPxP, e_bxP[:, None, :], 0), axis=2)
               + jnp.sum(jnp.exp(lneg_bxM - m_bx1), axis=1, keepdims=True))
    return jnp.sum(jnp.where(off_bxP, jnp.log(den_bxP) + m_bx1 - l_bxP, 0))


def rank_loss_cubic(f_PxD, s_P, n_MxD, *, temperature, block=None):
    """The O(P^3) mask formulation; `block` anchors at a time (None: all at once)."""
    P = f_PxD.shape[0]
    l_PxP = (f_PxD @ f_PxD.T) / temperature
    lneg_PxM = (f_PxD @ n_MxD.T) / temperature
    d_PxP = jnp.abs(s_P[:, None] - s_P[None, :])
    off_PxP = ~jnp.eye(P, dtype=bool)
    if block is None or block >= P:
        total = _cubic_rows(l_PxP, d_PxP, lneg_PxM, off_PxP)
    else:
        nb = P // block
        parts = (x.reshape(nb, block, x.shape[1]) for x in (l_PxP, d_PxP, lneg_PxM, off_PxP))
        total = jnp.sum(lax.map(jax.checkpoint(lambda a: _cubic_rows(*a)), tuple(parts)))
    return total / (P * (P - 1))


METHODS = ("rank_loss", "row-sort", "cubic", "cubic-blocked")


def _compile(fn, args):
    vg = jax.jit(jax.value_and_grad(fn, argnums=(0, 2)))
    c = vg.lower(*args).compile()
    ma = c.memory_analysis()
    mem = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
    return c, mem


def _time(c, args, repeat):
    jax.block_until_ready(c(*args))  # warm-up
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = jax.block_until_ready(c(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), out


def _max_rel_diff(out, ref):
    (v, (gf, gn)), (v0, (gf0, gn0)) = out, ref
    dv = abs(float(v) - float(v0)) / max(abs(float(v0)), 1e-30)
    dg = max(float(jnp.max(jnp.abs(a - b))) / max(float(jnp.max(jnp.abs(b))), 1e-30)
             for a, b in ((gf, gf0), (gn, gn0)))
    return max(dv, dg)


def parts(args):
    """--parts: rank_loss's pieces at each P, each its own jit (best of --repeat calls)."""
    def best(fn, *a):
        fn = jax.jit(fn)
        jax.block_until_ready(fn(*a))
        ts = []
        for _ in range(max(args.repeat, 1)):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*a))
            ts.append(time.perf_counter() - t0)
        return min(ts)

    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind} ({os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}); D={args.dim}, M={args.negatives}, t={args.temperature}; ms, best of {args.repeat}")
    print(f"{'P':>6s} {'searchsorted':>12s} {'cumsum':>8s} {'gather':>8s} {'value+grad':>11s} {'4 searchsorted':>15s}")
    for P in args.sizes:
        rng = np.random.default_rng(P)
        s = jnp.asarray(np.sort(np.round(rng.uniform(size=P), 2)).astype(np.float32))
        f = rng.normal(size=(P, args.dim))
        f = jnp.asarray((f / np.linalg.norm(f, axis=1, keepdims=True)).astype(np.float32))
        n = rng.normal(size=(args.negatives, args.dim))
        n = jnp.asarray((n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32))
        fv = jnp.ones(P, bool)
        d, left, _ = losses._run_keys(s, fv)
        x = jnp.asarray(rng.standard_normal((P, P)).astype(np.float32))
        idx = jnp.asarray(rng.integers(0, P, (P, P)).astype(np.int32))
        t_ss = best(lambda k, q: losses._rows_searchsorted(k, q, "right"), left, -d)
        t_cs = best(lambda x: jnp.cumsum(x, axis=1), x)
        t_ga = best(losses._gather, x, idx)
        t_vg = best(jax.value_and_grad(lambda f, n: losses.rank_loss(f, s, n, temperature=args.temperature),
                                       argnums=(0, 1)), f, n)
        print(f"{P:6d} {1e3 * t_ss:12.1f} {1e3 * t_cs:8.1f} {1e3 * t_ga:8.1f} {1e3 * t_vg:11.1f} "
              f"{4 * t_ss / t_vg:14.0%}", flush=True)
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024, 2048, 4096])
    ap.add_argument("--dim", type=int, default=64, help="feature width D")
    ap.add_argument("--negatives", type=int, default=64, help="rock negatives M")
    ap.add_argument("--temperature", type=float, default=0.1)
    ap.add_argument("--layout", choices=("random", "half-circle"), default="random",
                    help="features: random unit vectors, or on a half circle by slip")
    ap.add_argument("--repeat", type=int, default=3, help="timed calls per entry (median)")
    ap.add_argument("--max-gb", type=float, default=4.0,
                    help="skip the all-at-once cubic baseline above this compiled memory")
    ap.add_argument("--max-seconds", type=float, default=60.0,
                    help="skip a cubic baseline where its predicted time per call exceeds this")
    ap.add_argument("--block", type=int, default=64, help="anchors per cubic-blocked block")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS),
                    help="which to run (rank_loss always runs: it is the reference)")
    ap.add_argument("--parts", action="store_true", help="time rank_loss's pieces instead (module docstring)")
    args = ap.parse_args(argv)
    if args.parts:
        return parts(args)

    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind} "
          f"({os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}); D={args.dim}, "
          f"M={args.negatives}, t={args.temperature}, {args.layout} features; value+grad, "
          f"median of {args.repeat}",
          flush=True)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # JAX's backend is up
    t = args.temperature
    methods = {
        "rank_loss": functools.partial(losses.rank_loss, temperature=t),
        "row-sort": functools.partial(rank_loss_rowsort, temperature=t),
        "cubic": functools.partial(rank_loss_cubic, temperature=t),
        "cubic-blocked": functools.partial(rank_loss_cubic, temperature=t, block=args.block),
    }
    methods = {k: v for k, v in methods.items() if k == "rank_loss" or k in args.methods}
    rows, prev = [], {}  # prev[name] = (P, seconds) of its last run, to predict the next
    for P in args.sizes:
        rng = np.random.default_rng(P)
        s = np.round(rng.uniform(size=P), 2).astype(np.float32)  # ~100 slip values: many ties
        f = rng.normal(size=(P, args.dim))
        if args.layout == "half-circle":
            f = 0.03 * f
            f[:, 0] += np.cos(np.pi * s)
            f[:, 1] += np.sin(np.pi * s)
        f = (f / np.linalg.norm(f, axis=1, keepdims=True)).astype(np.float32)
        n = rng.normal(size=(args.negatives, args.dim)).astype(np.float32)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        fsn = tuple(jnp.asarray(x) for x in (f, s, n))
        ref = None
        res = dict.fromkeys(METHODS, "not run")
        for name, fn in methods.items():
            if name == "cubic-blocked" and (P % args.block or P <= args.block):
                res[name] = "n/a"
                continue
            c, mem = _compile(fn, fsn)
            if name == "cubic" and mem > args.max_gb * 2**30:
                res[name] = f"skipped: {mem / 2**30:.2f} GiB"
                continue
            if name.startswith("cubic") and name in prev:
                guess = prev[name][1] * (P / prev[name][0]) ** 3
                if guess > args.max_seconds:
                    res[name] = f"skipped: ~{guess:.0f} s"
                    continue
            sec, out = _time(c, fsn, args.repeat if P <= 1024 else 1)
            if name == "rank_loss":
                ref, diff = out, 0.0
            else:
                diff = _max_rel_diff(out, ref)
            prev[name] = (P, sec)
            res[name] = (sec, mem, diff)
            print(f"  P={P:5d} {name:13s} {sec:9.4f} s {mem / 2**20:9.1f} MiB  rel.diff {diff:.1e}",
                  flush=True)
        rows.append((P, res))

    print("\nP      rank_loss s (MiB)   row-sort s (x)     cubic s (x, MiB)          "
          "cubic-blocked s (x)")
    for P, res in rows:
        base = res["rank_loss"][0]

        def cell(name, with_mem=False):
            r = res[name]
            if isinstance(r, str):
                return r
            txt = f"{r[0]:.4f} ({r[0] / base:.1f}x"
            return txt + (f", {r[1] / 2**20:.0f} MiB)" if with_mem else ")")
        print(f"{P:<6d} {base:.4f} ({res['rank_loss'][1] / 2**20:.0f})".ljust(27)
              + cell("row-sort").ljust(19) + cell("cubic", True).ljust(26) + cell("cubic-blocked"))
    print(f"(x = baseline time / rank_loss time; skipped: compiled memory over --max-gb "
          f"{args.max_gb:g} or predicted time over --max-seconds {args.max_seconds:g}; "
          f"peak RSS of this process {rss0:.2f} GiB after imports, "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB at the end)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
