"""The sample-efficiency study (docs/DESIGN.md §5): from the same N transitions at step Δt, networks,
least squares with features, and learning the SDE then solving its HJB, against the exact V^π.

``config`` (the methods and the grid), ``compute`` (the cells), ``tables`` (summary, slopes,
winners, headline), ``render`` (figures and summary.md from the tables), ``model_based`` (identify
the SDE, solve the fitted HJB). This package's :func:`run` is the study: compute, then render."""

from studies.sample_efficiency.config import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.sample_efficiency.tables import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.sample_efficiency.compute import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.sample_efficiency import compute as _compute
from studies.runtime.contract import StudyResult
from studies.sample_efficiency.config import SampleEfficiencyConfig


def run(config: SampleEfficiencyConfig, out, *, progress=None, executor=None) -> StudyResult:
    """The study contract's ``run``: :func:`studies.sample_efficiency.compute.run` with the study's renderer."""
    from studies.sample_efficiency import render  # pyplot only when a study is drawn

    return _compute.run(config, out, progress=progress, executor=executor, render=render.render)
