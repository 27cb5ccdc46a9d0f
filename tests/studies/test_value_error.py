"""studies.value_error and its CLI commands, end to end with tiny budgets."""

import json

import pytest

from studies.cli import main
from studies.value_error import ValueErrorConfig, run_study


def test_tiny_study_end_to_end(tmp_path):
    # The quick preset's structure with a smaller budget (the full --quick run is the CI job).
    config = ValueErrorConfig.quick(losses=("td", "dtd"), dts=(0.1, 0.01), noise_levels=(1.0,), n_paths_sweep=(50,),
                                    n_paths=100, n_steps=20, n_updates=100, seeds=2, sweeps=("dt", "samples"))
    result = run_study(config, tmp_path, progress=None)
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


@pytest.mark.parametrize("argv,match", [
    (["evaluate", "ou1d", "--loss", "beta-dtd", "--dt", "0.01"], "--beta is required"),
    (["evaluate", "ou1d", "--loss", "td", "--beta", "0.5", "--dt", "0.01"], "applies only"),
    (["evaluate", "nope", "--loss", "td", "--dt", "0.01"], "unknown problem"),
])
def test_evaluate_bad_input(tmp_path, capsys, argv, match):
    assert main(argv + ["--out", str(tmp_path)]) == 2
    assert match in capsys.readouterr().err
