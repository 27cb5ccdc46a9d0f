"""Issue 30, the studies side: the cases of its "Why" (items 1, 3, 4, 6) as named regression tests.

- 1: the value-error command line that the kernel killed at 23.3 GB is refused up front, naming
  --predicted-points and the largest value that fits; the refusal changes nothing in the folder, so
  a rerun with a smaller value keeps the finished fits; the analyser's memory estimate against
  measured peaks.
- 2/3: user code that exits, raises or is interrupted is one line with its file and line; a study's
  problem file edited before a rerun is refused, naming what changed.
- 4: a 5-D problem (was ``KeyError: 5``), a full disk while claiming a folder (no stale lock).
- 5/6: an empty --network-problems, user problem references in every study that takes problems.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hjb_toolkit import problems
from studies.cli.main import build_parser, main
from studies.registry import STUDIES
from studies.runtime import fingerprint, outdir, resources

ROOT = Path(__file__).resolve().parents[2]

OU_FILE = '''\
"""ou1d of one's own (a user problem file)."""
from hjb_toolkit import problems


def make(discount_rate: float = {gamma}):
    return problems.get("ou1d", discount_rate=discount_rate)
'''

DW2D_FILE = '''\
"""A 2-D double well of one's own."""
from hjb_toolkit import problems


def make(discount_rate: float = 1.0):
    return problems.get("doublewell2d", discount_rate=discount_rate)
'''

LQ5D_FILE = '''\
"""A 5-D linear-quadratic problem."""
import numpy as np
from hjb_toolkit.lq import LinearQuadraticProblem


def make(discount_rate: float = 1.0):
    n = 5
    return LinearQuadraticProblem(A=-np.eye(n), B=np.eye(n)[:, :1], K=np.zeros((1, n)), sigma=0.3 * np.eye(n),
                                  action_cov=0.1 * np.eye(1), Q=np.eye(n), R=np.eye(1), discount_rate=discount_rate)
