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
