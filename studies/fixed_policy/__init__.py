"""The fixed-policy critic study (issue 28 item 1, docs/DESIGN.md §4.4, §5): each PPO critic (td,
β-dTD, β-iv-dTD, β-naive-dTD), fitted by PPO's own critic update on rollouts of a policy that does not
move, against V^π: exact on ``lq:d=D`` chains of locomotion dimension (d = 11, 17, 27) with process
noise, Monte Carlo on Brax (a TD-PPO checkpoint), with paired log-ratio comparisons against TD,
Holm-corrected within each env.

``config`` (grid, validation), ``sde`` (the lq chain, process noise, the closed-form V^π),
``brax_policy`` (the checkpoint, rollouts, Monte-Carlo V^π), ``fit`` (the critic fits), ``compute``
(the cells), ``tables`` (summary, paired, power, headline), ``render`` (figure, summary.md), ``plan``
(the commands for the larger runs). :func:`run` is the study: compute, then render."""

from studies.fixed_policy.config import *  # noqa: F401,F403
from studies.fixed_policy.tables import *  # noqa: F401,F403
from studies.fixed_policy import compute as _compute
from studies.fixed_policy.config import FixedPolicyConfig
from studies.runtime.contract import StudyResult


def run(config: FixedPolicyConfig, out, *, progress=None, executor=None) -> StudyResult:
    """The study contract's ``run``: :func:`studies.fixed_policy.compute.run` with the study's renderer."""
    from studies.fixed_policy import render

    return _compute.run(config, out, progress=progress, executor=executor, render=render.render)


def tables_only(config: FixedPolicyConfig, out, *, progress=None) -> StudyResult:
    """The tables, figure and summary.md of the cells finished so far in ``out``, computing nothing."""
    from studies.fixed_policy import render

    return _compute.run(config, out, progress=progress, render=render.render, compute=False)