'''


def _write(tmp_path: Path, name: str, text: str) -> str:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return str(path)


def _forget_user_problems() -> None:
    """What a new process would see: user files imported again, problem specs rebuilt."""
    for key in [k for k in sys.modules if k.startswith("_hjbtk_user_problem_")]:
        del sys.modules[key]
    problems.spec.cache_clear()


@pytest.fixture(autouse=True)
def _fresh(monkeypatch):
    monkeypatch.delenv("HJBTK_DEBUG", raising=False)
    _forget_user_problems()
    yield
    _forget_user_problems()


def _one_error_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip() and not line.startswith("W0000")]
    assert len(err) == 1 and err[0].startswith("hjbtk: error:"), err
    return err[0]


# --- "Why" 1: the out-of-memory kill ---------------------------------------------------------------


def test_the_issue_value_error_command_is_refused_up_front_naming_predicted_points(tmp_path, capsys, monkeypatch):
    """The issue's command line (a 2-D problem file, td / naive-dtd / iv-dtd, the default 100 000
    predicted points): iv-dTD's 100 000 × 6⁴ quadrature rows are estimated at ≈ 48 GB; under a 16 GB
    machine it is refused before the folder exists, with the largest value that fits."""
    monkeypatch.setenv("HJBTK_MEMORY_LIMIT", "16e9")
    ref = _write(tmp_path, "myprob.py", DW2D_FILE) + ":make"
    out = tmp_path / "ve"
    argv = ["study", "value-error", "--problems", ref, "--losses", "td", "naive-dtd", "iv-dtd", "--dts", "0.03",
            "0.01", "--sweeps", "dt", "--seeds", "2", "--updates", "1000", "--grid-points", "101", "--out", str(out)]
    assert main(argv) == 2
    line = _one_error_line(capsys)
    assert "--predicted-points 100000 is too large" in line and "iv-dtd" in line, line
    best = int(line.rsplit("the largest --predicted-points that fits is ", 1)[1].split()[0])
    need = lambda m: resources.analyser_bytes(m, 2, "previous", resources.polynomial_count(2, 4))  # noqa: E731
    assert need(100_000) > 40e9  # the estimate of the killed run (it died at 23.3 GB, still growing)
    assert need(best) <= resources.budget() < need(best + 1)
    assert not out.exists()  # refused before anything was created


def test_a_rerun_with_a_smaller_predicted_points_keeps_the_finished_fits(tmp_path, capsys, monkeypatch):
    """A finished folder; a rerun asking for too many predicted points is refused and changes no byte
    of it; a rerun with a smaller value resumes (the fits are skipped) and predicts."""
    out = tmp_path / "ve"
    tiny = ["study", "value-error", "--problems", "ou1d", "--losses", "td", "--dts", "0.1", "--sweeps", "dt",
            "--seeds", "2", "--updates", "5", "--n-paths", "1000", "--n-steps", "10", "--batch-size", "16",
            "--grid-points", "21", "--fem-cells", "20", "--out", str(out)]
    assert main([*tiny, "--no-predict"]) == 0
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert any(str(p).startswith("cells") for p in before) and Path(".hjbtk.lock") not in before

    # 104 MB (80 % of 130): the analyser's fixed 96 MB and 150 of the 10 000 training states fit, all of them not
    monkeypatch.setenv("HJBTK_MEMORY_LIMIT", "1.3e8")
    capsys.readouterr()
    assert main([*tiny, "--predict", "--predicted-points", "1000000"]) == 2
    assert "--predicted-points" in _one_error_line(capsys)
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before

    assert main([*tiny, "--predict", "--predicted-points", "150"]) == 0
    said = capsys.readouterr()
    assert "1 of 1 groups already finished" in said.out + said.err, said
    cells = sorted(p for p in before if str(p).startswith("cells"))
    assert all((out / p).read_bytes() == before[p] for p in cells)
    assert (out / "predicted.csv").exists()
    assert json.loads((out / "config.json").read_text())["predicted_points"] == 150


MEASURE = textwrap.dedent('''
    import sys, threading, time
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from hjb_toolkit import problems
    from rl import expected as E
    from rl import losses as L
    from studies.runtime import resources as R
    name, loss, m = sys.argv[1], sys.argv[2], int(sys.argv[3])
    prob = problems.get(name)
    feats = E.polynomial_features(prob.domain, 2)
    def states(k):
        lo, hi = np.asarray(prob.domain.lower), np.asarray(prob.domain.upper)
        return E.StateDistribution(lo + (hi - lo) * np.random.default_rng(0).random((k, prob.dim)), np.ones(k))
    def rss():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * 4096.0
    E.analyse(prob, loss, 0.01, feats, states=states(10))  # compiled, warmed up
    base, top, done = rss(), [0.0], threading.Event()
    def sample():  # the peak RSS during the analysis (ru_maxrss may hold an earlier, higher peak)
        while not done.is_set():
            top[0] = max(top[0], rss())
            time.sleep(0.002)
    t = threading.Thread(target=sample)
    t.start()
    E.analyse(prob, loss, 0.01, feats, states=states(m))
    done.set()
    t.join()
    print(max(top[0], rss()) - base, R.analyser_bytes(m, prob.dim, L.spec(loss).needs, feats.size))
