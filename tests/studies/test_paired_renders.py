"""The value-error and control summaries compare each critic with TD seed by seed (seed k of every
loss or critic shares seed k's keys), as paired log-ratios with Holm over the summary's named family
(issue 28, item 2; docs/DESIGN.md §4.4). Synthetic tables with a known answer: no fitting, no training."""

import math

import numpy as np
import pytest

from studies.runtime.stats import difference_interval, holm, paired_difference_interval, paired_log_ratio_interval

ALPHA = 0.05

# Per-seed TD errors spread over a factor 16 (seed effects, shared by both losses), and a variant that is
# 1.2× TD on every seed up to a ±1 % wobble: the paired log-ratio resolves the 20 % (its spread is the
# wobble's), the unpaired comparison does not (its spread is the seeds').
TD = np.array([0.05, 0.1, 0.2, 0.4, 0.8])
WOBBLE = np.array([1.01, 0.99, 1.0, 1.01, 0.99])
VARIANT = 1.2 * TD * WOBBLE


def _ve_rows(problem, loss, beta, dt, errors, seeds=None):
    seeds = range(len(errors)) if seeds is None else seeds
    return [dict(problem=problem, loss=loss, beta=beta, dt=dt, noise=1.0, n_paths=100, n_transitions=1000, seed=k,
                 relative_grid=float(e)) for k, e in zip(seeds, errors)]


def _ve_summary(problem, loss, beta, dt, sweep="dt"):
    return dict(problem=problem, sweep=sweep, loss=loss, beta=beta, dt=dt, noise=1.0, n_paths=100, n_transitions=1000)


def test_value_error_quotes_the_paired_log_ratio_where_unpaired_would_not_resolve():
    from studies.value_error.render import _interval, beats_td_markdown
    from studies.value_error.tables import td_comparisons

    # the variant's rows in another seed order than TD's: pairing is by seed, not by row
    order = [3, 0, 4, 1, 2]
    rows = _ve_rows("ou1d", "td", "", 0.1, TD) + _ve_rows("ou1d", "dtd", "", 0.1, VARIANT[order], seeds=order)
    summary = [_ve_summary("ou1d", "td", "", 0.1), _ve_summary("ou1d", "dtd", "", 0.1)]
    (c,) = td_comparisons(summary, rows)
    want = paired_log_ratio_interval(VARIANT, TD, 1 - ALPHA, family_size=1)
    assert c["pairs"] == 5 and c["family"] == 1
    assert (c["ratio"], c["low"], c["high"], c["p"]) == pytest.approx((want.mean, want.low, want.high, want.p), rel=1e-12)
    assert 1.15 < c["low"] < c["ratio"] < c["high"] < 1.25 and c["verdict"] == "worse"
    # the unpaired comparison of the same logs includes 0: the render must not be quoting it
    assert difference_interval(np.log(VARIANT), np.log(TD)).low < 0
    text = "\n".join(beats_td_markdown(summary, rows))
    assert _interval(want.mean, want.low, want.high) in text and "paired by seed" in text
    # pairing by row order instead of seed would give another answer (the test above could fail)
    shuffled = paired_log_ratio_interval(VARIANT[order], TD, 1 - ALPHA)
    assert not math.isclose(shuffled.low, want.low, rel_tol=1e-3)


def test_value_error_holm_runs_over_the_named_family():
    from studies.value_error.render import beats_td_markdown, family_text
    from studies.value_error.tables import td_comparisons

    # three comparisons (two variants at one Δt, one at another) with different evidence, and a β-sweep
    # row that is not a comparison (no TD in that sweep)
    rng = np.random.default_rng(0)
    rows = _ve_rows("p", "td", "", 0.1, TD) + _ve_rows("p", "td", "", 0.01, TD)
    rows += _ve_rows("p", "dtd", "", 0.1, VARIANT)                                   # clearly worse
    rows += _ve_rows("p", "iv-dtd", "", 0.1, TD * np.exp(0.1 * rng.standard_normal(5)))  # no effect
    rows += _ve_rows("p", "beta-dtd", 0.5, 0.01, TD * 1.05 * np.exp(0.03 * rng.standard_normal(5)))
    summary = [_ve_summary("p", "td", "", 0.1), _ve_summary("p", "dtd", "", 0.1), _ve_summary("p", "iv-dtd", "", 0.1),
               _ve_summary("p", "td", "", 0.01), _ve_summary("p", "beta-dtd", 0.5, 0.01),
               _ve_summary("p", "beta-dtd", 0.5, 0.01, sweep="beta")]
    out = td_comparisons(summary, rows)
    assert [c["loss"] for c in out] == ["dtd", "iv-dtd", "beta-dtd"] and {c["family"] for c in out} == {3}
    raw = [paired_log_ratio_interval(*pair, 1 - ALPHA, family_size=3) for pair in
           ((VARIANT, TD), ([r["relative_grid"] for r in rows if r["loss"] == "iv-dtd"], TD),
            ([r["relative_grid"] for r in rows if r["loss"] == "beta-dtd"], TD))]
    assert [c["p"] for c in out] == pytest.approx([iv.p for iv in raw], rel=1e-12)
    assert [c["p_holm"] for c in out] == pytest.approx(list(holm([iv.p for iv in raw])), rel=1e-12)
    # the smallest p is multiplied by the family size (Holm's first step): the correction is applied
    i = int(np.argmin([iv.p for iv in raw]))
    assert out[i]["p_holm"] == pytest.approx(3 * raw[i].p, rel=1e-12) and out[i]["p_holm"] > out[i]["p"]
    # the Bonferroni level of the family, and the interval at that level
    assert [c["level"] for c in out] == pytest.approx([1 - ALPHA / 3] * 3, rel=1e-15)
    assert (out[0]["low"], out[0]["high"]) == pytest.approx((raw[0].low, raw[0].high), rel=1e-12)
    named = family_text(out)
    assert named.startswith("3 comparisons: 3 variants (dtd, iv-dtd, beta-dtd (β=0.5)) against TD at 2 settings of p")
    assert named in "\n".join(beats_td_markdown(summary, rows))


