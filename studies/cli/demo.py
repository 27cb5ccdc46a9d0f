"""``hjbtk demo``: the toolkit's main job on a small embedded default, gathered into one report.

Six parts, each a study run on its quick preset into a sub-folder of ``OUT``:

1. ``convergence/`` — the paper's convergence rate c/γ against the discretised operator's
   numerical and spectral abscissae and the measured decay of ∂V/∂t = TV − V (model-based);
2. ``value_error/`` — TD, dTD and β-dTD policy evaluation on SDE samples against the exact
   value (model-free against model-based);
3. ``control/`` — PPO on an SDE whose optimum and exact values are known (lq2d), TD against
   β-dTD: the normalised regret (J* − J)/(J* − J_ref) and the critic's error against the exact V^π
   of the current policy;
4. ``locomotion/`` — a short PPO run on Brax Hopper per critic (TD and β-dTD: the quick preset's
   β-naive-dTD is left to ``hjbtk study locomotion``, a compile of its own, about 70 s of CPU);
5. ``sample_efficiency/`` — on the same transitions of ou1d: TD/naive-dTD networks, LSTD and
   PhiBE-1/2 with features, and the model-based FEM (fit μ̂, D̂, solve the HJB), against N and Δt;
6. ``dimension/`` — on the lq and sepwell families at d = 2 and 10: LSTD/PhiBE with quadratic
   features against the fitted linear-Gaussian model's closed form (the closed-form part of
   ``hjbtk study dimension``; its networks are left out of the demo's budget).

``OUT/report.md`` opens with what was run and how long it took (wall and CPU seconds per part) and
each study's headline as a sentence with its numbers (the study's ``headline_sentence(tables)``, from
its ``tables`` module, of the tables its ``run`` returned: the demo parses no file), then each summary
(tables and figures, linked from their sub-folders). Every part is resumable: rerunning the demo
into the same folder skips what is finished.

The parts are independent, so they run in ``jobs`` worker processes at once (default: one per usable
core, at most :data:`MAX_JOBS`; ``--jobs 1`` runs them in this process, in order). Most of a part's
time is XLA compilation and tracing, which are single-threaded, so two parts side by side use both
cores (issue 32, measured quiet from an empty cache: 161 s with 2 workers against 296 s in one
process). The longest parts start first (:attr:`Part.cost`); the report keeps the parts' own order.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import multiprocessing
import os
import re
import sys
import time
from pathlib import Path
from typing import Callable

from hjb_toolkit.io import figure_formats, write_text
from studies.registry import STUDIES
from studies.runtime import outdir
from studies.runtime.contract import Progress, StudyResult

STUDY = "demo"

# The locomotion quick preset's own budget (4096 steps per seed, the golden-tested config). Compilation
# dominates a critic's run either way (issue 32, measured with an empty compilation cache, td alone:
# 70.7 s CPU at 4096 steps, 78.8 s at the 16 384 the demo ran before; of the compiles, PPO's chunk and
# its init program, the hopper's reset, take 125 and 93 s of the 221 s wall under load ≈ 15).
LOCOMOTION_STEPS = 4096
LOCOMOTION_CRITICS = ("td", "beta-dtd")
DIMENSION_SEEDS = 2
"""The demo's cuts to fit 5 minutes (issue 32 item 4; measured CPU per part with an empty cache:
locomotion 204 s for three critics, dimension 130 s for three seeds): two critics, two seeds."""


#: The demo's figures are PNG only (the report shows PNGs; `hjbtk study <name>` writes a PDF beside
#: each): a PDF costs about as much CPU as its PNG (issue 32: the convergence part's 11 figures took
#: 43.0 s CPU as PNG and PDF, 22.1 s as PNG only, fonts cached, load ≈ 15).
FIGURE_FORMATS = ("png",)

MAX_JOBS = 6
"""The most worker processes the demo starts (one per part)."""

PART_PEAK_BYTES = 3 << 30
"""A bound on one part's peak resident memory (measured: see BENCHMARKS.md, "Demo time"), against
which ``jobs`` is checked before any worker starts."""


def _demote(markdown: str, prefix: str) -> str:
    """Shift headings down two levels and make relative links point into ``prefix``/."""
    text = re.sub(r"^(#+)", lambda m: "##" + m.group(1), markdown, flags=re.M)
    return re.sub(r"(!?\[[^\]]*\]\()(?!https?:|/)([^)]+\))", lambda m: f"{m.group(1)}{prefix}/{m.group(2)}", text)


@dataclasses.dataclass(frozen=True)
class Part:
    """One part of the demo: a study's ``run`` on its quick preset, written into ``OUT/<folder>``.

    ``run(folder, progress) -> StudyResult``; the report quotes ``sentence(result)`` (the study's
    headline sentence; without one, ``StudyResult.headline``'s ``name: value`` pairs) and shows
    ``figure`` (a file name among ``StudyResult.figures``; the first PNG if absent)."""

    key: str
    title: str
    folder: str
    run: Callable[[Path, Progress], StudyResult]
    figure: str
    sentence: Callable[[StudyResult], str] | None = None
    cost: float = 0.0
    """CPU seconds the part took (measured, quiet machine, empty cache): the longest start first."""


def _run_quick(name: str, changes: dict, folder: Path, log: Progress) -> StudyResult:
    study = STUDIES[name]
    return study.run(study.quick(**changes), folder, progress=log)


def _quick_run(name: str, **changes) -> Callable[[Path, Progress], StudyResult]:
    """``run(folder, progress)`` of the registered study ``name`` (`studies.registry.STUDIES`) on its
    ``quick()`` preset (with ``changes``); picklable, for the worker processes."""
    return functools.partial(_run_quick, name, changes)


def _headline_sentence(name: str, result: StudyResult) -> str:
    return STUDIES[name].module.headline_sentence(result.tables)


def _sentence(name: str) -> Callable[[StudyResult], str]:
    """The registered study ``name``'s headline sentence of a result (``headline_sentence(tables)``)."""
    return functools.partial(_headline_sentence, name)


def parts() -> tuple[Part, ...]:
    """The six parts; each is one registered study's ``run`` on its ``quick()`` config (locomotion
    shortened)."""
    return (
        Part("convergence", "Model-based: does ∂V/∂t = TV − V converge at the paper's rate?", "convergence",
             _quick_run("convergence"), "rates_vs_gamma.png", _sentence("convergence"), 71),
        Part("value_error", "Model-free vs exact: what do TD and dTD learn?", "value_error",
             _quick_run("value-error"), "value_ou1d.png", _sentence("value-error"), 69),
        Part("control", "Model-free against model-based control: PPO where the optimum is known", "control",
             _quick_run("control"), "figure_lq2d.png", _sentence("control"), 76),
        Part("locomotion", "Locomotion: PPO with TD and β-dTD critics", "locomotion",
             _quick_run("locomotion", timesteps=LOCOMOTION_STEPS, critics=LOCOMOTION_CRITICS), "figure1.png", _sentence("locomotion"),
             146),
        Part("sample_efficiency", "Same samples: learn V, fit features, or learn the SDE and solve its HJB?",
             "sample_efficiency", _quick_run("sample-efficiency"), "error_vs_n_ou1d.png", _sentence("sample-efficiency"),
             70),
        Part("dimension", "Where dimension decides: model-free against model-based in d = 2 and 10", "dimension",
             _quick_run("dimension", network_methods=(), network_problems=(), seeds=DIMENSION_SEEDS), "error_vs_d_lq.png",
             _sentence("dimension"), 64),
    )


@dataclasses.dataclass
class DemoResult:
    """``report`` (the path of report.md) and ``failures`` ({part key: one-line reason})."""

    report: Path
    failures: dict[str, str]


def _one_line(e: BaseException) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__


def usable_cores() -> int:
    """CPUs this process may run on (its affinity where the OS says, else ``os.cpu_count()``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def default_jobs(n_parts: int) -> int:
    """One worker per usable core, at most :data:`MAX_JOBS`, ``n_parts`` and what the available
    memory holds at :data:`PART_PEAK_BYTES` each."""
    from hjb_toolkit.checks import available_memory

    return max(1, min(MAX_JOBS, n_parts, usable_cores(), available_memory() // PART_PEAK_BYTES))


def check_jobs(jobs, n_parts: int) -> int:
    """``jobs`` as an int in [1, MAX_JOBS], and within the memory this machine has now (one line
    naming ``--jobs`` and the valid range otherwise: ValueError, exit status 2)."""
    from hjb_toolkit.checks import available_memory

    if isinstance(jobs, bool) or not isinstance(jobs, int) or not 1 <= jobs <= MAX_JOBS:
        raise ValueError(f"--jobs must be an integer in [1, {MAX_JOBS}] (worker processes), got {jobs!r}")
    jobs = min(jobs, n_parts)
    free = available_memory()
    if jobs > 1 and jobs * PART_PEAK_BYTES > free:
        fits = max(1, int(free // PART_PEAK_BYTES))
        raise ValueError(f"--jobs {jobs} needs about {jobs * PART_PEAK_BYTES / 2**30:.0f} GiB "
                         f"({PART_PEAK_BYTES / 2**30:.0f} GiB per part) and {free / 2**30:.1f} GiB is available: "
                         f"use --jobs {fits} or fewer")
    return jobs


def run_demo(out: str | Path = "demo", *, progress: bool = True, jobs: int | None = None) -> DemoResult:
    """Run the quick studies into ``out`` and write ``out/report.md``.

    ``jobs`` worker processes run the parts (None: :func:`default_jobs`; 1: in this process, in
    order). A part that raises is reported in ``report.md`` (which part, and why) and the demo goes
    on with the others; ``DemoResult.failures`` lists them, so that the caller can exit non-zero.
    """
    all_parts = parts()
    jobs = check_jobs(default_jobs(len(all_parts)) if jobs is None else jobs, len(all_parts))
    with outdir.claim(out, STUDY, {"locomotion_steps": LOCOMOTION_STEPS, "locomotion_critics": list(LOCOMOTION_CRITICS),
                                  "dimension_seeds": DIMENSION_SEEDS}) as out:
        return _demo(out, progress, all_parts, jobs)


@dataclasses.dataclass
class _Outcome:
    """One part's run: its result or its failure (one line), wall and CPU seconds."""

    result: StudyResult | None
    failure: str | None
    wall: float
    cpu: float


def _run_part(part: Part, out: Path, log: Progress) -> _Outcome:
    """Run one part into ``out/<folder>``: a part that raises is a failure, not an exception."""
    t, c = time.perf_counter(), time.process_time()
    result, failure = None, None
    try:
        with figure_formats(FIGURE_FORMATS):
            result = part.run(out / part.folder, log)
    except KeyboardInterrupt:
        raise
    except Exception as e:  # the demo reports a failed part and runs the others
        failure = _one_line(e)
        log(f"!! {part.key} failed: {failure}")
    outcome = _Outcome(result, failure, time.perf_counter() - t, time.process_time() - c)
    log(f"-- {part.key}: {outcome.wall:.0f} s wall, {outcome.cpu:.0f} s CPU (user + sys, all threads)")
    return outcome


class _Prefixed:
    """A text stream that writes ``prefix`` at the start of every line to ``stream`` (a worker's
    stdout and stderr: every line of a part, its studies' own prints included, names the part)."""

    def __init__(self, stream, prefix: str):
        self._stream, self._prefix, self._at_start = stream, prefix, True

    def write(self, text: str) -> int:
        for piece in text.splitlines(keepends=True):
            if self._at_start:
                self._stream.write(self._prefix)
            self._stream.write(piece)
            self._at_start = piece.endswith("\n")
        self._stream.flush()
        return len(text)

    def flush(self) -> None:
        self._stream.flush()

    def __getattr__(self, name):  # isatty, fileno, encoding, ...: the stream's own
        return getattr(self._stream, name)


def _worker(part: Part, out: str, progress: bool) -> _Outcome:
    """A worker process's part (pickled: its ``run`` a module-level function or a partial of one),
    every line it prints prefixed with its key."""
    from studies.cli.main import _enable_compilation_cache

    # a worker runs several parts one after the other: prefix the process's own streams, not the last part's
    own_out, own_err = (s._stream if isinstance(s, _Prefixed) else s for s in (sys.stdout, sys.stderr))
    sys.stdout, sys.stderr = _Prefixed(own_out, f"[{part.key}] "), _Prefixed(own_err, f"[{part.key}] ")
    _enable_compilation_cache()
    log: Progress = print if progress else (lambda *_: None)
    return _run_part(part, Path(out), log)


def _run_parallel(out: Path, all_parts, jobs: int, progress: bool, log: Progress) -> dict[str, _Outcome]:
    """Every part in ``jobs`` spawned worker processes, the most costly first."""
    outcomes: dict[str, _Outcome] = {}
    order = sorted(all_parts, key=lambda p: -p.cost)
    log(f"running {len(order)} parts in {jobs} worker processes (longest first: {', '.join(p.key for p in order)}); "
        f"each part's lines are prefixed with its name")
    pool = concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = {pool.submit(_worker, p, str(out), progress): p for p in order}
        for future in concurrent.futures.as_completed(futures):
            part = futures[future]
            try:
                outcomes[part.key] = future.result()
            except Exception as e:  # the worker itself died (killed, out of memory): the part failed
                outcomes[part.key] = _Outcome(None, f"its worker process ended ({_one_line(e)})", float("nan"),
                                              float("nan"))
                log(f"!! {part.key} failed: {outcomes[part.key].failure}")
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return outcomes


def _demo(out: Path, progress: bool, all_parts=None, jobs: int = 1) -> DemoResult:
    log: Progress = print if progress else (lambda *_: None)
    all_parts = parts() if all_parts is None else all_parts
    t0 = time.perf_counter()
    if jobs > 1:
        outcomes = _run_parallel(out, all_parts, jobs, progress, log)
    else:
        outcomes = {}
        for n, part in enumerate(all_parts, 1):
            log(f"== {n}/{len(all_parts)} {part.title} ==")
            outcomes[part.key] = _run_part(part, out, log)
    elapsed = time.perf_counter() - t0
    ordered = [p.key for p in all_parts if p.key in outcomes]
    results = {k: outcomes[k].result for k in ordered if outcomes[k].result is not None}
    failures = {k: outcomes[k].failure for k in ordered if outcomes[k].failure is not None}
    seconds = {k: outcomes[k].wall for k in ordered}
    cpu = {k: outcomes[k].cpu for k in ordered}
    lines = _report(out, all_parts, results, failures, seconds, cpu, elapsed=elapsed, jobs=jobs)
    path = out / "report.md"
    write_text(path, "\n".join(lines))
    log(f"wrote {path} ({elapsed:.0f} s wall in all, {jobs} worker process{'es' if jobs > 1 else ''})"
        + (f"; failed: {', '.join(failures)}" if failures else ""))
    return DemoResult(path, failures)


def _report(out: Path, all_parts, results: dict[str, StudyResult], failures: dict[str, str],
            seconds: dict[str, float], cpu: dict[str, float] | None = None, *, elapsed: float | None = None,
            jobs: int = 1) -> list[str]:
    """report.md's lines: what ran and how long (wall, and CPU where given; ``elapsed`` the demo's own
    wall time, the parts' sum when None), the figures, each study's headline, then its summary."""
    ran = [p for p in all_parts if p.key in results]
    cpu = cpu or {}
    elapsed = sum(seconds.values()) if elapsed is None else elapsed
    how = "one process" if jobs == 1 else f"{jobs} worker processes at once"
    from rl.results import cpu_name
    per_part = ", ".join(f"{k} {v:.0f} s" + (f" ({cpu[k]:.0f} s CPU)" if k in cpu else "") for k, v in seconds.items())
    lines = ["# hjb-toolkit demo report", "",
             "Model-based ground truth and model-free learning on the same problems, on a small default "
             f"(quick presets). Total {elapsed:.0f} s wall on {cpu_name()}, {how}, load average {os.getloadavg()[0]:.1f} at the end "
             f"(per part: {per_part}).", ""]
    if failures:
        lines += ["**Some parts failed** (run `hjbtk doctor` to check the installation):", "",
                  *[f"- `{k}`: {why}" for k, why in failures.items()], ""]
    if ran:
        lines += ["| " + " | ".join(p.key.replace("_", " ") for p in ran) + " |", "|" + "---|" * len(ran),
                  "| " + " | ".join(f"![{p.key}]({p.folder}/{_figure(p, results[p.key])})" for p in ran) + " |", ""]
    lines += ["## Headlines", "", *[headline_line(p, results[p.key]) for p in ran], "",
              "Sections:", *[f"{i}. {p.title}" + (" — failed" if p.key in failures else "")
                             for i, p in enumerate(all_parts, 1)], ""]
    for i, part in enumerate(all_parts, 1):
        lines += [f"## {i}. {part.title}", ""]
        if part.key in failures:
            lines += [f"This part failed: {failures[part.key]}", ""]
            continue
        summary = results[part.key].summary
        if summary is not None and Path(summary).is_file():
            lines += [f"Full results: [`{part.folder}/`]({part.folder}/summary.md).", "",
                      _demote(Path(summary).read_text(), part.folder), ""]
    return lines


def _figure(part: Part, result: StudyResult) -> str:
    """The part's figure, relative to its folder: ``part.figure`` if the study wrote it, else its first PNG."""
    names = [Path(f).name for f in result.figures if str(f).endswith(".png")]
    return part.figure if part.figure in names or not names else names[0]


def headline_line(part: Part, result: StudyResult) -> str:
    """One bullet of the report: the study's headline sentence (``part.sentence``), or without one its
    ``name: value`` pairs as the study named them."""
    try:
        body = None if part.sentence is None else part.sentence(result)
    except Exception as e:  # a sentence that cannot be made must not lose the report: the pairs instead
        body = None
        print(f"hjbtk: note: the {part.key} headline sentence failed ({_one_line(e)}); quoting its pairs",
              file=sys.stderr)
    if body is None:
        body = ("; ".join(result.headline_lines()) or "no headline") + "."
    return f"- **{part.key.replace('_', ' ')}** — {body}"
