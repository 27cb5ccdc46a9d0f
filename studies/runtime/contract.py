"""The study contract (docs/DESIGN.md §5): what every study is, takes and returns.

A study is

- a frozen config dataclass, validated in ``__post_init__`` (one place), with a ``quick()``
  classmethod giving the small preset the demo and the tests run;
- a ``run(config, out, *, progress=None, executor=None) -> StudyResult`` that computes tidy
  tables (lists of flat dicts, one row per measurement), writes them and its figures into ``out``,
  and returns them;
- a sibling ``<study>_render`` module that draws figures and ``summary.md`` from the tables only.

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


__all__ = ["Progress", "StudyResult", "format_value", "parse_cell", "printer", "resolve_progress", "silent"]
