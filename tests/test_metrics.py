"""jtrav.metrics on hand-computable cases, degenerate input, and a brute-force threshold scan."""

import itertools
import math
import warnings

import numpy as np
import pytest

from jtrav import metrics
from jtrav.metrics import DegenerateMetricWarning

SCORE = np.array([0.1, 0.4, 0.35, 0.8])
UNSAFE = np.array([0, 0, 1, 1])


def test_hazard_metrics_by_hand():
    m = metrics.hazard_metrics(SCORE, UNSAFE, threshold=0.35)
    # pairs (unsafe, safe) ranked correctly: (0.35 > 0.1), (0.8 > 0.1), (0.8 > 0.4) -> 3 of 4
    assert m["auroc"] == pytest.approx(0.75)
    # ranked by score: 0.8 (unsafe, P = 1), 0.4, 0.35 (unsafe, P = 2/3): AP = (1 + 2/3) / 2
    assert m["ap"] == pytest.approx(5 / 6)
    # alarms at >= 0.35: 0.4, 0.35, 0.8 -> tp 2, fp 1, fn 0
    assert m["precision"] == pytest.approx(2 / 3)
    assert m["recall"] == 1.0
    assert m["f1"] == pytest.approx(0.8)
    # thresholds 0.8: F1 2/3; 0.4: 1/2; 0.35: 4/5; 0.1: 2/3
    assert m["max_f1"] == pytest.approx(0.8)
    assert set(m) == set(metrics.HAZARD_KEYS) and all(type(v) is float for v in m.values())


def test_threshold_is_inclusive_and_max_f1_threshold():
    m = metrics.hazard_metrics(SCORE, UNSAFE.astype(bool), threshold=0.8)
    assert (m["precision"], m["recall"]) == (1.0, 0.5)  # 0.8 itself counts as an alarm
    assert metrics.threshold_for_max_f1(SCORE, UNSAFE) == pytest.approx(0.35)
    # ties in F1 go to the lowest threshold: both 0.5 and 0.2 give F1 = 2/3 here
    assert metrics.threshold_for_max_f1([0.2, 0.5, 0.1], [1, 0, 0]) == pytest.approx(0.2)


def test_tied_scores_and_perfect_separation():
    m = metrics.hazard_metrics([0.5, 0.5], [0, 1], threshold=0.5)
    assert m["auroc"] == 0.5 and m["ap"] == 0.5 and m["precision"] == 0.5 and m["recall"] == 1
    with pytest.warns(DegenerateMetricWarning, match=r"^hazard_metrics: precision is NaN \(no "):
        m = metrics.hazard_metrics([0.9, 0.1, 0.7, 0.2], [1, 0, 1, 0], threshold=0.95)
    assert m["auroc"] == 1.0 and m["ap"] == 1.0 and m["max_f1"] == 1.0
    assert math.isnan(m["precision"]) and m["recall"] == 0.0 and m["f1"] == 0.0


def brute_force(score, unsafe, threshold):
    alarm = score >= threshold
    tp, fp = np.sum(alarm & unsafe), np.sum(alarm & ~unsafe)
    fn = np.sum(~alarm & unsafe)
    f1s = []
    for t in np.unique(score):
        a = score >= t
        f1s.append(2 * np.sum(a & unsafe) / (2 * np.sum(a & unsafe) + np.sum(a & ~unsafe)
                                              + np.sum(~a & unsafe)))
    pos, neg = score[unsafe], score[~unsafe]
    auroc = np.mean([1.0 if p > q else 0.5 if p == q else 0.0
                     for p, q in itertools.product(pos, neg)])
    return dict(auroc=auroc, precision=tp / (tp + fp), recall=tp / (tp + fn),
                f1=2 * tp / (2 * tp + fp + fn), max_f1=max(f1s),
                best=np.unique(score)[int(np.argmax(f1s))])


def test_against_brute_force_on_random_tied_scores():
    rng = np.random.default_rng(0)
    score = np.round(rng.uniform(size=60), 1)  # many ties
    unsafe = rng.uniform(size=60) < 0.5 * score + 0.1
    want = brute_force(score, unsafe, 0.5)
    got = metrics.hazard_metrics(score, unsafe, threshold=0.5)
    for k in ("auroc", "precision", "recall", "f1", "max_f1"):
        assert got[k] == pytest.approx(want[k]), k
    assert metrics.threshold_for_max_f1(score, unsafe) == pytest.approx(want["best"])


