"""A fuzzed command line (issue 30): every ``hjbtk`` command, random flags and values, valid and
hostile, must end with exit status 0 or 2 — never a traceback, never a kill.

The commands and their flags are read from the argparse parser in-process
(:func:`studies.cli.build_parser`), not copied here: a new flag is fuzzed as soon as it exists.
Each action gets values by its kind: a flag (present, its ``--no-`` form, or absent), a choice
(one of them, or a wrong word), a number (at and past the usual ranges: 0, ±1, NaN, ±inf, 1e308,
1e309, a 24-digit integer, an empty string, a word, a float for an int), a path (new, a file, below
a file, missing, unwritable even for root under /proc, too long, empty) or a name (problem and loss
names, user references that do not exist or are not factories, empty). Sometimes a list is left
empty or an unknown flag is added.

Bounded cost (so that a case never starts real, long training):

- The valid sizes in the strategy are small (at most 9: ``--updates 9``, ``--timesteps 9``,
  ``--cells 9``); the large ones are absurd (1e308, a 24-digit integer), which a guard must refuse
  up front. Values in between (10⁴…10⁹ points, cells or timesteps) are left to the memory model's
  own tests: here they would only run long or allocate much, which is no finding of this test.
- Each case runs in-process through ``main(argv)`` under a wall-clock limit (SIGALRM,
  :data:`CASE_SECONDS`): a case that passed every up-front check and is still working then is
  stopped and counted as "started" (not a failure: it got past validation; whether the run then
  finishes is the commands' own tests' concern).
- The whole test stops generating after its budget (:data:`DEFAULT_BUDGET` seconds of cases in the
  default suite; :data:`SLOW_BUDGET` under ``-m slow``). The ``fuzz`` settings profile
  (``--hypothesis-profile=fuzz``) raises the number of examples of the default test.

Cases that end with an exception other than ``SystemExit`` fail, and hypothesis shrinks them to
the smallest argv. Known failures that belong to studies/ are kept as ``xfail(strict=True)``
regression cases at the bottom (they pass once fixed).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from studies.cli.main import build_parser, main  # noqa: E402  (studies/cli/ after the issue-31 move)

ROOT = Path(__file__).resolve().parents[2]

CASE_SECONDS = 10.0
"""Wall-clock limit of one in-process case in the default suite (slow: :data:`SLOW_CASE_SECONDS`)."""
SLOW_CASE_SECONDS = 60.0
ALARM_REPEAT = 2.0
"""Seconds between repeated alarms once a case is past its limit (:func:`run_case`)."""
DEFAULT_BUDGET = 40.0
"""Seconds of cases in the default suite (the issue allows 60 s; the parser is built once before, outside it)."""
SLOW_BUDGET = 630.0
"""Seconds of cases under ``-m slow`` (the issue asks for at least 10 minutes)."""

settings.register_profile("fuzz", max_examples=2000, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                                 HealthCheck.filter_too_much])
_DEFAULT_SETTINGS = dict(deadline=None, print_blob=True, database=None,
                         suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                                HealthCheck.function_scoped_fixture])

# --- the parser, read in-process -------------------------------------------------------------------


def _leaf_parsers(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """``{(command words): parser}`` of every runnable command (``study X`` included)."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return {prefix: parser}
    out = {}
    for action in subs:
        for name, sub in action.choices.items():
            out.update(_leaf_parsers(sub, prefix + (name,)))
    return out


COMMANDS = _leaf_parsers(build_parser())  # argv=None: every command module registers its full arguments


def test_the_fuzzer_sees_every_command_of_the_parser():
    names = {" ".join(k) for k in COMMANDS}
    assert {"solve", "rates", "evaluate", "expected", "train", "tune", "problems", "doctor", "demo"} <= names
    assert {n for n in names if n.startswith("study ")} >= {"study value-error", "study convergence"}


# --- values ----------------------------------------------------------------------------------------

INTS = ["0", "-1", "1", "2", "3", "4", "9", "-0", "nan", "inf", "1e3", "1.5", "", "x", " 2", "0x10",
        "999999999999999999999999", str(2**63)]
FLOATS = ["0", "-0.0", "1e-300", "0.01", "0.1", "0.5", "1", "2", "-1", "nan", "NaN", "inf", "-inf", "1e308",
          "1e309", "", "x", "1,5", "0x10"]
NAMES = ["ou1d", "lq2d", "doublewell1d", "td", "dtd", "iv-dtd", "oracle-dtd", "beta-dtd", "hopper", "paper",
         "quick", "own", "bogus", "", " ", "nan", "-1", "missing.py:make", "os:getcwd", "math:pi",
         "hjb_toolkit.problems:nothing", "x" * 300]


