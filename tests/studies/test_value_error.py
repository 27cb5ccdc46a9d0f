"""studies.value_error and its CLI commands, end to end with tiny budgets."""

import json

import pytest

import numpy as np

from studies.cli import main
from studies.stats import mean_interval
from studies.value_error import COLUMNS, ValueErrorConfig, log_interval, run_study


def test_tiny_study_end_to_end(tmp_path):
    # The quick preset's structure with a smaller budget (the full --quick run is the CI job).
    # Without the prediction (tests/studies/test_value_error_predicted.py runs it).
    config = ValueErrorConfig.quick(losses=("td", "dtd"), dts=(0.1, 0.01), noise_levels=(1.0,), n_paths_sweep=(50,),
                                    n_paths=100, n_steps=20, n_updates=100, seeds=2, sweeps=("dt", "samples"),
                                    predict=False)
    result = run_study(config, tmp_path, progress=None)
    assert not (tmp_path / "predicted.csv").exists() and result["comparison"] == []
    assert len(result["rows"]) == 2 * (2 * 2 + 2)  # (losses × dts + losses × one sample size) × seeds
    for name in ("config.json", "results.csv", "summary.csv", "summary.md", "error_vs_dt_ou1d.png",
                 "error_vs_dt_ou1d.pdf", "error_vs_samples_ou1d.png", "value_ou1d.png"):
        assert (tmp_path / name).is_file(), name
    text = (tmp_path / "summary.md").read_text()
    assert "Where does a dTD variant beat TD?" in text and "| 0.01 |" in text
    for row in result["summary"]:
        assert row["n_seeds"] == 2 and row["error_low"] <= row["error_mean"] <= row["error_high"]
    assert json.loads((tmp_path / "config.json").read_text())["seeds"] == 2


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
    result = run_study(config, tmp_path, progress=None)
    for row in result["rows"]:
        assert set(COLUMNS) <= set(row) and row["n_transitions"] == 2000
    for row in result["summary"]:
        for c in COLUMNS:
            assert 0.0 < row[f"{c}_low"] <= row[f"{c}_gmean"] <= row[f"{c}_high"], (c, row)
    text = (tmp_path / "summary.md").read_text()
    assert "computed on the log scale" in text and "## Findings" in text and "H¹-seminorm" in text
    assert "| Δt | transitions |" in text
    assert json.loads((tmp_path / "config.json").read_text())["fit"]["n_updates"] == 100


def test_log_interval_stays_positive_where_a_t_interval_does_not():
    # Three seeds of a positive error with a large spread: the t-interval of the mean runs below 0
    # (as the old demo report's 0.0596 [-0.0345, 0.154] did), the log-scale interval does not.
    errors = [0.012, 0.05, 0.117]
    assert mean_interval(errors).low < 0
    i = log_interval(errors)
    assert 0 < i.low < i.mean < i.high and i.mean == pytest.approx(np.exp(np.mean(np.log(errors))))
