"""The value-error study (docs/DESIGN.md §5): each critic loss's fitted value against the exact V^π,
over Δt, noise, β and the number of transitions, measured against the analyser's prediction.

``config`` (the sweeps), ``compute`` (the vmapped fits per cell group), ``tables`` (summary, values,
comparison, headline), ``render`` (figures and summary.md from the tables), ``predicted`` (the
analyser's prediction of every cell). This package's :func:`run` is the study: compute, then render."""

from studies.value_error.config import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.value_error.tables import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.value_error.compute import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.value_error import compute as _compute
from studies.runtime.contract import StudyResult
from studies.value_error.config import ValueErrorConfig


def run(config: ValueErrorConfig, out, *, progress=None, executor=None) -> StudyResult:
    """The study contract's ``run``: :func:`studies.value_error.compute.run` with the study's renderer."""
    from studies.value_error import render  # pyplot only when a study is drawn

    return _compute.run(config, out, progress=progress, executor=executor, render=render.render)
