"""studies.locomotion_accuracy: the critic-accuracy column rendered from the runs' per-seed CSVs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hjb_toolkit.io import write_csv
from studies.locomotion import Run
from studies.locomotion.accuracy import accuracy_curve_rows, accuracy_rows, seed_accuracy
from studies.locomotion.render import accuracy_markdown, figure_accuracy

NAN = float("nan")


def _write_run(root, run, errors):
    """errors: (seeds, checks) relative errors at chunks 2, 4, …; NaN rows between the checks."""
    d = root / "runs" / run.key
    for k, errs in enumerate(errors):
        rows = []
        for i, e in enumerate(errs):
            rows.append([1000 * (2 * i + 1), 1.0, 1, NAN, NAN, NAN, NAN, NAN])
            rows.append([1000 * (2 * i + 2), 1.0, 1, e, 0.1 * e, 0.9, 0.01, 50.0 + i])
        write_csv(d / f"returns_seed{k}.csv", rows, header=["x", "return", "episodes", "critic_mc_relative",
                                                            "critic_mc_bias", "critic_mc_spearman",
                                                            "critic_mc_relative_se", "eval_return"])
    return d


def test_seed_accuracy_takes_the_last_check_and_the_mean_over_checks(tmp_path):
    d = _write_run(tmp_path, Run("hopper", 0.05, "td"), [[0.5, 0.3], [0.4, 0.2]])
    s = seed_accuracy(d)
    assert s["mc_relative_final"] == [0.3, 0.2]
    assert s["mc_relative_mean"] == pytest.approx([0.4, 0.3])
    assert s["eval_return_final"] == [51.0, 51.0]


def test_a_run_without_the_check_records_nothing(tmp_path):
    d = tmp_path / "r"
    write_csv(d / "returns_seed0.csv", [[1, 1.0, 1]], header=["x", "return", "episodes"])
    assert seed_accuracy(d) == {}


def test_rows_give_intervals_and_the_difference_to_td_and_the_figure_renders(tmp_path):
    td, beta = Run("hopper", 0.05, "td"), Run("hopper", 0.05, "beta-dtd")
    done = {}
    for run, errs in ((td, [[0.5, 0.30], [0.5, 0.32], [0.5, 0.34]]), (beta, [[0.4, 0.20], [0.4, 0.22], [0.4, 0.24]])):
        done[run.key] = seed_accuracy(_write_run(tmp_path, run, errs))
    rows = accuracy_rows([td, beta], done)
    by = {r["critic"]: r for r in rows}
    # errors: the geometric mean and a log-scale interval (positive however few the seeds)
    assert by["td"]["mc_relative_final"] == pytest.approx((0.30 * 0.32 * 0.34) ** (1 / 3))
    assert 0 < by["td"]["mc_relative_final_low"] < 0.30 and 0.34 < by["td"]["mc_relative_final_high"]
    # β/TD: paired log-ratios (seed k with seed k), the ratio of the geometric means
    ratios = np.array([0.20, 0.22, 0.24]) / np.array([0.30, 0.32, 0.34])
    assert by["beta-dtd"]["ratio_td"] == pytest.approx(np.exp(np.log(ratios).mean()))
    assert by["beta-dtd"]["ratio_td"] == pytest.approx(by["beta-dtd"]["mc_relative_final"] / by["td"]["mc_relative_final"])
    assert by["beta-dtd"]["family"] == 2 and by["beta-dtd"]["ratio_td_n"] == 3
    # the paired log-ratios hardly vary (sd 0.029), so even at Bonferroni's 1 − 0.05/2 the interval excludes 1
    assert by["beta-dtd"]["ratio_td_high"] < 1 and by["beta-dtd"]["ratio_td_p_holm"] < 0.05
    # beyond noise at floor 0.01: sqrt((rel² − 0.01²)/(1 − 0.01²)) per seed
    bn = np.sqrt((np.array([0.30, 0.32, 0.34]) ** 2 - 1e-4) / (1 - 1e-4))
    assert by["td"]["mc_beyond_noise_final"] == pytest.approx(np.exp(np.log(bn).mean()))
    assert by["td"]["inside_floor"] == 0 and math.isnan(by["td"]["ratio_td"])
    assert math.isnan(by["td"]["mc_rmse_final"])  # not recorded by these CSVs
    # Spearman 0.9 at every seed: Fisher z keeps the interval inside [−1, 1]
    assert by["td"]["mc_spearman_final"] == pytest.approx(0.9) and by["td"]["mc_spearman_final_high"] <= 1
    text = accuracy_markdown(rows)
    assert "| hopper | 0.05 | beta-dtd | 0.219 [" in text
    assert "Family: the table's 2 β/TD ratios" in text
    curves = accuracy_curve_rows(tmp_path, [td, beta])
    assert [(r["critic"], r["x"]) for r in curves] == [(c, x) for c in ("td", "beta-dtd") for x in (2000.0, 4000.0)]
    assert curves[1]["mean"] == pytest.approx(0.32) and curves[1]["std"] == pytest.approx(np.std([0.30, 0.32, 0.34]))
    assert figure_accuracy(curves, tmp_path / "critic_accuracy")
    assert (tmp_path / "critic_accuracy.png").stat().st_size > 0
    assert accuracy_curve_rows(tmp_path, [Run("ant", 0.0, "td")]) == []
    assert figure_accuracy([], tmp_path / "none") == []


@pytest.mark.slow
def test_quick_study_with_checks_writes_the_accuracy_column(tmp_path):
    from studies.cli.main import main

    out = tmp_path / "loco"
    assert main(["study", "locomotion", "--quick", "--critics", "td", "beta-dtd", "--critic-accuracy-every", "2",
                 "--critic-accuracy-states", "4", "--critic-accuracy-rollouts", "4", "--eval-every", "2",
                 "--eval-episodes", "2", "--out", str(out)]) == 0
    text = (out / "summary.md").read_text()
    assert "## Critic accuracy against Monte-Carlo values of the policy" in text
    assert (out / "critic_accuracy.csv").exists() and (out / "critic_accuracy.png").exists()
    import json
    run = json.loads((out / "runs" / "hopper-noise0-beta-dtd-state-next" / "run.json").read_text())
    assert len(run["mc_relative_final"]) == 2 and all(np.isfinite(run["mc_relative_final"]))
    assert all(np.isfinite(run["eval_return_final"]))


def test_a_seed_inside_its_floor_is_left_out_of_every_beyond_noise_column(tmp_path):
    """Seed 2's error (0.005) is below its floor (0.01 · 1): NaN beyond noise, so it leaves the geometric
    mean and, pairwise, the ratio (n = 2 pairs), and the row counts it."""
    td, beta = Run("hopper", 0.0, "td"), Run("hopper", 0.0, "beta-dtd")
    done = {td.key: seed_accuracy(_write_run(tmp_path, td, [[0.3], [0.4], [0.5]])),
            beta.key: seed_accuracy(_write_run(tmp_path, beta, [[0.2], [0.3], [0.005]]))}
    by = {r["critic"]: r for r in accuracy_rows([td, beta], done)}
    assert by["beta-dtd"]["inside_floor"] == 1 and by["beta-dtd"]["seeds"] == 3
    assert by["beta-dtd"]["ratio_td_bn_n"] == 2 and by["beta-dtd"]["ratio_td_n"] == 3
    bn = lambda e: np.sqrt((e**2 - 1e-4) / (1 - 1e-4))  # noqa: E731
    assert by["beta-dtd"]["mc_beyond_noise_final"] == pytest.approx(np.sqrt(bn(0.2) * bn(0.3)))
    assert by["beta-dtd"]["ratio_td_bn"] == pytest.approx(np.sqrt(bn(0.2) / bn(0.3) * bn(0.3) / bn(0.4)))
    assert "(1 of 3 inside floor)" in accuracy_markdown(list(by.values()))


def test_aggregates_count_finite_seeds_and_take_one_task_of_runs():
    """A NaN seed (diverged before it had a value) is not a seed: ``seeds`` counts the finite ones the
    estimators used (issue 28: it was x.size)."""
    from studies.locomotion import aggregate_rows
    td, beta = Run("hopper", 0.0, "td"), Run("hopper", 0.0, "beta-dtd")
    done = {td.key: {"final_return": [1.0, NAN, 3.0], "auc": [10.0, 12.0, 14.0]},
            beta.key: {"final_return": [5.0, 6.0, 7.0], "auc": [NAN, NAN, 20.0]}}
    by = {(r["critic"], r["quantity"]): r for r in aggregate_rows([td, beta], done)}
    assert by[("td", "final_return")]["seeds"] == 2 and by[("td", "final_return")]["iqm"] == pytest.approx(2.0)
    assert by[("beta-dtd", "auc")]["seeds"] == 1  # a single run: a degenerate interval, no crash
    assert by[("beta-dtd", "auc")]["iqm_low"] == by[("beta-dtd", "auc")]["iqm_high"] == 20.0
    assert by[("beta-dtd", "final_return")]["p_improvement"] == 1.0
