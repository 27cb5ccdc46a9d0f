"""Small statistics used by every study: t-intervals over seeds and differences of means, and the
few-seed RL aggregates of rliable (Agarwal et al., NeurIPS 2021): the interquartile mean with
stratified-bootstrap intervals, the probability of improvement, performance profiles; and the
number of seeds a two-sample comparison needs for a given power.

rliable itself is not a dependency (archived, and it pulls in ``arch``); its estimators are a few
lines on ``scipy.stats``: the IQM is ``scipy.stats.trim_mean(x, 0.25)`` over all runs of all tasks,
the stratified bootstrap resamples the runs of each task independently (``scipy.stats.bootstrap``
with one sample per task does exactly that), and the probability of improvement is the
Mann–Whitney statistic U/(n·m) averaged over tasks (ties count ½).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats as _st


@dataclass(frozen=True)
class Interval:
    """A mean (or effect) with a two-sided confidence interval [low, high] at ``level``.

    ``p``: the two-sided p-value of the test that goes with the interval (NaN where none was made);
    ``family``: the number of comparisons the interval's level was Bonferroni-corrected for (1: none),
    so ``level`` is the per-comparison level actually used, 1 − (1 − nominal)/family."""

    mean: float
    low: float
    high: float
    n: int
    level: float = 0.95
    p: float = math.nan
    family: int = 1

    @property
    def effect(self) -> float:
        """The point estimate (``mean``; for a ratio interval, the ratio)."""
        return self.mean

    @property
    def half_width(self) -> float:
        return 0.5 * (self.high - self.low)

    def excludes(self, value: float) -> bool:
        """Whether ``value`` lies outside [low, high] (False for a degenerate or NaN interval)."""
        return self.n >= 2 and self.low < self.high and not (self.low <= value <= self.high)

    def format(self, digits: int = 3) -> str:
        if self.n < 2:
            return f"{self.mean:.{digits}g} (n={self.n})"
        return f"{self.mean:.{digits}g} ± {self.half_width:.{digits}g}"


def mean_interval(values, level: float = 0.95) -> Interval:
    """Student-t interval for the mean of independent samples (e.g. one value per seed).

    With a single sample the interval is degenerate (low = high = mean); NaNs are dropped.
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    n = x.size
    if n == 0:
        return Interval(float("nan"), float("nan"), float("nan"), 0, level)
    m = float(x.mean())
    if n < 2:
        return Interval(m, m, m, n, level)
    half = float(_st.t.ppf(0.5 + level / 2, n - 1) * x.std(ddof=1) / np.sqrt(n))
    return Interval(m, m - half, m + half, n, level)


def log_interval(values, level: float = 0.95) -> Interval:
    """Geometric mean of positive errors with a t-interval computed on the log scale (positive).

    Non-finite and non-positive values are dropped (an error of exactly 0 has no logarithm)."""
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x) & (x > 0)]
    if x.size == 0:
        return Interval(math.nan, math.nan, math.nan, 0, level)
    i = mean_interval(np.log(x), level)
    return Interval(math.exp(i.mean), math.exp(i.low), math.exp(i.high), i.n, level)


def difference_interval(a, b, level: float = 0.95) -> Interval:
    """Welch interval for mean(a) − mean(b) with unequal variances (independent seeds)."""
    x = np.asarray(a, dtype=np.float64).ravel()
    y = np.asarray(b, dtype=np.float64).ravel()
    x, y = x[np.isfinite(x)], y[np.isfinite(y)]
    d = float(x.mean() - y.mean()) if x.size and y.size else float("nan")
    if x.size < 2 or y.size < 2:
        return Interval(d, d, d, min(x.size, y.size), level)
    vx, vy = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    se = np.sqrt(vx + vy)
    if se == 0.0:
        return Interval(d, d, d, min(x.size, y.size), level)
    dof = (vx + vy) ** 2 / (vx**2 / (x.size - 1) + vy**2 / (y.size - 1))
    half = float(_st.t.ppf(0.5 + level / 2, dof) * se)
    return Interval(d, d - half, d + half, min(x.size, y.size), level)


def corrected_level(level: float, family_size: int) -> float:
    """Bonferroni's per-comparison level for a family of ``family_size`` comparisons at ``level``:
    1 − (1 − level)/m, so that all m intervals hold together with probability ≥ ``level``."""
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level!r}")
    m = int(family_size)
    if m < 1 or m != family_size:
        raise ValueError(f"family_size must be an integer >= 1, got {family_size!r}")
    return 1.0 - (1.0 - level) / m


def _paired(x, y) -> tuple[np.ndarray, np.ndarray]:
    """x and y as 1-D float arrays of equal length with every pair holding a NaN or inf dropped."""
    a = np.asarray(x, dtype=np.float64).ravel()
    b = np.asarray(y, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"paired samples need equal lengths, got {a.size} and {b.size}")
    keep = np.isfinite(a) & np.isfinite(b)
    return a[keep], b[keep]


