"""One contract, one test over every registered study (issue 31; as optax's ``_common_test.py`` runs
one test over every optimizer): every entry of `studies.registry.STUDIES` has

- ``run(config, out, *, progress=None, executor=None) -> StudyResult``, ``executor`` an object
  (`studies.runtime.executor.Executor`; a name such as "ray" is refused before anything is written);
- one render signature (`studies.runtime.contract.RENDER_PARAMETERS`), which compute receives;
- a frozen config with a ``quick()`` preset, a ``hjbtk study <name>`` command;
- (slow) a quick preset that returns a headline and its tables, stays within its budget
  (``Study.quick_seconds``), and a rerun that resumes: the same tables, no cell written again.

The executor is honoured: local and Ray give the same tables for convergence, value-error and
sample-efficiency (a tiny config of each in the default run, the quick presets under ``slow``), and
a tuning run resumes where it was interrupted.
"""

import dataclasses
import importlib
import inspect
import math
import time
from inspect import Parameter
from pathlib import Path

import pytest

from studies.cli.main import main
from studies.registry import STUDIES
from studies.runtime.contract import RENDER_PARAMETERS, StudyResult
from studies.runtime.executor import make_executor

NAMES = list(STUDIES)
POSITIONAL, KEYWORD = Parameter.POSITIONAL_OR_KEYWORD, Parameter.KEYWORD_ONLY
STUDIES_DIR = Path(__file__).resolve().parents[2] / "studies"


def _same_rows(a, b, rtol: float = 0.0, skip=()) -> list:
    """The cells where two tables differ (numbers to ``rtol``, NaN equal to NaN; ``skip``: columns
    left out, e.g. wall times)."""
    bad = []
    if len(a) != len(b):
        return [("rows", len(a), len(b))]
    for i, (x, y) in enumerate(zip(a, b)):
        if set(x) != set(y):
            bad.append((i, sorted(set(x) ^ set(y))))
            continue
        for k in x:
            u, v = x[k], y[k]
            if k in skip or u == v:
                continue
            if isinstance(u, float) and isinstance(v, float) and (
                    (math.isnan(u) and math.isnan(v)) or math.isclose(u, v, rel_tol=rtol, abs_tol=0.0)):
                continue
            bad.append((i, k, u, v))
    return bad


def test_the_registry_holds_every_study_package():
    packages = {p.name for p in STUDIES_DIR.iterdir() if (p / "render.py").is_file()}
    assert packages == {s.package for s in STUDIES.values()} and len(packages) == 8


@pytest.mark.parametrize("name", NAMES)
def test_run_takes_config_out_progress_and_an_executor(name):
    params = list(inspect.signature(STUDIES[name].module.run).parameters.values())
    assert [p.name for p in params] == ["config", "out", "progress", "executor"]
    assert [p.kind for p in params] == [POSITIONAL, POSITIONAL, KEYWORD, KEYWORD]
    assert all(p.default is None for p in params[2:])


@pytest.mark.parametrize("name", NAMES)
def test_one_render_signature_which_compute_receives(name):
    package = STUDIES[name].package
    render = importlib.import_module(f"studies.{package}.render").render
    params = list(inspect.signature(render).parameters.values())
    assert tuple(p.name for p in params) == RENDER_PARAMETERS
    assert [p.kind for p in params] == [POSITIONAL] * 3 + [KEYWORD] * 3
    assert all(p.default is None for p in params[3:])
    compute = importlib.import_module(f"studies.{package}.compute")
    assert inspect.signature(compute.run).parameters["render"].kind is KEYWORD


@pytest.mark.parametrize("name", NAMES)
def test_the_config_is_frozen_with_a_quick_preset(name):
    study = STUDIES[name]
    cls = study.config_class
    assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen
    quick = study.quick()
    assert isinstance(quick, cls)
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(quick, dataclasses.fields(cls)[0].name, None)
    assert study.module.STUDY == name  # config.json's study is the registry's name


