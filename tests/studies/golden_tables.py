"""Comparing a study's CSV tables with the golden ones written by the code before the study contract
(issue 21: the same numbers on the same seeds)."""

import csv
import math
from pathlib import Path

import pytest


def assert_same_table(path: Path, golden: Path, rel: float = 1e-9) -> None:
    """The CSV at ``path`` against the golden one: same header and rows, strings and integers exactly,
    floats to rtol ``rel`` (default 1e-9; NaN equal to NaN)."""
    ours, theirs = (list(csv.DictReader(open(p))) for p in (path, golden))
    assert len(ours) == len(theirs), path.name
    assert list(ours[0]) == list(theirs[0]), path.name
    for a, b in zip(ours, theirs):
        for k in b:
            if a[k] == b[k]:
                continue
            x, y = float(a[k]), float(b[k])
            assert (math.isnan(x) and math.isnan(y)) or x == pytest.approx(y, rel=rel, abs=0), (path.name, k, a, b)
