"""Real signals to the real command line, in subprocesses: nothing lost, nothing mixed.

- SIGINT to ``hjbtk train`` (an sde: env run) as soon as the process can take it — while it is
  still importing jax — leaves a checkpoint after the first chunk, exit status 130, and
  ``--resume`` ends with the same parameters and history, bit for bit, as an uninterrupted run.
- Two concurrent writers to one folder: the second is refused at once (exit 2, one line naming
  the holder's PID) and the first completes. The holder is paused with SIGSTOP while the second
  starts, so the outcome does not depend on timing.
- ``kill -9`` of ``hjbtk study value-error`` mid-grid: the rerun recomputes only the unfinished
  cells (progress line, cell files' mtimes) and writes the tables of an uninterrupted run (slow).
- The issue's case: ``study convergence --problems ou1d`` then ``--problems lq2d`` into one folder
  is refused, and the ou1d results stay whole; a resumed convergence or value-error grid writes
  the same tables as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from studies import convergence, value_error
from studies.runtime import outdir
from studies.cli.main import main

ROOT = Path(__file__).resolve().parents[2]
SMALL_PPO = dict(num_envs=16, num_steps=16, minibatch_size=128, num_epochs=2, hidden_sizes=[32, 32],
                 updates_per_chunk=2, learning_rate=1e-3)
TRAIN_STEPS = 40_000  # 79 chunks of 512 steps: long enough that an early signal lands before the end


def _cli(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "studies", *args], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_for(condition, what: str, timeout: float = 300.0, proc: subprocess.Popen | None = None) -> None:
    t0 = time.monotonic()
    while not condition():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the process ended (rc {proc.returncode}) before {what}: {proc.stderr.read()[-2000:]}")
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _catches_sigterm(pid: int) -> bool:
    """Whether ``pid`` has a handler for SIGTERM (Linux /proc): hjbtk's StopRequest is installed."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    caught = int(next(line.split()[1] for line in status.splitlines() if line.startswith("SigCgt:")), 16)
    return bool(caught >> (signal.SIGTERM - 1) & 1)


def _final_checkpoint(run: Path) -> tuple[int, dict, dict]:
    """(step, {leaf name: array}, metadata) of the latest checkpoint of a train folder, read raw."""
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(create=False)
    with ocp.CheckpointManager((run / "checkpoints").absolute(), options=options, item_names=("state", "meta")) as m:
        step = m.latest_step()
        got = m.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()))
    return step, {k: np.asarray(v) for k, v in got["state"].items()}, got["meta"]


def _one_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if "pjrt_executable" not in line]  # XLA's cache notice
    assert len(lines) == 1, err
    return lines[0]


def _train_args(tmp_path: Path) -> tuple[str, ...]:
    preset = tmp_path / "small.json"
    preset.write_text(json.dumps(SMALL_PPO))
    return ("train", "--env", "sde:lq2d", "--critic", "td", "--preset", str(preset), "--timesteps", str(TRAIN_STEPS),
            "--quiet")


def _assert_bit_for_bit(a: Path, b: Path, chunks: int) -> None:
    step_a, leaves_a, meta_a = _final_checkpoint(a)
    step_b, leaves_b, meta_b = _final_checkpoint(b)
    assert step_a == step_b == chunks and sorted(leaves_a) == sorted(leaves_b)
    for k in leaves_a:  # parameters, optimiser, normaliser, env states, RNG: bit for bit
        assert leaves_a[k].dtype == leaves_b[k].dtype and np.array_equal(leaves_a[k], leaves_b[k], equal_nan=True), k
    assert meta_a["history"] == meta_b["history"]  # every chunk's returns and losses
    assert (a / "returns.csv").read_text() == (b / "returns.csv").read_text()


@contextlib.contextmanager
def _holding_the_lock(first: subprocess.Popen, out: Path):
    """Once ``first`` has claimed ``out``, pause it (SIGSTOP) so that it holds the lock while the body
    starts a second writer; SIGCONT on the way out."""
    _wait_for(lambda: outdir.holder(out) == first.pid, "the first run's claim", proc=first)
    first.send_signal(signal.SIGSTOP)
    try:
        yield
    finally:
        first.send_signal(signal.SIGCONT)


def _assert_refused(second: subprocess.Popen, holder: int) -> None:
    """The second writer was refused at once: exit 2, one line naming the holder's PID."""
    _, err = second.communicate(timeout=300)
    assert second.returncode == 2
    assert f"is in use by another hjbtk run (PID {holder})" in _one_line(err)


