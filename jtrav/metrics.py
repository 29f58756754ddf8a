"""Evaluation metrics: hazard detection (AUROC, AP, P/R/F1, max-F1), Spearman, quantile coverage,
and a per-sol bootstrap of all of them.

Host-side NumPy (scikit-learn for the ROC/PR curves, SciPy for Spearman). "Unsafe" is the
positive class; a pixel is predicted unsafe when its hazard score is >= the threshold.

Bootstrap (`SolBootstrap`): test sols are resampled with replacement and the pixels keep their sol,
so a resample is a vector of per-sol counts and every metric becomes a *weighted* metric (a pixel's
weight = how often its sol was drawn). `Ranked` sorts a score once and then gives the weighted ROC /
PR statistics of any resample in O(N); `RankedPair` does the same for Spearman. Both equal the
scikit-learn / SciPy values on the replicated sample (tests check it, ties included). Distinct
count vectors are evaluated once (3 test sols have only 10 distinct resamples).

Degenerate input, by rule:
- Wrong shapes, NaN or infinite scores, labels other than 0/1 -> ValueError naming the argument.
- A metric the data cannot define is NaN, with a DegenerateMetricWarning saying why:
  AUROC needs both classes; AP, recall, F1 and max-F1 need at least one unsafe row; precision
  needs at least one predicted-unsafe row; Spearman needs 2+ rows and non-constant inputs;
  everything is NaN on empty input. With unsafe rows but no alarm, precision is NaN and
  recall = F1 = 0 (a detector that flags nothing has F1 0).
- `threshold_for_max_f1` raises ValueError when no row is unsafe (no threshold is better than
  another, and a NaN threshold would only fail later).
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.stats
from sklearn.metrics import average_precision_score, precision_recall_curve, roc_auc_score

__all__ = ["DegenerateMetricWarning", "hazard_metrics", "threshold_for_max_f1", "spearman",
           "quantile_coverage", "median_coverage", "Ranked", "RankedPair", "SolBootstrap", "interval"]

HAZARD_KEYS = ("auroc", "ap", "precision", "recall", "f1", "max_f1")


class DegenerateMetricWarning(UserWarning):
    """A metric came back NaN because the data cannot define it."""


def _undefined(metric, reason):
    warnings.warn(f"{metric} is NaN ({reason})", DegenerateMetricWarning, stacklevel=3)
    return float("nan")


def _finite_1d(x, name):
    x = np.asarray(x)
    if x.ndim != 1:
        raise ValueError(f"{name} must be 1-d, got shape {x.shape}")
    if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)
            or x.dtype == bool):
        raise ValueError(f"{name} must be numeric, got dtype {x.dtype}")
    x = x.astype(np.float64)
    bad = ~np.isfinite(x)
    if bad.any():
        raise ValueError(f"{name} holds {int(bad.sum())} NaN/inf values (first at index "
                         f"{int(np.argmax(bad))})")
    return x


def _scores_and_labels(score_N, unsafe_N):
    score_N = _finite_1d(score_N, "score_N")
    raw = np.asarray(unsafe_N)
    if raw.shape != score_N.shape:
        raise ValueError(f"unsafe_N has shape {raw.shape}, score_N has shape {score_N.shape}")
    if raw.dtype != bool:
        vals = _finite_1d(raw, "unsafe_N")
        if not np.all((vals == 0) | (vals == 1)):
            raise ValueError("unsafe_N must hold booleans or 0/1, got values "
                             f"{np.unique(vals)[:5].tolist()}")
        raw = vals == 1
    return score_N, raw


def _f1(precision, recall):
    denom = precision + recall
    return np.where(denom > 0, 2 * precision * recall / np.where(denom > 0, denom, 1), 0.0)


def _pr_curve(score_N, unsafe_N):
    """(f1, thresholds) over every distinct score; f1[k] is for predicting score >= thr[k]."""
    precision, recall, thresholds = precision_recall_curve(unsafe_N, score_N)
    # The last point (recall 0, precision 1) has no threshold.
    return _f1(precision[:-1], recall[:-1]), thresholds


def hazard_metrics(score_N, unsafe_N, *, threshold) -> dict:
    """AUROC, AP, precision/recall/F1 at `threshold` (unsafe = score >= threshold), max-F1.

    Returns a dict of Python floats keyed `auroc`, `ap`, `precision`, `recall`, `f1`, `max_f1`.
    Undefined metrics are NaN; one DegenerateMetricWarning lists them with the reasons.
    """
    score_N, unsafe_N = _scores_and_labels(score_N, unsafe_N)
    threshold = float(threshold)
    if not np.isfinite(threshold):
        raise ValueError(f"threshold must be finite, got {threshold}")
    nan, why = float("nan"), {}
    out = dict.fromkeys(HAZARD_KEYS, nan)
    n, n_unsafe = unsafe_N.size, int(unsafe_N.sum())
    if n == 0:
        why = dict.fromkeys(HAZARD_KEYS, "no rows (empty score_N)")
    else:
        alarm_N = score_N >= threshold
        tp = int(np.sum(alarm_N & unsafe_N))
        fp = int(np.sum(alarm_N & ~unsafe_N))
        fn = n_unsafe - tp
        if 0 < n_unsafe < n:
            out["auroc"] = float(roc_auc_score(unsafe_N, score_N))
        else:
            why["auroc"] = f"unsafe_N holds one class only ({n_unsafe} unsafe of {n})"
        if tp + fp:
            out["precision"] = tp / (tp + fp)
        else:
            why["precision"] = f"no score >= threshold {threshold:g}"
        if n_unsafe:
            out["ap"] = float(average_precision_score(unsafe_N, score_N))
            out["recall"] = tp / n_unsafe
            out["f1"] = 2 * tp / (2 * tp + fp + fn)
            out["max_f1"] = float(np.max(_pr_curve(score_N, unsafe_N)[0]))
        else:
            why.update(dict.fromkeys(("ap", "recall", "f1", "max_f1"), "no unsafe row"))
    if why:
        warnings.warn("hazard_metrics: " + "; ".join(f"{k} is NaN ({v})" for k, v in why.items()),
                      DegenerateMetricWarning, stacklevel=2)
    return out


def threshold_for_max_f1(score_N, unsafe_N) -> float:
    """The score threshold whose alarms (score >= it) give the highest F1; lowest among ties.

    Used to choose the operating point on the calibration sols. Raises ValueError when
    there is no unsafe row (or no row at all).
    """
    score_N, unsafe_N = _scores_and_labels(score_N, unsafe_N)
    if not unsafe_N.any():
        raise ValueError("cannot choose a threshold: unsafe_N holds no unsafe row "
                         f"({unsafe_N.size} rows)")
    f1_K, thr_K = _pr_curve(score_N, unsafe_N)
    # thresholds ascend, so the first maximum is the lowest threshold (the more cautious one).
    return float(thr_K[int(np.argmax(f1_K))])


def spearman(x_N, y_N) -> float:
    """Spearman rank correlation (ties get average ranks); NaN if undefined."""
    x_N, y_N = _finite_1d(x_N, "x_N"), _finite_1d(y_N, "y_N")
    if x_N.shape != y_N.shape:
        raise ValueError(f"x_N has shape {x_N.shape}, y_N has shape {y_N.shape}")
    if x_N.size < 2:
        return _undefined("spearman", f"needs 2+ rows, got {x_N.size}")
    for name, v in (("x_N", x_N), ("y_N", y_N)):
        if np.all(v == v[0]):
            return _undefined("spearman", f"{name} is constant")
    return float(scipy.stats.spearmanr(x_N, y_N).statistic)


def quantile_coverage(q_Nx3, y_N) -> float:
    """Fraction of y inside [q10, q90] (columns 0 and 2, both ends included); NaN if empty."""
    q_Nx3 = np.asarray(q_Nx3)
    if q_Nx3.ndim != 2 or q_Nx3.shape[1] != 3:
        raise ValueError(f"q_Nx3 must have shape (N, 3), got {q_Nx3.shape}")
    lo_N = _finite_1d(q_Nx3[:, 0], "q_Nx3[:, 0]")
    hi_N = _finite_1d(q_Nx3[:, 2], "q_Nx3[:, 2]")
    y_N = _finite_1d(y_N, "y_N")
    if y_N.shape != lo_N.shape:
        raise ValueError(f"y_N has shape {y_N.shape}, q_Nx3 has {lo_N.shape[0]} rows")
    if y_N.size == 0:
        return _undefined("quantile_coverage", "no rows")
    return float(np.mean((y_N >= lo_N) & (y_N <= hi_N)))


def median_coverage(q_Nx3, y_N) -> float:
    """Fraction of y at or below q50 (column 1): 0.5 for a calibrated median; NaN if empty."""
    q_Nx3 = np.asarray(q_Nx3)
    if q_Nx3.ndim != 2 or q_Nx3.shape[1] != 3:
        raise ValueError(f"q_Nx3 must have shape (N, 3), got {q_Nx3.shape}")
    med_N, y_N = _finite_1d(q_Nx3[:, 1], "q_Nx3[:, 1]"), _finite_1d(y_N, "y_N")
    if y_N.shape != med_N.shape:
        raise ValueError(f"y_N has shape {y_N.shape}, q_Nx3 has {med_N.shape[0]} rows")
    if y_N.size == 0:
        return _undefined("median_coverage", "no rows")
    return float(np.mean(y_N <= med_N))


# --- weighted statistics for the bootstrap ----------------------------------------------------------
RANKED_KEYS = ("auroc", "ap", "max_f1", "precision", "recall", "f1")


class Ranked:
    """One score sorted once: weighted AUROC, AP, max-F1 and P/R/F1 at a threshold in O(N) per weight.

    With unit weights the values equal `hazard_metrics` (scikit-learn's AUROC with ties counted
    one half, its step-wise AP over distinct thresholds); with integer weights they equal those of
    the sample with each row repeated weight times. Undefined values are NaN, silently (a
    bootstrap resample may hold one class only).
    """

    def __init__(self, score_N, unsafe_N, *, threshold=None):
        score_N, unsafe_N = _scores_and_labels(score_N, unsafe_N)
        self.order = np.argsort(-score_N, kind="stable")
        s = score_N[self.order]
        self.pos = unsafe_N[self.order].astype(np.float64)
        self.ends = np.flatnonzero(np.r_[s[1:] != s[:-1], True]) if s.size else np.zeros(0, int)
        # rows with score >= threshold are the first n_alarm of the descending order
        self.n_alarm = None if threshold is None else int(np.searchsorted(-s, -float(threshold), side="right"))
        self.n = s.size

    def stats(self, weight_N=None) -> np.ndarray:
        """[auroc, ap, max_f1, precision, recall, f1] (RANKED_KEYS) under per-row weights."""
        nan = np.full(len(RANKED_KEYS), np.nan)
        if self.n == 0:
            return nan
        w = np.ones(self.n) if weight_N is None else np.asarray(weight_N, np.float64)[self.order]
        wp = w * self.pos
        ctp, cfp = np.cumsum(wp), np.cumsum(w - wp)
        tp, fp = ctp[self.ends], cfp[self.ends]
        P, N = tp[-1], fp[-1]
        out = nan
        if P > 0 and N > 0:
            tp0, fp0 = np.r_[0.0, tp[:-1]], np.r_[0.0, fp[:-1]]
            out[0] = float(np.sum((fp - fp0) * (tp + tp0)) / (2 * P * N))
        if P > 0:
            prec = np.divide(tp, tp + fp, out=np.zeros_like(tp), where=(tp + fp) > 0)
            out[1] = float(np.sum((tp - np.r_[0.0, tp[:-1]]) / P * prec))
            out[2] = float(np.max(2 * tp / (P + tp + fp)))
        if self.n_alarm is not None:
            k = self.n_alarm
            a_tp, a_fp = (ctp[k - 1], cfp[k - 1]) if k else (0.0, 0.0)
            if a_tp + a_fp > 0:
                out[3] = a_tp / (a_tp + a_fp)
            if P > 0:
                out[4] = a_tp / P
                out[5] = 2 * a_tp / (P + a_tp + a_fp)
        return out


    def many(self, counts_BxG, group_N, *, max_steps: int | None = 4096) -> np.ndarray:
        """B x len(RANKED_KEYS): `stats` under weight_N = counts_BxG[b, group_N] for every b at once.

        AUROC (a G x G matrix of positive-of-sol-a over negative-of-sol-b wins, ties one half) and
        P / R / F1 at the threshold (per-sol alarm counts) are exact. AP and max-F1 change only at
        the tie groups that hold a positive; with more than `max_steps` of those (None: no limit),
        consecutive ones are merged into max_steps equal-count blocks, i.e. AP's precision is read
        at the end of each block of ~P/max_steps positives, as if their scores were tied (an AP
        error well below the bootstrap spread; `tests/test_metrics.py` bounds it)."""
        C = np.asarray(counts_BxG, np.float64)
        B, G = C.shape
        out = np.full((B, len(RANKED_KEYS)), np.nan)
        if self.n == 0:
            return out
        g_sorted = np.asarray(group_N)[self.order]
        grp_of_row = np.searchsorted(self.ends, np.arange(self.n))  # tie group of each sorted row
        kp = np.unique(grp_of_row[self.pos > 0])  # tie groups holding a positive
        end_k, prev_k = self.ends[kp], np.where(kp > 0, self.ends[np.maximum(kp - 1, 0)], -1)
        CP, CN, CNprev = (np.zeros((kp.size, G)) for _ in range(3))
        tot_p, tot_n, alarm_p, alarm_n = (np.zeros(G) for _ in range(4))
        for g in range(G):
            in_g = g_sorted == g
            cp, cn = np.cumsum(self.pos * in_g), np.cumsum((1 - self.pos) * in_g)
            CP[:, g], CN[:, g] = cp[end_k], cn[end_k]
            CNprev[:, g] = np.where(prev_k >= 0, cn[np.maximum(prev_k, 0)], 0)
            tot_p[g], tot_n[g] = cp[-1], cn[-1]
            if self.n_alarm:
                alarm_p[g], alarm_n[g] = cp[self.n_alarm - 1], cn[self.n_alarm - 1]
        # no positive lies between two positive groups: the count before group k is that of the last one
        CPprev = np.vstack([np.zeros((1, G)), CP[:-1]])
        P, N = C @ tot_p, C @ tot_n
        # AUROC: a positive in group k beats the negatives after k and ties half of those in k
        M_GxG = (CP - CPprev).T @ ((tot_n[None] - CN) + 0.5 * (CN - CNprev))
        with np.errstate(invalid="ignore", divide="ignore"):
            auc = np.einsum("bg,gh,bh->b", C, M_GxG, C) / (P * N)
        out[:, 0] = np.where((P > 0) & (N > 0), auc, np.nan)
        if max_steps is not None and kp.size > max_steps:
            keep = np.unique(np.linspace(0, kp.size - 1, int(max_steps)).round().astype(np.int64))
            CP, CN = CP[keep], CN[keep]
            CPprev = np.vstack([np.zeros((1, G)), CP[:-1]])
        CT, dP = CP + CN, CP - CPprev  # rows at or above each step; positives gained at it
        step = max(1, int(2e6 // max(len(CP), 1)))
        for lo in range(0, B, step):
            c = C[lo:lo + step].T  # G x b
            tp, tot = CP @ c, CT @ c
            p = P[lo:lo + step]
            prec = np.divide(tp, tot, out=np.zeros_like(tp), where=tot > 0)
            ap = np.einsum("kb,kb->b", dP @ c, prec)
            f1 = (np.max(np.divide(2 * tp, p[None] + tot, out=np.zeros_like(tp), where=p[None] + tot > 0), axis=0)
                  if len(CP) else np.zeros(len(p)))
            with np.errstate(invalid="ignore", divide="ignore"):
                out[lo:lo + step, 1] = np.where(p > 0, ap / p, np.nan)
            out[lo:lo + step, 2] = np.where(p > 0, f1, np.nan)
        if self.n_alarm is not None:
            a_tp, a_fp = C @ alarm_p, C @ alarm_n
            with np.errstate(invalid="ignore", divide="ignore"):
                out[:, 3] = np.where(a_tp + a_fp > 0, a_tp / (a_tp + a_fp), np.nan)
                out[:, 4] = np.where(P > 0, a_tp / P, np.nan)
                out[:, 5] = np.where(P > 0, 2 * a_tp / (P + a_tp + a_fp), np.nan)
        return out


class RankedPair:
    """Spearman rho of (x, y) under per-row weights, both sorted once.

    Ranks are the mid-ranks of the weighted sample (a tie group occupying weighted positions
    c+1 .. c+W gets c + (W + 1) / 2), then a weighted Pearson correlation: with integer weights this
    is scipy.stats.spearmanr of the sample with each row repeated weight times.
    """

    def __init__(self, x_N, y_N):
        x_N, y_N = _finite_1d(x_N, "x_N"), _finite_1d(y_N, "y_N")
        if x_N.shape != y_N.shape:
            raise ValueError(f"x_N has shape {x_N.shape}, y_N has shape {y_N.shape}")
        self.n = x_N.size
        self.groups = [np.unique(v, return_inverse=True)[1].ravel() for v in (x_N, y_N)]

    def _ranks(self, gid, w):
        Wg = np.bincount(gid, weights=w)
        return (np.cumsum(Wg) - Wg + (Wg + 1) / 2)[gid]

    def rho(self, weight_N=None) -> float:
        if self.n < 2:
            return float("nan")
        w = np.ones(self.n) if weight_N is None else np.asarray(weight_N, np.float64)
        rx, ry = (self._ranks(g, w) for g in self.groups)
        W = w.sum()
        if W <= 0:
            return float("nan")
        dx, dy = rx - np.sum(w * rx) / W, ry - np.sum(w * ry) / W
        vx, vy = np.sum(w * dx * dx), np.sum(w * dy * dy)
        if vx <= 1e-12 * W * W or vy <= 1e-12 * W * W:
            return float("nan")
        return float(np.sum(w * dx * dy) / np.sqrt(vx * vy))


    def many(self, counts_BxG, group_N) -> np.ndarray:
        """B values of `rho` under weight_N = counts_BxG[b, group_N], all at once and exactly.

        A row's weighted mid-rank is linear in the per-sol counts c: R_i = A_i . c + 1/2, with
        A_ig = (rows of sol g below x_i) + (rows of sol g tied with x_i) / 2. So every weighted sum
        of the correlation is a polynomial in c of degree <= 3 whose coefficients (G x G x G at
        most) are summed once over the rows."""
        C = np.asarray(counts_BxG, np.float64)
        B, G = C.shape
        if self.n < 2:
            return np.full(B, np.nan)
        order = np.argsort(np.asarray(group_N), kind="stable")
        grp = np.asarray(group_N)[order]
        bounds = np.searchsorted(grp, np.arange(G + 1))  # rows of sol g: bounds[g]:bounds[g+1]
        A = []
        for gid in self.groups:  # x then y, as dense tie-group ranks 0..T-1
            gid = gid[order]
            T = int(gid.max()) + 1
            cnt_TxG = np.bincount(gid * G + grp, minlength=T * G).reshape(T, G).astype(np.float64)
            below_TxG = np.cumsum(cnt_TxG, axis=0) - cnt_TxG
            A.append(below_TxG[gid] + 0.5 * cnt_TxG[gid])
        Ax, Ay = A
        n_g = np.diff(bounds).astype(np.float64)
        part = lambda a, g: a[bounds[g]:bounds[g + 1]]
        Sx = np.stack([part(Ax, g).sum(0) for g in range(G)])  # G x G: sol of the row, count
        Sy = np.stack([part(Ay, g).sum(0) for g in range(G)])
        Q = {k: np.stack([part(a, g).T @ part(b, g) for g in range(G)])
             for k, (a, b) in {"xy": (Ax, Ay), "xx": (Ax, Ax), "yy": (Ay, Ay)}.items()}
        W = C @ n_g
        quad = lambda M: np.einsum("bg,gh,bh->b", C, M, C)
        cub = lambda T: np.einsum("bg,bh,bk,ghk->b", C, C, C, T, optimize=True)
        sx, sy = quad(Sx) + 0.5 * W, quad(Sy) + 0.5 * W
        sxy = cub(Q["xy"]) + 0.5 * quad(Sx + Sy) + 0.25 * W
        sxx = cub(Q["xx"]) + quad(Sx) + 0.25 * W
        syy = cub(Q["yy"]) + quad(Sy) + 0.25 * W
        with np.errstate(invalid="ignore", divide="ignore"):
            cov = sxy / W - sx * sy / W**2
            vx, vy = sxx / W - (sx / W) ** 2, syy / W - (sy / W) ** 2
            rho = cov / np.sqrt(vx * vy)
            tiny = 1e-9 * (W**2)
        return np.where((W > 0) & (vx > tiny) & (vy > tiny), np.clip(rho, -1, 1), np.nan)


class SolBootstrap:
    """Resamples of whole sols (with replacement), shared by every statistic of one evaluation.

    `counts_BxG[b, g]` = how often sol `sols[g]` was drawn in resample b (G draws of G sols,
    seeded). `run(stat, sol_N)` evaluates `stat(weight_N) -> 1-d array` once per distinct count
    vector, with weight_N = the count of each row's sol, and returns the B x K values; statistics
    run on the same resamples are paired (a difference of two is the bootstrap of the difference).
    """

    def __init__(self, sols, *, n_boot: int = 1000, seed: int = 0):
        self.sols = np.unique(np.asarray(sols))
        if self.sols.size == 0:
            raise ValueError("SolBootstrap: no sols to resample")
        if n_boot < 1:
            raise ValueError(f"n_boot must be >= 1, got {n_boot}")
        G = self.sols.size
        self.counts_BxG = np.random.default_rng(seed).multinomial(G, np.full(G, 1.0 / G), size=int(n_boot))
        self._uniq, inv = np.unique(self.counts_BxG, axis=0, return_inverse=True)
        self._inv = np.asarray(inv).ravel()
        self.n_boot, self.seed = int(n_boot), int(seed)

    @property
    def n_distinct(self) -> int:
        return len(self._uniq)

    def _positions(self, sol_N):
        pos_N = np.searchsorted(self.sols, np.asarray(sol_N))
        if pos_N.size and (pos_N.max() >= self.sols.size or np.any(self.sols[pos_N] != np.asarray(sol_N))):
            raise ValueError("SolBootstrap.run: sol_N holds a sol that is not one of the resampled sols")
        return pos_N

    def ranked(self, ranked: "Ranked", sol_N) -> np.ndarray:
        """B x len(RANKED_KEYS) resample values of a Ranked score (its rows' sols `sol_N`)."""
        return ranked.many(self._uniq, self._positions(sol_N))[self._inv]

    def spearman(self, pair: "RankedPair", sol_N) -> np.ndarray:
        """B resample values of a RankedPair's rho."""
        return pair.many(self._uniq, self._positions(sol_N))[self._inv]

    def run(self, stat, sol_N) -> np.ndarray:
        pos_N = self._positions(sol_N)
        vals = np.array([np.atleast_1d(np.asarray(stat(u[pos_N].astype(np.float64)), np.float64))
                         for u in self._uniq])
        return vals[self._inv]


def interval(values_B, *, level: float = 0.95) -> tuple[float, float]:
    """Percentile interval of the finite bootstrap values (NaN, NaN if none is finite)."""
    v = np.asarray(values_B, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    a = 100 * (1 - level) / 2
    lo, hi = np.percentile(v, [a, 100 - a])
    return float(lo), float(hi)
