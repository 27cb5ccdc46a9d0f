"""The study contract (docs/DESIGN.md §5): what every study is, takes and returns.

A study is

- a frozen config dataclass, validated in ``__post_init__`` (one place), with a ``quick()``
  classmethod giving the small preset the demo and the tests run;
- a ``run(config, out, *, progress=None, executor=None) -> StudyResult`` that computes tidy
  tables (lists of flat dicts, one row per measurement), writes them and its figures into ``out``,
  and returns them;
- a ``render`` module in the study's package (``studies/<study>/render.py``) that draws figures and
  ``summary.md`` from the tables only. The compute module never imports it: the study's package
  (``studies/<study>/__init__.py``) passes ``render`` to ``compute.run`` (:data:`Render`).

The demo and the README quote :attr:`StudyResult.headline`, never a parsed file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

#: One progress callable type for studies, the executor, the CLI and the demo: it receives a
#: single human-readable line (no trailing newline). ``None`` means silent.
Progress = Callable[[str], None]


#: A study's renderer as its compute module receives it, one signature for every study:
#: ``render(tables, out, config, *, seconds=None, computed=None, skipped=None) -> list[Path]`` draws
#: the figures (PNG and PDF) and ``summary.md`` into ``out`` from the tables (and the config; the
#: run's wall time and the cells it computed / found finished, where the summary quotes them) and
#: returns the figures. tests/studies/test_contract.py checks every registered study's.
Render = Callable[..., Sequence[Path]]
RENDER_PARAMETERS = ("tables", "out", "config", "seconds", "computed", "skipped")
"""The parameters of every study's ``render``, in order (the last three keyword-only)."""


def silent(_: str) -> None:
    """The progress callable that prints nothing."""


def printer(prefix: str = "") -> Progress:
    """A progress callable that prints each line, flushed, with an optional prefix."""
    def show(line: str) -> None:
        print(f"{prefix}{line}", flush=True)
    return show


def resolve_progress(progress: Progress | bool | None) -> Progress:
    """``True`` → print, ``False``/``None`` → silent, a callable → itself."""
    if progress is True:
        return printer()
    if progress is None or progress is False:
        return silent
    if not callable(progress):
        raise TypeError(f"progress must be a callable taking one line, True/False or None, got {progress!r}")
    return progress


@dataclass(frozen=True)
class StudyResult:
    """What a study's ``run`` returns.

    Fields:
      study: the study's name (as in ``config.json``).
      out: the output folder.
      tables: table name → tidy rows (each a flat dict of JSON-able scalars); the same rows as the
        CSV of that name in ``out``.
      figures: paths of the figures written (PNG; a PDF beside each).
      headline: a few named numbers or short strings, the ones the demo and the README quote.
      summary: path of ``summary.md`` (``None`` if the study writes none).
    """

    study: str
    out: Path
    tables: Mapping[str, Sequence[Mapping[str, object]]] = field(default_factory=dict)
    figures: Sequence[Path] = ()
    headline: Mapping[str, object] = field(default_factory=dict)
    summary: Path | None = None

    def headline_lines(self) -> list[str]:
        """The headline as ``name: value`` lines, numbers with 4 significant digits."""
        return [f"{k}: {format_value(v)}" for k, v in self.headline.items()]


def format_value(value, digits: int = 4) -> str:
    """The one number formatter of the reports: ``digits`` significant digits, ``nan``/``inf``
    spelled out, integers as integers, anything else by ``str``."""
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return f"{value:.{digits}g}"
    return str(value)


def listing(items: Sequence[str], last: str = "and") -> str:
    """``a``, ``a and b``, ``a, b and c``: the items of a headline sentence joined for reading."""
    items = [str(i) for i in items]
    if len(items) <= 1:
        return "".join(items)
    return f"{', '.join(items[:-1])} {last} {items[-1]}"


def parse_cell(value: str, empty=None):
    """A CSV cell as :func:`hjb_toolkit.io.write_csv` wrote it, back as its value: bools, ints, floats
    (nan/inf included), else the text; an empty cell is ``empty``."""
    if value in ("True", "False"):
        return value == "True"
    if value == "":
        return empty
    try:
        return int(value)
    except ValueError:
        pass
    try:
        return float(value)
    except ValueError:
        return value


def check_names(param: str, values: Sequence[str], valid: Sequence[str]) -> None:
    """A study grid's list of names: not empty, every entry among ``valid`` (ValueError naming
    ``param`` and the valid names otherwise)."""
    if not values:
        raise ValueError(f"{param} must not be empty (the grid would be empty); valid: {', '.join(valid)}")
    for v in values:
        if v not in valid:
            raise ValueError(f"unknown name {v!r} in {param}; valid: {', '.join(valid)}")


def check_problems(param: str, values: Sequence[str], *, allow_empty: bool = False) -> None:
    """A study's list of problems: not empty (unless ``allow_empty``), each a registered name or a
    ``package.module:function`` / ``file.py:function`` reference (:func:`hjb_toolkit.problems.spec`,
    whose ValueError lists the valid names; a reference is imported and built once)."""
    from hjb_toolkit import problems

    if not values and not allow_empty:
        raise ValueError(f"{param} must not be empty (the grid would be empty); valid: {', '.join(problems.names())}, "
                         f"or a reference 'path/to/file.py:function'")
    for v in values:
        try:
            problems.spec(v)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{param}: {e}") from e


__all__ = ["check_names", "check_problems", "format_value", "listing", "parse_cell", "printer", "Progress", "Render", "RENDER_PARAMETERS",
           "resolve_progress", "silent", "StudyResult"]
