"""The dimension study (issue 27, docs/DESIGN.md §4.3, §5): on the families with an exact V^π in any d
(``lq:d=D``, ``sepwell:d=D``), networks, least squares with quadratic features and model-based methods
(identify, then a closed form, a mesh-free solver or a learned simulator) on the same transitions, as d
grows.

``config`` (methods, grid, validation), ``compute`` (the cells), ``fits`` (the fits on given data, the
memory probe), ``tables`` (summary, N to 5 %, cost, winners, crossover, headline), ``render`` (figures
and summary.md from the tables). This package's :func:`run` is the study: compute, then render."""

from studies.dimension.config import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.dimension.tables import *  # noqa: F401,F403
from studies.dimension import compute as _compute
from studies.dimension.config import DimensionConfig
from studies.runtime.contract import StudyResult


def run(config: DimensionConfig, out, *, progress=None, executor=None) -> StudyResult:
    """The study contract's ``run``: :func:`studies.dimension.compute.run` with the study's renderer."""
    from studies.dimension import render  # pyplot only when a study is drawn

    return _compute.run(config, out, progress=progress, executor=executor, render=render.render)


def tables_only(config: DimensionConfig, out, *, progress=None) -> StudyResult:
    """The tables, figures and summary.md of the cells of ``config``'s grid finished so far in ``out``
    (a run stopped early), computing nothing; summary.md says how many cells are missing."""
    from studies.dimension import render

    return _compute.run(config, out, progress=progress, render=render.render, compute=False)
