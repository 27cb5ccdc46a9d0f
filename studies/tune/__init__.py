"""The tune study (docs/DESIGN.md §5): DEHB over the paper's Table 2 for one PPO critic on one env.

``config`` (the search space and the tuning run), ``compute`` (the trials, :func:`tune`), ``search``
(DEHB's ask/tell), ``tables`` (the incumbent and the `StudyResult`), ``render`` (summary.md from the
trials). This package's :func:`run` is the study: compute, then render."""

from studies.tune.config import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.tune.tables import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.tune.compute import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.runtime.contract import StudyResult
from studies.tune import compute as _compute
from studies.tune.config import TuneConfig


def run(config: TuneConfig, out, *, progress=None, executor=None) -> StudyResult:
    """The study contract's ``run``: :func:`studies.tune.compute.run` with the study's renderer."""
    from studies.tune import render

    return _compute.run(config, out, progress=progress, executor=executor, render=render.render)
