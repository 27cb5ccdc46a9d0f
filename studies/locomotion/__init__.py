"""The locomotion study (docs/DESIGN.md §5): the paper's Figure 1, PPO critics on noisy Brax tasks.

``config`` (the grid and its ablation axes), ``compute`` (one run, the grid), ``tables`` (aggregates,
power, headline), ``render`` (figures and summary.md from the tables), ``accuracy`` (the critic-
accuracy column), ``plan`` (the wall-time plan of a grid). This package's :func:`run` is the study:
compute, then render."""

from studies.locomotion.config import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.locomotion.tables import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.locomotion.compute import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.locomotion import compute as _compute
from studies.locomotion.config import LocomotionConfig
from studies.runtime.contract import StudyResult


def run(config: LocomotionConfig, out, *, progress=None, executor=None) -> StudyResult:
    """The study contract's ``run``: :func:`studies.locomotion.compute.run` with the study's renderer."""
    from studies.locomotion import render  # pyplot only when a study is drawn

    return _compute.run(config, out, progress=progress, executor=executor, render=render.render)
