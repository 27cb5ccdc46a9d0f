import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from studies.runtime.stats import difference_interval, mean_interval, per_task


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
    assert iqm(np.array([[1, 5], [2, 6], [3, 7], [4, 8]])) == pytest.approx(4.5)  # runs × tasks, all pooled
    assert iqm([1.0, 2.0, 30.0]) == pytest.approx(11.0)  # 3 runs: nothing trimmed


def test_probability_of_improvement_by_hand():
    from studies.runtime.stats import probability_of_improvement
    # pairs (x > y): 1 beats 0; 2 beats 0, ties 2 (½); 3 beats 0 and 2: 4.5 of 9
    assert probability_of_improvement([1, 2, 3], [0, 2, 4]) == pytest.approx(0.5)
    assert probability_of_improvement([5, 6], [1, 2]) == 1.0
    # averaged over tasks, not pooled
    assert probability_of_improvement(np.array([[5, 0], [6, 0]]), np.array([[1, 1], [2, 1]])) == pytest.approx(0.5)
    assert probability_of_improvement(per_task([[5, 6], [0, 0]]), per_task([[1, 2], [1, 1]])) == pytest.approx(0.5)


def test_stratified_bootstrap_interval_contains_estimate_and_resamples_within_tasks():
    from studies.runtime.stats import iqm_interval, probability_of_improvement_interval
    rng = np.random.default_rng(0)
    tasks = np.stack([rng.normal(0, 1, 10), rng.normal(100, 1, 10)], axis=1)  # 10 runs × 2 tasks
    iv = iqm_interval(tasks)
    assert iv.low <= iv.estimate <= iv.high
    # stratified: each resample keeps 10 runs per task, so the pooled IQM stays near the midpoint
    # (an unstratified bootstrap could draw mostly one task and swing by ±50)
    assert 40 < iv.low and iv.high < 60
    p = probability_of_improvement_interval(rng.normal(1, 1, 8), rng.normal(0, 1, 8))
    assert 0 <= p.low <= p.estimate <= p.high <= 1


def test_performance_profile():
    from studies.runtime.stats import performance_profile
    np.testing.assert_allclose(performance_profile(np.array([[1, 3], [2, 4]]), [0, 1, 2.5, 4]), [1, 0.75, 0.5, 0])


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


# ----------------------------------------------------------------------------- layout, rliable fixtures

FIXTURES = json.loads((Path(__file__).parent / "data" / "rliable_fixtures.json").read_text())


def test_issue_example_matches_rliable_in_its_layout():
    """Issue 28's trap: the (runs × tasks) matrices give rliable's 0.639; the old tasks × runs reading
    (what per_task of the rows means) gives 0.667, and a nested list is refused, not guessed."""
    from studies.runtime.stats import probability_of_improvement
    ex = FIXTURES["issue_example"]
    x, y = np.array(ex["x"]), np.array(ex["y"])
    assert probability_of_improvement(x, y) == pytest.approx(ex["rliable_probability_of_improvement"], abs=1e-12)
    assert ex["rliable_probability_of_improvement"] == pytest.approx(0.639, abs=5e-4)
    assert probability_of_improvement(per_task(x), per_task(y)) == pytest.approx(ex["tasks_x_runs_reading"])
    assert ex["tasks_x_runs_reading"] == pytest.approx(0.667, abs=5e-4)
    with pytest.raises(ValueError, match=r"shape \(runs, tasks\)"):
        probability_of_improvement(ex["x"], ex["y"])  # the same numbers as nested lists


def test_layout_refusals():
    from studies.runtime.stats import iqm, iqm_interval, performance_profile
    for bad in ([[1.0, 2.0], [3.0, 4.0]], [np.ones(3), np.ones(3)], ([1.0, 2.0], [3.0])):
        with pytest.raises(ValueError, match="rliable's layout"):
            iqm(bad)
    with pytest.raises(ValueError, match="shape"):
        iqm_interval(np.ones((2, 2, 2)))
    with pytest.raises(ValueError, match="at least one finite"):
        performance_profile(np.array([[1.0, np.nan], [2.0, np.nan]]), [0.0])


