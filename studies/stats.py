"""Small statistics used by every study: t-intervals over seeds and differences of means."""

from __future__ import annotations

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
