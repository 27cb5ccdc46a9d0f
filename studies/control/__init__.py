"""The control study (docs/DESIGN.md §5): model-free PPO against model-based control on SDEs whose V^π
and optimum are known.

``config`` (the settings), ``compute`` (the grid of runs and the exact evaluation), ``tables`` (rows
and headline), ``render`` (figures and summary.md from the tables), ``learned`` (the model-based
learner). This package's :func:`run` is the study: compute, then render."""

from studies.control.config import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.control.tables import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.control.compute import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.control import compute as _compute
from studies.control.config import ControlConfig
from studies.runtime.contract import StudyResult


def run(config: ControlConfig, out, *, progress=None, executor=None) -> StudyResult:
    """The study contract's ``run``: :func:`studies.control.compute.run` with the study's renderer."""
    from studies.control import render  # pyplot only when a study is drawn

    return _compute.run(config, out, progress=progress, executor=executor, render=render.render)
