"""DEHB over Table 2 (tune study): the ConfigSpace search space and DEHB's ask/tell under a budget."""

from __future__ import annotations

import contextlib
import importlib
import warnings
from pathlib import Path
from typing import Any

from studies.tune.config import TABLE2, TuneConfig, searched


def search_space(critic: str, overrides: dict | None = None, seed: int | None = None):
    """Table 2 as a ``ConfigSpace.ConfigurationSpace`` (names = PPOConfig fields).

    Raises:
        ValueError: every hyperparameter is fixed by ``overrides`` (nothing left to tune).
    """
    CS = require("ConfigSpace")
    names = searched(critic, overrides)
    if not names:
        raise ValueError("every Table-2 hyperparameter is fixed by --set; nothing left to tune")
    cs = CS.ConfigurationSpace(seed=seed)
    hps = []
    for name in names:
        kind, values, log = TABLE2[name]
        if kind == "ordinal":
            hps.append(CS.OrdinalHyperparameter(name, list(values)))
        elif kind == "categorical":
            hps.append(CS.CategoricalHyperparameter(name, list(values)))
        elif kind == "int":
            hps.append(CS.UniformIntegerHyperparameter(name, values[0], values[1], log=log))
        else:
            hps.append(CS.UniformFloatHyperparameter(name, values[0], values[1], log=log))
    cs.add(hps)
    return cs


def require(module: str):
    """Import one of the optional tuning dependencies, or say how to install them."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ValueError(f"hjbtk tune needs {module}: pip install 'hjb-toolkit[tune]'") from None


def python_value(name: str, value: Any) -> Any:
    """ConfigSpace hands back NumPy scalars; PPOConfig and JSON want Python ones."""
    kind = TABLE2[name][0]
    if kind == "categorical":
        return bool(value)
    if kind in ("ordinal", "int"):
        return int(value)
    return float(value)


def _make_dehb(cs, config: TuneConfig, state_dir: Path):
    """DEHB on ``cs`` between the config's fidelities, its state (and its own log file, silent) in
    ``state_dir``. Only DEHB's public interface is used: the constructor, ask, tell and save."""
    DEHB = require("dehb").DEHB
    logger = require("loguru").logger
    # dehb logs every ask/tell at INFO to stdout: our progress lines say what matters.
    logger.disable("dehb")
    # Each DEHB instance adds a file sink to loguru's global logger and never removes it; loguru
    # numbers sinks in order, so the one the constructor adds is the next id after a probe's.
    probe = logger.add(lambda _: None)
    logger.remove(probe)
    dehb = DEHB(cs=cs, f=None, min_fidelity=config.budget_min, max_fidelity=config.budget_max, eta=config.eta,
                n_workers=1, output_path=str(state_dir), seed=config.seed, save_freq="end")
    with contextlib.suppress(ValueError):  # no sink of that id: nothing was left open
        logger.remove(probe + 1)
    return dehb


class Search:
    """DEHB's ask/tell under a budget of ``fevals`` trials or ``brackets`` Hyperband brackets, through
    DEHB's public interface only (``ask``, ``tell``, ``save``; no private attribute).

    The budget is read from what ``ask`` returns: every job carries its ``bracket_id`` (brackets are
    numbered 0, 1, …, and DEHB opens bracket k only when the earlier ones have nothing left to hand
    out); the first job of bracket ``brackets`` is the end of a bracket budget. That job was asked
    but is never run or told: it is the last thing asked before :meth:`save`. With one trial at a time
    (a local executor) the trials are those of ``DEHB.run(fevals=..., brackets=...)``; with several
    at a time a batch stops at the first job beyond the budget.
    """

    def __init__(self, cs, config: TuneConfig, state_dir: Path):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.dehb = _make_dehb(cs, config, state_dir)
        kind, budget = config.budget_kind
        self.fevals = budget if kind == "fevals" else None
        self.brackets = budget if kind == "brackets" else None
        self.beyond: dict | None = None
        """The first job asked beyond the bracket budget (never run), once there is one."""

    def _ask(self) -> dict:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return self.dehb.ask()

    def ask(self, done: int, parallelism: int) -> list[dict]:
        """Up to ``parallelism`` jobs within the budget (``done`` trials finished so far); none when
        the budget is spent."""
        jobs: list[dict] = []
        while len(jobs) < parallelism and self.beyond is None:
            if self.fevals is not None and done + len(jobs) >= self.fevals:
                break
            job = self._ask()
            if self.brackets is not None and int(job["bracket_id"]) >= self.brackets:
                self.beyond = job
                break
            jobs.append(job)
        return jobs

    def tell(self, job: dict, result: dict) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.dehb.tell(job, {"fitness": float(result["fitness"]), "cost": float(result.get("seconds", 0.0))})

    def replay(self, rows: list[dict], names: tuple[str, ...]) -> None:
        """Bring a new search to where an interrupted one stood: ask and tell the recorded trials
        (``rows`` of trials.csv, in order) again. DEHB is seeded, so asking again gives the same jobs
        when the trials ran one at a time; a job that differs from its row (a run with several trials
        at a time) cannot be resumed: ValueError."""
        for row in rows:
            job = self._ask()
            same = (int(job["bracket_id"]) == int(row["bracket"])
                    and int(round(float(job["fidelity"]))) == int(row["fidelity"])
                    and all(python_value(n, job["config"][n]) == row[n] for n in names))
            if not same:
                raise ValueError(f"cannot resume this tuning run: DEHB asks again for another trial {row['trial']} "
                                 f"than the one recorded (trials that ran several at a time do not replay); "
                                 f"use another folder")
            self.tell(job, {"fitness": row["fitness"], "seconds": row.get("seconds") or 0.0})

    def save(self) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.dehb.save()


__all__ = ["python_value", "require", "Search", "search_space"]
