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
    """A mean with a two-sided confidence interval [low, high] at ``level``."""

    mean: float
    low: float
    high: float
    n: int
    level: float = 0.95

    @property
    def half_width(self) -> float:
        return 0.5 * (self.high - self.low)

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
