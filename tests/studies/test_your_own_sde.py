"""The guide docs/your-own-sde.md as a test: examples/your_own_sde.py defines a 2-D problem with a
known value in a user's file and runs it through ``hjbtk solve``, ``rates``, ``evaluate`` and
``study value-error``."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from hjb_toolkit import io
from studies.cli.main import main

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "your_own_sde.py"


def _example():
    spec = importlib.util.spec_from_file_location("your_own_sde_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_hjbtk_solve_takes_a_problem_from_a_users_file(tmp_path):
    ref = f"{EXAMPLE}:make"
    assert main(["solve", ref, "--order", "2", "--cells", "16", "--out", str(tmp_path)]) == 0
    record = io.read_json(tmp_path / "solution.json")
    assert record["problem"] == ref and record["dofs"] == 33 ** 2
    points = np.asarray(record["value"]["points"])
    error = np.max(np.abs(np.asarray(record["value"]["values"]) - _example().exact(points)))
    assert error < 2e-3  # P2, h = 1/8: O(h³) of a cos(πx) solution (measured 1.1e-3 at 16 cells)


@pytest.mark.slow
def test_the_example_runs_every_command(tmp_path):
    result = _example().main(str(tmp_path))
    assert result["status"] == {"solve": 0, "rates": 0, "evaluate": 0, "value-error": 0}
    assert result["alpha"] == 0.2  # float64 constants: exactly min D = 0.2
    assert result["fem_max_error"] < 5e-4  # P2 at 24 cells (measured 2.1e-4)
    evaluation = io.read_json(tmp_path / "evaluate" / "evaluation.json")
    assert evaluation["exact_method"] == "fem P2 (box)" and np.isfinite(evaluation["relative_l2_error"])
    rates = io.read_json(tmp_path / "rates" / "rates.json")
    assert rates["dofs"] == 13 ** 2
    assert (tmp_path / "value-error" / "summary.md").is_file()
    # figures are named by problems.file_label, not by the reference's path (no sub-folders)
    assert not [p for p in (tmp_path / "value-error").iterdir() if p.is_dir()]
    assert (tmp_path / "value-error" / "value_your_own_sde.make.png").is_file()