def _final_row(env, critic, seed, regret, error):
    return dict(problem="lq2d", env=env, critic=critic, seed=seed, J_ratio=1 + 0.3 * regret, regret=regret,
                regret_mean=0.1 * regret, critic_relative_onpolicy=error, critic_centred_onpolicy=error,
                critic_h1_onpolicy=error, action_gap=0.1, dt_gap=-0.01)


def _final(env, critic, regrets, errors, seeds=None):
    seeds = range(len(regrets)) if seeds is None else seeds
    return [_final_row(env, critic, k, r, e) for k, r, e in zip(seeds, regrets, errors)]


def test_control_compares_critics_with_td_paired_by_seed_with_holm_over_the_family():
    from studies.control import render

    order = [2, 4, 0, 3, 1]
    errors = np.array([0.08, 0.3, 0.12, 0.2, 0.05])
    final = (_final("sde:lq2d", "td", TD, errors)
             + _final("sde:lq2d", "beta-dtd", VARIANT[order], (errors * WOBBLE)[order], seeds=order)
             + _final("sde:lq2d@dt=0.1", "td", TD, errors)
             + _final("sde:lq2d@dt=0.1", "beta-dtd", TD * WOBBLE[::-1], errors * 0.7 * WOBBLE)
             + _final("sde:lq2d", "model-based", TD, [math.nan] * 5))  # a learner: not compared
    out = render.td_comparisons(final)
    assert [(c["env"], c["critic"], c["quantity"]) for c in out] == [
        ("sde:lq2d", "beta-dtd", "regret"), ("sde:lq2d", "beta-dtd", "critic_relative_onpolicy"),
        ("sde:lq2d@dt=0.1", "beta-dtd", "regret"), ("sde:lq2d@dt=0.1", "beta-dtd", "critic_relative_onpolicy")]
    assert {c["family"] for c in out} == {4} and {c["kind"] for c in out} == {"ratio"}
    want = paired_log_ratio_interval(VARIANT, TD, 1 - ALPHA, family_size=4)
    assert (out[0]["effect"], out[0]["low"], out[0]["high"]) == pytest.approx((want.mean, want.low, want.high), rel=1e-12)
    assert [c["p_holm"] for c in out] == pytest.approx(list(holm([c["p"] for c in out])), rel=1e-12)
    assert out[0]["p_holm"] < ALPHA and out[2]["p_holm"] > ALPHA  # 1.2× resolved; the ±1 % wobble alone is not
    # the table quotes the paired ratio and its Holm p, and the note names the family
    lines = render._final_section({"final": final})
    row = next(r for r in lines if r.startswith("| lq2d | sde:lq2d | beta-dtd |"))
    assert render._comparison_text(out[0]) in row and render._comparison_text(out[1]) in row
    assert "p_Holm" in render._comparison_text(out[0])
    note = lines[-1]
    assert "the 4 comparisons of this table (1 critics (beta-dtd) × 2 envs × {regret π_k, critic rel. err}" in note
    assert "paired by seed" in note and "in 2 of 4" in note  # 1.2× regret and 0.7× error at dt=0.1