@pytest.mark.parametrize("name", NAMES)
def test_each_study_has_its_command(name, capsys):
    assert (STUDIES_DIR / "cli" / "commands" / f"{STUDIES[name].command_module}.py").is_file()
    with pytest.raises(SystemExit) as e:
        main(["study", name, "--help"])
    assert e.value.code == 0 and f"hjbtk study {name}" in capsys.readouterr().out


@pytest.mark.parametrize("name", NAMES)
def test_an_executor_name_is_refused_before_anything_is_written(name, tmp_path):
    out = tmp_path / "o"
    with pytest.raises(TypeError, match="Executor"):
        STUDIES[name].run(STUDIES[name].quick(), out, executor="ray")
    assert not out.exists()


# ----------------------------------------------------------------------------- the executor honoured

def _tiny(name: str):
    """A config of a few seconds for the local-against-Ray comparison (the quick presets: slow test)."""
    study = STUDIES[name]
    if name == "convergence":
        from studies.convergence import DynamicsConfig

        return study.quick(problems=("ou1d",), discount_rates=(1.0, 10.0),
                           dynamics=DynamicsConfig.quick(problems=("ou1d",), losses=("td", "dtd"), dts=(0.1,)))
    if name == "value-error":
        from rl.evaluation import FitConfig

        return study.quick(losses=("td", "dtd"), dts=(0.1,), n_paths_sweep=(100,), seeds=2, predict=False,
                           fit=FitConfig(n_paths=100, n_steps=20, n_updates=50, batch_size=64, hidden=(8, 8)))
    return study.config_class(
        problems=("ou1d",), methods=("lstd", "phibe1"), dts=(0.01,), sizes=(1_000,), seeds=2,
        network_methods=("td",), network_problems=("ou1d",), network_dts=(0.01,), network_sizes=(2_000,),
        network_updates=20, network_batch=64, network_hidden=(8, 8), fem_cells_1d=60, grid_points_1d=61,
        state_sample=256)


#: Float32 network fits (value-error, sample-efficiency's networks) are not bit for bit the same in a
#: Ray worker: its XLA CPU client reduces in another order than the parent's (1e-6 relative measured
#: on the locomotion returns, tests/studies/test_locomotion.py). Everything in float64 (FEM, least
#: squares, spectra) must agree exactly.
FLOAT32_RTOL = {"convergence": 0.0, "value-error": 1e-5, "sample-efficiency": 1e-5}
TIMING = ("seconds", "seconds_per_fit", "wall_seconds")


@pytest.fixture(scope="module")
def ray_executor():
    pytest.importorskip("ray")
    with make_executor("ray", num_cpus=2) as ex:
        yield ex


def _local_and_ray(name: str, config, tmp_path, ray_executor) -> tuple[dict, dict]:
    """Run ``config`` locally and through Ray; return both results' tables (row lists per table name)."""
    assert ray_executor.kind == "ray"  # the second run really goes through Ray, not a local fallback
    study = STUDIES[name]
    local = study.run(config, tmp_path / "local")
    ray = study.run(config, tmp_path / "ray", executor=ray_executor)
    assert local.headline.keys() == ray.headline.keys()
    return local.tables, ray.tables


def _differences(name: str, local: dict, ray: dict) -> list:
    """What differs between the local and the Ray tables (empty: the same), timing columns skipped."""
    if sorted(local) != sorted(ray):
        return [("tables", sorted(local), sorted(ray))]
    if sum(map(len, local.values())) == 0:  # something is compared (a tiny grid may leave one table empty)
        return [("nothing compared", name)]
    out = []
    for table in local:
        if len(local[table]) != len(ray[table]):
            out.append((table, "rows", len(local[table]), len(ray[table])))
            continue
        bad = _same_rows(local[table], ray[table], rtol=FLOAT32_RTOL[name], skip=TIMING)
        if bad:
            out.append((table, bad[:5]))
    return out


@pytest.mark.parametrize("name", list(FLOAT32_RTOL))
def test_local_and_ray_give_the_same_tables(name, tmp_path, ray_executor):
    local, ray = _local_and_ray(name, _tiny(name), tmp_path, ray_executor)
    assert _differences(name, local, ray) == []


