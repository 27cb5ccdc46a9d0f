"""Optimal-PhiBE as a learner of the control study (studies.control.phibe_learner)."""

import numpy as np
import pytest

from rl import envs as rl_envs
from studies import control
from studies.control.config import LEARNERS, OPTIMAL_PHIBE, ControlConfig
from studies.control.phibe_learner import PhiBELearnerConfig, feedback_table, learning_curve
from rl.optimal_phibe import AffinePolicy


def test_optimal_phibe_is_a_learner_of_the_grid():
    cfg = ControlConfig(problems=("lq2d",), critics=("td",), dts=(None,), seeds=2, timesteps=1024)
    assert [r.critic for r in cfg.runs()] == ["td", *LEARNERS] and OPTIMAL_PHIBE in LEARNERS
    assert [r.critic for r in ControlConfig(problems=("lq2d",), critics=("td",), dts=(None,), learner=None).runs()] == ["td"]
    with pytest.raises(ValueError, match="q_fraction"):
        PhiBELearnerConfig(q_fraction=1.0)
    with pytest.raises(ValueError, match="order"):
        PhiBELearnerConfig(order=3)


def test_feedback_table_is_the_clipped_affine_policy():
    axes = (np.linspace(-1, 1, 3), np.linspace(-2, 2, 5))
    table = feedback_table(AffinePolicy(np.array([[2.0, 0.5]]), np.array([0.1])), axes)
    assert table.shape == (3, 5, 1)
    assert table[2, 4, 0] == 1.0 and table[0, 0, 0] == -1.0 and np.isclose(table[1, 2, 0], 0.1)


@pytest.mark.slow
def test_optimal_phibe_improves_with_data_on_lq2d():
    """From the env's steps only, the regret of Optimal-PhiBE's feedback falls from N = 1000 to 4000
    and is then below 10 % (measured, 12-cell solve, seed 0: 1.17 → 0.044; seed 1: 0.21 → 0.069; an
    affine feedback clipped to |a| ≤ 1 on the reflecting box, fitted from Euler data with PhiBE-1's
    O(Δt) bias, so it plateaus near 5 %: 0.048 and 0.068 at N = 16 000)."""
    ref = control.reference("lq2d", (0, 128), 32)
    env = rl_envs.make_env("sde:lq2d")
    s0 = control.initial_states(env, 0, 128)
    rows = learning_curve("sde:lq2d", ref, s0, 32, control.LearnerConfig(budgets=(1000, 4000), cells=12), seed=0)
    assert [r["x"] <= r["budget"] for r in rows] == [True, True]
    assert rows[1]["regret"] < rows[0]["regret"] and rows[1]["regret"] < 0.10, rows


@pytest.mark.slow
def test_the_grid_runs_optimal_phibe_and_reads_its_curve(tmp_path):
    """The run task of the grid (compute.run_one) dispatches optimal-phibe to its learner and writes
    learned.csv / run.json that the tables read back (2 seeds, budgets 400 and 800)."""
    import dataclasses

    from studies.control import compute
    from studies.control.config import EvaluationConfig, LearnerConfig, Run

    cfg = ControlConfig(problems=("lq2d",), critics=("td",), dts=(None,), seeds=2, timesteps=1024,
                        evaluation=EvaluationConfig(cells=8, initial_states=16, mc_paths=16, reference_cells=12),
                        learner=LearnerConfig(budgets=(400, 800), cells=8))
    run = next(r for r in cfg.runs() if r.critic == OPTIMAL_PHIBE)
    task = {**dataclasses.asdict(run), "dir": str(tmp_path / "run"), **cfg.shared(), "overrides": [], "progress": False}
    summary = compute.run_one(task)
    assert summary["run"]["critic"] == OPTIMAL_PHIBE and len(summary["final"]["regret"]) == 2
    curves = compute.read_learned(tmp_path / "run")
    assert curves["regret"].shape == (2, 2) and np.all(curves["x"] <= np.array([400, 800]))
    assert np.all(np.isfinite(curves["J_ratio"])) and np.all(curves["J_ratio"] >= 1 - 1e-6)
    assert isinstance(run, Run)
