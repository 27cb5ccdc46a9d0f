"""``hjbtk study locomotion --plan``: the grid's env steps, memory and time, printed; nothing written."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rl.presets import from_preset
from studies.locomotion import plan as lp
from studies.cli.main import main
from studies.locomotion import LocomotionConfig

PAPER = ["--envs", "hopper", "halfcheetah", "ant", "humanoid", "--noise", "0", "0.01", "0.05",
         "--critics", "td", "beta-naive-dtd", "beta-dtd", "--seeds", "5", "--timesteps", "2500000"]


def test_plan_of_the_papers_grid_prints_its_cost_and_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["study", "locomotion", "--plan", *PAPER]) == 0
    text = capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []
    assert "36 runs, 5 seeds (vmapped)" in text
    config = LocomotionConfig(noise_levels=(0.0, 0.01, 0.05), critics=("td", "beta-naive-dtd", "beta-dtd"))
    total = 0
    for run in config.runs():
        c = from_preset("paper", env=run.env, critic=run.critic, num_seeds=5, total_timesteps=2_500_000)
        total += c.num_updates * c.batch_size * 5  # whole chunks: a little over 2.5M steps per seed
    assert f"total: {total:,} env steps of training;" in text
    assert "time on a GPU: not measured" in text  # docs/results/gpu-rates.csv holds no measurement yet
    assert "this machine: " in text and "time at the measured CPU rate" in text


def test_study_without_out_or_plan_is_a_one_line_error(capsys):
    assert main(["study", "locomotion", "--envs", "hopper"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out is required (unless --plan)" in err[0]


def _rates():
    return {("hopper", "td", False, "own"): lp.Rate(4000.0, "m/td0", "cpu A"),
            ("hopper", "beta-dtd", True, "own"): lp.Rate(1000.0, "m/bdtd05", "cpu A")}


def test_rates_fall_back_to_the_nearest_measured_run_and_say_so():
    rates = _rates()
    assert lp.lookup(rates, "hopper", "td", 0.0, "own").steps_per_second == 4000.0
    hit = lp.lookup(rates, "hopper", "beta-naive-dtd", 0.01, "own")  # proxy critic, any noise > 0
    assert hit.steps_per_second == 1000.0 and "(as beta-dtd)" in hit.source
    scaled = lp.lookup(rates, "ant", "td", 0.0, "own")
    assert scaled.steps_per_second == pytest.approx(4000.0 * lp.RAW_RATES["ant"] / lp.RAW_RATES["hopper"])
    assert "raw step rates" in scaled.source
    assert lp.lookup(rates, "ant", "td", 0.0, "own", scale_envs=False) is None
    assert lp.lookup(rates, "hopper", "td", 0.05, "own") is None  # noise > 0 is not noise 0


def test_plan_rows_time_is_steps_over_rate_and_gpu_rows_come_from_the_table(tmp_path):
    table = tmp_path / "gpu.csv"
    table.write_text(",".join(lp.GPU_COLUMNS) + "\nH100,hopper,td,0,own,5,90000,2027-01-01,hjbtk ...\n")
    config = LocomotionConfig(envs=("hopper",), noise_levels=(0.0,), critics=("td",), seeds=2, timesteps=100_000)
    (row,) = lp.plan_rows(config, rates=_rates(), gpu=lp.gpu_rates(table))
    assert row["env_steps"] % (2 * 64 * 32) == 0 and row["env_steps"] >= 2 * 100_000
    assert row["cpu_hours"] == pytest.approx(row["env_steps"] / 4000.0 / 3600)
    assert row["gpu_hours"] == pytest.approx(row["env_steps"] / 90000.0 / 3600) and row["gpu_device"] == "H100"
    text = lp.format_plan(config, [row], this_cpu="cpu B")
    assert "this machine: cpu B; CPU rates measured on: cpu A" in text and "time on a GPU: " in text
    assert not math.isnan(row["memory_mb"])


def test_memory_estimate_counts_parameters_adam_batch_and_states():
    assert lp.network_parameters(2, 1, (3,)) == (2 * 3 + 3 + 3 * 1 + 1) + 1 + (2 * 3 + 3 + 3 * 1 + 1)
    cfg = from_preset("paper", env="hopper", critic="td", num_seeds=2)
    params = lp.network_parameters(11, 3, (256, 256))
    batch = 64 * 32 * (3 * 11 + 3 + 8) * 2
    assert lp.memory_bytes("hopper", cfg) == 2 * (4 * (3 * params + batch) + 64 * lp.STATE_BYTES["hopper"])


def test_auc_of_a_curve_that_begins_before_the_first_episode_ends():
    # halfcheetah: the training return is NaN until the first 1000-step episodes end
    from studies.runtime.rungrid import curve_statistics

    x = np.array([10.0, 20.0, 30.0, 40.0, 50.0])
    ys = np.array([[np.nan, np.nan, 1.0, 3.0, 5.0],   # mean over [30, 50] of a line from 1 to 5: 3
                   [2.0, 2.0, 2.0, 2.0, 2.0],          # finite throughout: the plain mean over training
                   [np.nan, np.nan, np.nan, np.nan, 4.0],  # one point: no area
                   [np.nan] * 5])                     # a seed that never finished an episode
    final, auc = curve_statistics(x, ys)
    np.testing.assert_allclose(auc[:2], [3.0, 2.0])
    assert np.isnan(auc[2]) and np.isnan(auc[3])
    np.testing.assert_allclose(final[:3], [5.0, 2.0, 4.0])  # the last 10 % of [10, 50]: x >= 46
    assert np.isnan(final[3])