def test_rliable_point_estimates():
    from studies.runtime.stats import iqm, mean_over_runs, performance_profile, probability_of_improvement
    r = FIXTURES["random"]
    x, y = np.array(r["x"]), np.array(r["y"])
    assert iqm(x) == pytest.approx(r["iqm_x"], rel=1e-12) and iqm(y) == pytest.approx(r["iqm_y"], rel=1e-12)
    assert mean_over_runs(x) == pytest.approx(r["mean_x"], rel=1e-12)
    assert mean_over_runs(y) == pytest.approx(r["mean_y"], rel=1e-12)
    assert probability_of_improvement(x, y) == pytest.approx(r["probability_of_improvement"], rel=1e-12)
    np.testing.assert_allclose(performance_profile(x, r["tau"]), r["profile_x"], rtol=1e-12)
    np.testing.assert_allclose(performance_profile(y, r["tau"]), r["profile_y"], rtol=1e-12)


def test_rliable_bootstrap_intervals():
    """Both are Monte-Carlo estimates of the same stratified-bootstrap quantiles (rliable: 50 000
    resamples, here 5 000, different generators). The 2.5 % quantile of B = 5 000 resamples has a
    standard error of sqrt(0.025·0.975/B)/f(q), about 1 % of the IQM interval's width here (seeds 0–3
    landed within 2 %), so the IQM endpoints must agree to 5 % of the width. P(X > Y) of 5 × 4 runs per
    task moves in steps of 1/60, 4.2 % of its interval's width: one step plus the same 2 % is 7 %. A
    wrong stratification or layout moves them by far more (the layout alone: 0.639 → 0.667)."""
    from studies.runtime.stats import iqm_interval, probability_of_improvement_interval
    r = FIXTURES["random"]
    x, y = np.array(r["x"]), np.array(r["y"])
    lo, hi = r["iqm_x_interval"]
    iv = iqm_interval(x, resamples=5_000)
    assert (iv.low, iv.high) == pytest.approx((lo, hi), abs=0.05 * (hi - lo))
    lo, hi = r["probability_of_improvement_interval"]
    p = probability_of_improvement_interval(x, y, resamples=5_000)
    assert (p.low, p.high) == pytest.approx((lo, hi), abs=0.07 * (hi - lo))


def test_single_run_task_beside_others_and_the_seed_count():
    """A task with one run next to tasks with several (NaN-padded matrix) no longer crashes: the single
    run is resampled to itself. NaN runs are not counted (n = finite runs)."""
    from studies.runtime.stats import iqm_interval, runs_count, score_matrix
    m = score_matrix([[1.0, 2.0, 3.0], [10.0]])
    assert m.shape == (3, 2) and np.isnan(m[1:, 1]).all()
    iv = iqm_interval(m)
    assert iv.n == 4 == runs_count(m)
    assert iv.estimate == pytest.approx(2.5)  # 4 runs pooled, 25 % trimmed each side: mean(2, 3)
    assert iv.low <= iv.estimate <= iv.high
    assert runs_count(np.array([1.0, np.nan, 3.0])) == 2


# ----------------------------------------------------------------------------- small-n coverage

def test_coverage_at_three_seeds_t_on_logs_reaches_95_percentile_bootstrap_does_not():
    """Measured by simulation: 400 experiments of 3 log-normal seeds (σ = 1 on the log scale). The
    t interval on the logs (log_interval) covers the true geometric mean in 95 % of them: a binomial
    proportion over 400 has sd sqrt(.95·.05/400) ≈ 0.011, so [0.91, 0.99] is ±3.6 sd. The 95 %
    percentile stratified bootstrap of the mean log (what aggregates.csv uses, 500 resamples) covers
    about 75 % (normal theory: P(|t₂| ≤ 1.96·sqrt(2/3)) ≈ 0.75, less the discreteness of 10 distinct
    resamples): below 0.86 (≈ 4 sd above 0.75, ≈ 8 sd below 0.95)."""
    from studies.runtime.stats import log_interval, mean_over_runs, stratified_bootstrap
    rng = np.random.default_rng(7)
    t_hits = boot_hits = 0
    trials = 400
    for i in range(trials):
        logs = rng.normal(0.0, 1.0, 3)
        iv = log_interval(np.exp(logs))
        t_hits += iv.low <= 1.0 <= iv.high  # true geometric mean exp(0) = 1
        b = stratified_bootstrap(mean_over_runs, logs, resamples=500, seed=i)
        boot_hits += b.low <= 0.0 <= b.high
    assert 0.91 <= t_hits / trials <= 0.99
    assert boot_hits / trials < 0.86


