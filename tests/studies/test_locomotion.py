"""The locomotion grid end to end on its quick preset (real Brax hopper, tiny budget)."""

import dataclasses
import json
import socket
from pathlib import Path

import numpy as np
import pytest

from rl import train_loop
from studies import locomotion
from studies.locomotion import render as locomotion_render
from studies.runtime import outdir
from studies.runtime.executor import make_executor
from studies.cli.main import main
from golden_tables import assert_same_table

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


GOLDEN = Path(__file__).parent / "golden" / "locomotion"


GRID = dataclasses.replace(locomotion.LocomotionConfig.quick(), critics=("td", "beta-dtd"))
"""The default run's grid: the quick preset less beta-naive-dtd (a compile of its own; its loss's
gradients are tests/rl/test_losses.py's). The full quick preset is the golden test's (-m golden)."""


FLOAT32_PPO_REL = 1e-3
"""Tolerance of the float32 PPO returns against the golden ones (written before issue 32). Issue 32's
fused Taylor pass (β-dTD's ΔsᵀHΔs) and the critic's normaliser applied as one affine map
(rl.ppo.value_function) changed these float32 programs at round-off, TD included: measured on the
grid's rows (AMD EPYC, 2026-12-21) 1.6e-6 (td) and 2.4e-6 (beta-dtd) relative in the mean return,
2.6e-5 and 3e-5 in its std across seeds. Another seed, critic or preset moves them by far more than
1e-3 (the two critics differ by 20 % at the first chunk)."""


@pytest.fixture(scope="module")
def quick_grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("loco")
    result = locomotion.run(GRID, out)
    return out, result


def test_grid_runs_give_the_golden_returns(quick_grid):
    """Each run of the grid is the quick preset's run of the same critic (cells are independent, the
    seeds fixed): its returns.csv equals the golden one."""
    out, _ = quick_grid
    for run in GRID.runs():
        assert_same_table(out / "runs" / run.key / "returns.csv", GOLDEN / "runs" / f"{run.key}.returns.csv",
                          rel=FLOAT32_PPO_REL)


@pytest.mark.golden
def test_quick_grid_gives_the_golden_tables(tmp_path):
    """The quick preset's tables equal those of the code before the study contract (golden/locomotion,
    written by the original code: runs.csv, aggregates.csv, power.csv and each run's returns.csv)."""
    out = tmp_path / "loco"
    result = locomotion.run(locomotion.LocomotionConfig.quick(), out)
    for name in ("runs", "aggregates", "power"):
        assert_same_table(out / f"{name}.csv", GOLDEN / f"{name}.csv")
    for run in locomotion.LocomotionConfig.quick().runs():
        assert_same_table(out / "runs" / run.key / "returns.csv", GOLDEN / "runs" / f"{run.key}.returns.csv")
    assert locomotion.LocomotionConfig.quick().seeds >= 2
    finals = {}
    for r in result.tables["runs"]:
        finals.setdefault(r["critic"], []).append(r["final_return"])
    assert result.headline == {f"final_return {c}": pytest.approx(sum(v) / len(v)) for c, v in finals.items()}


def test_render_reads_the_tables_back(quick_grid, tmp_path):
    """locomotion_render draws the same summary from the CSVs read back as from the tables in memory."""
    from studies.locomotion import render as locomotion_render

    out, result = quick_grid
    tables = locomotion_render.read_tables(out)
    assert set(tables) == {"runs", "aggregates", "power", "curves", "run_info"}
    locomotion_render.render(tables, tmp_path, GRID)
    assert (tmp_path / "summary.md").read_text() == result.summary.read_text()