def test_one_class_and_empty_give_nan_with_reason():
    with pytest.warns(DegenerateMetricWarning, match="auroc is NaN.*one class.*max_f1 is NaN"):
        m = metrics.hazard_metrics([0.2, 0.7], [0, 0], threshold=0.5)
    assert math.isnan(m["auroc"]) and math.isnan(m["ap"]) and math.isnan(m["recall"])
    assert math.isnan(m["f1"]) and math.isnan(m["max_f1"]) and m["precision"] == 0.0
    with pytest.warns(DegenerateMetricWarning, match="one class"):
        m = metrics.hazard_metrics([0.2, 0.7], [1, 1], threshold=0.5)
    assert math.isnan(m["auroc"]) and m["ap"] == 1.0
    assert (m["precision"], m["recall"], m["f1"], m["max_f1"]) == (1.0, 0.5, 2 / 3, 1.0)
    with pytest.warns(DegenerateMetricWarning, match="empty"):
        m = metrics.hazard_metrics([], [], threshold=0.5)
    assert all(math.isnan(v) for v in m.values())
    with pytest.raises(ValueError, match="no unsafe row"):
        metrics.threshold_for_max_f1([0.1, 0.2], [0, 0])


def test_bad_input_raises_naming_the_argument():
    with pytest.raises(ValueError, match="score_N holds 1 NaN"):
        metrics.hazard_metrics([0.1, np.nan], [0, 1], threshold=0.5)
    with pytest.raises(ValueError, match="unsafe_N has shape"):
        metrics.hazard_metrics([0.1, 0.2], [0, 1, 1], threshold=0.5)
    with pytest.raises(ValueError, match="0/1"):
        metrics.hazard_metrics([0.1, 0.2], [0, 2], threshold=0.5)
    with pytest.raises(ValueError, match="threshold"):
        metrics.hazard_metrics([0.1, 0.2], [0, 1], threshold=float("nan"))
    with pytest.raises(ValueError, match="y_N holds"):
        metrics.spearman([1, 2], [1, np.inf])
    with pytest.raises(ValueError, match="q_Nx3"):
        metrics.quantile_coverage(np.zeros((3, 2)), np.zeros(3))


