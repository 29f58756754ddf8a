"""Training losses: Rank-N-Contrast ranking, mask, multimodal alignment, pinball; traversability.

Equations follow docs/architecture.md ("Contracts"), which transcribes the paper's Eqs. for L_rank
(Rank-N-Contrast, Zha et al. 2023, with non-driven hazards added to every denominator), L_mask,
L_MM (CLIP-style, Radford et al. 2021) and the pinball loss of the quantile head.

All functions are pure and jit-able. Masks mark the valid rows of padded inputs: padded rows are
zeroed before any arithmetic, so neither their values (even NaN or inf) nor their existence change
the loss or its gradient. Features are used as given (the model L2-normalises them). Sums run in
float32 at least (bf16 features are upcast).

Accuracy: every sum of exponentials is exact to rounding whatever the spread of the logits (any
temperature), in float32 as in float64. mask_loss and multimodal_loss use log-sum-exp. rank_loss
sums in linear space (a 1024 x 1024 cumsum is ~30x faster than lax.cumlogsumexp on CPU) with a
shift per row, and sums again, with lower shifts, the denominators whose terms that shift would
underflow; the `rank_loss` docstring gives the rule and what it costs.

Edge cases, chosen so that a batch without the needed rows contributes nothing rather than NaN:
- `rank_loss`: fewer than 2 valid rows -> 0 (no pairs). No valid negatives (M = 0 or all masked)
  -> the negatives' term vanishes from the denominators (their sum is empty, i.e. 0).
- `mask_loss`: no valid rows -> 0. No valid negatives -> the log-sum-exp term is dropped (taken as
  0, an empty sum inside a log has no finite value), leaving the attraction term. One valid row ->
  the attraction term is 0 (no other row), leaving the negatives' term.
- `multimodal_loss`: no valid pixels -> (0, 0, 0). Segments without valid pixels stay in v2p's
  softmax (they are real segments, negatives for every pixel) and are left out of p2v (not in K+).
- `pinball_loss`: no valid rows -> 0.
In each "-> 0" case the gradient is exactly zero as well. A valid row holding NaN gives NaN.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["rank_loss", "mask_loss", "pixel_loss", "multimodal_loss", "pinball_loss",
           "traversability"]


def _float_dtype(*xs):
    return jnp.result_type(jnp.float32, *[x.dtype for x in xs])


def _neg_big(dtype):
    # A finite stand-in for -inf: exp() of it is 0, yet logaddexp/logsumexp of it keep finite
    # gradients (logsumexp over all -inf entries has a NaN gradient).
    return jnp.asarray(jnp.finfo(dtype).min / 8, dtype)


def _valid(mask, n, name):
    if mask is None:
        return jnp.ones((n,), bool)
    mask = jnp.asarray(mask)
    if mask.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {mask.shape}")
    return mask.astype(bool)


def _rows(x, ndim, name):
    x = jnp.asarray(x)
    if x.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-d, got shape {x.shape}")
    return x


def _zero_invalid(x, valid):
    """Replace padded rows by 0 so garbage (NaN, inf) can reach neither value nor gradient."""
    return jnp.where(valid.reshape(valid.shape + (1,) * (x.ndim - 1)), x, jnp.zeros((), x.dtype))


def _neg_logsumexp(f_PxD, n_MxD, n_valid_M, temperature, dtype):
    """Per-anchor log sum_m exp(f_i . n_m / t) over valid negatives, and whether any exist."""
    ln_PxM = (f_PxD @ n_MxD.T) / temperature
    ln_PxM = jnp.where(n_valid_M[None, :], ln_PxM, _neg_big(dtype))
    return jax.nn.logsumexp(ln_PxM, axis=1), jnp.any(n_valid_M)


def _prepare(f_PxD, n_MxD, f_mask_P, n_mask_M):
    f_PxD = _rows(f_PxD, 2, "f_PxD")
    n_MxD = _rows(n_MxD, 2, "n_MxD")
    if n_MxD.shape[1] != f_PxD.shape[1]:
        raise ValueError(f"n_MxD width {n_MxD.shape[1]} != f_PxD width {f_PxD.shape[1]}")
    dtype = _float_dtype(f_PxD, n_MxD)
    fv_P = _valid(f_mask_P, f_PxD.shape[0], "f_mask_P")
    nv_M = _valid(n_mask_M, n_MxD.shape[0], "n_mask_M")
    f_PxD = _zero_invalid(f_PxD.astype(dtype), fv_P)
    n_MxD = _zero_invalid(n_MxD.astype(dtype), nv_M)
    return f_PxD, n_MxD, fv_P, nv_M, dtype


def _run_keys(s_P, fv_P):
    """Per-anchor monotone keys over rows sorted by slip (padded rows last).

    d_iq = |s_i - s_q| falls along q up to i and rises after it. left[i] = -d_iq for q <= i
    (ascending), +inf after; right[i] = d_iq for q >= i (ascending), -inf before, +inf on padded
    columns so no finite query reaches them.
    """
    P = s_P.shape[0]
    d_PxP = jnp.abs(s_P[:, None] - s_P[None, :])
    q_1xP, i_Px1 = jnp.arange(P)[None, :], jnp.arange(P)[:, None]
    left_PxP = jnp.where(q_1xP <= i_Px1, -d_PxP, jnp.inf)
    right_PxP = jnp.where(fv_P[None, :], jnp.where(q_1xP >= i_Px1, d_PxP, -jnp.inf), jnp.inf)
    return d_PxP, left_PxP, right_PxP


def _rows_searchsorted(keys_PxP, v_PxP, side):
    """Row-wise np.searchsorted(keys[i], v[i], side) for rows sorted ascending.

    A branchless binary search over powers of two: its loop carries one int32 P x P array,
    where vmap(jnp.searchsorted) holds about five (320 MiB at P = 4096) and runs slower on CPU.
    """
    P = keys_PxP.shape[1]
    steps = P.bit_length()

    def body(t, pos_PxP):
        cand_PxP = pos_PxP + jnp.left_shift(1, steps - 1 - t)
        k_PxP = jnp.take_along_axis(keys_PxP, jnp.minimum(cand_PxP, P) - 1, axis=1)
        below = (k_PxP < v_PxP) if side == "left" else (k_PxP <= v_PxP)
        return jnp.where((cand_PxP <= P) & below, cand_PxP, pos_PxP)

    return lax.fori_loop(0, steps, body, jnp.zeros(v_PxP.shape, jnp.int32))


def _gather(x_PxP, idx_PxP):
    return jnp.take_along_axis(x_PxP, jnp.clip(idx_PxP, 0, x_PxP.shape[1] - 1), axis=1)


def _suffix_sum(x_PxP):
    return jnp.flip(jnp.cumsum(jnp.flip(x_PxP, axis=1), axis=1), axis=1)


# Sums of exponentials in linear space, exact for any spread of the logits. A sum is kept once its
# value, after shifting the row, is >= e^-W: what underflowed (terms < tiny, e^-87 in float32) is
# then < P e^-_MARGIN of it, far below rounding.
_MARGIN = 47.0
# Shifted terms outside every range still being summed are capped at e^_CAP so that no cumsum
# overflows; the terms inside those ranges are <= e^-1 (see _log_range_sums), never capped.
_CAP = 10.0
# A guard only: finite rows settle within 1 + spread / (W - 1) passes; any query still pending
# after this many comes back NaN rather than wrong.
_MAX_PASSES = 10_000


def _window(dtype):
    """W: 40 in float32, 661 in float64."""
    return -math.log(jnp.finfo(dtype).tiny) - _MARGIN


def _log_range_sums(x_PxP, valid_PxP, range_sums):
    """log(range_sums(e^x)) for every valid query, exact to rounding for any spread of x.

    `range_sums(e_PxP, live_PxP)` maps P x P terms to P x P query sums, each the sum of a range
    of its row's terms; queries not `live` (None: all are) may give anything.

    The first pass shifts each row by its max and sums in linear space (cumsums are many times
    faster than log-space scans on CPU). A query whose shifted sum is below e^-W may have lost
    terms to underflow: it stays pending. Its sum bounds its range's largest term from above
    (by tiny where everything underflowed), so the next pass shifts each row down to the
    largest such bound among its pending queries (+1 for rounding): no pending term then
    exceeds e^-1, and each pass lowers the shift by at least W - 1 while staying at or above
    every pending query's largest term, so a query settles within (row max - its largest
    logit) / (W - 1) passes. Rows whose logits spread less than W never take a second pass.
    """
    dtype = x_PxP.dtype
    W, tiny, neg = _window(dtype), jnp.finfo(dtype).tiny, _neg_big(dtype)
    m_Px1 = jnp.max(x_PxP, axis=1, keepdims=True)
    lin_PxP = range_sums(jnp.exp(x_PxP - m_Px1), None)
    out_PxP = jnp.log(jnp.maximum(lin_PxP, tiny)) + m_Px1
    pending_PxP = valid_PxP & (lin_PxP < math.exp(-W))  # a NaN sum is settled: it must show

    def more(carry):
        return jnp.any(carry[1]) & (carry[3] < _MAX_PASSES)

    def again(carry):
        # Everything here depends on the pass (shift, pending queries), which also keeps XLA
        # from hoisting loop-invariant P x P temporaries out of the loop and holding them.
        out_PxP, pending_PxP, s_Px1, k, lin_PxP = carry
        bound_PxP = jnp.log(jnp.maximum(lin_PxP, tiny)) + 1
        row_Px1 = jnp.any(pending_PxP, axis=1, keepdims=True)
        s_Px1 = s_Px1 + jnp.where(
            row_Px1, jnp.max(jnp.where(pending_PxP, bound_PxP, neg), axis=1, keepdims=True), 0)
        lin_PxP = range_sums(jnp.exp(jnp.minimum(x_PxP - s_Px1, _CAP)), pending_PxP)
        # an infinite shift (an infinite logit) would never settle: let it show instead
        done_PxP = pending_PxP & (~(lin_PxP < math.exp(-W)) | ~jnp.isfinite(s_Px1))
        out_PxP = jnp.where(done_PxP, jnp.log(jnp.maximum(lin_PxP, tiny)) + s_Px1, out_PxP)
        return out_PxP, pending_PxP & ~done_PxP, s_Px1, k + 1, lin_PxP

    out_PxP, pending_PxP, *_ = lax.while_loop(
        more, again, (out_PxP, pending_PxP, m_Px1, 0, lin_PxP))
    return jnp.where(pending_PxP, jnp.nan, out_PxP)


@jax.custom_vjp
def _rank_log_dens(l_PxP, lse_neg_P, s_P, fv_P, pair_PxP):
    """sum over valid pairs (i, j) of log(sum_{k in S_ij} e^{l_ik} + e^{lse_neg_i}).

    l_PxP holds a large negative off the valid pairs; rows are sorted by slip, padded rows last.
    """
    return _rank_log_dens_fwd(l_PxP, lse_neg_P, s_P, fv_P, pair_PxP)[0]


def _rank_log_dens_fwd(l_PxP, lse_neg_P, s_P, fv_P, pair_PxP):
    P = l_PxP.shape[0]
    d_PxP, left_PxP, right_PxP = _run_keys(s_P, fv_P)
    # S_ij = [0, A_ij) u [B_ij, P). Rows k tied with j have -d_ik == -d_ij, counted into the
    # prefix by side='right', and d_ik == d_ij, where side='left' starts the suffix. For
    # d_ij = 0 the two cover every k and meet only at q = i, whose term is 0.
    a_PxP = _rows_searchsorted(left_PxP, -d_PxP, "right")
    b_PxP = _rows_searchsorted(right_PxP, d_PxP, "left")

    def ranges(live_PxP):  # queries not live get empty ranges
        if live_PxP is None:
            return a_PxP, b_PxP
        return jnp.where(live_PxP, a_PxP, 0), jnp.where(live_PxP, b_PxP, P)

    # Prefix and suffix are summed separately (a suffix as total - prefix would cancel).
    def range_sums(e_PxP, live_PxP):
        a_PxP, b_PxP = ranges(live_PxP)
        return (jnp.where(a_PxP > 0, _gather(jnp.cumsum(e_PxP, axis=1), a_PxP - 1), 0)
                + jnp.where(b_PxP < P, _gather(_suffix_sum(e_PxP), b_PxP), 0))

    log_den_PxP = _log_range_sums(l_PxP, pair_PxP, range_sums)
    log_den_PxP = jnp.logaddexp(log_den_PxP, lse_neg_P[:, None])
    total = jnp.sum(jnp.where(pair_PxP, log_den_PxP, 0))
    # -log den, the log of the backward pass's terms, kept instead of log den: one P x P less
    y_PxP = jnp.where(pair_PxP, -log_den_PxP, _neg_big(l_PxP.dtype))
    return total, (l_PxP, y_PxP, lse_neg_P, s_P, fv_P, pair_PxP)


def _rank_log_dens_bwd(res, g):
    """d/dl_iq = e^{l_iq} sum_{j : q in S_ij} 1/den_ij, where q in S_ij <=> d_ij <= d_iq.

    {j : d_ij <= d_iq} is an interval [lo, hi] around i, so the sum is a suffix of the left run
    plus a prefix of the right run, each a cumsum that starts at i (no cancellation), formed
    by _log_range_sums like the denominators: the 1/den_ij spread as widely as they do.
    """
    l_PxP, y_PxP, lse_neg_P, s_P, fv_P, pair_PxP = res
    P = l_PxP.shape[0]
    d_PxP, left_PxP, right_PxP = _run_keys(s_P, fv_P)
    lo_PxP = _rows_searchsorted(left_PxP, -d_PxP, "left")
    hi_PxP = _rows_searchsorted(right_PxP, d_PxP, "right") - 1
    q_1xP, i_Px1 = jnp.arange(P)[None, :], jnp.arange(P)[:, None]

    def range_sums(w_PxP, live_PxP):
        lo, hi = lo_PxP, hi_PxP
        if live_PxP is not None:  # queries not live get the empty range [i, i]
            lo, hi = jnp.where(live_PxP, lo, i_Px1), jnp.where(live_PxP, hi, i_Px1)
        return (_gather(_suffix_sum(jnp.where(q_1xP <= i_Px1, w_PxP, 0)), lo)
                + _gather(jnp.cumsum(jnp.where(q_1xP >= i_Px1, w_PxP, 0), axis=1), hi))

    log_c_PxP = _log_range_sums(y_PxP, pair_PxP, range_sums)
    # e^{l_iq} / den_ij <= 1 for each j summed (q in S_ij), so this stays <= P.
    dl_PxP = jnp.where(pair_PxP, g * jnp.exp(jnp.where(pair_PxP, log_c_PxP + l_PxP, 0)), 0)
    dneg_P = jnp.sum(jnp.where(pair_PxP, g * jnp.exp(lse_neg_P[:, None] + y_PxP), 0), 1)
    return dl_PxP, dneg_P, None, None, None


_rank_log_dens.defvjp(_rank_log_dens_fwd, _rank_log_dens_bwd)


def rank_loss(f_PxD, s_P, n_MxD, *, temperature, f_mask_P=None, n_mask_M=None):
    """Rank-N-Contrast over valid rows, ordered by slip, with negatives in every denominator.

    L = 1/(P(P-1)) sum_i sum_{j!=i} -log( e^{l_ij} / (sum_{k in S_ij} e^{l_ik} + sum_m e^{l_in_m}) )
    with S_ij = {k != i : |s_i - s_k| >= |s_i - s_j|} (ties included), l_ij = f_i . f_j / t and
    P the number of valid rows. Returns 0 when P < 2; see the module docstring for other edges.

    O(P^2 log P) time, O(P^2) memory. Rows are sorted by slip once (O(P log P)); then for anchor
    i the distances d_iq = |s_i - s_q| fall along q down to i and rise after it, so "d_iq >= d_ij"
    selects a prefix [0, A_ij) left of i and a suffix [B_ij, P) right of it. searchsorted finds
    A and B (sides chosen so that every k tied with j is inside S_ij), and prefix/suffix sums of
    e^{l_iq} give each denominator. This equals sorting each anchor's row by distance (that order
    is the merge of the two runs) without P row sorts, which dominate the time on CPU. The
    gradient is written by hand (_rank_log_dens_bwd) to keep memory at a few P x P arrays.

    Accuracy, for any temperature: each denominator, and each sum over j in the gradient, is a
    sum of positive terms formed in linear space (relative error ~log2(P) eps) after shifting
    its row. The first pass shifts by the row's max logit; a sum is kept where its shifted value
    is >= e^-W (W = -log(tiny) - 47: 40 in float32, 661 in float64), so what underflowed is
    < P e^-47 of it. The others are summed again, their row shifted down to what their last sum
    bounds their largest logit by: one more pass per ~W of a row's logit spread. Unit features
    spread <= 2/t: one pass for t >= 0.05, five at t = 0.01 (measured, half-circle layout), the
    same under jit and vmap (the passes are a while_loop). Against float64 (tests/test_losses.py:
    t in {0.01, 0.02, 0.1}, P in {2, 64, 1024}, M in {0, 16}, with ties and padding) float32 is
    within 1e-4 on the value and 1e-3 on the gradient (relative to its largest component);
    measured <= 2e-5 and <= 4e-5. What remains is float32 rounding of the logits themselves.
    """
    f_PxD, n_MxD, fv_P, nv_M, dtype = _prepare(f_PxD, n_MxD, f_mask_P, n_mask_M)
    s_P = _rows(s_P, 1, "s_P")
    P = f_PxD.shape[0]
    if s_P.shape != (P,):
        raise ValueError(f"s_P must have shape ({P},), got {s_P.shape}")
    if P < 2:
        return jnp.zeros((), dtype)
    s_P = lax.stop_gradient(jnp.where(fv_P, s_P.astype(dtype), 0))
    nan_slip = jnp.any(jnp.isnan(s_P))
    # Padded rows go last; the loss is a sum over (i, j), so reordering rows changes nothing.
    order_P = jnp.argsort(jnp.where(fv_P, s_P, jnp.inf))
    f_PxD, s_P, fv_P = f_PxD[order_P], s_P[order_P], fv_P[order_P]

    pair_PxP = fv_P[:, None] & fv_P[None, :] & ~jnp.eye(P, dtype=bool)
    l_PxP = jnp.where(pair_PxP, (f_PxD @ f_PxD.T) / temperature, _neg_big(dtype))
    if n_MxD.shape[0] > 0:
        lse_neg_P, _ = _neg_logsumexp(f_PxD, n_MxD, nv_M, temperature, dtype)
    else:
        lse_neg_P = jnp.full((P,), _neg_big(dtype))
    total = _rank_log_dens(l_PxP, lse_neg_P, s_P, fv_P, pair_PxP) - jnp.sum(
        jnp.where(pair_PxP, l_PxP, 0))
    n_valid = jnp.sum(fv_P).astype(dtype)
    loss = total / jnp.maximum(n_valid * (n_valid - 1), 1)
    # A NaN slip on a valid row would only scramble the order; make it visible instead.
    return jnp.where(nan_slip, jnp.nan, loss)


def rank_loss_segments(f_PxD, seg_P, slip_S, n_MxD, *, temperature, f_mask_P=None, n_mask_M=None):
    """`rank_loss` of rows whose slip is their segment's: s_i = slip_S[seg_P[i]], exactly.

    Track pixels are labelled with the slip of their visual-odometry interval, so an image's P
    rows hold at most S distinct slips (S = 8 at the main job's and the paper's sizes), and whether
    k is in S_ij (|s_i - s_k| >= |s_i - s_j|) depends on k's segment only. So each anchor's
    denominators are sums over segments: with E_iG = sum_{k in G, k != i} e^{l_ik} (a P x P exp
    and a P x P @ P x S product, each group shifted by its own max so none underflows),
    log den_ij = logsumexp_{G : d(i, G) >= d(i, g_j)} log E_iG, logaddexp the negatives', and
    sum_{j != i} log den_ij = sum_g n_ig log den_i(g) with n_ig the valid j != i of segment g.
    The distances are the same float32 |s_i - s_G| rank_loss compares, so every S_ij is the same
    set; the sums run in another order, so values and gradients agree to float32 rounding
    (tests/test_losses.py), not bit for bit. O(P^2 D + P^2 S) with no sort, search or scan, and
    plain autodiff. Rows with seg outside [0, S) are ignored, like padded ones.
    """
    f_PxD, n_MxD, fv_P, nv_M, dtype = _prepare(f_PxD, n_MxD, f_mask_P, n_mask_M)
    seg_P = _rows(seg_P, 1, "seg_P")
    slip_S = _rows(slip_S, 1, "slip_S")
    P, S = f_PxD.shape[0], slip_S.shape[0]
    if seg_P.shape != (P,):
        raise ValueError(f"seg_P must have shape ({P},), got {seg_P.shape}")
    if P < 2 or S == 0:
        return jnp.zeros((), dtype)
    fv_P = fv_P & (seg_P >= 0) & (seg_P < S)
    seg_P = jnp.clip(seg_P, 0, S - 1)
    f_PxD = _zero_invalid(f_PxD, fv_P)
    slip_S = lax.stop_gradient(slip_S.astype(dtype))
    nan_slip = jnp.any(fv_P & jnp.isnan(slip_S[seg_P]))
    neg = _neg_big(dtype)
    pair_PxP = fv_P[:, None] & fv_P[None, :] & ~jnp.eye(P, dtype=bool)
    l_PxP = jnp.where(pair_PxP, (f_PxD @ f_PxD.T) / temperature, neg)
    onehot_PxS = (seg_P[:, None] == jnp.arange(S)[None, :]) & fv_P[:, None]
    # each (anchor, segment) sum shifted by its own largest logit: the largest term is 1 (one
    # masked row max per segment; a scatter-max is many times slower on CPU under vmap)
    m_PxS = lax.stop_gradient(jnp.stack(
        [jnp.max(jnp.where(onehot_PxS[None, :, g], l_PxP, neg), axis=1) for g in range(S)], axis=1))
    e_PxP = jnp.where(pair_PxP, jnp.exp(l_PxP - jnp.take(m_PxS, seg_P, axis=1)), 0)
    e_PxS = e_PxP @ onehot_PxS.astype(dtype)
    log_e_PxS = jnp.where(e_PxS > 0, jnp.log(jnp.where(e_PxS > 0, e_PxS, 1)) + m_PxS, neg)
    d_PxS = jnp.abs(slip_S[seg_P][:, None] - slip_S[None, :])
    incl_PxSxS = d_PxS[:, None, :] >= d_PxS[:, :, None]         # [i, g, G]: G in S_ij for j in g
    log_den_PxS = jax.nn.logsumexp(jnp.where(incl_PxSxS, log_e_PxS[:, None, :], neg), axis=2)
    if n_MxD.shape[0] > 0:
        lse_neg_P, _ = _neg_logsumexp(f_PxD, n_MxD, nv_M, temperature, dtype)
        log_den_PxS = jnp.logaddexp(log_den_PxS, lse_neg_P[:, None])
    count_S = jnp.sum(onehot_PxS, axis=0)
    n_PxS = (count_S[None, :] - onehot_PxS).astype(dtype) * fv_P[:, None]  # valid j != i per segment
    total = jnp.sum(n_PxS * log_den_PxS) - jnp.sum(jnp.where(pair_PxP, l_PxP, 0))
    n_valid = jnp.sum(fv_P).astype(dtype)
    loss = total / jnp.maximum(n_valid * (n_valid - 1), 1)
    return jnp.where(nan_slip, jnp.nan, loss)


def mask_loss(f_PxD, n_MxD, *, temperature, f_mask_P=None, n_mask_M=None):
    """(1/P) sum_i [ log sum_m e^{f_i . n_m / t} - (1/(P-1)) sum_{j!=i} f_i . f_j / t ].

    P = valid rows. No valid rows -> 0; no valid negatives -> the log-sum-exp term is dropped;
    P = 1 -> the attraction term is 0. O(P(M + D)): sum_{j!=i} f_j = (sum_j f_j) - f_i.
    """
    f_PxD, n_MxD, fv_P, nv_M, dtype = _prepare(f_PxD, n_MxD, f_mask_P, n_mask_M)
    n_valid = jnp.sum(fv_P).astype(dtype)
    others_PxD = jnp.sum(f_PxD, axis=0, keepdims=True) - f_PxD
    attract_P = jnp.sum(f_PxD * others_PxD, axis=1) / temperature / jnp.maximum(n_valid - 1, 1)
    term_P = -attract_P
    if n_MxD.shape[0] > 0:
        lse_neg_P, any_neg = _neg_logsumexp(f_PxD, n_MxD, nv_M, temperature, dtype)
        term_P = term_P + jnp.where(any_neg, lse_neg_P, 0)
    return jnp.sum(jnp.where(fv_P, term_P, 0)) / jnp.maximum(n_valid, 1)


def pixel_loss(f_PxD, s_P, n_MxD, *, e_QxD, temperature, w_mask=0.05, f_mask_P=None,
               n_mask_M=None, e_mask_Q=None):
    """L_pix = (1 - w_mask) L_rank(track f, slip s, negatives n) + w_mask L_mask(expanded e, n).

    `e_QxD` are the features of the mask-expanded track pixels (the batch's `mask_uv`).
    """
    l_rank = rank_loss(f_PxD, s_P, n_MxD, temperature=temperature, f_mask_P=f_mask_P,
                       n_mask_M=n_mask_M)
    l_mask = mask_loss(e_QxD, n_MxD, temperature=temperature, f_mask_P=e_mask_Q,
                       n_mask_M=n_mask_M)
    return (1 - w_mask) * l_rank + w_mask * l_mask


def multimodal_loss(f_NxD, seg_N, z_SxD, *, gamma, f_mask_N=None, z_mask_S=None):
    """Two-way alignment of pixel features f and segment embeddings z; returns (mm, v2p, p2v).

    l_is = gamma f_i . z_s;  v2p = -(1/N) sum_i log softmax_s(l_i.)[seg_i];
    p2v = -(1/|K+|) sum_{s in K+} (1/|P_s|) sum_{i in P_s} log softmax_j(l_.s)[i];
    mm = (v2p + p2v) / 2. N counts valid pixels; K+ = valid segments with at least one valid
    pixel, P_s = the valid pixels of segment s. Softmaxes run over valid rows only. `z_mask_S`
    (an addition to the contract) marks padded segments. A pixel is valid when f_mask_N is set,
    0 <= seg_i < S and segment seg_i is valid; other pixels are ignored (seg = -1 pads).
    No valid pixel -> (0, 0, 0) with zero gradients.
    """
    f_NxD = _rows(f_NxD, 2, "f_NxD")
    z_SxD = _rows(z_SxD, 2, "z_SxD")
    seg_N = _rows(seg_N, 1, "seg_N")
    N, S = f_NxD.shape[0], z_SxD.shape[0]
    if z_SxD.shape[1] != f_NxD.shape[1]:
        raise ValueError(f"z_SxD width {z_SxD.shape[1]} != f_NxD width {f_NxD.shape[1]}")
    if seg_N.shape != (N,):
        raise ValueError(f"seg_N must have shape ({N},), got {seg_N.shape}")
    if not jnp.issubdtype(seg_N.dtype, jnp.integer):
        raise ValueError(f"seg_N must hold integer segment indices, got {seg_N.dtype}")
    dtype = _float_dtype(f_NxD, z_SxD)
    zero = jnp.zeros((), dtype)
    if N == 0 or S == 0:
        return zero, zero, zero
    zv_S = _valid(z_mask_S, S, "z_mask_S")
    in_range_N = (seg_N >= 0) & (seg_N < S)
    seg_N = jnp.clip(seg_N, 0, S - 1)
    pv_N = _valid(f_mask_N, N, "f_mask_N") & in_range_N & zv_S[seg_N]
    f_NxD = _zero_invalid(f_NxD.astype(dtype), pv_N)
    z_SxD = _zero_invalid(z_SxD.astype(dtype), zv_S)
    neg = _neg_big(dtype)

    l_NxS = gamma * (f_NxD @ z_SxD.T)
    # v2p: each pixel picks its segment among the valid segments.
    row_NxS = jax.nn.log_softmax(jnp.where(zv_S[None, :], l_NxS, neg), axis=1)
    v2p_N = jnp.take_along_axis(row_NxS, seg_N[:, None], axis=1)[:, 0]
    n_pix = jnp.sum(pv_N).astype(dtype)
    v2p = -jnp.sum(jnp.where(pv_N, v2p_N, 0)) / jnp.maximum(n_pix, 1)

    # p2v: each segment picks its pixels among all valid pixels, averaged within the segment.
    col_NxS = jax.nn.log_softmax(jnp.where(pv_N[:, None], l_NxS, neg), axis=0)
    p2v_N = jnp.take_along_axis(col_NxS, seg_N[:, None], axis=1)[:, 0]
    sums_S = jax.ops.segment_sum(jnp.where(pv_N, p2v_N, 0), seg_N, num_segments=S)
    counts_S = jax.ops.segment_sum(pv_N.astype(dtype), seg_N, num_segments=S)
    kplus_S = counts_S > 0
    per_seg_S = jnp.where(kplus_S, sums_S / jnp.maximum(counts_S, 1), 0)
    p2v = -jnp.sum(per_seg_S) / jnp.maximum(jnp.sum(kplus_S), 1).astype(dtype)
    return (v2p + p2v) / 2, v2p, p2v


def pinball_loss(q_NxK, y_N, *, quantiles: Sequence[float] = (0.1, 0.5, 0.9), mask_N=None):
    """sum_k rho_{tau_k}(y - q_k), rho_tau(u) = max(tau u, (tau - 1) u); mean over valid rows.

    No valid rows -> 0.
    """
    q_NxK = _rows(q_NxK, 2, "q_NxK")
    y_N = _rows(y_N, 1, "y_N")
    N, K = q_NxK.shape
    if K != len(quantiles):
        raise ValueError(f"q_NxK has {K} columns but {len(quantiles)} quantiles were given")
    if y_N.shape != (N,):
        raise ValueError(f"y_N must have shape ({N},), got {y_N.shape}")
    dtype = _float_dtype(q_NxK, y_N)
    valid_N = _valid(mask_N, N, "mask_N")
    q_NxK = _zero_invalid(q_NxK.astype(dtype), valid_N)
    y_N = _zero_invalid(y_N.astype(dtype), valid_N)
    tau_K = jnp.asarray(quantiles, dtype)
    u_NxK = y_N[:, None] - q_NxK
    rho_N = jnp.sum(jnp.maximum(tau_K * u_NxK, (tau_K - 1) * u_NxK), axis=1)
    return jnp.sum(jnp.where(valid_N, rho_N, 0)) / jnp.maximum(jnp.sum(valid_N), 1).astype(dtype)


def traversability(q_Nx3):
    """max(q90 - q10, q50) from (q10, q50, q90) in the last axis: high = hazardous."""
    q_Nx3 = jnp.asarray(q_Nx3)
    if q_Nx3.ndim < 1 or q_Nx3.shape[-1] != 3:
        raise ValueError(f"q_Nx3 must end in an axis of 3 (q10, q50, q90), got {q_Nx3.shape}")
    return jnp.maximum(q_Nx3[..., 2] - q_Nx3[..., 0], q_Nx3[..., 1])
