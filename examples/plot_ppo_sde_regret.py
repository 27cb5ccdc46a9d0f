"""
PPO on an SDE environment, scored by its exact regret
=====================================================

The ``sde:`` environments are controlled SDEs whose optimum is known: for ``sde:lq2d`` (a damped
oscillator with a quadratic cost, Δt = 0.05) the optimal value ``J*`` comes from policy iteration on
the env's own box (with its reflection and action clipping; within 0.08 % of the whole-space LQR).
``hjbtk train --exact-every K`` evaluates PPO's current policy π_k exactly after every K-th chunk
(a FEM solve of its fixed-policy HJB) and records

- J = E_{s0}[V^{π_k}(s0)] of the stochastic policy and ``J_mean`` of its mean action,
- the normalised regret ``(J* − J)/(J* − J_ref)``: 0 at the optimum, 1 for the zero action (J_ref).

A tiny budget here: one chunk of 10 PPO updates (10 240 env steps, one seed).
"""

# %%
# Train, with the exact evaluation switched on
# --------------------------------------------
import shutil
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd

from studies.cli.main import main as hjbtk

out = Path(tempfile.mkdtemp(prefix="hjbtk-ppo-")) / "lq2d"
status = hjbtk(["train", "--env", "sde:lq2d", "--critic", "td", "--total-timesteps", "10240",
                "--exact-every", "1", "--quiet", "--out", str(out)])
assert status == 0

# %%
# Read the exact columns
# ----------------------
# ``returns_seed0.csv`` has one row per evaluated chunk (``x`` = env steps).
curve = pd.read_csv(out / "returns_seed0.csv")
last = curve.iloc[-1]
columns = ["x", "J", "J_mean", "J_star", "J_ref", "regret", "regret_mean"]
print(curve[columns].to_string(index=False))

# %%
# The checks
# ----------
# ``J*`` is the optimum of this very problem, so no policy beats it: J_mean ≤ ``J*`` up to the FEM's
# discretisation (P1, 32 cells per axis: 1 % of ``|J*|`` is a generous bound on it). The regret is
# normalised so that the zero action scores 1; after 10 240 steps PPO's mean action must already
# do clearly better than doing nothing (measured 0.099 when this example was written; the bound
# 0.5 leaves room for other BLAS/XLA builds). The stochastic policy's regret stays large: most of
# it is the cost of its own exploration noise (docs/results/control).
tolerance = 0.01 * abs(last.J_star)
assert last.J_mean <= last.J_star + tolerance and last.J <= last.J_star + tolerance, last
assert -0.01 <= last.regret_mean < 0.5, last.regret_mean
# and the regret is the normalisation it says it is
assert abs((last.J_star - last.J_mean) / (last.J_star - last.J_ref) - last.regret_mean) < 1e-12

# %%
# The figure
# ----------
fig, ax = plt.subplots(figsize=(6, 3.5))
bars = {"zero action": 1.0, "PPO stochastic π": last.regret,
        "PPO mean action": last.regret_mean, "optimum": 0.0}
ax.bar(list(bars), list(bars.values()), color=["grey", "C0", "C1", "k"])
ax.set(ylabel="regret (J* − J)/(J* − J_ref)",
       title=f"sde:lq2d after {int(last.x)} env steps")
fig.tight_layout()
plt.show()

# %%
# The run's folder was temporary
shutil.rmtree(out.parent)
