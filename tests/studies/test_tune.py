"""studies.tune / hjbtk tune: DEHB over Table 2 writes trials and a preset the trainer loads.

The DEHB loop is checked with a cheap synthetic objective (milliseconds per trial); one real
hopper trial checks the path through rl.train_loop (its compile dominates: ~1 min on 2 cores).
"""

from __future__ import annotations

import csv
import inspect
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from rl.presets import from_preset, load_preset
from rl import train_loop
from studies import tune
from studies.cli.main import main
from studies.runtime.executor import make_executor

pytest.importorskip("dehb")


def _synthetic_trial(item: dict) -> dict:
    """A known landscape: best at learning_rate 1e-4 and clip_range 0.2; more steps → lower fitness."""
    c = item["config"]
    fitness = (math.log10(c["learning_rate"]) + 4.0) ** 2 + (c["clip_range"] - 0.2) ** 2 \
        + 100.0 / c["total_timesteps"]
    return {"fitness": fitness, "final_return": -fitness, "auc": -fitness, "steps": c["total_timesteps"],
            "seconds": 0.0, "compile_seconds": 0.0, "diverged": None}


def _rows(path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_table2_search_space():
    cs = tune.search_space("beta-dtd")
    hps = {hp.name: hp for hp in cs.values()}
    assert set(hps) == set(tune.TUNABLE)
    assert list(hps["num_steps"].sequence) == [8, 16, 32]
    assert (hps["num_epochs"].lower, hps["num_epochs"].upper) == (5, 19)  # range(5, 20)
    assert list(hps["minibatch_size"].sequence) == [256, 512]
    lr = hps["learning_rate"]
    assert (lr.lower, lr.upper, lr.log) == (1e-6, 5e-3, True)
    assert set(hps["normalize_advantage"].choices) == {True, False}
    for name, bounds in {"gae_lambda": (0.8, 0.9999), "clip_range": (0.0, 0.9), "ent_coef": (0.0, 0.3),
                         "vf_coef": (0.0, 1.0), "beta": (0.0, 1.0)}.items():
        assert (hps[name].lower, hps[name].upper) == bounds
    assert "beta" not in {hp.name for hp in tune.search_space("td").values()}
    assert "num_steps" not in tune.searched("td", {"num_steps": 8})


def test_dehb_with_a_synthetic_objective_writes_a_loadable_preset(tmp_path, capsys):
    config = tune.TuneConfig(env="hopper", critic="beta-dtd", budget_min=100, budget_max=900, fevals=14)
    result = tune.tune(config, tmp_path / "t", trial_fn=_synthetic_trial)
    out = tmp_path / "t"
    rows = _rows(out / "trials.csv")
    assert len(rows) == 14 == len(result.trials)
    # eta = 3 between 100 and 900: Hyperband's fidelities are exactly 100, 300, 900.
    assert {int(r["fidelity"]) for r in rows} == {100, 300, 900}
    for r in rows:
        assert 1e-6 <= float(r["learning_rate"]) <= 5e-3 and 0.0 <= float(r["beta"]) <= 1.0
        assert int(r["num_steps"]) in (8, 16, 32) and 5 <= int(r["num_epochs"]) <= 19
    # The incumbent is the best trial at the largest fidelity reached.
    top = [r for r in rows if int(r["fidelity"]) == 900]
    best = min(top, key=lambda r: float(r["fitness"]))
    assert result.incumbent["trial"] == int(best["trial"])
    preset = json.loads((out / "incumbent.json").read_text())
    assert preset["learning_rate"] == pytest.approx(float(best["learning_rate"]), rel=1e-12)
    assert preset["total_timesteps"] == 900 and preset["num_envs"] == 64
    assert preset["env"] == "hopper" and preset["critic"] == "beta-dtd"
    # Both loaders of the train CLI accept it, and the preset's values win over the paper's.
    assert load_preset(out / "incumbent.json")["beta"] == preset["beta"]
    cfg = from_preset(str(out / "incumbent.json"), env="hopper", critic="beta-dtd")
    assert cfg.learning_rate == preset["learning_rate"] and cfg.num_epochs == int(best["num_epochs"])
    assert json.loads((out / "config.json").read_text())["study"] == "tune"
    assert "] 14/14 done: trial " in capsys.readouterr().err
    # A second run into the same folder resumes: the finished search has nothing left to run.
    before = (out / "trials.csv").read_bytes()
    assert len(tune.tune(config, out, trial_fn=_synthetic_trial, progress=False).trials) == 14
    assert (out / "trials.csv").read_bytes() == before


def test_dehb_trials_run_through_a_ray_executor(tmp_path):
    pytest.importorskip("ray")
    config = tune.TuneConfig(env="hopper", critic="td", budget_min=100, budget_max=300, fevals=6,
                             overrides={"num_steps": 8})
    with make_executor("ray", num_cpus=2) as ex:
        result = tune.tune(config, tmp_path / "t", executor=ex, trial_fn=_synthetic_trial, progress=False)
    rows = _rows(tmp_path / "t" / "trials.csv")
    assert len(rows) == 6 and sorted(int(r["trial"]) for r in rows) == list(range(6))
    assert all(float(r["fitness"]) == pytest.approx(_synthetic_trial(
        {"config": {"learning_rate": float(r["learning_rate"]), "clip_range": float(r["clip_range"]),
                    "total_timesteps": int(r["fidelity"])}})["fitness"]) for r in rows)
    assert "beta" not in rows[0] and result.preset["beta"] is None and result.preset["num_steps"] == 8


def test_hjbtk_tune_runs_a_real_hopper_trial(tmp_path, capsys):
    """One real trial, as small as the trainer allows: 8 envs × 8 steps, 1 epoch, 10-step episodes."""
    out = tmp_path / "tune"
    rc = main(["tune", "--env", "hopper", "--critic", "beta-dtd", "--budget-min", "128", "--budget-max", "384",
               "--fevals", "1", "--set", "num_envs=8", "--set", "num_steps=8", "--set", "minibatch_size=64",
               "--set", "num_epochs=1", "--set", "hidden_sizes=[16,16]", "--set", "episode_length=10",
               "--out", str(out)])
    assert rc == 0
    rows = _rows(out / "trials.csv")
    assert len(rows) == 1 and int(rows[0]["fidelity"]) == 128 and int(rows[0]["steps"]) == 128
    # Fitness = −final return, recomputed here from the trial's own per-seed curve (one point).
    seed_curve = _rows(out / "trials" / "0000" / "returns_seed0.csv")
    assert float(rows[0]["fitness"]) == pytest.approx(-float(seed_curve[-1]["return"]), rel=1e-6)
    assert np.isfinite(float(rows[0]["fitness"])) and float(rows[0]["fitness"]) < tune.FAILED_FITNESS
    cfg = from_preset(str(out / "incumbent.json"), env="hopper", critic="beta-dtd")
    assert (cfg.num_envs, cfg.num_steps, cfg.hidden_sizes, cfg.total_timesteps) == (8, 8, (16, 16), 384)
    assert cfg.beta == pytest.approx(float(rows[0]["beta"]))
    assert "incumbent: trial 0 (of 1 trials)" in capsys.readouterr().out


def test_ten_real_trials_compile_the_chunk_once(tmp_path):
    """Issue 14: the searched continuous hyperparameters (learning rate, λ, clip range, entropy and
    value weights, β, the advantage flag) are runtime inputs of the compiled chunk, so 10 trials of
    one architecture compile once. Tiny settings: positional backend, 8 envs × 8 steps, 16-16 nets,
    fidelities 640 and 1920 steps (both ≥ one 10-update chunk, so the chunk has one shape)."""
    train_loop._CACHE.clear()
    before = train_loop.compile_count()
    config = tune.TuneConfig(env="hopper", critic="beta-dtd", budget_min=640, budget_max=1920, fevals=10,
                             overrides={"num_envs": 8, "num_steps": 8, "minibatch_size": 64, "num_epochs": 1,
                                        "hidden_sizes": [16, 16], "episode_length": 10, "backend": "positional"})
    tune.tune(config, tmp_path / "t", progress=False)
    rows = _rows(tmp_path / "t" / "trials.csv")
    assert len(rows) == 10
    assert len({r["learning_rate"] for r in rows}) > 1 and len({r["beta"] for r in rows}) > 1
    assert train_loop.compile_count() - before == 1
    assert sum(float(r["compile_seconds"]) > 0 for r in rows) == 1


@pytest.mark.slow
def test_hjbtk_tune_on_a_local_ray_instance_runs_real_trials_in_parallel(tmp_path):
    """Two real hopper trials at once on a 2-CPU Ray instance (~2-3 min here: two compiles)."""
    pytest.importorskip("ray")
    out = tmp_path / "tune"
    rc = main(["tune", "--env", "hopper", "--critic", "td", "--budget-min", "128", "--budget-max", "384",
               "--fevals", "2", "--set", "num_envs=8", "--set", "num_steps=8", "--set", "minibatch_size=64",
               "--set", "num_epochs=1", "--set", "hidden_sizes=[16,16]", "--set", "episode_length=10",
               "--executor", "ray", "--num-cpus", "2", "--quiet", "--out", str(out)])
    assert rc == 0
    rows = _rows(out / "trials.csv")
    assert len(rows) == 2 and all(float(r["fitness"]) < tune.FAILED_FITNESS for r in rows)
    assert {r["trial"] for r in rows} == {"0", "1"}
    assert (out / "trials" / "0001" / "returns.csv").exists()


@pytest.mark.parametrize("argv, message", [
    (["--env", "walker", "--critic", "td"], "unknown env 'walker'"),
    (["--env", "hopper", "--critic", "dtd"], "unknown critic 'dtd'"),
    (["--env", "hopper", "--critic", "td", "--budget-min", "0"], "--budget-min must be a positive integer"),
    (["--env", "hopper", "--critic", "td", "--budget-min", "500", "--budget-max", "500"],
     r"--budget-min \(500\) must be < --budget-max \(500\)"),
    (["--env", "hopper", "--critic", "td", "--fevals", "0"], "--fevals must be an integer >= 1"),
    (["--env", "hopper", "--critic", "td", "--objective", "best"], "unknown objective 'best'"),
    (["--env", "hopper", "--critic", "td", "--set", "colour=3"], "--set: colour cannot be set"),
    (["--env", "hopper", "--critic", "td", "--set", "beta=0.3"], "--set beta applies only"),
    (["--env", "hopper", "--critic", "td", "--set", "num_envs=8"], "does not fit the fixed settings"),
    (["--env", "hopper", "--critic", "td", "--executor", "dask"], "unknown executor 'dask'"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, message):
    rc = main(["tune", *argv, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and re.search(message, err[0]), err
    assert not (tmp_path / "o").exists()  # nothing written


# ----------------------------------------------------------------------------- same outputs, DEHB's private API

GOLDEN = Path(__file__).parent / "golden" / "tune"


def _assert_same_table(rows: list[dict], golden: list[dict]) -> None:
    """trials.csv against the golden copy written by the code before issue 21's split: strings and
    integers exactly, floats to rtol 1e-9."""
    assert len(rows) == len(golden) and list(rows[0]) == list(golden[0])
    for row, want in zip(rows, golden):
        for key, text in want.items():
            try:
                expected = float(text)
            except ValueError:
                assert row[key] == text, (key, row[key], text)
                continue
            if text.lstrip("-").isdigit():
                assert row[key] == text, (key, row[key], text)
            else:
                assert float(row[key]) == pytest.approx(expected, rel=1e-9, abs=0.0), (key, row[key], text)


def test_dehb_is_used_through_its_public_interface_only():
    """No private DEHB attribute (``._`` on the dehb object or class, no override of a private
    method): counting trials and brackets needs only what ``ask`` returns."""
    from importlib.metadata import version

    from studies.tune import search

    source = inspect.getsource(search)
    assert not re.search(r"(dehb|DEHB)\._", source) and "def _setup_logger" not in source
    assert version("dehb") == "0.1.1", "pinned in pyproject.toml's tune extra and requirements/lock-all.txt"


@pytest.mark.parametrize("budget", [{"fevals": 14}, {"brackets": 2}])
def test_a_tiny_dehb_run_gives_the_golden_trials(tmp_path, budget):
    """Both budgets (the brackets one ends at the first job of the bracket past the budget) against
    the golden trials and preset (tests/studies/golden/tune, written by the code before the split)."""
    (kind,) = budget
    config = tune.TuneConfig(env="hopper", critic="beta-dtd", budget_min=100, budget_max=900, **budget)
    result = tune.tune(config, tmp_path / "t", trial_fn=_synthetic_trial, progress=False)
    _assert_same_table(_rows(tmp_path / "t" / "trials.csv"), _rows(GOLDEN / f"trials_{kind}.csv"))
    golden_preset = json.loads((GOLDEN / f"incumbent_{kind}.json").read_text())
    for preset in (json.loads((tmp_path / "t" / "incumbent.json").read_text()), result.preset):
        assert set(preset) == set(golden_preset)
        for key, want in golden_preset.items():
            if isinstance(want, float):
                assert preset[key] == pytest.approx(want, rel=1e-9, abs=0.0), key
            else:
                assert list(preset[key]) == want if isinstance(want, list) else preset[key] == want, key


def test_study_result_headline_names_the_incumbent(tmp_path):
    config = tune.TuneConfig(env="hopper", critic="td", budget_min=100, budget_max=300, fevals=5,
                             overrides={"num_steps": 8})
    lines = []
    result = tune.study_result(config, tune.tune(config, tmp_path / "t", trial_fn=_synthetic_trial,
                                                 progress=lines.append))
    assert len(lines) == 5 and lines[-1].startswith("[tune hopper/td] 5/5 done: trial 4")
    assert result.study == "tune" and result.tables["trials"] == [
        {k: v for k, v in row.items()} for row in result.tables["trials"]]
    assert len(result.tables["trials"]) == 5 == result.headline["trials"]
    best = result.tables["trials"][result.headline["best trial"]]
    assert result.headline["best fitness"] == best["fitness"] and result.headline["best fidelity"] == best["fidelity"]
    assert "num_steps" not in result.headline["best config"] and "learning_rate=" in result.headline["best config"]
    assert result.summary is None and not result.figures


def test_quick_preset_is_valid_and_small():
    quick = tune.TuneConfig.quick()
    assert quick.budget_max <= 384 and quick.fevals == 3
    assert tune.TuneConfig.quick(fevals=2).fevals == 2