@pytest.mark.slow
@pytest.mark.parametrize("name", list(FLOAT32_RTOL))
def test_local_and_ray_give_the_same_tables_for_the_quick_presets(name, tmp_path, ray_executor):
    local, ray = _local_and_ray(name, STUDIES[name].quick(), tmp_path, ray_executor)
    assert _differences(name, local, ray) == []


# ----------------------------------------------------------------------------- a rerun resumes

def _synthetic_trial(item: dict) -> dict:
    """A tuning trial without training: fitness from the learning rate and the fidelity."""
    c = item["config"]
    fitness = (math.log10(c["learning_rate"]) + 3.0) ** 2 + 1000.0 / c["total_timesteps"]
    return {"fitness": fitness, "final_return": -fitness, "auc": -fitness, "steps": c["total_timesteps"],
            "seconds": 0.0, "compile_seconds": 0.0, "diverged": None}


class _Interrupt(Exception):
    pass


def _stops_at_trial_5(item: dict) -> dict:
    if item["trial"] == 5:
        raise _Interrupt("killed")
    return _synthetic_trial(item)


@pytest.mark.parametrize("budget", [{"fevals": 12}, {"brackets": 2}])
def test_an_interrupted_tuning_run_resumes_to_the_uninterrupted_trials(tmp_path, budget):
    from studies import tune

    config = tune.TuneConfig(env="hopper", critic="beta-dtd", budget_min=100, budget_max=900, **budget)
    whole = tune.tune(config, tmp_path / "whole", trial_fn=_synthetic_trial, progress=False)
    with pytest.raises(Exception, match="killed"):
        tune.tune(config, tmp_path / "resumed", trial_fn=_stops_at_trial_5, progress=False)
    assert len((tmp_path / "resumed" / "trials.csv").read_text().splitlines()) == 1 + 5
    lines = []
    resumed = tune.tune(config, tmp_path / "resumed", trial_fn=_synthetic_trial, progress=lines.append)
    assert "5 trials finished earlier" in lines[0]
    for name in ("trials.csv", "incumbent.json"):
        assert (tmp_path / "resumed" / name).read_bytes() == (tmp_path / "whole" / name).read_bytes(), name
    assert resumed.incumbent["trial"] == whole.incumbent["trial"]
    # A finished run resumes too: nothing left to do, the same files.
    again = tune.tune(config, tmp_path / "resumed", trial_fn=_synthetic_trial, progress=False)
    assert len(again.trials) == len(whole.trials)
    assert (tmp_path / "resumed" / "trials.csv").read_bytes() == (tmp_path / "whole" / "trials.csv").read_bytes()


def _recorded_cells(out: Path) -> dict:
    """Every per-cell record of a study folder and when it was written (``cells/``; ``runs/*/run.json``
    of the run grids; a tuning run's ``trials.csv``)."""
    files = [*out.glob("cells/*"), *out.glob("runs/*/run.json"), *out.glob("trials.csv")]
    return {p: p.stat().st_mtime_ns for p in files}


@pytest.mark.slow  # every quick preset, twice: about the length of `hjbtk demo` plus control and tune
@pytest.mark.parametrize("name", NAMES)
def test_the_quick_preset_keeps_its_budget_and_a_rerun_resumes(name, tmp_path):
    study = STUDIES[name]
    t0 = time.perf_counter()
    result = study.run(study.quick(), tmp_path)
    seconds = time.perf_counter() - t0
    assert isinstance(result, StudyResult) and result.study == name and result.out == tmp_path
    assert result.headline and result.summary is not None and result.summary.is_file()
    for table in result.tables:
        assert (tmp_path / f"{table}.csv").is_file(), table
    assert seconds <= study.quick_seconds, f"{name} quick preset: {seconds:.0f} s > {study.quick_seconds} s"
    recorded = _recorded_cells(tmp_path)
    assert recorded, "no per-cell record to resume from"
    again = study.run(study.quick(), tmp_path)
    assert _recorded_cells(tmp_path) == recorded  # nothing computed or written again
    for table in result.tables:
        assert not _same_rows(result.tables[table], again.tables[table]), table