def test_fisher_z_interval_stays_inside_minus_one_one():
    from studies.runtime.stats import fisher_z_interval
    rhos = [0.99, 0.6, 0.95]
    student = mean_interval(rhos)
    assert student.high > 1.0  # the old column's failure
    iv = fisher_z_interval(rhos)
    assert -1 < iv.low < iv.mean < iv.high < 1
    z = np.arctanh(rhos)
    assert iv.mean == pytest.approx(np.tanh(z.mean()), rel=1e-12)
    t = stats.t.ppf(0.975, 2) * z.std(ddof=1) / np.sqrt(3)
    assert (iv.low, iv.high) == pytest.approx((np.tanh(z.mean() - t), np.tanh(z.mean() + t)), rel=1e-12)
    assert fisher_z_interval([1.0, 1.0, np.nan]).n == 2


# ----------------------------------------------------------------------------- beyond noise

def test_beyond_noise_recovers_a_known_error_where_the_old_denominator_did_not():
    """Synthetic values with a known answer: V^π with rms q near 0 in places, a critic V = V^π + e with
    ‖e‖/‖V^π‖ = 0.2 exactly, and V_MC = V^π + ε, ε ~ N(0, s²), s = 0.8·q (a floor near the issue's
    0.6–0.9). The corrected estimate sqrt((rel² − floor²)/(1 − floor²)) must give 0.2; the old one,
    sqrt(rel² − floor²), gives 0.2·‖V^π‖/‖V_MC‖ ≈ 0.2/sqrt(1.64) = 0.156. Noise of the estimate: with
    M = 200 000 states ‖ε‖² has relative sd sqrt(2/M), i.e. sd ≈ 0.64·q²·sqrt(2M) against ‖e‖² =
    0.04·q²·M, 5 % of it, so 2.5 % (0.005) on the estimate: ±0.015 is 3 sd, and 0.156 is 9 sd away."""
    from rl.critic_accuracy import accuracy_metrics, beyond_noise, beyond_noise_rmse
    rng = np.random.default_rng(0)
    m = 200_000
    v_pi = rng.normal(0.3, 0.5, m)
    q = float(np.sqrt(np.mean(v_pi**2)))
    e = rng.normal(0.0, 1.0, m)
    e *= 0.2 * np.linalg.norm(v_pi) / np.linalg.norm(e)
    s = 0.8 * q
    v_mc = v_pi + rng.normal(0.0, s, m)
    got = accuracy_metrics(v_pi + e, v_mc, np.full(m, s))
    rel, floor = got["critic_mc_relative"], got["critic_mc_relative_se"]
    assert 0.6 < floor < 0.7  # 0.8/sqrt(1.64) = 0.625
    assert beyond_noise(rel, floor) == pytest.approx(0.2, abs=0.015)
    assert abs(np.sqrt(rel**2 - floor**2) - 0.2) > 0.03  # the old formula misses by 0.044
    # in reward units: ‖e‖/√M = 0.2·q
    assert beyond_noise_rmse(got["critic_mc_rmse"], got["critic_mc_rmse_se"]) == pytest.approx(0.2 * q, rel=0.075)
    assert got["critic_mc_value_rms"] == pytest.approx(np.linalg.norm(v_mc) / np.sqrt(m))
    # inside the floor, or a floor ≥ 1: NaN, elementwise
    out = beyond_noise(np.array([0.5, 0.3, 2.0]), np.array([0.3, 0.5, 1.2]))
    assert out[0] == pytest.approx(np.sqrt((0.25 - 0.09) / 0.91)) and np.isnan(out[1:]).all()