def _paths(base: Path) -> list[str]:
    afile = base / "a-file"
    afile.write_text("not a folder\n")
    foreign = base / "foreign"
    foreign.mkdir(exist_ok=True)
    (foreign / "notes.txt").write_text("someone else's\n")
    return [str(base / "new"), str(afile), str(afile / "below"), str(base / "missing" / "deep" / "out"),
            "/proc/hjbtk-fuzz/out", "/dev/null", str(base / ("n" * 300)), "", str(foreign), str(base / "new2")]


def _is_path(action: argparse.Action) -> bool:
    words = f"{action.dest} {action.help or ''}".lower()
    return action.dest in ("out", "preset", "ray_address") or "directory" in words or "folder" in words \
        or "file" in action.dest


def _value(action: argparse.Action, paths: list[str]):
    if action.choices is not None:
        return st.one_of(st.sampled_from([str(c) for c in action.choices]), st.sampled_from(["bogus", "", "-1"]))
    if action.type is int:
        return st.sampled_from(INTS)
    if action.type is float:
        return st.sampled_from(FLOATS)
    if _is_path(action):
        return st.sampled_from(paths)
    return st.sampled_from(NAMES + FLOATS[:6] + INTS[:4])


def _argv_for(draw, words: tuple[str, ...], parser: argparse.ArgumentParser, paths: list[str]) -> list[str]:
    argv = list(words)
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            if draw(st.integers(0, 40)) == 0:
                argv.append("--help")
            continue
        if not action.option_strings:  # a positional
            if draw(st.integers(0, 10)) > 0:
                argv.append(draw(_value(action, paths)))
            continue
        required = action.required and draw(st.integers(0, 8)) > 0
        if not required and draw(st.integers(0, 3)) > 0:
            continue  # most optional flags are left out
        flag = draw(st.sampled_from(action.option_strings))
        if action.nargs == 0:
            argv.append(flag)
            continue
        if action.nargs in ("+", "*"):
            values = draw(st.lists(_value(action, paths), min_size=0 if draw(st.integers(0, 6)) == 0 else 1,
                                   max_size=3))
            argv += [flag, *values]
            continue
        argv += [flag, draw(_value(action, paths))]
    if draw(st.integers(0, 20)) == 0:
        argv.append("--bogus-flag")
    return argv


@st.composite
def command_lines(draw, paths: list[str]) -> list[str]:
    words = draw(st.sampled_from(sorted(COMMANDS)))
    return _argv_for(draw, words, COMMANDS[words], paths)


# --- running one case ------------------------------------------------------------------------------


class _Overtime(BaseException):
    """Raised by the alarm: the case got past validation and is still working (module docstring)."""


def run_case(argv: list[str], limit: float) -> tuple[int | None, str, str]:
    """``(exit status or None if stopped at the limit, stdout, stderr)`` of ``main(argv)``.

    Any exception other than SystemExit propagates: that is a finding."""
    out, err = io.StringIO(), io.StringIO()
    armed = [True]

    def on_alarm(signum, frame):
        if armed[0]:
            raise _Overtime

    old = signal.signal(signal.SIGALRM, on_alarm)
    # Repeating (every ALARM_REPEAT s after the limit): an alarm that lands in a finaliser or a weakref
    # callback is swallowed by Python ("Exception ignored in ..."); the next one stops the case.
    signal.setitimer(signal.ITIMER_REAL, limit, ALARM_REPEAT)
    rc = None
    try:
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    rc = main(argv)
                except SystemExit as e:
                    rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
        finally:
            armed[0] = False
    except _Overtime:
        rc = None
    finally:
        while True:  # an alarm between the lines above is caught here; once disarmed, none is raised
            try:
                armed[0] = False
                signal.setitimer(signal.ITIMER_REAL, 0)
                signal.signal(signal.SIGALRM, old)
                break
            except _Overtime:
                rc = None
        held = sys.modules.get("studies.runtime.outdir")
        if held is not None:
            held.release()  # a case stopped at the limit may still hold its --out
    return rc, out.getvalue(), err.getvalue()


