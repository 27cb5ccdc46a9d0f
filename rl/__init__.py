"""rl — model-free: critic losses (TD, naive-dTD, dTD, β-mixtures), policy evaluation on SDE
samples (:func:`fit_value`), and PPO with a pluggable critic on Brax (``rl.ppo``, ``rl.train_loop``).

Brax is imported only by ``rl.envs`` / ``rl.ppo``, so ``import rl`` stays light.
"""

from rl import losses
from rl.evaluation import FitConfig, FitResult, fit_value

__all__ = ["losses", "fit_value", "FitConfig", "FitResult"]
