"""The dimension study (issue 27, item 5): the quick preset runs and resumes, user errors are one line
with exit 2, refusals are rows, and the model-based linear-Gaussian error falls with N at d = 10 in
the study's own table."""

from __future__ import annotations

import math

import jax
import pytest

from studies.cli.main import main
from studies.dimension import DimensionConfig, run
from studies.dimension.compute import refusal, units
from studies.dimension.tables import holm

pytestmark = pytest.mark.usefixtures("float64")  # float64 for this module only (conftest.py)


def _tiny(**kw) -> DimensionConfig:
    """A small grid of the quick preset: lq and sepwell at d = 2, N = 10⁴, 2 seeds, TD with 50 updates."""
    base = dict(dims=(2,), sizes=(10_000,), seeds=2, network_methods=("td",), network_dims=(2,),
                network_sizes=(10_000,), network_seeds=2, network_updates=50, held_out=100)
    base.update(kw)
    return DimensionConfig.quick(**base)


def test_quick_runs_and_resumes(tmp_path):
    lines: list[str] = []
    config = _tiny()
    result = run(config, tmp_path / "out", progress=lines.append)
    rows = result.tables["results"]
    # 2 families × 2 seeds × 4 closed-form methods + 2 families × 2 seeds × TD
    assert len(rows) == 2 * 2 * 4 + 2 * 2
    by = {(r["problem"], r["method"], r["seed"]): r for r in rows}
    for seed in range(2):
        # the closed form of the fitted LQ: a finite, small error on lq (N = 10⁴ at d = 2: about 1 %)
        assert 0 < by[("lq", "model-lg", seed)]["relative_error"] < 0.2
        # off the lq family it is refused, with its reason, not a crash
        assert math.isnan(by[("sepwell", "model-lg", seed)]["relative_error"])
        assert by[("sepwell", "model-lg", seed)]["failure"].startswith("refused")
        for m in ("lstd", "phibe1", "phibe2", "td"):
            r = by[("lq", m, seed)]
            assert r["failure"] == "" and math.isfinite(r["relative_error"]), r
            assert r["seconds"] > 0 and r["peak_mb"] >= 0
    assert (result.out / "summary.md").is_file() and (result.out / "winners.csv").is_file()
    assert any(p.name == "error_vs_d_lq.png" for p in result.figures)
    assert result.headline["cells"] == 2  # one winners row per (family, d, Δt, N)
    # a rerun computes nothing and gives the same table
    again: list[str] = []
    result2 = run(config, tmp_path / "out", progress=again.append)
    assert any("0 cells to compute" in line for line in again), again
    assert result2.tables["results"] == rows


def test_model_based_linear_gaussian_error_falls_with_n_at_d10(tmp_path):
    """lq:d=10, Δt = 0.01, N = 10⁴ and 10⁵, 3 paired seeds: the summary's geometric-mean error of the
    fitted LQ's closed form falls (expected like N^{-1/2}: the drift's information grows with NΔt;
    measured at the identify level, tests/hjb_toolkit/test_identify_highdim.py, a slope near −0.6),
    and by at least a factor 1.5 (a tenfold N gives √10 ≈ 3.2 in expectation; 1.5 leaves room for
    three seeds' spread)."""
    config = DimensionConfig(problems=("lq",), dims=(10,), dts=(0.01,), sizes=(10_000, 100_000), seeds=3,
                             methods=("model-lg",), network_methods=(), network_problems=(), held_out=200)
    result = run(config, tmp_path / "lg", progress=None)
    summary = {r["n_transitions"]: r for r in result.tables["summary"] if r["method"] == "model-lg"}
    assert summary[10_000]["seeds_ok"] == 3 and summary[100_000]["seeds_ok"] == 3
    assert summary[100_000]["error"] * 1.5 < summary[10_000]["error"], summary


@pytest.mark.parametrize("argv, word", [
    (["--problems", "nope"], "problems"),
    (["--dims", "0"], "dims"),
    (["--dims", "-3"], "dims"),
    (["--dims", "100000000"], "d=100000000"),
    (["--sizes", "15"], "sizes"),
    (["--dts", "0"], "dts"),
    (["--methods", "td"], "methods"),
])
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, argv, word):
    assert main(["study", "dimension", "--quick", *argv, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0], err
    assert not (tmp_path / "x").exists()  # refused before anything was written


def test_least_squares_refused_where_the_features_do_not_fit():
    config = DimensionConfig.quick()
    assert refusal("lstd", "lq", 50, 1_000_000, config).startswith("refused: N·p²")
    assert refusal("lstd", "lq", 2, 10_000, config) == ""
    assert refusal("model-lg", "sepwell", 2, 10_000, config).startswith("refused")
    # the default grid: the smallest N first (every d), then the units with networks, then the rest by N
    plan = units(DimensionConfig())
    first = [u for u in plan if u[3] == 10_000]
    assert plan[:len(first)] == first
    nets = [i for i, u in enumerate(plan) if "td" in u[5]]
    assert nets == list(range(len(first), len(first) + len(nets)))
    rest = [u[3] for u in plan[len(first) + len(nets):]]
    assert rest == sorted(rest)


def test_holm():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    out = holm([0.5, float("nan")])
    assert out[0] == 0.5 and math.isnan(out[1])