def _t_from_differences(d: np.ndarray, level: float) -> tuple[float, float, float, float]:
    """(mean, low, high, p) of the one-sample t interval and two-sided t-test of mean(d) = 0.
    Fewer than 2 differences: a degenerate interval and p = NaN. Zero spread: degenerate interval,
    p = 0 if the mean differs from 0 and 1 if it is 0 (the t statistic is ±∞ or 0/0 → no evidence)."""
    n = d.size
    if n == 0:
        return math.nan, math.nan, math.nan, math.nan
    m = float(d.mean())
    if n < 2:
        return m, m, m, math.nan
    se = float(d.std(ddof=1) / np.sqrt(n))
    if se == 0.0:
        return m, m, m, (0.0 if m != 0.0 else 1.0)
    half = float(_st.t.ppf(0.5 + level / 2, n - 1) * se)
    p = float(2 * _st.t.sf(abs(m) / se, n - 1))
    return m, m - half, m + half, p


def paired_difference_interval(x, y, level: float = 0.95, *, family_size: int = 1) -> Interval:
    """Paired t interval for mean(x_k − y_k), where x_k and y_k share seed k's keys, with the two-sided
    p-value of the paired t-test. Pairs holding a NaN are dropped pairwise (n = pairs used).
    ``family_size`` = m: the interval is at Bonferroni's level 1 − (1 − level)/m (see :func:`holm`);
    the p-value is the raw one (correct a family's p-values with :func:`holm`)."""
    lv = corrected_level(level, family_size)
    a, b = _paired(x, y)
    m, lo, hi, p = _t_from_differences(a - b, lv)
    return Interval(m, lo, hi, int(a.size), lv, p, int(family_size))


def paired_log_ratio_interval(x, y, level: float = 0.95, *, family_size: int = 1) -> Interval:
    """The ratio of geometric means of paired positive samples, exp(mean_k(log x_k − log y_k)), with
    the paired t interval on the log-ratios mapped back by exp (so [low, high] is an interval for the
    ratio, and excludes 1 exactly when the paired t-test of mean log-ratio = 0 rejects at ``level``),
    and that test's two-sided p-value in ``p``.

    Seed k of x and of y must share keys (same data, same initialisation): that is what makes the
    differences paired. Pairs where either value is NaN or ±inf are dropped pairwise, n = pairs used.
    A finite value ≤ 0 has no logarithm and raises ValueError. ``family_size`` = m gives Bonferroni's
    level 1 − (1 − level)/m: the m intervals hold simultaneously with probability ≥ ``level``, and the
    interval of the smallest p-value excludes 1 exactly when Holm's first step rejects it (Holm's later
    steps are less strict than Bonferroni, so a Holm-significant comparison may still have a
    Bonferroni interval that touches 1: the interval is the conservative statement). The p-value is
    the raw one: correct a family's p-values with :func:`holm`."""
    lv = corrected_level(level, family_size)
    a, b = _paired(x, y)
    if np.any(a <= 0) or np.any(b <= 0):
        raise ValueError("paired_log_ratio_interval needs positive samples (a log-ratio of a value "
                         "<= 0 is undefined)")
    m, lo, hi, p = _t_from_differences(np.log(a) - np.log(b), lv)
    return Interval(math.exp(m), math.exp(lo), math.exp(hi), int(a.size), lv, p, int(family_size))


def holm(pvalues) -> np.ndarray:
    """Holm–Bonferroni adjusted p-values (Holm 1979), in the input's order: with the m finite
    p-values sorted, p_(1) ≤ … ≤ p_(m), the adjusted value of p_(i) is
    max_{j ≤ i} min(1, (m − j + 1)·p_(j)) — monotone in p and capped at 1. Rejecting every adjusted
    p-value ≤ α controls the family-wise error rate at α. NaN entries (comparisons not made) stay NaN
    and do not count in m."""
    p = np.asarray(pvalues, dtype=np.float64)
    flat = p.ravel()
    out = np.full(flat.shape, np.nan)
    idx = np.flatnonzero(np.isfinite(flat))
    if idx.size:
        if np.any((flat[idx] < 0) | (flat[idx] > 1)):
            raise ValueError("p-values must lie in [0, 1]")
        order = idx[np.argsort(flat[idx], kind="stable")]
        m = order.size
        scaled = np.minimum(1.0, (m - np.arange(m)) * flat[order])
        out[order] = np.maximum.accumulate(scaled)
    return out.reshape(p.shape)


# ----------------------------------------------------------------------------- rliable aggregates

def _tasks(scores) -> list[np.ndarray]:
    """Scores as a list of 1-D float arrays, one per task (NaNs dropped); a flat sequence of numbers
    is one task."""
    if len(scores) and np.ndim(scores[0]) == 0:
        scores = [scores]
    tasks = [np.asarray(t, dtype=np.float64).ravel() for t in scores]
    tasks = [t[np.isfinite(t)] for t in tasks]
    if not tasks or any(t.size == 0 for t in tasks):
        raise ValueError("every task needs at least one finite score")
    return tasks


def iqm(scores) -> float:
    """Interquartile mean of all runs of all tasks: the mean of the middle 50 % (25 % trimmed on each
    side, ``scipy.stats.trim_mean``; with fewer than 4 runs nothing is trimmed and it is the mean)."""
    return float(_st.trim_mean(np.concatenate(_tasks(scores)), 0.25))


