"""``hjbtk solve`` end to end: fem, fd and lqr outputs; user errors exit 2 with one line."""

import json
import subprocess
import sys

import numpy as np
import pytest

from hjb_toolkit import problems
from studies.cli.main import main


def _read(out):
    return json.loads((out / "solution.json").read_text())


def test_fem_writes_solution_and_figures(tmp_path, capsys):
    out = tmp_path / "fem"
    assert main(["solve", "doublewell1d", "--method", "fem", "--order", "2", "--cells", "64", "--out", str(out)]) == 0
    rec = _read(out)
    assert rec["problem"] == "doublewell1d" and rec["method"] == "fem" and rec["order"] == 2
    assert rec["dofs"] == 129 and rec["cells"] == [64]
    assert {"mesh", "assemble", "solve", "total"} <= set(rec["seconds"])
    k = rec["value"]["points_per_axis"]
    assert np.shape(rec["value"]["points"]) == (k, 1) and len(rec["value"]["values"]) == k
    assert (out / "value.png").stat().st_size > 1000 and (out / "value.pdf").exists()
    printed = capsys.readouterr().out
    assert "doublewell1d" in printed and "129 unknowns" in printed


def test_fd_and_fem_outputs_agree_on_the_coarse_grid(tmp_path):
    assert main(["solve", "doublewell2d", "--method", "fd", "--cells", "64", "--out", str(tmp_path / "fd")]) == 0
    assert main(["solve", "doublewell2d", "--method", "fem", "--cells", "64", "--out", str(tmp_path / "fem")]) == 0
    fd, fem = _read(tmp_path / "fd"), _read(tmp_path / "fem")
    assert fd["dofs"] == fem["dofs"] == 65 * 65 and fd["order"] is None
    np.testing.assert_allclose(fd["value"]["points"], fem["value"]["points"])
    # Two second-order methods on the same 64x64 mesh: they differ by O(h²) (≈ 0.1% of the range).
    values_fd, values_fem = np.array(fd["value"]["values"]), np.array(fem["value"]["values"])
    assert np.abs(values_fd - values_fem).max() < 1e-2 * np.ptp(values_fem)
    assert (tmp_path / "fd" / "value.png").exists()


def test_lqr_is_the_closed_form(tmp_path):
    out = tmp_path / "lqr"
    assert main(["solve", "lq2d", "--method", "lqr", "--out", str(out)]) == 0
    rec = _read(out)
    assert rec["dofs"] is None and rec["method"] == "lqr"
    pts = np.array(rec["value"]["points"])
    np.testing.assert_allclose(rec["value"]["values"], problems.spec("lq2d").lq.value(pts), rtol=1e-12)
    assert (out / "value.png").exists()


@pytest.mark.parametrize("argv, message", [
    (["solve", "no-such-problem", "--out", "X"], "unknown problem"),
    (["solve", "pendulum", "--method", "lqr", "--out", "X"], "closed form"),
    (["solve", "ou1d", "--cells", "0", "--out", "X"], "--cells"),
])
def test_user_errors_exit_2_with_one_line(argv, message, tmp_path, capsys):
    argv = [a if a != "X" else str(tmp_path / "x") for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hjbtk: error:") and message in err[0]


@pytest.mark.parametrize("argv", [["solve", "ou1d", "--order", "3", "--out", "x"],
                                  ["solve", "ou1d", "--method", "spectral", "--out", "x"],
                                  ["solve", "ou1d"]])
def test_bad_options_exit_2_with_one_line(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]


def test_console_entry_point_unknown_problem_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "studies", "solve", "nope", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "unknown problem" in proc.stderr
