"""The tune study's tables (docs/DESIGN.md §5): the incumbent's order and preset, and the `StudyResult`
(trials table and headline) of a tuning run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from studies.runtime.contract import StudyResult, format_value
from studies.tune.config import FAILED_FITNESS, NOT_IN_PRESET, STUDY, TuneConfig, searched


@dataclass(frozen=True)
class TuneResult:
    """What a tuning run produced: the incumbent, every trial, and the files."""

    incumbent: dict
    """The incumbent trial's row (as in trials.csv)."""
    preset: dict
    """The PPOConfig fields written to incumbent.json."""
    trials: list
    """Every finished trial's row, in finishing order."""
    out: Path
    wall_seconds: float


def study_result(config: TuneConfig, result: TuneResult) -> StudyResult:
    """A `TuneResult` as the study contract's `StudyResult` (see :func:`run`)."""
    inc = result.incumbent
    best_config = ", ".join(f"{n}={format_value(inc[n])}" for n in searched(config.critic, config.overrides))
    headline = {"best trial": inc["trial"], "best fitness": inc["fitness"], "objective": config.objective,
                "best fidelity": inc["fidelity"], "best config": best_config, "trials": len(result.trials),
                "wall seconds": result.wall_seconds}
    return StudyResult(study=STUDY, out=result.out, tables={"trials": result.trials}, headline=headline)


def headline_sentence(tables) -> str:
    """The demo's headline: how many trials ran, and the incumbent's trial, fidelity and fitness
    (lower is better), from the trials table."""
    trials = list(tables.get("trials", ()))
    if not trials:
        return "No trial finished."
    best = max(trials, key=rank)
    return (f"The search ran {len(trials)} trials; the best, trial {best['trial']} at fidelity "
            f"{format_value(best['fidelity'])}, reached a fitness of {format_value(float(best['fitness']))} "
            f"(final return {format_value(float(best['final_return']))}).")


def rank(row: dict) -> tuple:
    """Incumbent order: a trial that worked, at the largest fidelity, with the lowest fitness."""
    return (row["fitness"] < FAILED_FITNESS, row["fidelity"], -row["fitness"])


def incumbent_preset(config: TuneConfig, row: dict) -> dict:
    """The preset file's content for the trial ``row``: PPOConfig fields (see module docstring)."""
    ppo = config.base_config(**{n: row[n] for n in searched(config.critic, config.overrides)},
                             total_timesteps=config.budget_max)
    fields = ppo.to_dict()
    for name in NOT_IN_PRESET:
        fields.pop(name)
    return fields


__all__ = ["headline_sentence", "incumbent_preset", "rank", "study_result", "TuneResult"]
