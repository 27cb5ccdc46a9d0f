"""Named regression tests for the hostile cases of issue 30 ("Why") fixed in the lower packages
(hjb_toolkit, pde_solvers, rl): each is exit 2 with one line, or a correct result.

- 4. a full disk (and a read-only file system, a missing permission) while a command writes;
- 5. the singular Gram matrix of ``hjbtk expected lq2d --loss td --dt 0.01 --fem-cells 8``;
- 5. an oracle-dTD fit whose loss ran away, reported ``diverged: false`` with no warning;
- 5. ``rates.json`` storing NaN as the string "nan".

The OS errors are simulated by monkeypatching the file calls of hjb_toolkit.io (tests run as root,
where a read-only folder does not stop a write).
"""

from __future__ import annotations

import errno
import json
import math
import os

import numpy as np
import pytest

from hjb_toolkit import io
from studies.cli.main import main

_FDOPEN = os.fdopen  # the real one (the tests below replace os.fdopen, which io.os shares)


def _run(capsys, argv):
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    captured = capsys.readouterr()
    return rc, captured.out, captured.err.strip()


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if not line.startswith("warning:")]
    assert len(lines) == 1 and lines[0].startswith("hjbtk: error:"), err
    return lines[0]


class _FailingFile:
    """A file object whose writes fail with ``code`` (the temporary file exists by then)."""

    code = errno.ENOSPC

    def __init__(self, fd, mode, *args, **kwargs):
        self.f = _FDOPEN(fd, mode, *args, **kwargs)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()

    def write(self, data):
        raise OSError(self.code, os.strerror(self.code))


def _fail_writes(monkeypatch, code):
    monkeypatch.setattr(io.os, "fdopen", type("F", (_FailingFile,), {"code": code}))


def _partial_files(folder):
    return [p for p in folder.rglob("*") if p.name.endswith(".tmp")]


# --- 4. a full disk, a read-only file system, a missing permission -----------------------------------

@pytest.mark.parametrize("code, words", [(errno.ENOSPC, "disk is full"), (errno.EROFS, "read-only"),
                                         (errno.EACCES, "permission denied")])
def test_issue30_a_full_disk_during_solve_is_one_line_exit_2_and_nothing_half_written(tmp_path, capsys,
                                                                                        monkeypatch, code, words):
    out = tmp_path / "solve"
    _fail_writes(monkeypatch, code)
    rc, _, err = _run(capsys, ["solve", "ou1d", "--cells", "16", "--out", str(out)])
    line = _one_error_line(err)
    assert rc == 2 and errno.errorcode[code] in line and words in line and str(out) in line, err
    assert _partial_files(tmp_path) == []
    assert not (out / "config.json").exists()  # the first file written failed: nothing is half there


def test_issue30_a_failed_write_leaves_no_stale_lock_file(tmp_path, capsys, monkeypatch):
    out = tmp_path / "solve"
    _fail_writes(monkeypatch, errno.ENOSPC)
    rc, _, err = _run(capsys, ["solve", "ou1d", "--cells", "16", "--out", str(out)])
    assert rc == 2, err
    assert not (out / ".hjbtk.lock").exists()


# --- 5. the singular Gram matrix -----------------------------------------------------------------

def test_issue30_the_singular_gram_matrix_is_explained_with_the_flags_to_change(tmp_path, capsys):
    # The issue's command; --max-points 200 (of the default 1000) keeps it quick and leaves even more
    # of the 81 P1 hat functions of the 8 × 8 mesh without a state of ν in their support.
    rc, _, err = _run(capsys, ["expected", "lq2d", "--loss", "td", "--dt", "0.01", "--fem-cells", "8",
                               "--max-points", "200"])
    line = _one_error_line(err)
    assert rc == 2
    assert "Singular matrix" not in line
    for words in ("Gram matrix", "singular", "ν", "--fem-cells", "--max-points", "p=81"):
        assert words in line, line


