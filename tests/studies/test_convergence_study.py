"""The convergence study and the ``hjbtk rates`` command end to end, with tiny budgets.

The quick study's tables are compared with ``tests/studies/golden/convergence/`` (written by the
study before it moved onto the study contract, ``seconds`` columns dropped): strings, ints and
bools exactly, floats to a relative 1e-9.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import matplotlib.image as mpimg
import pytest

from studies import convergence
from studies.convergence import dynamics
from studies.convergence import render as convergence_render
from studies.cli.main import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
GOLDEN = Path(__file__).parent / "golden" / "convergence"
TIMING = {"seconds"}  # wall time: not a result
ROUND_OFF_ABS = 1e-12
"""Values that are round-off by construction (the dynamics' fixed-point residual, the null space's
departure from a constant: ~1e-16) compare as zero when both are below this: a relative comparison of
round-off compares the CPU's summation order, not the code (the golden residual 6.31e-16 came out
7.12e-16 on an AMD EPYC with AVX-512 at the pre-wave commit too). Every other float compares at rtol."""


def _round_off(a, b) -> bool:
    return all(isinstance(x, float) and abs(x) <= ROUND_OFF_ABS for x in (a, b))


def _valid_png(path) -> None:
    assert path.read_bytes()[:8] == PNG_MAGIC
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


def _same(a, b, rtol: float) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None:
            return False
        a, b = float(a), float(b)
        return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=rtol, abs_tol=0.0)
    return a == b and type(a) is type(b)


def assert_same_tables(got: dict, want: dict, rtol: float) -> None:
    """Same table names, columns and rows (in order); floats to ``rtol``, everything else exactly."""
    assert sorted(got) == sorted(want)
    for name, rows in want.items():
        assert len(got[name]) == len(rows), name
        for i, (g, w) in enumerate(zip(got[name], rows)):
            keys = set(w) - TIMING
            assert set(g) - TIMING == keys, (name, i, set(g) ^ set(w))
            bad = {k: (g[k], w[k]) for k in keys if not (_round_off(g[k], w[k]) or _same(g[k], w[k], rtol))}
            assert not bad, (name, i, bad)


QUICK_LOSSES = ("td", "dtd", "oracle-dtd")


def _quick_config():
    # Two problems (1-D with the paper's condition holding at γ ≥ 1, 2-D with div D ≠ 0 where it
    # fails below γ ≈ 33) over the quick γ sweep; the full --quick run covers all eight. The
    # dynamics sweep on three losses (every registered one: tests/studies/test_dynamics.py). This
    # is `hjbtk study convergence --quick --problems ou1d statediff2d --losses td dtd oracle-dtd`,
    # the run the golden tables come from.
    names = ("ou1d", "statediff2d")
    return convergence.ConvergenceStudyConfig.quick(
        problems=names, dynamics=dynamics.DynamicsConfig.quick(problems=names, losses=QUICK_LOSSES))


def _check_rates(rows) -> None:
    """What every rates row of the quick study must say, whatever the golden numbers."""
    for row in rows:
        # The measured asymptotic rate is 1 whatever the paper's condition says (DESIGN.md §2).
        assert row["spectral_abscissa"] == pytest.approx(1.0, abs=1e-6)
        assert row["empirical_rate"] == pytest.approx(1.0, abs=1e-2)
        assert row["paper_rate"] <= row["numerical_abscissa"]
    assert {row["paper_condition_holds"] for row in rows} == {True, False}
    ou1d_1 = next(r for r in rows if r["problem"] == "ou1d" and r["discount_rate"] == 1.0)
    assert ou1d_1["threshold"] == pytest.approx(0.8) and ou1d_1["paper_condition_holds"] is True
    assert ou1d_1["paper_rate"] == pytest.approx(0.0625)  # α/4/γ, α = 1/4
    # Issue 11: the verdict per row, judged by the numerical abscissa, and what else goes with it.
    for row in rows:
        holds = row["paper_condition_holds"]
        assert row["verdict"] == ("bound holds" if holds else "condition fails")
        if holds:
            assert row["tightness"] == pytest.approx(row["numerical_abscissa"] / row["paper_rate"], rel=1e-9)
            assert row["worst_excess"] <= 1.0 + 1e-9  # ‖exp(−tA)‖_M ≤ e^{−(c/γ)t} on the small mesh
        assert row["errors_grow"] == (row["numerical_abscissa"] < 0)
        assert row["structural_rate"] == pytest.approx(1.0, abs=1e-6)
        assert row["shape_rate"] > 1.0 and 0.0 < row["eta_max_iteration"] < 2.0


def test_quick_study_tables_match_the_golden_ones_and_the_files(tmp_path):
    result = convergence.run(_quick_config(), tmp_path)
    assert result.study == "convergence" and result.out == tmp_path
    assert_same_tables(result.tables, convergence_render.read_tables(GOLDEN), rtol=1e-9)
    # the tables are the rows of the CSVs, exactly
    assert_same_tables(convergence_render.read_tables(tmp_path), result.tables, rtol=0.0)
    # summary.md comes from the tables alone: rendering the CSVs read back writes the same text
    again = tmp_path / "again"
    again.mkdir()
    config = json.loads((tmp_path / "config.json").read_text())
    seconds = float(result.summary.read_text().split("; total ")[1].split(" s.")[0])
    convergence_render.render(convergence_render.read_tables(tmp_path), again, config=_quick_config(),
                              seconds=seconds)
    assert (again / "summary.md").read_text() == result.summary.read_text()
    assert config["problems"] == ["ou1d", "statediff2d"] and config["cells_2d"] == 20

    for stem in ("error_ou1d", "error_statediff2d", "rates_vs_gamma", "worst_case", "dynamics_ou1d",
                 "dynamics_statediff2d"):
        _valid_png(tmp_path / f"{stem}.png")
        assert (tmp_path / f"{stem}.pdf").read_bytes()[:4] == b"%PDF"
        assert {tmp_path / f"{stem}.png", tmp_path / f"{stem}.pdf"} <= set(result.figures)

    rows = result.tables["rates"]
    assert len(rows) == 2 * 4
    _check_rates(rows)
    assert list(result.tables["trajectories"][0]) == ["problem", "discount_rate", "t", "error_relative", "envelope"]
    worst = result.tables["worst_case"]
    assert {w["problem"] for w in worst} == {"ou1d", "statediff2d"}
    assert all(w["worst_case"] <= w["omega_bound"] * (1 + 1e-9) for w in worst)
    # The per-loss expected dynamics: every registered loss × Δt on the study's problems.
    dyn = result.tables["dynamics"]
    assert {d["loss"] for d in dyn} == set(QUICK_LOSSES) and {d["problem"] for d in dyn} == {"ou1d", "statediff2d"}
    assert {d["dt"] for d in dyn} == {0.1, 0.01, 0.001}
    # the losses whose prediction holds no V(s) (dTD, and its model-based oracle) leave the level free
    assert all(d["null_dim"] == (1 if d["loss"] in ("dtd", "oracle-dtd") else 0) for d in dyn)

    h = result.headline
    assert (h["problems"], h["discount_rates"], h["rows"]) == (2, 4, 8)
    assert h["condition_holds"] == sum(r["paper_condition_holds"] for r in rows) == h["bound_holds"]
    assert h["bound_fails"] == 0 and h["condition_fails"] == 8 - h["condition_holds"]
    tight = [r["tightness"] for r in rows if r["paper_condition_holds"]]
    assert (h["tightness_min"], h["tightness_max"]) == (min(tight), max(tight)) and h["tightness_min"] > 1
    assert h["errors_grow_where_condition_fails"] == sum(r["errors_grow"] for r in rows if not r["paper_condition_holds"])
    assert h["structural_rate_min"] == pytest.approx(1.0, abs=1e-6) == h["structural_rate_max"]


def test_the_command_takes_every_config_field_as_a_flag_and_prints_the_headline(tmp_path, capsys):
    rc = main(["study", "convergence", "--quick", "--no-dynamics", "--problems", "ou1d", "--discount-rates", "1",
               "10", "--cells-1d", "16", "--worst-cells-1d", "8", "--worst-points", "3", "--no-step-bound",
               "--out", str(tmp_path)])
    assert rc == 0
    config = json.loads((tmp_path / "config.json").read_text())
    assert (config["cells_1d"], config["worst_cells_1d"], config["worst_points"], config["step_bound"],
            config["dynamics"], config["discount_rates"]) == (16, 8, 3, False, None, [1.0, 10.0])
    assert config["n_random"] == 4  # the rest is the quick preset
    out = capsys.readouterr().out.splitlines()
    assert "rows: 2" in out and "bound_fails: 0" in out and out[-1] == f"written {tmp_path / 'summary.md'}"
    with open(tmp_path / "rates.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["cells"] for r in rows] == ["16", "16"] and {r["eta_max_iteration"] for r in rows} == {"nan"}
    assert not (tmp_path / "dynamics.csv").exists()


def test_run_returns_the_rates_table_with_its_verdicts(tmp_path):
    config = convergence.ConvergenceStudyConfig.quick(problems=("ou1d",), discount_rates=(1.0,), cells_1d=16,
                                                      worst_cells_1d=8, worst_points=3, dynamics=None)
    rows = convergence.run(config, tmp_path).tables["rates"]
    assert [(r["problem"], r["discount_rate"]) for r in rows] == [("ou1d", 1.0)]
    assert rows[0]["verdict"] == "bound holds"


@pytest.mark.parametrize("change, text", [({"problems": ("nope",)}, "valid names"), ({"discount_rates": ()}, "γ"),
                                          ({"cells_1d": 0}, "cells_1d"), ({"order": 3}, "order"),
                                          ({"seed": -1}, "seed"), ({"worst_points": 1}, "worst_points"),
                                          ({"step_size": float("nan")}, "step_size"),
                                          ({"problems": ("lq2d",), "cells_2d": 10 ** 6}, "--cells-2d .* too large"),
                                          ({"problems": ("lq2d",), "worst_cells_2d": 60}, "largest worst_cells_2d")])
def test_the_config_refuses_bad_settings_on_construction(change, text):
    with pytest.raises(ValueError, match=text):
        convergence.ConvergenceStudyConfig.quick(**change)


def test_rates_command_writes_json_with_the_issue_fields(tmp_path, capsys):
    rc = main(["rates", "statediff1d", "--cells", "32", "--n-random", "2", "--out", str(tmp_path)])
    assert rc == 0
    d = json.loads((tmp_path / "rates.json").read_text())
    for key in ("paper_rate", "l2_bound_rate", "numerical_abscissa", "spectral_abscissa", "empirical_rate",
                "paper_condition_holds", "trajectory", "fit_window"):
        assert key in d
    assert d["paper_rate"] == pytest.approx(0.0625, rel=1e-6)  # α/4/γ with α = 0.25, γ = 1
    assert len(d["trajectory"]["t"]) == len(d["trajectory"]["error"]) == d["steps"] + 1
    assert "spectral_abscissa" in capsys.readouterr().out
    _valid_png(tmp_path / "rates.png")


def test_bad_input_is_one_line_exit_2(tmp_path, capsys):
    assert main(["rates", "ou1d", "--cells", "2", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "n_eigs" in err[0] and "cells=2" in err[0]
    assert main(["study", "convergence", "--quick", "--problems", "nope", "--out", str(tmp_path)]) == 2
    assert "valid names" in capsys.readouterr().err
    # a new folder: the failed run above claimed tmp_path for its settings (studies.outdir: one grid per folder)
    assert main(["rates", "ou1d", "--t-final", "-1", "--out", str(tmp_path / "other")]) == 2
    assert "t_final" in capsys.readouterr().err
