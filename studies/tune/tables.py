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


__all__ = ["incumbent_preset", "rank", "study_result", "TuneResult"]
