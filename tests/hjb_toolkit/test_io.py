"""hjb_toolkit.io: the one NaN convention of JSON, and OS errors on writing as one line (issue 30).

The OS errors are simulated by monkeypatching the calls hjb_toolkit.io makes (tests run as root
here, where chmod does not stop a write); one test uses a real read-only folder when not root.
"""

from __future__ import annotations

import errno
import json
import math
import os

import numpy as np
import pytest

from hjb_toolkit import io


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir())


# --- the NaN convention ----------------------------------------------------------------------------

def test_non_finite_floats_are_valid_json_tags_and_read_back():
    obj = {"nan": float("nan"), "list": [1.0, np.inf, -np.inf], "np": np.float32("nan"), "none": None,
           "arr": np.array([0.5, np.nan])}
    text = json.dumps(io.to_jsonable(obj), allow_nan=False)  # valid JSON: no NaN/Infinity tokens
    assert json.loads(text)["nan"] == {io.FLOAT_TAG: "nan"}
    assert json.loads(text)["list"] == [1.0, {io.FLOAT_TAG: "inf"}, {io.FLOAT_TAG: "-inf"}]
    back = io.from_jsonable(json.loads(text))
    assert math.isnan(back["nan"]) and math.isnan(back["np"]) and back["none"] is None
    assert back["list"] == [1.0, math.inf, -math.inf]
    assert back["arr"][0] == 0.5 and math.isnan(back["arr"][1])


def test_write_json_never_writes_the_string_nan(tmp_path):
    io.write_json(tmp_path / "r.json", {"rate": float("nan"), "bound": float("inf"), "name": "ok"})
    raw = json.loads((tmp_path / "r.json").read_text())  # any JSON reader parses it
    assert raw["rate"] == {"$float": "nan"} and raw["bound"] == {"$float": "inf"} and raw["name"] == "ok"
    back = io.read_json(tmp_path / "r.json")
    assert math.isnan(back["rate"]) and back["bound"] == math.inf and back["name"] == "ok"


def test_files_of_the_old_bare_string_convention_still_read_back(tmp_path):
    (tmp_path / "old.json").write_text('{"a": "nan", "b": ["inf", "-inf", 2.0]}')
    back = io.read_json(tmp_path / "old.json")
    assert math.isnan(back["a"]) and back["b"] == [math.inf, -math.inf, 2.0]


def test_a_dict_that_only_resembles_the_tag_is_kept():
    assert io.from_jsonable({"$float": "pi", "other": 1}) == {"$float": "pi", "other": 1}
    assert io.from_jsonable({"$float": "pi"}) == {"$float": "pi"} and io.from_jsonable({"$float": 1}) == {"$float": 1}


def test_csv_cells_keep_the_float_repr(tmp_path):
    io.write_csv(tmp_path / "t.csv", [{"a": float("nan"), "b": np.float64(np.inf), "c": 1.5}])
    assert (tmp_path / "t.csv").read_text() == "a,b,c\nnan,inf,1.5\n"


# --- OS errors: one line, nothing left behind ---------------------------------------------------

def _raiser(code):
    def fail(*args, **kwargs):
        raise OSError(code, os.strerror(code))
    return fail


_FDOPEN = os.fdopen  # the real one (io.os is the os module: the patch below replaces it everywhere)


class _FullDisk:
    """A file object whose writes fail as on a full disk (after the temporary file exists)."""

    def __init__(self, fd, mode):
        self.f = _FDOPEN(fd, mode)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()

    def write(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_full_disk_is_one_line_and_leaves_no_partial_file(tmp_path, monkeypatch):
    (tmp_path / "r.json").write_text('{"old": 1}\n')
    monkeypatch.setattr(io.os, "fdopen", _FullDisk)
    with pytest.raises(io.OutputError) as e:
        io.write_json(tmp_path / "r.json", {"new": 2})
    msg = str(e.value)
    assert "\n" not in msg and str(tmp_path / "r.json") in msg and "ENOSPC" in msg and "disk is full" in msg
    assert isinstance(e.value, ValueError) and e.value.errno == errno.ENOSPC  # the CLI's exit-2 errors
    assert _leftovers(tmp_path) == ["r.json"]  # the temporary file is gone
    assert (tmp_path / "r.json").read_text() == '{"old": 1}\n'  # the old content is intact


@pytest.mark.parametrize("code, words", [(errno.EROFS, "read-only"), (errno.EACCES, "permission denied"),
                                         (errno.ENOSPC, "disk is full"), (errno.EDQUOT, "quota")])
def test_an_os_error_at_replace_is_one_line_and_removes_the_temporary_file(tmp_path, monkeypatch, code, words):
    monkeypatch.setattr(io.os, "replace", _raiser(code))
    with pytest.raises(io.OutputError) as e:
        io.write_text(tmp_path / "a.txt", "x")
    assert "\n" not in str(e.value) and words in str(e.value) and errno.errorcode[code] in str(e.value)
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("code", [errno.EROFS, errno.EACCES])
def test_an_os_error_creating_the_folder_or_the_temporary_file_is_one_line(tmp_path, monkeypatch, code):
    monkeypatch.setattr(io.tempfile, "mkstemp", _raiser(code))
    with pytest.raises(io.OutputError, match=errno.errorcode[code]):
        io.write_bytes(tmp_path / "b.bin", b"1")
    monkeypatch.undo()
    monkeypatch.setattr(io.Path, "mkdir", _raiser(code))
    with pytest.raises(io.OutputError, match=r"cannot write .*new.*b\.bin"):
        io.write_bytes(tmp_path / "new" / "b.bin", b"1")
    assert _leftovers(tmp_path) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder (the monkeypatched tests cover it)")
def test_a_real_read_only_folder_is_one_line(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        with pytest.raises(io.OutputError, match="EACCES"):
            io.write_json(folder / "x.json", {})
    finally:
        folder.chmod(0o755)


def test_a_name_too_long_is_one_line_and_a_long_but_legal_name_is_written(tmp_path):
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    with pytest.raises(io.OutputError, match="ENAMETOOLONG.*too long") as e:
        io.write_text(tmp_path / ("n" * (limit + 1)), "x")
    assert len(str(e.value)) < 500  # the path is shortened in the message: still one readable line
    # A name at the limit is legal: the temporary file's name must not be the one that is too long.
    io.write_text(tmp_path / ("m" * limit), "x")
    assert _leftovers(tmp_path) == ["m" * limit]


def test_an_interrupt_while_writing_removes_the_temporary_file_and_propagates(tmp_path, monkeypatch):
    def interrupted(*args):
        raise KeyboardInterrupt
    monkeypatch.setattr(io.os, "chmod", interrupted)
    with pytest.raises(KeyboardInterrupt):
        io.write_text(tmp_path / "a.txt", "x")
    assert _leftovers(tmp_path) == []
