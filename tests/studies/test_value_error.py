"""studies.value_error and its CLI commands, end to end with tiny budgets; the tables against the
ones the code before the study contract wrote (golden/value_error/, SAME OUTPUTS)."""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from studies.cli.main import main
from studies.runtime.contract import StudyResult
from studies.runtime.stats import mean_interval
from studies.runtime.stats import log_interval
from studies.value_error import COLUMNS, TIMING_COLUMNS, ValueErrorConfig, headline, run


GOLDEN = Path(__file__).parent / "golden" / "value_error"
#: Alias columns of summary.csv dropped on the study contract (the headline replaces them).
REMOVED = ("error_mean", "error_low", "error_high")


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _same(a: str, b: str, rtol: float) -> bool:
    if a == b:
        return True
    try:
        x, y = float(a), float(b)
    except ValueError:
        return False
    if math.isnan(x) and math.isnan(y):
        return True
    if abs(x) <= ROUND_OFF_ABS and abs(y) <= ROUND_OFF_ABS:  # both round-off (a solve's residual ~1e-16)
        return True
    return math.isclose(x, y, rel_tol=rtol, abs_tol=0.0)


ROUND_OFF_ABS = 1e-12
"""Values that are round-off by construction (the analyser's linear-solve residual, ~1e-16) compare as
zero when both are below this: their relative difference is the CPU's summation order (9.35e-16 in the
golden, 9.89e-16 on an AMD EPYC with AVX-512)."""


FLOAT32_FIT_RTOL = 1e-4
"""Tolerance of the float32 network fits against the goldens written before issue 32: fit_value's value
function became rl.networks.MLPValueFn (the input scale as one affine map, the fused Taylor pass), which
changed its float32 programs at round-off: measured up to 5e-7 relative on the tiny preset's errors
(AMD EPYC, 2026-12-21). Another seed, loss or Δt moves them by far more than 1e-4."""


def assert_same_tables(out: Path, case: str, tables, timing=TIMING_COLUMNS, rtol: float = 1e-9):
    """Every golden CSV of ``case`` against ``out``'s: same columns (less REMOVED and timing), same
    rows in the same order, strings and ints exact, floats to ``rtol``."""
    for golden in sorted((GOLDEN / case).glob("*.csv")):
        want, got = read_csv(golden), read_csv(out / golden.name)
        assert len(got) == len(want), golden.name
        drop = set(REMOVED) | set(timing)
        cols = [c for c in want[0] if c not in drop]
        assert [c for c in got[0] if c not in drop] == cols, (golden.name, list(got[0]), cols)
        for i, (w, g) in enumerate(zip(want, got)):
            bad = {c: (w[c], g[c]) for c in cols if not _same(w[c], g[c], rtol)}
            assert not bad, (golden.name, i, bad)
        assert len(tables[golden.stem]) == len(got)  # the returned table is the CSV's rows


def tiny_config(**changes) -> ValueErrorConfig:
    """test_tiny_study_end_to_end's grid (golden/value_error/tiny)."""
    kw = dict(losses=("td", "dtd"), dts=(0.1, 0.01), noise_levels=(1.0,), n_paths_sweep=(50,), n_paths=100,
              n_steps=20, n_updates=100, seeds=2, sweeps=("dt", "samples"), predict=False)
    kw.update(changes)
    return ValueErrorConfig.quick(**kw)


def test_tiny_study_end_to_end(tmp_path):
    # The quick preset's structure with a smaller budget (the full --quick run is the slow test below).
    # Without the prediction (tests/studies/test_value_error_predicted.py runs it).
    result = run(tiny_config(), tmp_path)
    assert isinstance(result, StudyResult) and result.study == "value-error" and result.summary == tmp_path / "summary.md"
    assert not (tmp_path / "predicted.csv").exists() and "comparison" not in result.tables
    assert_same_tables(tmp_path, "tiny", result.tables, rtol=FLOAT32_FIT_RTOL)
    rows, summary = result.tables["results"], result.tables["summary"]
    assert len(rows) == 2 * (2 * 2 + 2)  # (losses × dts + losses × one sample size) × seeds
    for name in ("config.json", "results.csv", "summary.csv", "values.csv", "summary.md", "error_vs_dt_ou1d.png",
                 "error_vs_dt_ou1d.pdf", "error_vs_samples_ou1d.png", "value_ou1d.png"):
        assert (tmp_path / name).is_file(), name
    assert {tmp_path / n for n in ("error_vs_dt_ou1d.png", "value_ou1d.png")} <= set(result.figures)
    for row in summary:
        assert row["n_seeds"] == 2 and row["relative_grid_low"] <= row["relative_grid_gmean"] <= row["relative_grid_high"]
        assert "error_mean" not in row
    assert json.loads((tmp_path / "config.json").read_text())["seeds"] == 2
    # the value figure's curves: the exact value and each loss's seed-0 fit on the same 401 points
    values = result.tables["values"]
    assert [c for c in dict.fromkeys(r["curve"] for r in values)] == ["exact (lq closed form (inner half))", "td", "dtd"]
    assert len(values) == 3 * 401 and {"problem", "s1", "value"} <= set(values[0])
    # the headline: the Δt sweep's relative error per loss and Δt, from the summary table
    dt_rows = [r for r in summary if r["sweep"] == "dt"]
    assert result.headline == {f"ou1d {r['loss']} Δt={r['dt']:g}": r["relative_grid_gmean"] for r in dt_rows}
    assert result.headline == headline(result.tables)


