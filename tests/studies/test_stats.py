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


# ----------------------------------------------------------------------------- paired log-ratios, Holm

def test_holm_on_a_known_example():
    """Holm (1979) by hand: sorted p = 0.005, 0.01, 0.03, 0.04 (m = 4) scale by 4, 3, 2, 1 to
    0.02, 0.03, 0.06, 0.04, and the running maximum makes the last 0.06; returned in input order."""
    from studies.runtime.stats import holm
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02], rtol=1e-12)
    np.testing.assert_allclose(holm([0.5, 0.9]), [1.0, 1.0])  # capped at 1 (2·0.5, max(1, 0.9))
    out = holm([0.02, np.nan, 0.01])  # NaN: not a comparison, not counted in m = 2
    assert np.isnan(out[1]) and out[0] == pytest.approx(0.02) and out[2] == pytest.approx(0.02)
    with pytest.raises(ValueError, match="p-values"):
        holm([1.5])


def test_paired_log_ratio_matches_a_one_sample_t_test_on_the_logs():
    from studies.runtime.stats import paired_log_ratio_interval
    rng = np.random.default_rng(1)
    y = np.exp(rng.normal(0.0, 1.0, 8))
    x = y * np.exp(rng.normal(-0.4, 0.2, 8))
    d = np.log(x) - np.log(y)
    ref = stats.ttest_1samp(d, 0.0)
    ci = ref.confidence_interval(0.95)
    iv = paired_log_ratio_interval(x, y)
    assert iv.effect == pytest.approx(np.exp(d.mean()), rel=1e-12)
    assert (iv.low, iv.high) == pytest.approx((np.exp(ci.low), np.exp(ci.high)), rel=1e-12)
    assert iv.p == pytest.approx(ref.pvalue, rel=1e-9) and iv.n == 8 and iv.family == 1
    # the ratio of geometric means, so it agrees with log_interval's columns
    from studies.runtime.stats import log_interval
    assert iv.effect == pytest.approx(log_interval(x).mean / log_interval(y).mean, rel=1e-12)


def test_paired_interval_is_narrower_than_unpaired_when_seeds_share_keys():
    """Seed-to-seed spread common to both arms (the shared key) cancels in the paired differences,
    so the paired interval is far narrower than Welch's on the same logs; both are centred alike."""
    from studies.runtime.stats import paired_log_ratio_interval
    rng = np.random.default_rng(2)
    seed_effect = rng.normal(0.0, 1.0, 10)  # large, shared by x_k and y_k
    y = np.exp(seed_effect + rng.normal(0, 0.05, 10))
    x = np.exp(seed_effect - 0.2 + rng.normal(0, 0.05, 10))
    paired = paired_log_ratio_interval(x, y)
    welch = difference_interval(np.log(x), np.log(y))
    assert np.log(paired.effect) == pytest.approx(welch.mean, rel=1e-12)
    assert np.log(paired.high) - np.log(paired.low) < 0.2 * (welch.high - welch.low)
    assert paired.high < 1.0 and welch.low < 0.0 < welch.high  # only pairing resolves the effect


def test_paired_log_ratio_drops_nan_pairs_and_refuses_non_positive():
    from studies.runtime.stats import paired_log_ratio_interval
    iv = paired_log_ratio_interval([1.0, np.nan, 2.0, 1.0], [2.0, 1.0, np.nan, 2.0])
    assert iv.n == 2 and iv.effect == pytest.approx(0.5) and iv.low == iv.high  # zero spread
    assert iv.p == 0.0
    one = paired_log_ratio_interval([2.0], [1.0])
    assert (one.n, one.effect, one.low, one.high) == (1, 2.0, 2.0, 2.0) and np.isnan(one.p)
    with pytest.raises(ValueError, match="positive"):
        paired_log_ratio_interval([1.0, -1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="equal lengths"):
        paired_log_ratio_interval([1.0, 2.0], [1.0])


def test_family_size_gives_bonferroni_intervals_consistent_with_holms_first_step():
    """With m comparisons the interval is at level 1 − α/m; the smallest p-value's interval excludes 1
    exactly when its Holm-adjusted p-value m·p is below α."""
    from studies.runtime.stats import holm, paired_log_ratio_interval
    rng = np.random.default_rng(3)
    m = 5
    ivs = []
    for shift in (-0.6, -0.1, 0.0, 0.05, 0.1):
        y = np.exp(rng.normal(0, 1, 6))
        ivs.append(paired_log_ratio_interval(y * np.exp(rng.normal(shift, 0.3, 6)), y, family_size=m))
    assert all(iv.level == pytest.approx(1 - 0.05 / m) and iv.family == m for iv in ivs)
    adjusted = holm([iv.p for iv in ivs])
    first = int(np.argmin([iv.p for iv in ivs]))
    assert ivs[first].excludes(1.0) == (adjusted[first] < 0.05)
    # every interval: excludes 1 ⇔ its Bonferroni p (m·p) < α
    for iv in ivs:
        assert iv.excludes(1.0) == (min(1.0, m * iv.p) < 0.05)
    wide = paired_log_ratio_interval(*[np.exp(rng.normal(0, 1, 6)) for _ in range(2)])
    with pytest.raises(ValueError, match="family_size"):
        paired_log_ratio_interval([1.0, 2.0], [1.0, 2.0], family_size=0)
    assert wide.level == 0.95
