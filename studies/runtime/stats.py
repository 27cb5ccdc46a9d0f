"""Small statistics used by every study: t-intervals over seeds and differences of means, and the
few-seed RL aggregates of rliable (Agarwal et al., NeurIPS 2021): the interquartile mean with
stratified-bootstrap intervals, the probability of improvement, performance profiles; and the
number of seeds a two-sample comparison needs for a given power.

rliable itself is not a dependency (archived, and its dependency ``arch`` fails at import under
pandas 3.1); its estimators are a few lines on numpy/scipy: the IQM is
``scipy.stats.trim_mean(x, 0.25)`` over all runs of all tasks, the stratified bootstrap resamples
the runs of each task independently, and the probability of improvement is the Mann–Whitney
statistic U/(n·m) averaged over tasks (ties count ½). Their inputs are (runs × tasks) score
matrices, rliable's layout (see the section below); tests/studies/data/rliable_fixtures.json holds
rliable 1.2's own numbers as regression fixtures.

Comparisons (docs/DESIGN.md §4.4): seeds that share keys across methods are paired
(:func:`paired_difference_interval`, :func:`paired_log_ratio_interval`); positive quantities are
compared as log-ratios (ratios of geometric means, :func:`log_interval`); a family of comparisons is
corrected by :func:`holm` (p-values) and ``family_size`` (Bonferroni intervals); correlations are
averaged on Fisher's z scale (:func:`fisher_z_interval`). Small-n coverage: a t interval on the logs
is exact for log-normal errors at any n, while a percentile bootstrap of 3 seeds covers about 75 %
(both measured in tests/studies/test_stats.py).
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


# ----------------------------------------------------------------------------- rank correlations

def fisher_z_interval(rhos, level: float = 0.95) -> Interval:
    """The mean of per-seed correlations on Fisher's z scale, z = atanh(ρ), with its Student-t interval,
    mapped back by tanh: the centre is tanh(mean z) and [low, high] stays inside (−1, 1), where a
    t interval on ρ itself can pass ±1. |ρ| = 1 exactly (perfectly ordered states) has infinite z and
    is clipped to |ρ| = 1 − 10⁻⁹ (tanh brings it back to 1 at the printed precision). NaNs dropped."""
    r = np.asarray(rhos, dtype=np.float64).ravel()
    r = r[np.isfinite(r)]
    if np.any(np.abs(r) > 1):
        raise ValueError("correlations must lie in [-1, 1]")
    z = np.arctanh(np.clip(r, -1 + 1e-9, 1 - 1e-9))
    i = mean_interval(z, level)
    return Interval(math.tanh(i.mean), math.tanh(i.low), math.tanh(i.high), i.n, level) if i.n else i


# ----------------------------------------------------------------------------- rliable aggregates
#
# The layout, one and only: a score matrix of shape (runs, tasks), rliable's ``score_dict`` entries
# (``num_runs × num_tasks``); a 1-D array is the runs of one task; NaN marks a missing run (tasks may
# have different numbers of runs, even one). A nested Python list is refused, not guessed: before
# issue 28 this module read it as tasks × runs, so rliable's matrix written as a list gave another
# answer (P(X > Y) = 0.667 where rliable's is 0.639, tests/studies/data/rliable_fixtures.json). Per-task
# lists of runs (ragged) go through :func:`per_task`.

class TaskRuns(tuple):
    """Per-task 1-D arrays of finite runs (the estimators' internal form; build it with :func:`per_task`)."""


def per_task(runs_of_each_task) -> TaskRuns:
    """Scores given task by task: ``runs_of_each_task[j]`` holds the runs of task j (any lengths, NaNs
    dropped). The explicit way to pass the tasks × runs reading the matrix layout refuses."""
    tasks = [np.asarray(t, dtype=np.float64).ravel() for t in runs_of_each_task]
    return _validated([t[np.isfinite(t)] for t in tasks])


def score_matrix(runs_of_each_task) -> np.ndarray:
    """The (runs × tasks) matrix of per-task runs, NaN-padded where a task has fewer runs."""
    tasks = per_task(runs_of_each_task)
    out = np.full((max(t.size for t in tasks), len(tasks)), np.nan)
    for j, t in enumerate(tasks):
        out[:t.size, j] = t
    return out


def _validated(tasks: list[np.ndarray]) -> TaskRuns:
    if not tasks or any(t.size == 0 for t in tasks):
        raise ValueError("every task needs at least one finite score")
    return TaskRuns(tasks)


def _tasks(scores) -> TaskRuns:
    """Scores (the layout above) as :class:`TaskRuns`; a nested list or an array of 3+ dimensions is
    refused with ValueError."""
    if isinstance(scores, TaskRuns):
        return scores
    if isinstance(scores, (list, tuple)) and any(np.ndim(t) > 0 for t in scores):
        raise ValueError("scores must be a numpy array of shape (runs, tasks) (rliable's layout; 1-D: the runs "
                         "of one task), or studies.runtime.stats.per_task(runs of each task); a nested list is "
                         "refused because its orientation is ambiguous (this module used to read it as tasks × runs)")
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim > 2:
        raise ValueError(f"scores must be 1-D (runs) or 2-D (runs × tasks), got shape {x.shape}")
    x = x.reshape(-1, 1) if x.ndim < 2 else x
    return _validated([x[:, j][np.isfinite(x[:, j])] for j in range(x.shape[1])])


def runs_count(scores) -> int:
    """The finite runs of all tasks: what the estimators use (NaN runs do not count as seeds)."""
    return int(sum(t.size for t in _tasks(scores)))


def iqm(scores) -> float:
    """Interquartile mean of all runs of all tasks: the mean of the middle 50 % (25 % trimmed on each
    side, ``scipy.stats.trim_mean``; with fewer than 4 runs nothing is trimmed and it is the mean)."""
    return float(_st.trim_mean(np.concatenate(_tasks(scores)), 0.25))


@dataclass(frozen=True)
class BootstrapInterval:
    """A point estimate with a percentile stratified-bootstrap interval (``n``: finite runs in all).

    Coverage warning: with 3–5 runs per task the percentile interval is close to [min, max] of the
    few distinct resamples and covers well below its nominal level (measured in
    tests/studies/test_stats.py: about 75 % at 3 runs for a nominal 95 %)."""

    estimate: float
    low: float
    high: float
    n: int
    level: float = 0.95

    def format(self, digits: int = 3) -> str:
        return f"{self.estimate:.{digits}g} [{self.low:.{digits}g}, {self.high:.{digits}g}]"


def stratified_bootstrap(statistic, *groups, resamples: int = 2000, level: float = 0.95, seed: int = 0
                         ) -> BootstrapInterval:
    """Percentile interval of ``statistic(*groups)``, each group scores in the layout above: every
    task's runs are resampled with replacement, independently (stratified by task, as rliable does);
    a task with a single run is resampled to itself. ``statistic`` receives each group as
    :class:`TaskRuns`, which every estimator of this module accepts. ``n`` counts finite runs."""
    shaped = [_tasks(g) for g in groups]
    estimate = float(statistic(*shaped))
    n = sum(t.size for g in shaped for t in g)
    if all(t.size < 2 for g in shaped for t in g):
        return BootstrapInterval(estimate, estimate, estimate, n, level)
    rng = np.random.default_rng(seed)
    draws = [[t[rng.integers(0, t.size, size=(resamples, t.size))] for t in g] for g in shaped]
    values = np.array([statistic(*[TaskRuns(d[b] for d in g) for g in draws]) for b in range(resamples)])
    low, high = np.quantile(values, [0.5 - level / 2, 0.5 + level / 2])
    return BootstrapInterval(estimate, float(low), float(high), n, level)


def iqm_interval(scores, **kw) -> BootstrapInterval:
    """IQM with a stratified-bootstrap interval (:func:`stratified_bootstrap`)."""
    return stratified_bootstrap(iqm, scores, **kw)


def mean_over_runs(scores) -> float:
    """The plain mean of all runs of all tasks (rliable's "mean", beside the IQM)."""
    return float(np.concatenate(_tasks(scores)).mean())


def probability_of_improvement(x, y) -> float:
    """P(X > Y) averaged over tasks: per task the Mann–Whitney U/(n·m) of the runs of x against those
    of y (ties count ½). x and y: score matrices (runs × tasks) with the same tasks, the runs counts
    may differ."""
    xt, yt = _tasks(x), _tasks(y)
    if len(xt) != len(yt):
        raise ValueError(f"x has {len(xt)} tasks, y has {len(yt)}")
    per_task_p = []
    for a, b in zip(xt, yt):
        diff = a[:, None] - b[None, :]
        per_task_p.append(float(np.mean((diff > 0) + 0.5 * (diff == 0))))
    return float(np.mean(per_task_p))


def probability_of_improvement_interval(x, y, **kw) -> BootstrapInterval:
    """:func:`probability_of_improvement` with a stratified-bootstrap interval (x's and y's runs
    resampled independently within each task: unpaired, as rliable)."""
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
    effect = _standardised_effect(sd, difference, power, alpha)

    def achieved(n: int) -> float:
        dof = 2 * n - 2
        crit = _st.t.ppf(1 - alpha / 2, dof)
        nc = effect * np.sqrt(n / 2)
        return float(_st.nct.sf(crit, dof, nc) + _st.nct.cdf(-crit, dof, nc))

    return _smallest_n(achieved, effect, power, max_seeds)


def _standardised_effect(sd: float, difference: float, power: float, alpha: float) -> float:
    """|difference|/sd, after checking sd > 0 finite and power, alpha in (0, 1) (one-line ValueErrors)."""
    if not (sd > 0 and np.isfinite(sd)):
        raise ValueError(f"sd must be finite and > 0, got {sd!r}")
    if not 0 < power < 1 or not 0 < alpha < 1:
        raise ValueError(f"power and alpha must lie in (0, 1), got {power!r}, {alpha!r}")
    return abs(float(difference)) / sd


def _smallest_n(achieved, effect: float, power: float, max_seeds: int) -> int:
    """The smallest n ≥ 2 with ``achieved(n) ≥ power`` (power grows with n), ``max_seeds + 1`` when
    even ``max_seeds`` do not reach it or the effect is 0."""
    if effect == 0 or achieved(max_seeds) < power:
        return max_seeds + 1
    lo, hi = 2, 2
    while achieved(hi) < power:
        lo, hi = hi, hi * 2
    while lo < hi:  # bisection on [lo, hi]
        mid = (lo + hi) // 2
        if achieved(mid) >= power:
            hi = mid
        else:
            lo = mid + 1
    return hi


def _t_test_power(crit: float, dof: int, nc: float) -> float:
    """P(|T| > crit) for T noncentral t (``dof``, noncentrality ``nc``). scipy's noncentral t returns NaN
    for a large noncentrality at few degrees of freedom (nc ≈ 12 at 3 dof); there the probability is
    integrated directly: T = (Z + nc)/S with S = √(χ²_dof/dof), so
    P = ∫ [Φ̄(crit·s − nc) + Φ(−crit·s − nc)] f_S(s) ds, f_S(s) = √dof · chi_dof.pdf(√dof · s)."""
    p = float(_st.nct.sf(crit, dof, nc) + _st.nct.cdf(-crit, dof, nc))
    if math.isfinite(p):
        return p
    from scipy.integrate import quad

    r = math.sqrt(dof)
    value, _ = quad(lambda s: (_st.norm.sf(crit * s - nc) + _st.norm.cdf(-crit * s - nc)) * r * _st.chi.pdf(r * s, dof),
                    0.0, np.inf, limit=200)
    return float(value)


def seeds_for_paired_power(sd: float, difference: float, *, power: float = 0.8, alpha: float = 0.05,
                           max_seeds: int = 100_000) -> int:
    """Pairs (seeds, each run under both methods with shared keys) that a two-sided paired t-test at level
    ``alpha`` needs to detect a true mean difference ``difference`` with probability ``power``, when the
    paired differences have standard deviation ``sd`` (on the log scale: the log-ratios' sd, and
    difference = log of the ratio): the smallest n ≥ 2 with P(|T| > t_{1−α/2, n−1}) ≥ power, T noncentral
    t with n − 1 degrees of freedom and noncentrality difference/(sd/√n). Seeds sharing their keys cancel
    the seed-to-seed spread both methods share, so ``sd`` is usually far below the per-arm sd that
    :func:`seeds_for_power` takes. Returns ``max_seeds + 1`` when even that many do not suffice."""
    effect = _standardised_effect(sd, difference, power, alpha)

    def achieved(n: int) -> float:
        return _t_test_power(_st.t.ppf(1 - alpha / 2, n - 1), n - 1, effect * np.sqrt(n))

    return _smallest_n(achieved, effect, power, max_seeds)