def test_headline_counts_agreement_with_the_prediction():
    summary = [dict(problem="p", sweep="dt", loss="beta-dtd", beta=0.5, dt=0.1, relative_grid_gmean=0.2),
               dict(problem="p", sweep="samples", loss="td", beta="", dt=0.1, relative_grid_gmean=0.3)]
    comparison = [dict(metric="relative_grid", sweep="dt", verdict="agrees"),
                  dict(metric="relative_grid", sweep="dt", verdict="measured above"),
                  dict(metric="h1_grid", sweep="dt", verdict="agrees"),
                  dict(metric="relative_grid", sweep="samples", verdict="agrees")]
    assert headline({"summary": summary, "comparison": comparison}) == {
        "p beta-dtd (β=0.5) Δt=0.1": 0.2, "prediction agrees (Δt sweep)": 1, "prediction compared (Δt sweep)": 2}


@pytest.mark.slow  # about 6 min on a loaded 2-core machine
def test_quick_preset_writes_the_golden_tables(tmp_path):
    result = run(ValueErrorConfig.quick(), tmp_path)
    assert_same_tables(tmp_path, "quick", result.tables, rtol=FLOAT32_FIT_RTOL)


@pytest.mark.parametrize("kwargs,match", [
    (dict(problems=("nope",)), "unknown problem"), (dict(losses=("gae",)), "unknown loss"),
    (dict(dts=(0.0,)), "dt"), (dict(betas=(1.5,)), "beta"), (dict(seeds=0), "seeds"),
    (dict(n_paths_sweep=(0,)), "n_paths_sweep"), (dict(sweeps=("time",)), "sweep"), (dict(noise_levels=(-1.0,)), "noise"),
    (dict(predicted_degree=0), "predicted_degree"), (dict(predicted_points=0), "predicted_points"),
])
def test_bad_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ValueErrorConfig(**kwargs)


def test_evaluate_command(tmp_path, capsys):
    out = tmp_path / "ev"
    rc = main(["evaluate", "ou1d", "--loss", "td", "--dt", "0.05", "--updates", "200", "--paths", "100",
               "--out", str(out)])
    assert rc == 0
    record = json.loads((out / "evaluation.json").read_text())
    assert 0.0 < record["relative_l2_error"] < 1.0 and record["loss"] == "td"
    assert (out / "value.png").is_file()
    assert set(record["errors"]) == set(COLUMNS) and record["errors"]["relative_grid"] == record["relative_l2_error"]
    assert all(0.0 < record["errors"][c] < 10.0 for c in COLUMNS)


def test_evaluate_takes_a_registered_loss_that_needs_a_second_successor(tmp_path):
    out = tmp_path / "ds"
    assert main(["evaluate", "ou1d", "--loss", "ds-dtd", "--dt", "0.05", "--updates", "50", "--paths", "20",
                 "--out", str(out)]) == 0
    record = json.loads((out / "evaluation.json").read_text())
    assert record["loss"] == "ds-dtd" and record["n_transitions"] == 20 * 100
    assert all(np.isfinite(record["errors"][c]) for c in COLUMNS)


@pytest.mark.parametrize("argv,match", [
    (["evaluate", "ou1d", "--loss", "beta-dtd", "--dt", "0.01"], "--beta is required"),
    (["evaluate", "ou1d", "--loss", "td", "--beta", "0.5", "--dt", "0.01"], "applies only"),
    (["evaluate", "nope", "--loss", "td", "--dt", "0.01"], "unknown problem"),
])
def test_evaluate_bad_input(tmp_path, capsys, argv, match):
    assert main(argv + ["--out", str(tmp_path)]) == 2
    assert match in capsys.readouterr().err


def test_study_reports_every_metric_with_positive_log_intervals(tmp_path):
    config = ValueErrorConfig.quick(losses=("ds-dtd",), dts=(0.1, 0.01), n_paths=100, n_steps=20, n_updates=100,
                                    seeds=2, sweeps=("dt",), predict=False)
    assert config.fit.n_updates == 100 and config.fit.hidden == (32, 32)  # FitConfig nested, overridable
    result = run(config, tmp_path)
    for row in result.tables["results"]:
        assert set(COLUMNS) <= set(row) and row["n_transitions"] == 2000
    for row in result.tables["summary"]:
        for c in COLUMNS:
            assert 0.0 < row[f"{c}_low"] <= row[f"{c}_gmean"] <= row[f"{c}_high"], (c, row)
    assert (tmp_path / "summary.md").is_file()
    assert json.loads((tmp_path / "config.json").read_text())["fit"]["n_updates"] == 100


def test_log_interval_stays_positive_where_a_t_interval_does_not():
    # Three seeds of a positive error with a large spread: the t-interval of the mean runs below 0
    # (as the old demo report's 0.0596 [-0.0345, 0.154] did), the log-scale interval does not.
    errors = [0.012, 0.05, 0.117]
    assert mean_interval(errors).low < 0
    i = log_interval(errors)
    assert 0 < i.low < i.mean < i.high and i.mean == pytest.approx(np.exp(np.mean(np.log(errors))))