def test_quick_grid_writes_every_output(quick_grid):
    out, result = quick_grid
    assert len(locomotion.LocomotionConfig.quick().runs()) == 3  # the preset: hopper × noise 0 × three critics
    runs = GRID.runs()
    assert len(runs) == 2  # this grid: two of them
    for run in runs:
        header = (out / "runs" / run.key / "returns.csv").read_text().splitlines()[0]
        assert header == "x,mean,std,n_seeds"
        info = json.loads((out / "runs" / run.key / "run.json").read_text())
        assert len(info["final_return"]) == GRID.seeds
        assert all(np.isfinite(info["final_return"]))
    for fig in ("figure1.png", "figure1.pdf"):
        assert (out / fig).stat().st_size > 1000
    assert (out / "figure1.png").read_bytes()[:8] == PNG_MAGIC
    rows = (out / "runs.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * GRID.seeds
    for name, table in result.tables.items():  # the tables are the CSVs' rows (those written)
        if table:
            assert len((out / f"{name}.csv").read_text().splitlines()) == 1 + len(table), name
    assert {r["critic"] for r in result.tables["aggregates"]} == set(GRID.critics)
    assert len(result.tables["curves"]) == sum(len((out / "runs" / r.key / "returns.csv").read_text().splitlines()) - 1
                                               for r in runs)
    assert result.summary.is_file() and result.tables["critic_accuracy"] == []


def test_rerun_skips_finished_cells(quick_grid, monkeypatch):
    out, _ = quick_grid
    def boom(*a, **k):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(train_loop, "run_training", boom)
    markers = sorted((out / "runs").glob("*/run.json"))
    before = [m.stat().st_mtime_ns for m in markers]
    summary = locomotion.run(GRID, out).summary
    assert [m.stat().st_mtime_ns for m in markers] == before  # no run was touched
    assert summary.is_file()


def test_killed_cell_resumes_from_its_checkpoint(quick_grid, tmp_path):
    config = dataclasses.replace(locomotion.LocomotionConfig.quick(), critics=("td",))
    run = config.runs()[0]
    d = tmp_path / "runs" / run.key
    task = {**dataclasses.asdict(run), **config.shared(), "overrides": list(config.overrides)}
    with outdir.claim(tmp_path, locomotion.STUDY, config.to_dict()):  # as run_study does before any run
        train_loop.run_training(locomotion.run_config(task), d, max_chunks=1, progress=False)  # "killed" after one chunk
    locomotion.run(config, tmp_path)
    info = json.loads((d / "run.json").read_text())
    assert info["resumed"] is True
    # The resumed run ends with the uninterrupted run's numbers (same seeds, CPU).
    done = json.loads((quick_grid[0] / "runs" / run.key / "run.json").read_text())
    np.testing.assert_allclose(info["final_return"], done["final_return"], rtol=1e-5)


@pytest.mark.slow  # Ray against local for any task: tests/studies/test_executor.py (default run)
def test_ray_backend_gives_the_local_csvs(quick_grid, tmp_path):
    import ray  # noqa: F401  (the distributed extra is part of the test install: fail, don't skip)
    config = dataclasses.replace(locomotion.LocomotionConfig.quick(), critics=("td",))
    with make_executor("ray", num_cpus=2) as executor:
        locomotion.run(config, tmp_path, executor=executor)
    key = config.runs()[0].key
    ours = np.genfromtxt(tmp_path / "runs" / key / "returns.csv", delimiter=",", names=True)
    local = np.genfromtxt(quick_grid[0] / "runs" / key / "returns.csv", delimiter=",", names=True)
    assert ours.dtype.names == local.dtype.names
    # The same steps exactly; the float32 returns to 1e-5: a Ray worker's XLA CPU client reduces in
    # another order than the parent's (measured: 1e-6 relative, the same before the study contract).
    np.testing.assert_array_equal(ours["x"], local["x"])
    for name in ours.dtype.names:
        np.testing.assert_allclose(ours[name], local[name], rtol=1e-5, atol=1e-6, err_msg=name)


@pytest.mark.parametrize("kwargs, match", [
    ({"envs": ("hopper", "walker")}, "unknown name 'walker' in envs"),
    ({"critics": ()}, "critics must not be empty"),
    ({"noise_levels": ()}, "grid would be empty"),
    ({"noise_levels": (-0.1,)}, "noise_levels must be finite and >= 0"),
    ({"seeds": 0}, "seeds must be >= 1"),
    ({"noise_targets": ("action",)}, "unknown name 'action' in noise_targets"),
])
def test_bad_grid_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(locomotion.LocomotionConfig.quick(), **kwargs)


def test_refuses_a_folder_of_another_study(tmp_path, capsys):
    (tmp_path / "config.json").write_text('{"study": "convergence"}')
    rc = main(["study", "locomotion", "--quick", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "convergence" in err[0]
    assert (tmp_path / "config.json").read_text() == '{"study": "convergence"}'


def test_cli_unknown_env_is_one_line_exit_2(tmp_path, capsys):
    rc = main(["study", "locomotion", "--envs", "walker", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "walker" in err[0]


def test_unreachable_ray_address_is_one_line_and_writes_nothing(tmp_path, capsys):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "o"
    rc = main(["study", "locomotion", "--quick", "--executor", "ray", "--ray-address", f"127.0.0.1:{port}",
               "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--ray-address" in err[0]
    assert not out.exists()


def test_ppo_settings_ablation_runs_and_summary():
    """The PPO-settings axis adds one run per β critic (TD's is shared) and two difference tables."""
    config = dataclasses.replace(locomotion.LocomotionConfig.quick(), critics=("td", "beta-dtd"), ppo_settings=("own", "td"))
    runs = config.runs()
    keys = [r.key for r in runs]
    assert keys == ["hopper-noise0-td-state-next", "hopper-noise0-beta-dtd-state-next",
                    "hopper-noise0-beta-dtd-state-next-tdsettings"]  # the paper's keys are unchanged
    assert [r.is_paper for r in runs] == [True, True, False]
    rng = np.random.default_rng(0)
    done = {k: {"final_return": list(rng.normal(m, 1.0, 3)), "auc": list(rng.normal(m, 1.0, 3)),
                "steps_per_second": 1000.0} for k, m in zip(keys, (100.0, 100.0, 200.0))}
    text = locomotion_render.summary_markdown(config, runs, done, [("ppo_settings", "x")])
    assert "| hopper | 0 | state | beta-dtd | next | td |" in text
    own_minus_td = text.split("(own − td)")[1].splitlines()[2]
    assert own_minus_td.startswith("| hopper | 0 | beta-dtd | ")
    delta = float(own_minus_td.split("|")[4].split("[")[0])  # "effect [low, high], p_Holm p"
    assert -110 < delta < -90  # own (≈100) − TD settings (≈200)
    loss_alone = text.split("The loss alone")[1]
    assert "| better than TD |" in loss_alone  # 200 vs 100 at TD's settings
    with pytest.raises(ValueError, match="ppo_settings"):
        dataclasses.replace(locomotion.LocomotionConfig.quick(), ppo_settings=("tuned",))
    # Ablation variants only for the critics named: beta-naive-dtd keeps the paper's settings alone.
    some = dataclasses.replace(config, critics=("td", "beta-dtd", "beta-naive-dtd"), ablation_critics=("beta-dtd",))
    assert [r.key for r in some.runs()] == keys + ["hopper-noise0-beta-naive-dtd-state-next"]
    with pytest.raises(ValueError, match="ablation_critics"):
        dataclasses.replace(config, ablation_critics=("beta-iv-dtd",))


def test_aggregates_and_power_from_per_seed_results():
    """aggregate_rows / power_rows on hand-made per-seed results (no training): IQM = mean with 3
    seeds, P(β > TD) by hand, and the power rows from the pooled AUC spread."""
    td = locomotion.Run("hopper", 0.0, "td")
    beta = locomotion.Run("hopper", 0.0, "beta-dtd")
    done = {td.key: {"final_return": [1.0, 2.0, 3.0], "auc": [10.0, 12.0, 14.0]},
            beta.key: {"final_return": [0.0, 2.0, 4.0], "auc": [20.0, 22.0, 24.0]}}
    rows = locomotion.aggregate_rows([td, beta], done)
    by = {(r["critic"], r["quantity"]): r for r in rows}
    assert by[("td", "auc")]["iqm"] == pytest.approx(12.0)
    assert by[("td", "auc")]["iqm_low"] <= 12.0 <= by[("td", "auc")]["iqm_high"]
    assert by[("beta-dtd", "auc")]["p_improvement"] == 1.0
    # x = [0, 2, 4] against TD's [1, 2, 3]: 0 beats none, 2 beats 1 and ties 2, 4 beats all → 4.5/9
    assert by[("beta-dtd", "final_return")]["p_improvement"] == pytest.approx(0.5)
    assert np.isnan(by[("td", "auc")]["p_improvement"])
    power = locomotion.power_rows([td, beta], done)
    assert [r["effect"] for r in power] == list(locomotion.POWER_EFFECTS)
    assert power[0]["pooled_sd_auc"] == pytest.approx(2.0)  # both critics have sd 2
    # 10 % of TD's mean AUC (1.2) with sd 2 is d = 0.6: 45 seeds per arm; 20 % (d = 1.2): 12
    assert [r["seeds_needed"] for r in power] == [45, 12]
    text = locomotion_render.aggregates_markdown(rows, power)
    assert "| hopper | 0 | 12 | 2 | 45 | 12 |" in text
