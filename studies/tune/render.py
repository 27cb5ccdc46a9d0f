"""summary.md of the tune study (`studies.tune`), written from its trials table alone."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

from hjb_toolkit.io import write_text
from studies.runtime.contract import format_value
from studies.tune.config import searched
from studies.tune.tables import rank


def markdown(trials: Sequence[Mapping], config, seconds: float | None = None) -> str:
    """The incumbent (the best trial at the largest fidelity reached) and every trial, best first."""
    names = searched(config.critic, config.overrides)
    ordered = sorted(trials, key=rank, reverse=True)
    lines = [f"# DEHB over Table 2: {config.critic} on {config.env}", "",
             f"{len(trials)} trials, objective {config.objective} (fitness = −"
             f"{'final return' if config.objective == 'final' else 'mean return over training'}), fidelities "
             f"{config.budget_min}–{config.budget_max} environment steps per seed"
             + (f"; {format_value(float(seconds), 3)} s." if seconds is not None else "."), ""]
    if ordered:
        best = ordered[0]
        lines += [f"Incumbent: trial {best['trial']} at {best['fidelity']} steps, fitness "
                  f"{format_value(float(best['fitness']))}; its preset is `incumbent.json` "
                  f"(`hjbtk train --env {config.env} --critic {config.critic} --preset incumbent.json`).", ""]
    header = ["trial", "bracket", "fidelity", "fitness", "final_return", "auc", *names]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(format_value(r.get(h)) if r.get(h) not in ("", None) else "" for h in header) + " |"
              for r in ordered]
    return "\n".join(lines) + "\n"


def render(tables: Mapping[str, Sequence[Mapping]], out: str | Path, config, *, seconds: float | None = None,
           computed: int | None = None, skipped: int | None = None) -> list[Path]:
    """Write ``summary.md`` into ``out`` from the trials table; no figures. The contract's render
    signature (`studies.runtime.contract.Render`); ``computed`` and ``skipped`` are not shown here."""
    write_text(Path(out) / "summary.md", markdown(list(tables.get("trials", ())), config, seconds))
    return []


__all__ = ["markdown", "render"]
