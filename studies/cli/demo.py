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
"""

from __future__ import annotations

import dataclasses
import platform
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


def _quick_run(name: str, **changes) -> Callable[[Path, Progress], StudyResult]:
    """``run(folder, progress)`` of the registered study ``name`` (`studies.registry.STUDIES`) on its
    ``quick()`` preset (with ``changes``)."""
    study = STUDIES[name]
    return lambda d, log: study.run(study.quick(**changes), d, progress=log)


def _sentence(name: str) -> Callable[[StudyResult], str]:
    """The registered study ``name``'s headline sentence of a result (``headline_sentence(tables)``)."""
    return lambda result: STUDIES[name].module.headline_sentence(result.tables)


def parts() -> tuple[Part, ...]:
    """The six parts; each is one registered study's ``run`` on its ``quick()`` config (locomotion
    shortened)."""
    return (
        Part("convergence", "Model-based: does ∂V/∂t = TV − V converge at the paper's rate?", "convergence",
             _quick_run("convergence"), "rates_vs_gamma.png", _sentence("convergence")),
        Part("value_error", "Model-free vs exact: what do TD and dTD learn?", "value_error",
             _quick_run("value-error"), "value_ou1d.png", _sentence("value-error")),
        Part("control", "Model-free against model-based control: PPO where the optimum is known", "control",
             _quick_run("control"), "figure_lq2d.png", _sentence("control")),
        Part("locomotion", "Locomotion: PPO with TD and β-dTD critics", "locomotion",
             _quick_run("locomotion", timesteps=LOCOMOTION_STEPS, critics=LOCOMOTION_CRITICS), "figure1.png", _sentence("locomotion")),
        Part("sample_efficiency", "Same samples: learn V, fit features, or learn the SDE and solve its HJB?",
             "sample_efficiency", _quick_run("sample-efficiency"), "error_vs_n_ou1d.png", _sentence("sample-efficiency")),
        Part("dimension", "Where dimension decides: model-free against model-based in d = 2 and 10", "dimension",
             _quick_run("dimension", network_methods=(), network_problems=(), seeds=DIMENSION_SEEDS), "error_vs_d_lq.png",
             _sentence("dimension")),
    )


@dataclasses.dataclass
class DemoResult:
    """``report`` (the path of report.md) and ``failures`` ({part key: one-line reason})."""

    report: Path
    failures: dict[str, str]


def _one_line(e: BaseException) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__


def run_demo(out: str | Path = "demo", *, progress: bool = True) -> DemoResult:
    """Run the quick studies into ``out`` and write ``out/report.md``.

    A part that raises is reported in ``report.md`` (which part, and why) and the demo goes on
    with the next; ``DemoResult.failures`` lists them, so that the caller can exit non-zero.
    """
    with outdir.claim(out, STUDY, {"locomotion_steps": LOCOMOTION_STEPS, "locomotion_critics": list(LOCOMOTION_CRITICS),
                                  "dimension_seeds": DIMENSION_SEEDS}) as out:
        return _demo(out, progress)


def _demo(out: Path, progress: bool) -> DemoResult:
    log: Progress = print if progress else (lambda *_: None)
    seconds: dict[str, float] = {}
    cpu: dict[str, float] = {}
    failures: dict[str, str] = {}
    results: dict[str, StudyResult] = {}
    all_parts = parts()
    for n, part in enumerate(all_parts, 1):
        log(f"== {n}/{len(all_parts)} {part.title} ==")
        t, c = time.perf_counter(), time.process_time()
        try:
            with figure_formats(FIGURE_FORMATS):
                results[part.key] = part.run(out / part.folder, log)
        except KeyboardInterrupt:
            raise
        except Exception as e:  # the demo reports a failed part and runs the others
            failures[part.key] = _one_line(e)
            log(f"!! {part.key} failed: {failures[part.key]}")
        seconds[part.key], cpu[part.key] = time.perf_counter() - t, time.process_time() - c
        log(f"-- {part.key}: {seconds[part.key]:.0f} s wall, {cpu[part.key]:.0f} s CPU (user + sys, all threads)")
    total = sum(seconds.values())
    lines = _report(out, all_parts, results, failures, seconds, cpu)
    path = out / "report.md"
    write_text(path, "\n".join(lines))
    log(f"wrote {path} ({total:.0f} s)" + (f"; failed: {', '.join(failures)}" if failures else ""))
    return DemoResult(path, failures)


def _report(out: Path, all_parts, results: dict[str, StudyResult], failures: dict[str, str],
            seconds: dict[str, float], cpu: dict[str, float] | None = None) -> list[str]:
    """report.md's lines: what ran and how long (wall, and CPU where given), the figures, each study's
    headline, then its summary."""
    ran = [p for p in all_parts if p.key in results]
    cpu = cpu or {}
    per_part = ", ".join(f"{k} {v:.0f} s" + (f" ({cpu[k]:.0f} s CPU)" if k in cpu else "") for k, v in seconds.items())
    lines = ["# hjb-toolkit demo report", "",
             "Model-based ground truth and model-free learning on the same problems, on a small default "
             f"(quick presets). Total {sum(seconds.values()):.0f} s on {platform.processor() or platform.machine()} "
             f"({per_part}).", ""]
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
