"""tests/heavy.txt (the heavy stage's tests, conftest.py) names only test functions that exist, so a
renamed or deleted test cannot silently drop out of both stages, and the marker reaches them."""

import ast
from pathlib import Path

import pytest

from conftest import HEAVY_LIST, heavy_functions

ROOT = Path(__file__).resolve().parents[1]


def _functions(path: Path) -> set[str]:
    return {n.name for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.FunctionDef)}


def test_every_heavy_entry_names_a_test_function_that_exists():
    entries = heavy_functions()
    assert entries, f"{HEAVY_LIST} is empty"
    missing = []
    for entry in sorted(entries):
        file, _, func = entry.partition("::")
        path = ROOT / file
        if not (path.is_file() and func.startswith("test") and func in _functions(path)):
            missing.append(entry)
    assert not missing, f"{HEAVY_LIST.name} names tests that do not exist: {missing}"


def test_the_heavy_marker_is_registered_and_left_out_of_the_default_run(pytestconfig):
    assert any(m.startswith("heavy:") for m in pytestconfig.getini("markers"))
    assert "not heavy" in " ".join(pytestconfig.getini("addopts"))
