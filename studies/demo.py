"""``hjbtk demo``: the toolkit's main job on a small embedded default, gathered into one report.

Three parts, each a study run on its quick preset into a sub-folder of ``OUT``:

1. ``convergence/`` — the paper's convergence rate c/γ against the discretised operator's
   numerical and spectral abscissae and the measured decay of ∂V/∂t = TV − V (model-based);
2. ``value_error/`` — TD, dTD and β-dTD policy evaluation on SDE samples against the exact
   value (model-free against model-based);
3. ``locomotion/`` — a short PPO run on Brax Hopper per critic (TD, β-naive-dTD, β-dTD).

``OUT/report.md`` opens with what was run and how long it took, then each study's summary
(tables and figures, linked from their sub-folders). Every part is resumable: rerunning the demo
into the same folder skips what is finished.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import platform
import re
import time
from pathlib import Path

from studies import outdir
from hjb_toolkit.io import write_text

STUDY = "demo"

# A tenth of a second of simulated hopper per update and a few updates: enough for every critic
# to beat the random policy, small enough that compilation dominates (about a minute a critic).
LOCOMOTION_STEPS = 16_384


def _demote(markdown: str, prefix: str) -> str:
    """Shift headings down two levels and make relative links point into ``prefix``/."""
    text = re.sub(r"^(#+)", lambda m: "##" + m.group(1), markdown, flags=re.M)
    return re.sub(r"(!?\[[^\]]*\]\()(?!https?:|/)([^)]+\))", lambda m: f"{m.group(1)}{prefix}/{m.group(2)}", text)


def run_demo(out: str | Path = "demo", *, progress: bool = True) -> Path:
    """Run the three quick studies into ``out`` and write ``out/report.md``; returns its path."""
    from studies import convergence, locomotion, value_error

    out = outdir.claim(out, STUDY, {"locomotion_steps": LOCOMOTION_STEPS}, must_match=("locomotion_steps",))
    log = print if progress else (lambda *_: None)
    seconds: dict[str, float] = {}
    parts = []

    t = time.perf_counter()
    log("== 1/3 convergence rates (quick) ==")
    convergence.run_study(convergence.ConvergenceStudyConfig.quick(), out / "convergence", progress=log)
    seconds["convergence"] = time.perf_counter() - t
    parts.append(("Model-based: does ∂V/∂t = TV − V converge at the paper's rate?", "convergence",
                  out / "convergence" / "summary.md"))

    t = time.perf_counter()
    log("== 2/3 value error of model-free critics (quick) ==")
    value_error.run_study(value_error.ValueErrorConfig.quick(), out / "value_error", progress=log)
    seconds["value_error"] = time.perf_counter() - t
    parts.append(("Model-free vs exact: what do TD and dTD learn?", "value_error", out / "value_error" / "summary.md"))

    t = time.perf_counter()
    log("== 3/3 PPO on Brax hopper, one short run per critic ==")
    loco = dataclasses.replace(locomotion.QUICK, timesteps=LOCOMOTION_STEPS)
    loco_summary = locomotion.run_study(loco, out / "locomotion", progress=progress)
    seconds["locomotion"] = time.perf_counter() - t
    parts.append(("Locomotion: PPO with TD, β-naive-dTD and β-dTD critics", "locomotion", loco_summary))

    total = sum(seconds.values())
    lines = ["# hjb-toolkit demo report", "",
             "Model-based ground truth and model-free learning on the same problems, on a small default "
             f"(quick presets). Total {total:.0f} s on {platform.processor() or platform.machine()} "
             f"({', '.join(f'{k} {v:.0f} s' for k, v in seconds.items())}).", "",
             "| convergence of ∂V/∂t = TV − V | learned vs exact V | PPO on hopper |", "|---|---|---|",
             "| ![rates](convergence/rates_vs_gamma.png) | ![value](value_error/value_ou1d.png) "
             "| ![returns](locomotion/figure1.png) |", "",
             "## Headlines", "", *headlines(out), "",
             "Sections:", *[f"{i + 1}. {title}" for i, (title, _, _) in enumerate(parts)], ""]
    for i, (title, sub, summary) in enumerate(parts):
        lines += [f"## {i + 1}. {title}", "", f"Full results: [`{sub}/`]({sub}/summary.md).", "",
                  _demote(Path(summary).read_text(), sub), ""]
    path = out / "report.md"
    write_text(path, "\n".join(lines))
    log(f"wrote {path} ({total:.0f} s)")
    return path


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _num(x: str) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def headlines(out: Path) -> list[str]:
    """One bullet per study, computed from its CSV files (nothing here is typed in by hand)."""
    conv = _rows(out / "convergence" / "rates.csv")
    emp = [_num(r["empirical_rate"]) for r in conv]
    holds = [r for r in conv if r["paper_condition_holds"] == "True"]
    ratios = [_num(r["ratio_empirical_to_paper"]) for r in holds]
    lines = [f"- **Convergence.** Over {len({r['problem'] for r in conv})} problems × "
             f"{len({r['discount_rate'] for r in conv})} discount rates the measured decay rate of ‖V(t) − V^π‖ is "
             f"{min(emp):.4f}–{max(emp):.4f}. The paper's condition γ > b²/α holds in {len(holds)} of {len(conv)} "
             f"cases; there its rate c/γ is {min(ratios):.3g}× to {max(ratios):.3g}× below the measured one, and "
             "where it fails the paper gives no rate although the error still decays."]
    ve = [r for r in _rows(out / "value_error" / "summary.csv") if r["sweep"] == "dt"]
    by_loss: dict[str, list[str]] = {}
    for r in ve:
        label = r["loss"] + (f" (β={_num(r['beta']):g})" if r["beta"] else "")
        by_loss.setdefault(label, []).append(f"{_num(r['error_mean']):.3g} at Δt={_num(r['dt']):g}")
    lines.append("- **Model-free evaluation** (relative L² error against the exact V, mean over seeds): "
                 + "; ".join(f"{k}: {', '.join(v)}" for k, v in by_loss.items()) + ".")
    loco = _rows(out / "locomotion" / "cells.csv")
    finals: dict[str, list[float]] = {}
    for r in loco:
        finals.setdefault(r["critic"], []).append(_num(r["final_return"]))
    lines.append("- **PPO on hopper** (short run, final episodic return, mean over seeds): "
                 + ", ".join(f"{k} {sum(v) / len(v):.0f}" for k, v in finals.items())
                 + ". At this budget the runs only show that every critic trains; the paper-scale comparison is "
                 "`hjbtk study locomotion`.")
    return lines