def check_case(argv: list[str], limit: float, tally: dict) -> None:
    rc, out, err = run_case(argv, limit)
    tally["cases"] += 1
    if rc is None:
        tally["started"] += 1
        return
    tally[rc] = tally.get(rc, 0) + 1
    assert rc in (0, 2), f"hjbtk {' '.join(argv)!r} exited {rc}; stderr: {err[-2000:]}"
    assert "Traceback (most recent call last)" not in err, f"hjbtk {argv!r} printed a traceback: {err[-2000:]}"
    if rc == 2:
        lines = [line for line in err.splitlines() if line.startswith(("hjbtk", "usage"))]
        assert lines, f"hjbtk {argv!r} exited 2 without a message on stderr: {err[-2000:]!r}"


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory):
    """A working folder for the cases (``demo`` writes ./demo) and its hostile paths; no HJBTK_DEBUG."""
    base = tmp_path_factory.mktemp("fuzz")
    old_cwd, old_debug = os.getcwd(), os.environ.pop("HJBTK_DEBUG", None)
    os.chdir(base)
    try:
        yield base, _paths(base)
    finally:
        os.chdir(old_cwd)
        if old_debug is not None:
            os.environ["HJBTK_DEBUG"] = old_debug


def _fuzz(sandbox, budget: float, limit: float, max_examples: int, report: str | None = None,
          survey: bool = False):
    """Run fuzzed cases for ``budget`` seconds. ``survey``: record every failing case (argv and the
    first line of its error, one per kind of error) and go on, instead of stopping at the first and
    shrinking it; the test then fails at the end listing them."""
    base, paths = sandbox
    tally = {"cases": 0, "started": 0}
    findings: dict[str, list[str]] = {}
    end = time.monotonic() + budget

    @settings(max_examples=max_examples, **_DEFAULT_SETTINGS)
    @given(argv=command_lines(paths))
    def case(argv):
        if time.monotonic() > end:
            return  # budget spent: the remaining examples are not run
        if not survey:
            check_case(argv, limit, tally)
            return
        try:
            check_case(argv, limit, tally)
        except Exception as e:  # noqa: BLE001  (a finding: recorded, the survey goes on)
            text = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
            kind = f"{type(e).__name__}: {text}" if not isinstance(e, AssertionError) else text.split(";")[0]
            findings.setdefault(kind[:200], []).append(" ".join(argv))

    try:
        case()
        while survey and time.monotonic() < end:  # another run of max_examples fresh cases, until the budget
            case()
    finally:
        lines = [f"{tally}"] + [f"FINDING {k}\n    e.g. hjbtk {v[0]}  ({len(v)} cases)" for k, v in findings.items()]
        if report:
            Path(report).write_text("\n".join(lines) + "\n")
        print("fuzz: " + "\n".join(lines))
    assert not findings, "\n".join(lines)
    return tally


def test_fuzzed_command_lines_exit_0_or_2(sandbox):
    tally = _fuzz(sandbox, DEFAULT_BUDGET, CASE_SECONDS, max(settings.default.max_examples, 200))
    assert tally["cases"] > 0


@pytest.mark.slow
def test_fuzzed_command_lines_for_ten_minutes(sandbox):
    """The survey: ten minutes of cases, every kind of failure listed (HJBTK_FUZZ_REPORT=FILE writes them)."""
    tally = _fuzz(sandbox, SLOW_BUDGET, SLOW_CASE_SECONDS, 300, os.environ.get("HJBTK_FUZZ_REPORT"), survey=True)
    assert tally["cases"] > 0


# --- a few cases as real processes (a kill or a traceback at exit shows only there) ----------------

SUBPROCESS_CASES = [
    ["evaluate", "ou1d", "--dt", "nan", "--out", "{tmp}/e"],
    ["solve", "nosuch", "--out", "{tmp}/s"],
    ["rates", "ou1d", "--cells", "999999999999999999999999", "--out", "{tmp}/r"],
]


@pytest.mark.parametrize("argv", SUBPROCESS_CASES, ids=[" ".join(a[:2]) for a in SUBPROCESS_CASES])
def test_hostile_command_lines_as_processes_exit_2_with_one_line(tmp_path, argv):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("HJBTK_DEBUG", None)
    p = subprocess.run([sys.executable, "-m", "studies", *argv], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=300)
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr
    assert [line for line in p.stderr.splitlines() if line.startswith("hjbtk: error:")]


# --- what the fuzzer found in studies/ (kept until fixed: strict xfail, so a fix turns them green) --

LONG_NAME = "n" * 300  # a folder name longer than NAME_MAX (255 bytes on Linux file systems)

STUDIES_FINDINGS = [
    # fixed in studies/runtime/paths.py check_out (was an OSError ENAMETOOLONG traceback; found by the slow run)
    pytest.param(["solve", "ou1d", "--out", "{tmp}/" + LONG_NAME], id="out-name-too-long"),
]


@pytest.mark.parametrize("argv", STUDIES_FINDINGS)
def test_fuzz_findings_in_studies_exit_2_with_one_line(tmp_path, argv):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    tally = {"cases": 0, "started": 0}
    check_case(argv, SLOW_CASE_SECONDS, tally)
    assert tally.get(2) == 1, tally