@dataclass(frozen=True)
class BootstrapInterval:
    """A point estimate with a percentile stratified-bootstrap interval (``n``: runs in all)."""

    estimate: float
    low: float
    high: float
    n: int
    level: float = 0.95

    def format(self, digits: int = 3) -> str:
        return f"{self.estimate:.{digits}g} [{self.low:.{digits}g}, {self.high:.{digits}g}]"


def stratified_bootstrap(statistic, *groups, resamples: int = 2000, level: float = 0.95, seed: int = 0
                         ) -> BootstrapInterval:
    """Percentile interval of ``statistic(*groups)`` where each group is a list of tasks (each task a
    1-D array of runs): every task's runs are resampled with replacement, independently (stratified
    by task, as rliable does). ``statistic`` takes the groups in the same shape."""
    shaped = [_tasks(g) for g in groups]
    flat = [t for g in shaped for t in g]
    sizes = [len(g) for g in shaped]
    estimate = float(statistic(*shaped))

    def regroup(samples):
        out, i = [], 0
        for k in sizes:
            out.append(list(samples[i:i + k]))
            i += k
        return out

    n = sum(t.size for t in flat)
    if all(t.size < 2 for t in flat):
        return BootstrapInterval(estimate, estimate, estimate, n, level)
    res = _st.bootstrap(tuple(flat), lambda *s: statistic(*regroup(s)), n_resamples=resamples,
                        confidence_level=level, method="percentile", vectorized=False, paired=False,
                        random_state=np.random.default_rng(seed))
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return BootstrapInterval(estimate, low, high, n, level)


def iqm_interval(scores, **kw) -> BootstrapInterval:
    """IQM with a stratified-bootstrap interval (:func:`stratified_bootstrap`)."""
    return stratified_bootstrap(iqm, scores, **kw)


def mean_over_runs(scores) -> float:
    """The plain mean of all runs of all tasks (rliable's "mean", beside the IQM)."""
    return float(np.concatenate(_tasks(scores)).mean())


def probability_of_improvement(x, y) -> float:
    """P(X > Y) averaged over tasks: per task the Mann–Whitney U/(n·m) of the runs of x against those
    of y (ties count ½). x and y: matching lists of tasks (or one flat task each)."""
    xt, yt = _tasks(x), _tasks(y)
    if len(xt) != len(yt):
        raise ValueError(f"x has {len(xt)} tasks, y has {len(yt)}")
    per_task = []
    for a, b in zip(xt, yt):
        diff = a[:, None] - b[None, :]
        per_task.append(float(np.mean((diff > 0) + 0.5 * (diff == 0))))
    return float(np.mean(per_task))


def probability_of_improvement_interval(x, y, **kw) -> BootstrapInterval:
    """:func:`probability_of_improvement` with a stratified-bootstrap interval (x's and y's runs
    resampled independently within each task)."""
    return stratified_bootstrap(probability_of_improvement, x, y, **kw)


def performance_profile(scores, thresholds) -> np.ndarray:
    """Fraction of all runs (all tasks pooled) whose score exceeds each threshold τ."""
    runs = np.concatenate(_tasks(scores))
    tau = np.asarray(thresholds, dtype=np.float64)
    return (runs[None, :] > tau[:, None]).mean(axis=1)


def seeds_for_power(sd: float, difference: float, *, power: float = 0.8, alpha: float = 0.05,
                    max_seeds: int = 100_000) -> int:
    """Seeds per arm that a two-sided two-sample t-test at level ``alpha`` needs to detect a true
    difference of means ``difference`` with probability ``power``, when each arm's runs have standard
    deviation ``sd`` (equal variances): the smallest n with
    P(|T| > t_{1−α/2, 2n−2}) ≥ power, T noncentral t with 2n − 2 degrees of freedom and
    noncentrality difference/(sd·√(2/n)). Returns ``max_seeds + 1`` when even that many do not
    suffice (e.g. difference 0)."""
    if not (sd > 0 and np.isfinite(sd)):
        raise ValueError(f"sd must be finite and > 0, got {sd!r}")
    if not 0 < power < 1 or not 0 < alpha < 1:
        raise ValueError(f"power and alpha must lie in (0, 1), got {power!r}, {alpha!r}")
    effect = abs(float(difference)) / sd

    def achieved(n: int) -> float:
        dof = 2 * n - 2
        crit = _st.t.ppf(1 - alpha / 2, dof)
        nc = effect * np.sqrt(n / 2)
        return float(_st.nct.sf(crit, dof, nc) + _st.nct.cdf(-crit, dof, nc))

    if effect == 0 or achieved(max_seeds) < power:
        return max_seeds + 1
    lo, hi = 2, 2
    while achieved(hi) < power:
        lo, hi = hi, hi * 2
    while lo < hi:  # smallest n in [lo, hi] with enough power (power grows with n)
        mid = (lo + hi) // 2
        if achieved(mid) >= power:
            hi = mid
        else:
            lo = mid + 1
    return hi
