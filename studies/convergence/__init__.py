"""The convergence study (docs/DESIGN.md §5): the paper's rate c/γ against what the discretised
operator really does, problem by problem, and the per-loss expected dynamics against Δt.

``config`` (the sweeps), ``compute`` (the problem × γ cells), ``tables`` (rows and headline),
``render`` (figures and summary.md from the tables), ``dynamics`` (the per-loss expected dynamics).
This package's :func:`run` is the study: compute, then render."""

from studies.convergence.config import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.convergence.tables import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.convergence.compute import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.convergence import compute as _compute
from studies.convergence.config import ConvergenceStudyConfig
from studies.runtime.contract import StudyResult


def run(config: ConvergenceStudyConfig, out, *, progress=None, executor=None) -> StudyResult:
    """The study contract's ``run``: :func:`studies.convergence.compute.run` with the study's renderer."""
    from studies.convergence import render  # pyplot only when a study is drawn

    return _compute.run(config, out, progress=progress, executor=executor, render=render.render)
