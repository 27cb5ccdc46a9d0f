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

import dataclasses
import platform
import re
import time
from pathlib import Path

from studies import outdir
from studies.io import write_text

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
             "Sections:", *[f"{i + 1}. {title}" for i, (title, _, _) in enumerate(parts)], ""]
    for i, (title, sub, summary) in enumerate(parts):
        lines += [f"## {i + 1}. {title}", "", f"Full results: [`{sub}/`]({sub}/summary.md).", "",
                  _demote(Path(summary).read_text(), sub), ""]
    path = out / "report.md"
    write_text(path, "\n".join(lines))
    log(f"wrote {path} ({total:.0f} s)")
    return path
