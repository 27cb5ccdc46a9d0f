"""The hostile-input suite (issue 20): what a user can get wrong is one line on stderr and exit
status 2, before any work, and leaves the results already in a folder as they were.

The CLI runs in-process (``studies.cli.main(argv)``) except where the process's own stderr is the
point (the PjRt warning filter).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from hjb_toolkit import io
from studies.runtime import resources
from studies.cli.main import drop_stderr_lines, main  # noqa: F401  (drop_stderr_lines: run in a subprocess below)

ROOT = Path(__file__).resolve().parents[2]
EARLIER = {"earlier": "results", "value": 1.5}


@pytest.fixture
def folder(tmp_path):
    """An output folder holding an earlier result, which no refused command may touch."""
    d = tmp_path / "out"
    io.write_json(d / "earlier.json", EARLIER)
    return d


def refused(capsys, argv, *names):
    """Run ``hjbtk argv``; assert exit 2 and one stderr line naming every one of ``names``; return it."""
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own errors (studies.cli._Parser): one line too
        rc = e.code
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1, err
    assert err.startswith("hjbtk"), err
    for name in names:
        assert name in err, err
    return err


def intact(folder):
    assert io.read_json(folder / "earlier.json") == EARLIER


# --- no resource guards ----------------------------------------------------------------------------

@pytest.mark.parametrize("argv", [
    ["solve", "ou1d", "--cells", "2000000000"],
    ["solve", "lq2d", "--cells", "20000"],
    ["solve", "lq2d", "--cells", "100000"],
    ["solve", "lq3d", "--cells", "5000"],
    ["solve", "lq2d", "--method", "fd", "--cells", "100000"],
    ["rates", "lq2d", "--cells", "3000"],
])
def test_a_mesh_too_large_for_memory_is_refused_with_the_largest_that_fits(capsys, folder, argv):
    t0 = time.perf_counter()
    err = refused(capsys, argv + ["--out", str(folder)], "--cells", "the largest --cells that fits is", "memory")
    assert time.perf_counter() - t0 < 10  # refused before assembling anything
    best = int(err.rsplit(" ", 1)[1])
    assert best >= 1
    intact(folder)


def test_the_largest_cells_that_fit_are_accepted_by_the_same_estimate():
    limit = resources.budget()
    for dim, order in ((1, 1), (2, 1), (2, 2), (3, 1)):
        best = resources.largest(lambda c: resources.solve_bytes(resources.mesh_dofs(c, dim, order), dim) <= limit)
        resources.check_mesh(best, dim, order)
        with pytest.raises(resources.ResourceError, match=f"largest --cells that fits is {best}$"):
            resources.check_mesh(best + 1, dim, order)


def test_memory_limit_override_refuses_a_modest_mesh(capsys, folder, monkeypatch):
    monkeypatch.setenv("HJBTK_MEMORY_LIMIT", "1e8")  # 100 MB: a 2-D direct solve of 256² cells needs ~360 MB
    err = refused(capsys, ["solve", "lq2d", "--cells", "256", "--out", str(folder)], "--cells", "80 MB")
    assert "the largest --cells that fits is" in err
    intact(folder)


def test_train_with_too_many_seeds_is_refused(capsys, folder):
    assert "error:" in refused(capsys, ["train", "--env", "sde:lq2d", "--critic", "td", "--seeds", "100000", "--out", str(folder)],
            "--seeds", "the largest --seeds that fits is")
    intact(folder)


@pytest.mark.parametrize("argv", [
    ["study", "locomotion", "--envs", "hopper", "--noise", "0", "--critics", "td", "beta-dtd"],
    ["study", "control", "--problems", "lq2d", "--critics", "td"],
])
def test_a_ppo_study_with_too_many_seeds_is_refused_before_it_writes(capsys, tmp_path, argv):
    t0 = time.perf_counter()
    err = refused(capsys, argv + ["--seeds", "100000000", "--out", str(tmp_path / "new")],
                  "--seeds 100000000 is too large", "the largest --seeds that fits is")
    assert time.perf_counter() - t0 < 10  # before any environment is built
    assert "--num-envs" not in err  # a study has no such flag
    assert int(err.rsplit(" ", 1)[1]) >= 1
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("flag", ["--critic-accuracy-every", "--eval-every"])
def test_a_check_interval_that_a_critic_would_never_reach_is_refused(capsys, tmp_path, flag):
    # At 250k steps ant's TD preset has 49 chunks and beta-dTD's 13: "every 20" checks only TD.
    err = refused(capsys, ["study", "locomotion", "--envs", "ant", "--noise", "0", "--critics", "td", "beta-dtd",
                           "--seeds", "3", "--timesteps", "250000", flag, "20", "--out", str(tmp_path / "new")],
                  f"{flag} 20", "13 chunks", "ant-noise0-beta-dtd", f"{flag} <= 13")
    assert "never" in err
    assert not (tmp_path / "new").exists()


def test_train_with_too_many_envs_is_refused(capsys, folder):
    assert "error:" in refused(capsys, ["train", "--env", "hopper", "--critic", "td", "--num-envs", "100000000", "--minibatch-size", "32",
                     "--out", str(folder)], "--num-envs", "the largest --num-envs that fits is")
    intact(folder)


def test_expected_with_degree_40_in_3d_is_refused_with_its_cost(capsys, folder):
    err = refused(capsys, ["expected", "lq3d", "--loss", "td", "--dt", "0.1", "--degree", "40", "--out", str(folder)],
                  "--degree 40", "12341 features", "the largest --degree that fits is")
    assert int(err.rsplit(" ", 1)[1]) < 40
    intact(folder)


def test_expected_time_guard_names_max_minutes(capsys):
    assert "error:" in refused(capsys, ["expected", "lq3d", "--loss", "td", "--dt", "0.1", "--degree", "12", "--max-minutes", "0.01"],
            "--degree 12", "--max-minutes", "the largest --degree that fits is")


# --- tracebacks instead of one line ----------------------------------------------------------------

def _bad_outs(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("earlier\n")
    outs = {"a file": (str(a_file), "is a file"), "under a file": (str(a_file / "sub"), "which is a file"),
            "empty": ("", "must not be empty")}
    if Path("/sys").is_dir() and not os.access("/sys", os.W_OK) or os.geteuid() == 0:
        outs["unwritable"] = ("/sys/hjbtk-out", "cannot write in")  # /sys refuses even root
    return a_file, outs


@pytest.mark.parametrize("argv", [
    ["solve", "ou1d"],
    ["evaluate", "ou1d", "--loss", "td", "--dt", "0.1"],
    ["rates", "ou1d"],
    ["expected", "ou1d", "--loss", "td", "--dt", "0.1"],
    ["train", "--env", "sde:lq2d", "--critic", "td"],
    ["study", "value-error", "--quick"],
    ["study", "convergence", "--quick"],
])
def test_every_bad_out_is_one_line_before_any_work(capsys, tmp_path, argv):
    a_file, outs = _bad_outs(tmp_path)
    for label, (out, text) in outs.items():
        t0 = time.perf_counter()
        refused(capsys, argv + ["--out", out], "--out", text)
        assert time.perf_counter() - t0 < 5, label  # evaluate used to fail after 14 s of work
    assert a_file.read_text() == "earlier\n"


def test_a_preset_with_a_string_learning_rate_is_one_line(capsys, tmp_path, folder):
    preset = tmp_path / "preset.json"
    preset.write_text(json.dumps({"env": "sde:lq2d", "critic": "td", "learning_rate": "fast"}))
    assert "error:" in refused(capsys, ["train", "--preset", str(preset), "--out", str(folder)], "learning_rate", "float", "'fast'")
    intact(folder)


def test_a_config_json_holding_a_list_is_one_line(capsys, folder):
    (folder / "config.json").write_text("[1, 2, 3]\n")
    refused(capsys, ["study", "value-error", "--quick", "--out", str(folder)], "--out", "config.json", "list")
    intact(folder)
    assert json.loads((folder / "config.json").read_text()) == [1, 2, 3]


@pytest.mark.parametrize("seed, text", [("1e20", "invalid int value"), ("100000000000000000000", "[0, 4294967295]"),
                                        ("-1", "[0, 4294967295]"), ("4294967296", "[0, 4294967295]")])
@pytest.mark.parametrize("command", [["evaluate", "ou1d", "--loss", "td", "--dt", "0.1"],
                                     ["expected", "ou1d", "--loss", "td", "--dt", "0.1"],
                                     ["train", "--env", "sde:lq2d", "--critic", "td"]])
def test_out_of_range_seeds_are_one_line(capsys, folder, seed, text, command):
    assert "error:" in refused(capsys, command + ["--seed", seed, "--out", str(folder)], "--seed", text)
    intact(folder)


def test_a_seed_in_a_preset_out_of_range_is_one_line(capsys, tmp_path, folder):
    preset = tmp_path / "preset.json"
    preset.write_text(json.dumps({"env": "sde:lq2d", "critic": "td", "seed": 1e20}))
    assert "error:" in refused(capsys, ["train", "--preset", str(preset), "--out", str(folder)], "seed")
    intact(folder)


# --- wrong data, silently ------------------------------------------------------------------------

def test_rates_rows_carry_the_dimension_of_the_box():
    from studies.convergence import co_dim

    for dim, cells, order in ((1, 64, 1), (2, 32, 1), (2, 16, 2), (3, 12, 1), (3, 5, 2)):
        r = SimpleNamespace(cells=cells, order=order, dofs=(order * cells + 1) ** dim)
        assert co_dim(r) == dim
    assert co_dim(SimpleNamespace(cells=(8, 4), order=1, dofs=45)) == 2


def test_expected_degree_zero_is_refused_not_replaced_by_six(capsys):
    assert "error:" in refused(capsys, ["expected", "ou1d", "--loss", "td", "--dt", "0.1", "--degree", "0"], "--degree", ">= 1")


def test_fit_value_bounds_dt_by_the_discount_rate(capsys, folder):
    from hjb_toolkit import problems
    from rl.evaluation import MAX_DISCOUNT_PER_STEP, check_fit_dt, fit_value

    problem = problems.get("ou1d")
    with pytest.raises(ValueError, match=r"dt=100(\.0)? is too large: fitting V\^π needs 0 < dt <= 1"):
        fit_value(problem, "td", 100.0)
    assert check_fit_dt(1.0 / problem.discount_rate, problem.discount_rate) == 1.0
    assert MAX_DISCOUNT_PER_STEP == 1.0
    t0 = time.perf_counter()
    refused(capsys, ["evaluate", "ou1d", "--loss", "td", "--dt", "100", "--out", str(folder)], "dt=100", "dt <= 1")
    assert time.perf_counter() - t0 < 5
    intact(folder)


def test_run_folder_json_is_read_back_with_nan_restored(tmp_path):
    io.write_json(tmp_path / "run.json", {"final": float("nan"), "returns": [1.0, float("inf")]})
    back = io.read_json(tmp_path / "run.json")
    assert math.isnan(back["final"]) and back["returns"] == [1.0, math.inf]
    for module in ("control/compute", "locomotion/compute", "cli/demo", "runtime/outdir"):
        source = (ROOT / "studies" / f"{module}.py").read_text()
        assert "json.loads" not in source.replace("json.loads(json.dumps", ""), module  # all through hjb_toolkit.io


# --- noise on stderr -------------------------------------------------------------------------------

def test_the_stderr_filter_drops_the_pjrt_and_mujoco_totalmass_lines_only():
    code = ("import os, sys; from studies.cli.main import drop_stderr_lines; drop_stderr_lines(); "
            "os.write(2, b'W1218 05:56:03.892884 5542 pjrt_executable.cc:642] Assume version compatibility. '"
            "b'PjRt-IFRT does not track XLA executable versions.\\n'); "
            "os.write(2, b'W1218 other warning\\n'); "
            "os.write(2, b\"WARNING: compiler attribute 'settotalmass' is deprecated and will be removed\\n\"); "
            "print('python line', file=sys.stderr); "
            "sys.stderr.write('progress\\r'); sys.stderr.flush()")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, cwd=ROOT, timeout=60,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    assert r.stderr == b"W1218 other warning\npython line\nprogress\r"


def test_the_stderr_filter_drops_the_cpu_feature_lines_even_in_pieces():
    """XLA's ~1.7 kB "Target machine feature +prefer-no-gather is not supported" error (one per program
    loaded from the cache) is dropped even when it reaches the pipe in several writes."""
    line = (b"E1221 14:07:49.560808 8190 cpu_aot_loader.cc:220] Loading XLA:CPU AOT result. Target machine "
            b"feature +prefer-no-gather is not  supported on the host machine. " + b"[+64bit,+adx]" * 150
            + b" ... could lead to SIGILL\n")
    code = ("import os, sys, time; from studies.cli.main import drop_stderr_lines; drop_stderr_lines(); "
            f"line = {line!r}; "
            "[(os.write(2, line[i:i + 500]), time.sleep(0.01)) for i in range(0, len(line), 500)]; "
            "os.write(2, b'E1221 another error\\n')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, cwd=ROOT, timeout=60,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    assert r.stderr == b"E1221 another error\n"


def _hjbtk(env: dict, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "studies", *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=900)


def test_train_resume_and_evaluate_print_nothing_on_stderr(tmp_path, tiny_preset):
    """Issue 30 item 8 / issue 31 item 6, as a user runs them (subprocesses, the real stderr): train
    (no float64 UserWarnings), train --resume (its programs come from the compilation cache that
    train and the test session wrote: no cpu_aot_loader feature lines, no PjRt lines) and evaluate
    print nothing on stderr. With an unwritable HOME (a file) the caches go to a temporary folder,
    and one line says where."""
    env = {k: v for k, v in os.environ.items() if k not in ("HJBTK_DEBUG", "PYTHONWARNINGS")}
    env["PYTHONPATH"] = str(ROOT)
    run = tmp_path / "run"
    r = _hjbtk(env, "train", "--env", "sde:lq2d", "--critic", "td", "--preset", tiny_preset("sde"), "--seeds", "2",
               "--timesteps", "1024", "--quiet", "--out", str(run), cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.startswith("done"), r.stderr
    assert r.stderr == ""
    r = _hjbtk(env, "train", "--resume", "--quiet", "--out", str(run), cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.startswith("done"), r.stderr
    assert r.stderr == ""
    r = _hjbtk(env, "evaluate", "ou1d", "--loss", "td", "--dt", "0.1", "--updates", "200", "--out",
               str(tmp_path / "ev"), cwd=tmp_path)
    assert r.returncode == 0 and "wrote" in r.stdout, r.stderr
    assert r.stderr == ""

    # HOME is a file: ~/.cache and ~/.config cannot be made (even by root)
    (tmp_path / "home").write_text("not a folder")
    for k in ("JAX_COMPILATION_CACHE_DIR", "MPLCONFIGDIR", "XDG_CACHE_HOME", "XDG_CONFIG_HOME"):
        env.pop(k, None)
    # every program is cached (a quiet machine compiles the evaluation's programs in under the default 1 s)
    env.update(HOME=str(tmp_path / "home"), TMPDIR=str(tmp_path / "tmp"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    (tmp_path / "tmp").mkdir()
    r = _hjbtk(env, "train", "--resume", "--quiet", "--out", str(run), cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.startswith("done"), r.stderr
    fallback = tmp_path / "tmp" / f"hjb-toolkit-{os.getuid()}"
    assert r.stderr == (f"hjbtk: note: {tmp_path}/home/.cache/hjb-toolkit/jax is not writable, cache in {fallback}/jax; "
                        f"{tmp_path}/home/.config/matplotlib is not writable, cache in {fallback}/matplotlib\n")
    assert any((fallback / "jax").iterdir())  # the exact evaluation's programs were cached there


@pytest.mark.slow
def test_a_cached_run_prints_no_pjrt_warning(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("HJBTK_DEBUG", None)
    argv = [sys.executable, "-m", "studies", "expected", "ou1d", "--loss", "td", "--dt", "0.1", "--degree", "2"]
    for _ in range(2):  # the second run loads its programs from the cache
        r = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
        assert r.returncode == 0, r.stderr
        assert "PjRt-IFRT" not in r.stderr and "version compatibility" not in r.stderr, r.stderr
    assert any((tmp_path / "cache").iterdir())
