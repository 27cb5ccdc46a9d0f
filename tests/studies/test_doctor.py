"""The install's health: the lock pins what is installed, `hjbtk doctor`, environment failures as one
line, the demo's partial report, and quiet starts."""

import contextlib
import subprocess
import sys
from pathlib import Path

import pytest

from studies.cli import demo, doctor
from studies.cli.main import main

BROKEN_MUJOCO = "'mujoco._structs.MjModel' object has no attribute 'geom_solmix'"


def test_lock_pins_every_distribution_a_locked_install_brings_in():
    lock = doctor.read_lock()
    closure = doctor.requirement_closure("hjb-toolkit", ("all",))
    assert len(closure) > 50  # jax, brax, ray, ... and their dependencies
    unpinned = sorted(set(closure) - set(lock))
    differ = {n: (lock[n], v) for n, v in closure.items() if n in lock and lock[n] != v}
    assert not unpinned, f"installed but not in requirements/lock-all.txt: {unpinned}"
    assert not differ, f"installed version differs from the lock (lock, installed): {differ}"


def test_default_lock_agrees_with_the_full_lock():
    full = doctor.read_lock()
    default = doctor.read_lock(doctor.LOCK.with_name("lock.txt"))
    assert set(default) < set(full)
    assert {n: v for n, v in default.items() if full[n] != v} == {}


def test_read_lock_keeps_only_the_lines_whose_marker_holds(tmp_path):
    lock = tmp_path / "lock.txt"
    lock.write_text("numpy==1.0 ; python_full_version < '3.0'\n    # via x\nnumpy==2.0 ; python_full_version >= '3.0'\n"
                    "Foo_Bar[extra]==3.1\n")
    assert doctor.read_lock(lock) == {"numpy": "2.0", "foo-bar": "3.1"}


def test_doctor_ok_path(capsys):
    lines: list[str] = []
    rc = doctor.doctor(printer=lines.append)
    text = "\n".join(lines)
    assert rc == 0, text
    assert "FAIL" not in text
    for name, _ in doctor.smoke_checks():
        assert any(line.strip().startswith("ok") and name in line for line in lines), (name, text)


def test_known_incompatible_mujoco_is_a_fail_with_its_fix():
    versions = {p: doctor.installed(p) for p in doctor.PACKAGES} | {"mujoco": "4.1.0"}
    lines = {line.name: line for line in doctor.version_lines(versions)}
    assert not lines["mujoco"].ok
    assert "mujoco<4" in lines["mujoco"].fix
    assert "FAIL" in lines["mujoco"].render()
    # the cause of a failed check is traced to the same fix
    fix = doctor.diagnose(AttributeError(BROKEN_MUJOCO), versions)
    assert fix.startswith("mujoco 4.1.0 is not supported by brax") and "install mujoco<4" in fix


def test_a_failing_check_exits_1_with_cause_and_fix(monkeypatch):
    def broken():
        raise AttributeError(BROKEN_MUJOCO)

    monkeypatch.setattr(doctor, "smoke_checks", lambda full=False: [("Brax environments build", broken)])
    lines: list[str] = []
    assert doctor.doctor(printer=lines.append) == 1
    text = "\n".join(lines)
    assert "FAIL Brax environments build" in text and "geom_solmix" in text and "fix:" in text


def test_doctor_command_exit_status(monkeypatch, capsys):
    monkeypatch.setattr(doctor, "smoke_checks", lambda full=False: [("x", lambda: "fine")])
    assert main(["doctor"]) == 0
    monkeypatch.setattr(doctor, "smoke_checks", lambda full=False: [("x", lambda: 1 / 0)])
    assert main(["doctor"]) == 1
    assert "FAIL x" in capsys.readouterr().out


@pytest.fixture
def broken_brax(monkeypatch):
    from brax import envs as brax_envs

    from rl import train_loop

    # A trainer cached by an earlier test (rl.train_loop._CACHE) holds its env already built: start
    # without them, so the broken get_environment is the one the command meets.
    monkeypatch.setattr(train_loop, "_CACHE", type(train_loop._CACHE)(train_loop.CACHE_SIZE))

    def get_environment(*args, **kwargs):
        raise AttributeError(BROKEN_MUJOCO)

    monkeypatch.setattr(brax_envs, "get_environment", get_environment)


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith("hjbtk: error:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_train_with_a_broken_environment_is_one_line(broken_brax, tmp_path, capsys):
    rc = main(["train", "--env", "hopper", "--critic", "td", "--timesteps", "2048", "--out", str(tmp_path / "run")])
    assert rc == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "'hopper'" in line and "geom_solmix" in line and "hjbtk doctor" in line


def test_locomotion_study_with_a_broken_environment_is_one_line(broken_brax, tmp_path, capsys):
    rc = main(["study", "locomotion", "--quick", "--out", str(tmp_path / "loco")])
    assert rc == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "'hopper'" in line and "hjbtk doctor" in line


def test_debug_keeps_the_traceback(broken_brax, tmp_path, monkeypatch):
    monkeypatch.setenv("HJBTK_DEBUG", "1")
    with pytest.raises(Exception, match="geom_solmix"):
        main(["train", "--env", "hopper", "--critic", "td", "--timesteps", "2048", "--out", str(tmp_path / "run")])


def _good_part(folder: Path, log):
    from studies.runtime.contract import StudyResult

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "summary.md").write_text("# Good\n\nall fine\n")
    log("the good part ran")
    return StudyResult("good", folder, headline={"answer": 42, "error": 0.0123456}, summary=folder / "summary.md")


