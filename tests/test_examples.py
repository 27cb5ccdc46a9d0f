"""The gallery (examples/plot_*.py) run as tests, as scikit-fem runs its docs examples (issue 33).

Each example asserts its own numbers against a known answer (a closed form, a FEM solve, a
committed table), so running it is the test: a failed assert fails here. They are marked
``gallery`` (excluded from the default run; ``.ci/run`` runs ``-m gallery`` after it) because
together they take minutes on 2 cores. examples/your_own_sde.py, the command-line walk-through of
docs/your-own-sde.md, is not a gallery page: tests/studies/test_your_own_sde.py runs it.
"""

from __future__ import annotations

import os
import runpy
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("plot_*.py"))
BUDGET_S = 120.0
"""Per example, in CPU seconds of this process (user + system): each measured 8–30 s on this project's
2-core machine (wall time was 40–190 s with the machine shared by 7 jobs, load 14), so twice the
issue's one minute is a bound that catches an example that grew, not one that met a busy machine."""


def test_the_gallery_is_there():
    names = {p.stem for p in EXAMPLES}
    assert {"plot_your_own_sde", "plot_model_free_vs_model_based", "plot_ppo_sde_regret", "plot_read_results",
            "plot_figure1_plan"} <= names


@pytest.mark.gallery
@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_runs_and_its_asserts_hold(path, monkeypatch, tmp_path):
    pytest.importorskip("pandas")  # the [docs] extra
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.chdir(path.parent)  # as sphinx-gallery runs it
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    start = os.times()
    t0 = time.perf_counter()
    runpy.run_path(str(path), run_name="__main__")
    end = os.times()
    cpu = (end.user - start.user) + (end.system - start.system)
    print(f"{path.name}: {time.perf_counter() - t0:.1f} s wall, {cpu:.1f} s CPU")
    assert plt.get_fignums(), f"{path.name} drew no figure"
    plt.close("all")
    assert cpu < BUDGET_S, f"{path.name} took {cpu:.0f} CPU s (budget {BUDGET_S:.0f})"