def test_early_sigint_leaves_a_checkpoint_and_a_second_writer_is_refused(tmp_path):
    args = _train_args(tmp_path)
    cut = tmp_path / "cut"
    first = _cli(*args, "--out", str(cut))
    _wait_for(lambda: _catches_sigterm(first.pid), "the stop handlers", proc=first)
    first.send_signal(signal.SIGINT)  # still importing jax: the run must stop after its first chunk
    with _holding_the_lock(first, cut):
        _assert_refused(_cli(*args, "--out", str(cut)), first.pid)
    _, err = first.communicate(timeout=300)
    assert first.returncode == 130, err
    assert f"SIGINT: stopped after chunk 1 of {TRAIN_STEPS // 512 + 1}" in err and "--resume" in err
    step, _, meta = _final_checkpoint(cut)
    assert step == 1 and len(meta["history"]) == 1
    assert (cut / "returns.csv").is_file() and (cut / "train.json").is_file()  # the results so far
    assert outdir.holder(cut) is None


def test_a_stopped_run_resumes_bit_for_bit(tmp_path):
    """run_training's stop (what a signal asks for, here without one) and --resume's path in one
    process: the resumed run ends where the uninterrupted one does, bit for bit."""
    from rl.presets import from_preset
    from rl.train_loop import run_training

    preset = tmp_path / "small.json"
    preset.write_text(json.dumps(SMALL_PPO))
    config = from_preset(str(preset), env="sde:lq2d", critic="td", total_timesteps=8192)  # 16 chunks
    run_training(config, tmp_path / "full", progress=False)
    stops = iter([None, None, "SIGTERM"])
    stopped = run_training(config, tmp_path / "cut", progress=False, should_stop=lambda: next(stops))
    assert stopped.interrupted == "SIGTERM" and not stopped.completed and len(stopped.steps) == 3
    assert _final_checkpoint(tmp_path / "cut")[0] == 3
    resumed = run_training(config, tmp_path / "cut", resume=True, progress=False)
    assert resumed.completed and resumed.interrupted is None
    _assert_bit_for_bit(tmp_path / "full", tmp_path / "cut", config.num_chunks)


@pytest.mark.slow
def test_sigint_checkpoints_and_resume_is_bit_for_bit_and_a_second_writer_is_refused(tmp_path):
    """The done-when of issue 20 in subprocesses: early SIGINT, a concurrent writer refused, the first
    run completing (exit 0), and --resume matching it bit for bit."""
    args = _train_args(tmp_path)
    full, cut = tmp_path / "full", tmp_path / "cut"

    first = _cli(*args, "--out", str(full))
    with _holding_the_lock(first, full):
        second = _cli(*args, "--out", str(full))
        interrupted = _cli(*args, "--out", str(cut))
        _wait_for(lambda: _catches_sigterm(interrupted.pid), "the stop handlers", proc=interrupted)
        interrupted.send_signal(signal.SIGINT)  # still importing jax: the run must stop after its first chunk
        _assert_refused(second, first.pid)
    _, err = interrupted.communicate(timeout=300)
    assert interrupted.returncode == 130, err
    assert "SIGINT: stopped after chunk 1 of 79" in err and "--resume" in err
    step, _, meta = _final_checkpoint(cut)
    assert step == 1 and len(meta["history"]) == 1
    assert (cut / "returns.csv").is_file() and (cut / "train.json").is_file()  # the results so far

    out, err = first.communicate(timeout=300)
    assert first.returncode == 0 and out.startswith("done"), err

    resumed = _cli("train", "--resume", "--quiet", "--out", str(cut))
    out, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0 and out.startswith("done"), err
    _assert_bit_for_bit(full, cut, 79)


def test_checkpoint_every_is_a_flag_with_its_default_in_help(tmp_path, capsys):
    from rl.train_loop import parse_checkpoint_every

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    assert "(default: 60s)" in " ".join(capsys.readouterr().out.split())
    assert parse_checkpoint_every("60s") == (60.0, None) and parse_checkpoint_every("2min") == (120.0, None)
    assert parse_checkpoint_every("5chunks") == (None, 5) and parse_checkpoint_every("1chunk") == (None, 1)
    for bad in ("60", "0s", "-1s", "1.5chunks", "fast"):
        with pytest.raises(ValueError, match="--checkpoint-every must be"):
            parse_checkpoint_every(bad)
    rc = main(["train", "--env", "sde:lq2d", "--critic", "td", "--checkpoint-every", "often",
               "--out", str(tmp_path / "unused")])
    assert rc == 2 and "--checkpoint-every must be" in capsys.readouterr().err
    assert not (tmp_path / "unused").exists()


# ----------------------------------------------------------------------------- studies

def _tables(out: Path, names, drop=("seconds", "seconds_per_fit")) -> dict:
    """CSV tables without their timing columns (which no two runs share)."""
    got = {}
    for name in names:
        with open(out / name, newline="") as f:
            got[name] = [{k: v for k, v in row.items() if k not in drop} for row in csv.DictReader(f)]
    return got


CONVERGENCE_TABLES = ("rates.csv", "trajectories.csv", "worst_case.csv")


