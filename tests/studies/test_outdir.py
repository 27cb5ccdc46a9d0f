"""studies.outdir: claims (lock, kind, one grid per folder) and per-cell results.

In-process tests of the rules; tests/studies/test_interrupts.py runs the same cases through the
real command line in subprocesses (concurrent writers, kill -9, SIGINT).
"""

import json
import math
import os

import numpy as np
import pytest

from studies.runtime import outdir
from studies.cli.main import main


def test_claim_writes_config_and_allows_the_same_settings(tmp_path):
    out = tmp_path / "o"
    with outdir.claim(out, "locomotion", {"seeds": 2, "envs": ["hopper"]}, info={"started": "now"}) as got:
        assert got == out
        assert outdir.holder(out) == os.getpid()
    assert outdir.holder(out) is None  # released with the block
    record = json.loads((out / "config.json").read_text())
    assert record["study"] == "locomotion" and record["envs"] == ["hopper"] and record["run_info"]["started"] == "now"
    # the same settings again: a resume; tuples and lists are the same JSON; info is not compared
    with outdir.claim(out, "locomotion", {"seeds": 2, "envs": ("hopper",)}, info={"started": "later"}):
        pass


def test_a_different_grid_is_refused_and_nothing_is_overwritten(tmp_path):
    out = tmp_path / "o"
    with outdir.claim(out, "convergence", {"problems": ["ou1d"], "cells_1d": 48}):
        outdir.Cells(out).write(("ou1d", 1.0), {"rate": 1.0})
    before = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match=r"problems=\['ou1d'\], this run has problems=\['lq2d'\].*one grid"):
        with outdir.claim(out, "convergence", {"problems": ["lq2d"], "cells_1d": 48}):
            pass
    with pytest.raises(ValueError, match="cells_1d=48, this run has cells_1d=64"):
        outdir.check(out, "convergence", {"problems": ["ou1d"], "cells_1d": 64})
    with pytest.raises(ValueError, match="extra=None, this run has extra=1"):  # a new setting is a difference too
        outdir.check(out, "convergence", {"problems": ["ou1d"], "cells_1d": 48, "extra": 1})
    with pytest.raises(ValueError, match="holds results of study 'convergence', not 'solve'"):
        with outdir.claim(out, "solve", {"problems": ["ou1d"], "cells_1d": 48}):
            pass
    assert {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_nan_settings_compare_equal(tmp_path):
    with outdir.claim(tmp_path / "o", "x", {"beta": math.nan}):
        pass
    assert outdir.check(tmp_path / "o", "x", {"beta": float("nan")}) == tmp_path / "o"
    with pytest.raises(ValueError, match="beta"):
        outdir.check(tmp_path / "o", "x", {"beta": 1.0})


def test_bad_folders_are_refused_in_one_line(tmp_path):
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "notes.txt").write_text("mine")
    (tmp_path / "file").write_text("x")
    (tmp_path / "list").mkdir()
    (tmp_path / "list" / "config.json").write_text("[1, 2]")
    cases = [(tmp_path / "f", "not empty and holds no hjbtk results"), (tmp_path / "file", "is a file"),
             (tmp_path / "file" / "sub", "lies below .*which is a file"), ("", "--out must not be empty"),
             (tmp_path / "list", "holds a JSON list, not an object")]
    for out, match in cases:
        with pytest.raises(ValueError, match=match):
            with outdir.claim(out, "locomotion", {}):
                pass
    assert (tmp_path / "f" / "notes.txt").read_text() == "mine" and (tmp_path / "file").read_text() == "x"


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_an_unwritable_folder_is_refused(tmp_path):
    locked = tmp_path / "ro"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(ValueError, match="cannot be created or written"):
            with outdir.claim(locked / "out", "solve", {}):
                pass
    finally:
        locked.chmod(0o700)


def test_a_held_folder_refuses_a_second_writer_naming_the_pid(tmp_path):
    out = tmp_path / "o"
    held_r, held_w = os.pipe()
    go_r, go_w = os.pipe()
    pid = os.fork()  # a second process that holds the claim (forked: no slow start-up)
    if pid == 0:
        try:
            with outdir.claim(out, "solve", {}):
                os.write(held_w, b"1")
                os.read(go_r, 1)
        finally:
            os._exit(0)
    try:
        assert os.read(held_r, 1) == b"1"
        with pytest.raises(outdir.FolderInUse, match=rf"in use by another hjbtk run \(PID {pid}\)"):
            with outdir.claim(out, "solve", {}):
                pass
        assert outdir.holder(out) == pid
    finally:
        os.write(go_w, b"1")
        os.waitpid(pid, 0)
    with outdir.claim(out, "solve", {}):  # free again once the holder is done
        pass


def test_cells_round_trip_and_name_by_key(tmp_path):
    cells = outdir.Cells(tmp_path)
    key = ("ou1d", "beta-dtd", 0.5, 0.01)
    assert key not in cells and cells.path(key) is None
    cells.write(key, [{"error": 0.25, "nan": math.nan}])
    assert key in cells and list(key) in cells  # JSON keys: a tuple and its list are one cell
    assert cells.read(key)[0]["error"] == 0.25 and math.isnan(cells.read(key)[0]["nan"])
    cells.write_object("arrays", {"x": np.arange(3.0)})
    assert np.array_equal(cells.read("arrays")["x"], np.arange(3.0))
    assert outdir.cell_name(key).startswith("ou1d_beta-dtd_0.5_0.01-")
    assert outdir.cell_name(("a", 1)) != outdir.cell_name(("a", "1"))
    with pytest.raises(KeyError):
        cells.read("missing")
    assert not any(p.name.endswith(".tmp") for p in (tmp_path / "cells").iterdir())


def test_solve_refuses_another_commands_folder_and_another_setting(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["solve", "ou1d", "--cells", "16", "--out", str(out)]) == 0
    before = (out / "solution.json").read_bytes()
    for argv, match in [(["solve", "ou1d", "--cells", "32"], "cells=16, this run has cells=32"),
                        (["evaluate", "ou1d", "--loss", "td", "--dt", "0.1", "--updates", "10"],
                         "holds results of study 'solve', not 'evaluate'")]:
        capsys.readouterr()
        assert main([*argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and match in err[0], err
    assert (out / "solution.json").read_bytes() == before
    assert main(["solve", "ou1d", "--cells", "16", "--out", str(out)]) == 0  # the same settings: allowed


def test_train_and_evaluate_refuse_a_study_folder(tmp_path, capsys):
    study = tmp_path / "study"
    with outdir.claim(study, "convergence", {"problems": ["ou1d"]}):
        pass
    before = (study / "config.json").read_bytes()
    for argv in (["train", "--env", "sde:lq2d", "--critic", "td"],
                 ["evaluate", "ou1d", "--loss", "td", "--dt", "0.1"]):
        capsys.readouterr()
        assert main([*argv, "--out", str(study)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "holds results of study 'convergence'" in err[0], err
    # the claim removes its lock file when it ends (issue 30: no stale .hjbtk.lock)
    assert (study / "config.json").read_bytes() == before and sorted(p.name for p in study.iterdir()) == [
        "config.json"]
