import numpy as np
import pytest
from scipy import stats

from studies.runtime.stats import difference_interval, mean_interval


def test_mean_interval_matches_hand_computation():
    iv = mean_interval([1.0, 2.0, 3.0])
    # sd = 1, t_{0.975, 2} = 4.3027
    assert iv.mean == pytest.approx(2.0)
    assert iv.half_width == pytest.approx(4.302653 / np.sqrt(3), rel=1e-6)


def test_difference_interval_matches_scipy_welch():
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.0, 1.0, 7), rng.normal(0.0, 2.0, 5)
    ci = stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    iv = difference_interval(a, b)
    assert (iv.low, iv.high) == pytest.approx((ci.low, ci.high), rel=1e-9)


def test_single_sample_is_degenerate_and_nans_dropped():
    iv = mean_interval([np.nan, 4.0])
    assert (iv.n, iv.low, iv.high) == (1, 4.0, 4.0)


# ----------------------------------------------------------------------------- rliable aggregates

def test_iqm_by_hand():
    from studies.runtime.stats import iqm
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert iqm([[1, 2, 3, 4], [5, 6, 7, 8]]) == pytest.approx(4.5)  # runs of all tasks pooled
    assert iqm([1.0, 2.0, 30.0]) == pytest.approx(11.0)  # 3 runs: nothing trimmed


def test_probability_of_improvement_by_hand():
    from studies.runtime.stats import probability_of_improvement
    # pairs (x > y): 1 beats 0; 2 beats 0, ties 2 (½); 3 beats 0 and 2: 4.5 of 9
    assert probability_of_improvement([1, 2, 3], [0, 2, 4]) == pytest.approx(0.5)
    assert probability_of_improvement([5, 6], [1, 2]) == 1.0
    # averaged over tasks, not pooled
    assert probability_of_improvement([[5, 6], [0, 0]], [[1, 2], [1, 1]]) == pytest.approx(0.5)


def test_stratified_bootstrap_interval_contains_estimate_and_resamples_within_tasks():
    from studies.runtime.stats import iqm_interval, probability_of_improvement_interval
    rng = np.random.default_rng(0)
    tasks = [rng.normal(0, 1, 10), rng.normal(100, 1, 10)]
    iv = iqm_interval(tasks)
    assert iv.low <= iv.estimate <= iv.high
    # stratified: each resample keeps 10 runs per task, so the pooled IQM stays near the midpoint
    # (an unstratified bootstrap could draw mostly one task and swing by ±50)
    assert 40 < iv.low and iv.high < 60
    p = probability_of_improvement_interval([rng.normal(1, 1, 8)], [rng.normal(0, 1, 8)])
    assert 0 <= p.low <= p.estimate <= p.high <= 1


def test_performance_profile():
    from studies.runtime.stats import performance_profile
    np.testing.assert_allclose(performance_profile([[1, 2], [3, 4]], [0, 1, 2.5, 4]), [1, 0.75, 0.5, 0])


def test_seeds_for_power_matches_the_textbook_value():
    """Cohen's table: effect size d = 0.5 at two-sided α = 0.05 and 80 % power needs 64 per group
    (d = 0.8: 26; d = 0.2: 394)."""
    from studies.runtime.stats import seeds_for_power
    assert seeds_for_power(1.0, 0.5) == 64
    assert seeds_for_power(2.0, 1.6) == 26
    assert seeds_for_power(1.0, 0.2) == 394
    assert seeds_for_power(1.0, 0.0) == 100_001