''')


@pytest.mark.parametrize("problem,loss,states", [("ou1d", "iv-dtd", 20_000), ("lq2d", "iv-dtd", 1000)])
def test_the_analyser_memory_estimate_is_within_a_factor_of_the_measured_peak(problem, loss, states):
    """rl.expected's peak RSS rise (sampled every 2 ms, above the RSS after a warmed-up run of 10 states) for 2·10⁶ and 1.3·10⁶ rows
    (≈ 350 and 410 MB, large next to the allocator's noise of a few MB) against
    resources.analyser_bytes. The estimate must not be below the peak (it guards against an OOM
    kill) nor more than 3× above it (it would refuse what fits): measured 1.7× for both in the
    calibration (resources' docstring)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-c", MEASURE, problem, loss, str(states)], capture_output=True, text=True,
                       env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    rise, estimate = map(float, p.stdout.split())
    assert rise > 1e8, rise  # the measurement is above the noise
    assert 1.0 <= estimate / rise <= 3.0, (rise, estimate)


def test_a_5d_problem_gets_a_memory_estimate_and_solve_names_the_mesh_free_method(tmp_path, capsys):
    """Was ``KeyError: 5`` in resources: every d has an estimate; a tensor mesh in 5-D is refused by
    ``solve`` naming pde_solvers.meshfree (and lqr: this problem has a closed form)."""
    assert resources.solve_bytes(resources.mesh_dofs(4, 5), 5) > 0
    with pytest.raises(resources.ResourceError, match="--cells 40 is too large"):
        resources.check_mesh(40, 5)
    ref = _write(tmp_path, "lq5.py", LQ5D_FILE) + ":make"
    assert main(["solve", ref, "--out", str(tmp_path / "s")]) == 2
    line = _one_error_line(capsys)
    assert "5-D" in line and "pde_solvers.meshfree" in line and "--method lqr" in line, line
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("argv", [["rates", "{ref}"], ["expected", "{ref}", "--loss", "td", "--dt", "0.01"],
                                  ["study", "convergence", "--quick", "--problems", "{ref}"],
                                  ["evaluate", "{ref}", "--loss", "td", "--dt", "0.1"]],
                         ids=["rates", "expected", "convergence", "evaluate"])
def test_every_command_says_which_dimensions_it_does_not_take(tmp_path, capsys, argv):
    """A 5-D problem: each command either runs or refuses in one line naming the dimension; those
    that mesh the box name the mesh-free method. (evaluate takes it: this problem has a closed form;
    it still refuses --paths that do not fit.)"""
    ref = _write(tmp_path, "lq5.py", LQ5D_FILE) + ":make"
    argv = [a.replace("{ref}", ref) for a in argv]
    if argv[0] == "evaluate":
        argv += ["--paths", "100000000"]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    line = _one_error_line(capsys)
    assert ("5-D" in line and "pde_solvers.meshfree" in line) if argv[0] != "evaluate" else "--paths" in line, line
    assert not (tmp_path / "o").exists()


# --- "Why" 2 and 4: user code that fails -----------------------------------------------------------

FAILING = {
    "exit0.py": ("import sys\nsys.exit(0)\n\ndef make():\n    pass\n", "SystemExit (sys.exit(0))", 2),
    "raises.py": ("def helper():\n    raise RuntimeError('boom in the factory')\n\n\ndef make(discount_rate: float = 1.0):\n"
                  "    return helper()\n", "RuntimeError: boom in the factory", 2),
    "interrupt.py": ("raise KeyboardInterrupt\n", "KeyboardInterrupt", 1),
    "syntax.py": ("def make(:\n", "SyntaxError", 1),
}


@pytest.mark.parametrize("name", sorted(FAILING))
def test_user_code_that_fails_is_one_line_with_its_file_and_line(tmp_path, capsys, name):
    text, what, line_no = FAILING[name]
    ref = _write(tmp_path, name, text) + ":make"
    assert main(["solve", ref, "--out", str(tmp_path / "s")]) == 2
    line = _one_error_line(capsys)
    assert what in line and f"{tmp_path / name}:{line_no}" in line, line
    assert not (tmp_path / "s").exists()


def test_hjbtk_debug_keeps_the_user_traceback(tmp_path, monkeypatch):
    ref = _write(tmp_path, "raises.py", FAILING["raises.py"][0]) + ":make"
    monkeypatch.setenv("HJBTK_DEBUG", "1")
    with pytest.raises(ValueError, match="boom") as info:
        main(["solve", ref, "--out", str(tmp_path / "s")])
    assert isinstance(info.value.__cause__, RuntimeError)


def test_sys_exit_0_at_import_is_not_a_silent_success_as_a_process(tmp_path):
    ref = _write(tmp_path, "exit0.py", FAILING["exit0.py"][0]) + ":make"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("HJBTK_DEBUG", None)
    p = subprocess.run([sys.executable, "-m", "studies", "solve", ref, "--out", str(tmp_path / "s")],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert "SystemExit" in p.stderr and "exit0.py:2" in p.stderr


# --- "Why" 3: results of two problems mixed in one table -------------------------------------------


def test_a_rerun_after_the_problem_file_changed_is_refused_naming_what_changed(tmp_path):
    path = tmp_path / "mut.py"
    path.write_text(OU_FILE.format(gamma="1.0"))
    ref = f"{path}:make"
    out = tmp_path / "study"
    settings = {"problems": [ref], "seeds": 2}
    with outdir.claim(out, "value-error", settings):
        pass
    recorded = json.loads((out / "config.json").read_text())[fingerprint.KEY][ref]
    assert set(recorded) == {"source", "coefficients"}
    with outdir.claim(out, "value-error", settings):  # unchanged: a resume
        pass

    path.write_text(OU_FILE.format(gamma="1.0") + "# a comment\n")  # the source, not the coefficients
    _forget_user_problems()
    with pytest.raises(ValueError, match="its source file changed") as info:
        outdir.claim(out, "value-error", settings).__enter__()
    assert "coefficients" not in str(info.value)

    path.write_text(OU_FILE.format(gamma="2.0"))  # γ: source and coefficients
    _forget_user_problems()
    with pytest.raises(ValueError, match="its source file and its coefficients") as info:
        outdir.claim(out, "value-error", settings).__enter__()
    assert ref in str(info.value) and "nothing was overwritten" in str(info.value)
    assert json.loads((out / "config.json").read_text())[fingerprint.KEY][ref] == recorded


def test_every_registered_problem_has_a_stable_fingerprint():
    for name in ("ou1d", "lq2d", "doublewell2d"):
        a = fingerprint.fingerprint(name)
        problems.spec.cache_clear()
        assert fingerprint.fingerprint(name) == a and a["source"] == "built-in"
    assert fingerprint.fingerprint("ou1d") != fingerprint.fingerprint("lq2d")


# --- "Why" 4: a full disk: one line, no stale lock --------------------------------------------------


def test_a_full_disk_while_claiming_is_one_line_and_leaves_no_lock(tmp_path, capsys, monkeypatch):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(outdir, "write_json", full)
    out = tmp_path / "new" / "study"
    with pytest.raises(ValueError, match="No space left on device"):
        with outdir.claim(out, "convergence", {"problems": ["ou1d"]}):
            pass
    assert not (tmp_path / "new").exists()  # the folders the claim made, empty, are gone (lock file included)

    existing = tmp_path / "existing"
    existing.mkdir()
    with pytest.raises(ValueError, match="cannot be written"):
        with outdir.claim(existing, "convergence", {"problems": ["ou1d"]}):
            pass
    assert existing.is_dir() and list(existing.iterdir()) == []


def test_a_finished_claim_leaves_no_lock_file_and_a_held_one_still_refuses(tmp_path):
    out = tmp_path / "o"
    with outdir.claim(out, "convergence", {"problems": ["ou1d"]}):
        assert (out / outdir.LOCK_NAME).exists()
        with pytest.raises(outdir.FolderInUse):
            with outdir.lock(out):
                pass
    assert sorted(p.name for p in out.iterdir()) == ["config.json"]


# --- "Why" 5 and 6: list flags and user problems in every study ------------------------------------


def test_an_empty_network_problems_list_means_no_networks_as_its_help_says(tmp_path):
    parser = build_parser(["study", "sample-efficiency"])
    args = parser.parse_args(["study", "sample-efficiency", "--quick", "--network-problems", "--out", str(tmp_path)])
    assert args.network_problems == []
    config = STUDIES["sample-efficiency"].quick(network_problems=tuple(args.network_problems))
    assert config.network_problems == ()
    with pytest.raises(ValueError, match="nothing to run"):  # and with no method either: said so
        STUDIES["sample-efficiency"].quick(network_problems=(), methods=())


def test_every_study_that_takes_problems_takes_a_user_reference(tmp_path):
    """Over STUDIES: each config with a ``problems`` field takes ``file.py:function``, except control,
    whose PPO needs a controlled SDE, and dimension, whose problems are the families of any d (lq,
    sepwell); both say so in one line."""
    import dataclasses

    ref = _write(tmp_path, "own.py", OU_FILE.format(gamma="1.0")) + ":make"
    taking = []
    for name, study in STUDIES.items():
        if "problems" not in {f.name for f in dataclasses.fields(study.config_class)}:
            continue
        taking.append(name)
        if name == "control":
            with pytest.raises(ValueError, match="controlled SDE"):
                study.quick(problems=(ref,))
            continue
        if name == "dimension":  # its problems are the families with an exact V^π in any d, and it says so
            with pytest.raises(ValueError, match="valid: lq, sepwell"):
                study.quick(problems=(ref,))
            continue
        assert study.quick(problems=(ref,)).problems == (ref,), name
    assert {"value-error", "convergence", "sample-efficiency", "control"} <= set(taking)