def test_issue30_a_gram_matrix_with_an_empty_feature_is_refused_before_the_solve():
    from rl.expected import FeatureMap, StateDistribution, _gram_solve, gram_rank

    phi = np.array([[1.0, 0.5, 0.0], [1.0, -0.5, 0.0], [1.0, 0.2, 0.0]])  # feature 3 vanishes on ν
    G = phi.T @ phi / len(phi)
    assert gram_rank(G) == 2 and gram_rank(G + np.diag([0, 0, 1e-3])) == 3
    features = FeatureMap(fn=lambda s: s, size=3, dim=1, label="test features")
    states = StateDistribution(np.zeros((3, 1)), np.ones(3))
    with pytest.raises(ValueError, match=r"rank 2 < 3; 1 of the 3 features vanish.*--fem-cells.*--max-points"):
        _gram_solve(G, np.eye(3), features, states)
    np.testing.assert_allclose(_gram_solve(G + np.diag([0, 0, 1.0]), G + np.diag([0, 0, 1.0]), features, states),
                               np.eye(3), atol=1e-12)


# --- 5. rates.json: NaN in the one JSON convention --------------------------------------------------

def _strings(obj):
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _strings(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _strings(v)
    elif isinstance(obj, str):
        yield obj


def test_issue30_rates_json_has_no_nan_strings_and_reads_back_as_floats(tmp_path, capsys):
    out = tmp_path / "rates"
    rc, _, err = _run(capsys, ["rates", "statediff1d", "--cells", "16", "--n-random", "2", "--out", str(out)])
    assert rc == 0, err
    text = (out / "rates.json").read_text()

    def refuse(token):  # a strict JSON reader: no NaN/Infinity tokens
        raise ValueError(f"invalid JSON token {token}")

    raw = json.loads(text, parse_constant=refuse)
    assert not {"nan", "inf", "-inf"} & set(_strings(raw))
    back = io.read_json(out / "rates.json")
    tagged = text.count('"$float"')
    non_finite = sum(1 for v in _floats(back) if not math.isfinite(v))
    assert tagged == non_finite  # every tag is read back as a non-finite float


def _floats(obj):
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _floats(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _floats(v)
    elif isinstance(obj, float):
        yield obj


def test_issue30_a_nan_field_of_the_rates_record_is_tagged_not_a_string(tmp_path):
    # The rates command writes ConvergenceRates.to_dict() through hjb_toolkit.io; a NaN field
    # (e.g. paper_rate where the paper's condition cannot be evaluated) must be the tag.
    io.write_json(tmp_path / "rates.json", {"paper_rate": float("nan"), "empirical_rate": 0.25})
    raw = json.loads((tmp_path / "rates.json").read_text())
    assert raw["paper_rate"] == {"$float": "nan"}
    assert math.isnan(io.read_json(tmp_path / "rates.json")["paper_rate"])


# --- 5. oracle-dTD's runaway: diverged, with a warning -------------------------------------------------

def test_issue30_an_oracle_dtd_runaway_is_reported_diverged_with_a_warning(tmp_path, capsys):
    # The issue's `hjbtk evaluate … --loss oracle-dtd` case, small: on lq2d at Δt = 0.01 oracle-dTD's
    # flow runs away slowly (measured, unguarded: chunk means 58, 158, 277, 393, 476, 506 over the
    # first 1200 updates, against E[ρ̄²] ≈ 3 of V ≡ 0; 6000 updates end at a relative error of 73
    # with `diverged: false`). The residual test stops it once a chunk mean doubles its best.
    from rl.evaluation import RESIDUAL_RISE

    out = tmp_path / "ev"
    rc, _, err = _run(capsys, ["evaluate", "lq2d", "--loss", "oracle-dtd", "--dt", "0.01", "--updates", "1200",
                               "--out", str(out)])
    assert rc == 0, err
    warnings_ = [line for line in err.splitlines() if line.startswith("warning:")]
    assert len(warnings_) == 1 and "diverged: oracle-dtd" in warnings_[0] and "HJB residual" in warnings_[0], err
    record = io.read_json(out / "evaluation.json")
    assert record["diverged"] is True and record["warning"] == warnings_[0][len("warning: "):]
    watch = np.asarray(record["history"]["watch"], np.float64)
    stop = int(np.flatnonzero(np.isnan(watch))[0]) if np.isnan(watch).any() else len(watch)
    assert stop < len(watch)  # stopped before the end: the chunks after the stop are NaN
    assert watch[stop - 1] > RESIDUAL_RISE * np.min(watch[1:stop - 1])  # the rise that stopped it