def test_control_falls_back_to_a_paired_difference_for_a_quantity_that_is_not_positive():
    from studies.control import render

    regret_td = np.array([-0.002, 0.01, 0.02, 0.04, 0.08])  # FEM J slightly above J*: a regret below 0
    regret_b = regret_td + np.array([0.011, 0.009, 0.010, 0.012, 0.008])
    final = _final("sde:lq2d", "td", regret_td, TD) + _final("sde:lq2d", "beta-dtd", regret_b, VARIANT)
    out = {c["quantity"]: c for c in render.td_comparisons(final)}
    assert out["regret"]["kind"] == "difference" and out["critic_relative_onpolicy"]["kind"] == "ratio"
    want = paired_difference_interval(regret_b, regret_td, 1 - ALPHA, family_size=2)
    got = out["regret"]
    assert (got["effect"], got["low"], got["high"], got["p"]) == pytest.approx((want.mean, want.low, want.high, want.p))
    assert render._comparison_text(got).startswith("Δ +0.01 [")


def test_seeds_for_paired_power_matches_the_paired_t_test_by_simulation():
    """The returned n reaches 80 % power in a simulated paired t-test and n − 1 does not; the textbook
    values (Cohen's d = 0.5 → 34 pairs, d = 1 → 10) as a cross-check."""
    from scipy import stats as st

    from studies.runtime.stats import seeds_for_paired_power, seeds_for_power

    assert seeds_for_paired_power(1.0, 0.5) == 34 and seeds_for_paired_power(1.0, 1.0) == 10
    rng = np.random.default_rng(1)
    reps = 40_000  # Monte-Carlo s.e. of a power near 0.8: sqrt(0.16/40000) = 0.002

    def simulated(k, sd, difference):
        d = difference + sd * rng.standard_normal((reps, k))
        t = d.mean(axis=1) / (d.std(axis=1, ddof=1) / np.sqrt(k))
        return float(np.mean(np.abs(t) > st.t.ppf(0.975, k - 1)))

    # a moderate effect (n = 16), and a huge one where scipy's noncentral t gives NaN (nc ≈ 12 at 3 dof)
    # and the power is integrated instead (n = 3)
    for sd, difference in ((0.2, 0.15), (0.0158, math.log(1.1))):
        n = seeds_for_paired_power(sd, difference)
        # 0.01 = 5 Monte-Carlo s.e.: the exact power at n and n − 1 sits on either side of 0.8 by more
        assert simulated(n, sd, difference) >= 0.8 - 0.01 and simulated(n - 1, sd, difference) < 0.8 + 0.01, (sd, n)
    # pairing that cancels a shared seed effect needs fewer seeds than two independent arms of the same spread
    assert seeds_for_paired_power(0.2, 0.15) < seeds_for_power(0.2 * 3, 0.15)


def test_locomotion_paired_power_uses_the_spread_of_the_paired_log_ratios():
    from studies import locomotion
    from studies.locomotion import render as locomotion_render
    from studies.locomotion.tables import paired_power_rows
    from studies.runtime.stats import seeds_for_paired_power

    td = locomotion.Run("hopper", 0.0, "td")
    beta = locomotion.Run("hopper", 0.0, "beta-dtd")
    iv = locomotion.Run("hopper", 0.0, "beta-iv-dtd")
    # a large seed effect shared by all three (AUC 500…2000) and small per-critic deviations
    base = np.array([500.0, 1000.0, 2000.0])
    done = {td.key: {"auc": base.tolist()}, beta.key: {"auc": (1.1 * base * [1.02, 0.98, 1.0]).tolist()},
            iv.key: {"auc": (0.9 * base * [0.99, 1.0, 1.01]).tolist()}}
    rows = paired_power_rows([td, beta, iv], done)
    assert [r["effect"] for r in rows] == list(locomotion.POWER_EFFECTS)
    la = np.log([1.02, 0.98, 1.0])
    lb = np.log([0.99, 1.0, 1.01])
    sd = np.sqrt((((la - la.mean()) ** 2).sum() + ((lb - lb.mean()) ** 2).sum()) / 4)  # pooled, 2 + 2 dof
    assert rows[0]["paired_sd"] == pytest.approx(sd, rel=1e-12) and rows[0]["scale"] == "log-ratio"
    assert [r["pairs_needed"] for r in rows] == [seeds_for_paired_power(sd, math.log(1 + e))
                                                 for e in locomotion.POWER_EFFECTS]
    assert rows[0]["pairs_needed"] < locomotion.power_rows([td, beta, iv], done)[0]["seeds_needed"]
    text = "\n".join(locomotion_render._paired_power_lines(rows))
    assert f"| hopper | 0 | log-ratio | {format(sd, '.3g')} | 2 × 3 | {rows[0]['pairs_needed']} |" in text
    # an AUC <= 0 has no logarithm: the paired differences instead
    done[td.key]["auc"] = [-5.0, 10.0, 20.0]
    assert {r["scale"] for r in paired_power_rows([td, beta, iv], done)} == {"difference"}