def _bad_part(folder, log):
    raise AttributeError(BROKEN_MUJOCO)


# module-level functions, so that the parts pickle into the demo's worker processes
_PARTS = (demo.Part("good", "A part that runs", "good", _good_part, "x.png"),
          demo.Part("bad", "A part that fails", "bad", _bad_part, "y.png", cost=1.0))


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_demo_writes_its_report_when_a_part_fails(monkeypatch, tmp_path, capfd, jobs):
    monkeypatch.setattr(demo, "parts", lambda: _PARTS)
    assert main(["demo", "--out", str(tmp_path / "demo"), "--jobs", jobs]) == 1
    report = (tmp_path / "demo" / "report.md").read_text()
    assert "all fine" in report and "- **good** — answer: 42; error: 0.01235." in report
    assert "This part failed: AttributeError" in report and "geom_solmix" in report
    # the report keeps the parts' order whichever finished first, and says how they ran
    assert report.index("## 1. A part that runs") < report.index("## 2. A part that fails")
    assert ("one process" if jobs == "1" else "2 worker processes at once") in report
    out, err = capfd.readouterr()
    assert "'bad' failed" in err
    # in workers each part's progress lines carry its name, once (a worker may run several parts)
    assert ("[good] the good part ran" if jobs == "2" else "the good part ran") in out
    assert "] [" not in out


@pytest.mark.parametrize("jobs", ["0", "7", "x"])
def test_demo_refuses_a_bad_jobs_count_in_one_line(tmp_path, capsys, jobs):
    with pytest.raises(SystemExit) if jobs == "x" else contextlib.nullcontext():
        code = main(["demo", "--out", str(tmp_path / "demo"), "--jobs", jobs])
        assert code == 2
    err = capsys.readouterr().err
    assert "--jobs" in err and len(err.strip().splitlines()) <= 2 and "Traceback" not in err
    assert not (tmp_path / "demo").exists()


def test_demo_refuses_more_jobs_than_memory_holds(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("HJBTK_MEMORY_LIMIT", str(demo.PART_PEAK_BYTES * 2.5))
    assert main(["demo", "--out", str(tmp_path / "demo"), "--jobs", "3"]) == 2
    assert "use --jobs 2 or fewer" in capsys.readouterr().err
    assert demo.default_jobs(6) <= 2


def test_quiet_start_silences_exactly_the_known_messages():
    code = ("import warnings; import rl.envs; rl.envs.make_env('hopper'); "
            "print('Failed to import somethingelse: kept'); warnings.warn('another warning stays visible')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout + proc.stderr
    assert "Failed to import warp" not in out and "Failed to import mujoco_warp" not in out
    assert "not actively being maintained" not in out
    assert "another warning stays visible" in out and "kept" in out


def test_cuda_lock_agrees_with_the_full_lock_and_pins_the_plugin_at_jax_version():
    """requirements/lock-cuda.txt ([cuda,test]) pins every package the full lock also pins at the same
    version, and jax's CUDA plugin at jax's own version (a mismatched plugin fails at import)."""
    full = doctor.read_lock()
    cuda = doctor.read_lock(doctor.LOCK.with_name("lock-cuda.txt"))
    assert {n: (v, full[n]) for n, v in cuda.items() if n in full and full[n] != v} == {}
    text = doctor.LOCK.with_name("lock-cuda.txt").read_text()
    import re
    plugin = re.search(r"^jax-cuda12-plugin==(\S+)", text, re.M)
    pjrt = re.search(r"^jax-cuda12-pjrt==(\S+)", text, re.M)
    assert plugin and pjrt, "the CUDA lock does not pin jax's CUDA 12 plugin"
    assert plugin.group(1) == pjrt.group(1) == full["jax"] == full["jaxlib"]


def test_accelerator_line_names_gpus_or_says_cpu_only():
    from types import SimpleNamespace
    gpu = SimpleNamespace(platform="gpu", id=0, device_kind="NVIDIA H100", memory_stats=lambda: {"bytes_limit": 80 * 2**30})
    line = doctor.accelerator_line([gpu])
    assert line.ok and not line.warn and "NVIDIA H100" in line.detail and "80 GiB" in line.detail
    cpu = doctor.accelerator_line([SimpleNamespace(platform="cpu", id=0, device_kind="cpu")])
    assert cpu.ok and "cpu only" in cpu.detail


def test_a_worker_running_two_parts_prefixes_each_line_once(tmp_path, capsys, monkeypatch):
    # the worker's own streams are wrapped anew per part, not the previous part's wrapper again
    monkeypatch.setattr(sys, "stdout", sys.stdout)
    monkeypatch.setattr(sys, "stderr", sys.stderr)
    import studies.cli.main as cli_main

    monkeypatch.setattr(cli_main, "_enable_compilation_cache", lambda: None)  # leave this process's JAX config alone
    good2 = demo.Part("again", "Another part", "again", _good_part, "x.png")
    for part in (_PARTS[0], good2):
        assert demo._worker(part, str(tmp_path), True).failure is None
    out = capsys.readouterr().out
    assert "[good] the good part ran" in out and "[again] the good part ran" in out and "] [" not in out
