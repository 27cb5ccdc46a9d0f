import numpy as np
import pytest
from scipy import stats

from studies.stats import difference_interval, mean_interval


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
