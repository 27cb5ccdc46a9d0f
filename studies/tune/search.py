"""DEHB over Table 2 (tune study): the ConfigSpace search space and DEHB's ask/tell under a budget."""

from __future__ import annotations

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
    DEHB = require("dehb").DEHB
    logger = require("loguru").logger

    # dehb logs every ask/tell at INFO to stdout and adds a log file per instance; our progress
    # lines say what matters.
    logger.disable("dehb")

    class QuietDEHB(DEHB):
        def _setup_logger(self, kwargs):
            self.output_path = Path(kwargs["output_path"])
            self.output_path.mkdir(parents=True, exist_ok=True)
            self.logger = logger
            self.log_filename = None

    return QuietDEHB(cs=cs, f=None, min_fidelity=config.budget_min, max_fidelity=config.budget_max,
                     eta=config.eta, n_workers=1, output_path=str(state_dir), seed=config.seed,
                     save_freq="end")


DEHB_PRIVATE = ("_is_run_budget_exhausted", "_get_next_bracket")
"""The private DEHB methods :class:`Search` calls (tests/studies/test_tune.py checks they exist)."""


class Search:
    """DEHB's ask/tell under the run budget of ``DEHB.run`` (``fevals`` or ``brackets``).

    DEHB's public interface is ``ask``/``tell`` and ``run(fevals=..., brackets=...)``; ``run``
    evaluates with DEHB's own workers (its objective ``f``, Dask), not a `studies.runtime.executor` backend,
    and nothing public says whether the budget is spent or to which bracket the next job would belong.
    So this class, and only it, calls the two private methods ``run`` uses (:data:`DEHB_PRIVATE`),
    exactly as ``run`` does. dehb is pinned (``dehb==0.1.1`` in pyproject.toml's ``tune`` extra and
    requirements/lock-all.txt); tests/studies/test_tune.py fails loudly if those methods go.
    """

    def __init__(self, cs, config: TuneConfig, state_dir: Path):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.dehb = _make_dehb(cs, config, state_dir)
        kind, budget = config.budget_kind
        self.fevals = budget if kind == "fevals" else None
        self.brackets = budget if kind == "brackets" else None

    def exhausted(self) -> bool:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return self.dehb._is_run_budget_exhausted(self.fevals, self.brackets, None)

    def ask(self, done: int, parallelism: int) -> list[dict]:
        """Up to ``parallelism`` jobs within the budget (``done`` trials finished so far)."""
        jobs = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            while len(jobs) < parallelism:
                if self.fevals is not None and done + len(jobs) >= self.fevals:
                    break
                if self.brackets is not None and self.dehb._get_next_bracket(only_id=True) >= self.brackets:
                    break
                jobs.append(self.dehb.ask())
        return jobs

    def tell(self, job: dict, result: dict) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.dehb.tell(job, {"fitness": float(result["fitness"]), "cost": float(result.get("seconds", 0.0))})

    def save(self) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.dehb.save()


__all__ = ["DEHB_PRIVATE", "python_value", "require", "Search", "search_space"]
