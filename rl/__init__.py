"""rl — model-free: critic losses (TD, naive-dTD, dTD, β-mixtures), policy evaluation on SDE
samples (:func:`fit_value`), and PPO with a pluggable critic on Brax (``rl.ppo``, ``rl.train_loop``).

Brax is imported only by ``rl.envs`` / ``rl.ppo``, so ``import rl`` stays light.
"""

from rl import losses
from rl.evaluation import FitConfig, FitResult, fit_value

__all__ = ["losses", "fit_value", "FitConfig", "FitResult",
           # below: imported on first use (``rl.ppo`` and ``rl.envs`` import Brax)
           "expected", "least_squares", "sde_env", "envs", "ppo", "presets", "train_loop", "eval_episodes",
           "critic_accuracy", "PPOConfig", "run_training"]
"""What users may rely on (docs/api/rl): the names above, and each listed module's own ``__all__``."""

_LAZY_MODULES = ("expected", "least_squares", "sde_env", "envs", "ppo", "presets", "train_loop", "eval_episodes",
                 "critic_accuracy")
_LAZY_NAMES = {"PPOConfig": "ppo", "run_training": "train_loop"}


def __getattr__(name: str):
    """The public submodules and names that ``import rl`` does not import (PEP 562): on first use."""
    import importlib

    if name in _LAZY_MODULES:
        return importlib.import_module(f"rl.{name}")
    if name in _LAZY_NAMES:
        return getattr(importlib.import_module(f"rl.{_LAZY_NAMES[name]}"), name)
    raise AttributeError(f"module 'rl' has no attribute {name!r}")