def test_spearman_by_hand():
    # ranks differ by 1 at two places: rho = 1 - 6 * 2 / (4 * 15) = 0.8
    assert metrics.spearman([1, 2, 3, 4], [10, 30, 20, 40]) == pytest.approx(0.8)
    assert metrics.spearman([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    # ties: x ranks (1, 2.5, 2.5, 4) against y ranks (1, 2, 3, 4): Pearson of the ranks
    rx, ry = np.array([1, 2.5, 2.5, 4]), np.arange(1, 5.0)
    assert metrics.spearman([0, 5, 5, 9], [1, 2, 3, 4]) == pytest.approx(np.corrcoef(rx, ry)[0, 1])
    with pytest.warns(DegenerateMetricWarning, match="constant"):
        assert math.isnan(metrics.spearman([1, 1, 1], [1, 2, 3]))
    with pytest.warns(DegenerateMetricWarning, match="2\\+ rows"):
        assert math.isnan(metrics.spearman([1], [2]))


def test_quantile_coverage_by_hand():
    q = np.array([[0.0, 0.1, 0.2], [0.1, 0.2, 0.3], [0.2, 0.3, 0.4], [0.0, 0.0, 0.0]])
    y = np.array([0.2, 0.05, 0.3, 0.0])  # inside (edge), below, inside, inside (zero width)
    assert metrics.quantile_coverage(q, y) == 0.75
    with pytest.warns(DegenerateMetricWarning):
        assert math.isnan(metrics.quantile_coverage(np.zeros((0, 3)), np.zeros(0)))


def test_no_warning_on_ordinary_input():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        metrics.hazard_metrics(SCORE, UNSAFE, threshold=0.35)
        metrics.spearman([1, 2, 3], [1, 3, 2])


# --- weighted statistics of the bootstrap against scikit-learn / SciPy on the replicated sample -----
def _tied(rng, n):
    score = np.round(rng.uniform(size=n), 1)  # ~11 distinct values: many ties
    unsafe = rng.uniform(size=n) < 0.3 + 0.4 * score
    return score, unsafe


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ranked_matches_sklearn_with_ties_and_weights(seed):
    from sklearn.metrics import average_precision_score, roc_auc_score

    rng = np.random.default_rng(seed)
    score, unsafe = _tied(rng, 200)
    thr = 0.5
    r = metrics.Ranked(score, unsafe, threshold=thr)
    got = dict(zip(metrics.RANKED_KEYS, r.stats()))
    want = metrics.hazard_metrics(score, unsafe, threshold=thr)
    for k in metrics.RANKED_KEYS:
        assert got[k] == pytest.approx(want[k], abs=1e-12), k
    w = rng.integers(0, 4, size=200)  # integer weights = rows repeated, zeros dropped
    rep = np.repeat(np.arange(200), w)
    got = dict(zip(metrics.RANKED_KEYS, r.stats(w)))
    assert got["auroc"] == pytest.approx(roc_auc_score(unsafe[rep], score[rep]), abs=1e-12)
    assert got["ap"] == pytest.approx(average_precision_score(unsafe[rep], score[rep]), abs=1e-12)
    want = metrics.hazard_metrics(score[rep], unsafe[rep], threshold=thr)
    for k in ("max_f1", "precision", "recall", "f1"):
        assert got[k] == pytest.approx(want[k], abs=1e-12), k


def test_ranked_one_class_is_nan_silently():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        v = dict(zip(metrics.RANKED_KEYS, metrics.Ranked([0.1, 0.2, 0.3], [0, 1, 1], threshold=0.2).stats([1, 0, 0])))
    assert math.isnan(v["auroc"]) and math.isnan(v["ap"]) and math.isnan(v["recall"])


@pytest.mark.parametrize("seed", [0, 1])
def test_ranked_pair_matches_scipy_spearman_with_ties_and_weights(seed):
    import scipy.stats

    rng = np.random.default_rng(seed)
    x, y = np.round(rng.uniform(size=150), 1), np.round(rng.normal(size=150), 0)
    p = metrics.RankedPair(x, y)
    assert p.rho() == pytest.approx(scipy.stats.spearmanr(x, y).statistic, abs=1e-12)
    w = rng.integers(0, 3, size=150)
    rep = np.repeat(np.arange(150), w)
    assert p.rho(w) == pytest.approx(scipy.stats.spearmanr(x[rep], y[rep]).statistic, abs=1e-12)
    assert math.isnan(metrics.RankedPair([1, 1, 1], [1, 2, 3]).rho())


def test_median_coverage_by_hand():
    q = np.array([[0.0, 0.1, 0.2], [0.0, 0.2, 0.3], [0.0, 0.3, 0.4]])
    assert metrics.median_coverage(q, np.array([0.1, 0.25, 0.0])) == pytest.approx(2 / 3)  # edge counts


def test_bootstrap_is_seeded_and_resamples_whole_sols():
    sols = np.repeat([3, 7, 9, 11], 5)
    a = metrics.SolBootstrap(sols, n_boot=200, seed=4)
    b = metrics.SolBootstrap(sols, n_boot=200, seed=4)
    c = metrics.SolBootstrap(sols, n_boot=200, seed=5)
    assert np.array_equal(a.counts_BxG, b.counts_BxG) and not np.array_equal(a.counts_BxG, c.counts_BxG)
    assert np.all(a.counts_BxG.sum(1) == 4) and a.n_distinct <= 35  # C(7, 4) multisets of 4 sols
    # weights are the counts of each row's sol, constant within a sol
    seen = a.run(lambda w: w, sols)
    for row, cnt in zip(seen, a.counts_BxG):
        assert np.array_equal(row, np.repeat(cnt, 5))
    with pytest.raises(ValueError, match="not one of"):
        a.run(lambda w: w.sum(), np.array([3, 4]))


def test_bootstrap_interval_contains_point_and_paired_difference_of_identical_is_zero():
    rng = np.random.default_rng(0)
    sols = np.repeat(np.arange(8), 40)
    score, unsafe = _tied(rng, sols.size)
    boot = metrics.SolBootstrap(sols, n_boot=1000, seed=0)
    r1, r2 = metrics.Ranked(score, unsafe), metrics.Ranked(score.copy(), unsafe)
    v1, v2 = boot.run(r1.stats, sols), boot.run(r2.stats, sols)
    point = r1.stats()[0]
    lo, hi = metrics.interval(v1[:, 0])
    assert lo <= point <= hi and hi - lo > 0
    d = v1 - v2
    assert np.all(d[np.isfinite(d)] == 0.0)
    assert metrics.interval(d[:, 0]) == (0.0, 0.0)
    # a constant statistic has a zero-width interval; all-NaN gives NaN
    assert metrics.interval(np.full(10, 0.3)) == (pytest.approx(0.3), pytest.approx(0.3))
    assert all(math.isnan(v) for v in metrics.interval(np.full(3, np.nan)))


def test_bootstrap_of_many_distinct_resamples_is_fast():
    import time

    rng = np.random.default_rng(1)
    sols = rng.integers(0, 12, size=100_000)  # 12 sols: every resample is distinct
    score, unsafe = _tied(rng, sols.size)
    score = score + rng.uniform(size=sols.size) * 1e-3
    r = metrics.Ranked(score, unsafe, threshold=0.5)
    p = metrics.RankedPair(score, rng.uniform(size=sols.size))
    boot = metrics.SolBootstrap(sols, n_boot=1000, seed=0)
    assert boot.n_distinct == 1000
    t0 = time.process_time()  # CPU time: the machine is shared
    boot.ranked(r, sols)
    boot.spearman(p, sols)
    # measured ~0.3 s of CPU (one thread) for both; the O(N)-per-resample path took ~15 s
    assert time.process_time() - t0 < 8


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_all_resamples_at_once_equal_one_at_a_time(seed):
    # Ranked.many / RankedPair.many (the bootstrap's fast path) against the per-weight O(N) versions,
    # themselves checked against scikit-learn / SciPy above; ties, empty sols and one-class resamples
    rng = np.random.default_rng(seed)
    sol = rng.integers(0, 5, 300)
    score, unsafe = _tied(rng, 300)
    unsafe[sol == 4] = False  # a sol without any unsafe row: resamples of it alone have no AUROC
    boot = metrics.SolBootstrap(sol, n_boot=60, seed=seed)
    r = metrics.Ranked(score, unsafe, threshold=0.5)
    slow, fast = boot.run(r.stats, sol), boot.ranked(r, sol)
    assert np.array_equal(np.isnan(slow), np.isnan(fast))
    np.testing.assert_allclose(fast[np.isfinite(fast)], slow[np.isfinite(slow)], rtol=0, atol=1e-12)
    x, y = np.round(rng.uniform(size=300), 1), np.round(rng.normal(size=300))
    p = metrics.RankedPair(x, y)
    slow, fast = boot.run(lambda w: [p.rho(w)], sol)[:, 0], boot.spearman(p, sol)
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-10)


def test_merged_steps_change_ap_and_max_f1_by_little_and_auroc_not_at_all():
    rng = np.random.default_rng(5)
    sol = rng.integers(0, 6, 20_000)
    score = rng.normal(size=sol.size)
    unsafe = rng.uniform(size=sol.size) < 1 / (1 + np.exp(-2 * score))
    boot = metrics.SolBootstrap(sol, n_boot=100, seed=0)
    r = metrics.Ranked(score, unsafe, threshold=0.0)
    pos = boot._positions(sol)
    exact, merged = r.many(boot.counts_BxG, pos, max_steps=None), r.many(boot.counts_BxG, pos, max_steps=256)
    assert np.array_equal(exact[:, [0, 3, 4, 5]], merged[:, [0, 3, 4, 5]])
    assert np.max(np.abs(exact[:, 1:3] - merged[:, 1:3])) < 2e-3
    assert np.max(np.abs(exact[:, 1:3] - merged[:, 1:3])) > 0  # the merge did happen