def test_convergence_resumes_per_cell_and_refuses_another_grid(tmp_path, capsys):
    config = convergence.ConvergenceStudyConfig.quick(problems=("ou1d",), discount_rates=(1.0, 10.0),
                                                      dynamics=None)
    convergence.run(config, tmp_path / "whole", progress=None)

    seen = []

    def killed_after_one(line: str) -> None:  # progress comes after a cell is recorded
        seen.append(line)
        raise KeyboardInterrupt

    cut = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        convergence.run(config, cut, progress=killed_after_one)
    cells = sorted((cut / "cells").iterdir())
    assert len(cells) == 1 and not (cut / "rates.csv").exists()
    mtimes = {p: p.stat().st_mtime_ns for p in cells}
    lines = []
    convergence.run(config, cut, progress=lines.append)
    assert lines[0].startswith("convergence: 1 of 2 problem × γ cells already finished") and len(lines) == 2
    assert {p: p.stat().st_mtime_ns for p in cells} == mtimes  # finished cells were not recomputed
    assert _tables(cut, CONVERGENCE_TABLES) == _tables(tmp_path / "whole", CONVERGENCE_TABLES)

    # the case: another grid into the same folder is refused; the ou1d results stay whole
    before = {p.name: p.read_bytes() for p in cut.iterdir() if p.is_file()}
    capsys.readouterr()
    rc = main(["study", "convergence", "--quick", "--no-dynamics", "--problems", "lq2d", "--out", str(cut)])
    err = capsys.readouterr().err
    assert rc == 2 and "problems=['ou1d'], this run has problems=['lq2d']" in _one_line(err)
    assert {p.name: p.read_bytes() for p in cut.iterdir() if p.is_file()} == before
    assert not list(cut.glob("*lq2d*"))


def _tiny_value_error(**changes) -> value_error.ValueErrorConfig:
    from rl.evaluation import FitConfig

    kw = dict(losses=("td", "dtd"), dts=(0.1,), n_paths_sweep=(50,), seeds=2, sweeps=("dt",),
              fit=FitConfig(n_paths=50, n_steps=20, n_updates=30, batch_size=64, hidden=(8, 8)), grid_points=51,
              fem_cells=40, predicted_points=100)
    kw.update(changes)
    return value_error.ValueErrorConfig.quick(**kw)


VALUE_ERROR_TABLES = ("results.csv", "summary.csv", "predicted.csv", "comparison.csv")


@pytest.mark.slow  # about 4 min on a loaded 2-core machine (two fits compiled per run); convergence covers Cells by default
def test_value_error_resumes_per_cell_with_the_same_tables(tmp_path):
    config = _tiny_value_error()
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    value_error.run(config, whole, progress=None)
    # an interrupted run: the first group finished, the second did not (its cell file is missing)
    shutil.copytree(whole / "cells", cut / "cells")
    shutil.copy(whole / "config.json", cut / "config.json")
    kept = outdir.Cells(cut).path(("ou1d", "td", None))
    (outdir.Cells(cut).path(("ou1d", "dtd", None))).unlink()
    mtime = kept.stat().st_mtime_ns
    lines = []
    value_error.run(config, cut, progress=lines.append)
    assert lines[0].startswith("value-error: 1 of 2 groups already finished")
    assert [line.split(":")[0] for line in lines[1:2]] == ["[2/2] ou1d dtd"]  # only the unfinished group ran
    assert kept.stat().st_mtime_ns == mtime
    assert _tables(cut, VALUE_ERROR_TABLES) == _tables(whole, VALUE_ERROR_TABLES)
    assert sorted(p.name for p in cut.glob("*.png")) == sorted(p.name for p in whole.glob("*.png"))


@pytest.mark.slow
def test_kill_9_of_value_error_resumes_without_recomputing_finished_cells(tmp_path):
    args = ("study", "value-error", "--quick", "--losses", "td", "dtd", "naive-dtd", "--dts", "0.1",
            "--sweeps", "dt", "--seeds", "2", "--updates", "30", "--no-prediction")
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    reference = _cli(*args, "--out", str(whole))
    victim = _cli(*args, "--out", str(cut))
    cells = cut / "cells"
    _wait_for(lambda: cells.is_dir() and len(list(cells.glob("*.pkl"))) >= 1, "a finished cell", proc=victim)
    victim.kill()  # SIGKILL: no handler, no clean-up
    victim.communicate()
    done = {p: p.stat().st_mtime_ns for p in cells.glob("*.pkl")}
    assert 1 <= len(done) < 3 and not (cut / "results.csv").exists()
    rerun = _cli(*args, "--out", str(cut))
    out, err = rerun.communicate(timeout=900)
    assert rerun.returncode == 0, err
    assert f"value-error: {len(done)} of 3 groups already finished" in out
    assert out.count("settings × 2 seeds in") == 3 - len(done)  # one progress line per group computed
    assert {p: p.stat().st_mtime_ns for p in done} == done
    out, err = reference.communicate(timeout=900)
    assert reference.returncode == 0, err
    tables = ("results.csv", "summary.csv")
    assert _tables(cut, tables, drop=("seconds_per_fit",)) == _tables(whole, tables, drop=("seconds_per_fit",))
