"""
Model-free against model-based, on the same transitions
=======================================================

One set of simulated transitions of the double well ``ds = (s − s³ + a)dt + 0.7dB`` under a fixed
Gaussian policy, two ways to get V^π from it:

- **model-free**: least squares with polynomial features, LSTD (TD's fixed point) and PhiBE-2
  :cite:p:`zhu2024phibe`, straight from (s, r, s′);
- **model-based**: fit the drift μ̂ and the diffusion D̂ by least squares
  (``hjb_toolkit.identify``), then solve the fitted HJB ``(γ − L̂)V = ρ̄`` by finite elements.

Both are scored against the exact V^π: a fine P2 FEM solve of the true problem.
"""

# %%
# The whole comparison, in about twenty lines of the API
# ------------------------------------------------------
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from hjb_toolkit import problems, simulate
from hjb_toolkit.identify import fit_drift_diffusion
from pde_solvers import solve_fem
from rl import least_squares
from rl.expected import polynomial_features

problem = problems.get("doublewell1d")  # on the box [−2, 2]
with jax.enable_x64(True):  # ground truth and fits in float64
    # 2000 paths of 50 steps: 10⁵ transitions at Δt = 0.01
    data = simulate(problem, 0.01, 2000, 50, seed=0, dtype=jnp.float64)
    truth = solve_fem(problem, 400, order=2)  # the exact V^π (P2, 400 cells)

    features = polynomial_features(problem.domain, 6)
    gamma = problem.discount_rate
    lstd = least_squares.solve("lstd", data, features, discount_rate=gamma)
    phibe2 = least_squares.solve("phibe2", data, features, discount_rate=gamma)

    model = fit_drift_diffusion(data, degree=3, use_actions=False, domain=problem.domain)
    fitted = model.fixed_policy_problem(problem.reward_rate, gamma, problem.domain)
    model_based = solve_fem(fitted, 200, order=2)

grid = problem.domain.grid(401)
exact = np.asarray(truth(grid))
estimates = {"LSTD": lstd.value(grid), "PhiBE-2": phibe2.value(grid),
             "model-based (FEM)": np.asarray(model_based(grid))}
errors = {name: float(np.linalg.norm(v - exact) / np.linalg.norm(exact))
          for name, v in estimates.items()}
for name, e in errors.items():
    print(f"{name:>18}: relative L² error {e:.4f}")

# %%
# What to expect, and the check
# -----------------------------
# The model class (polynomials of degree 3) contains the true drift and diffusion, so the
# model-based value is close to exact; the feature methods carry the O(Δt) bias of their
# discretised equations and the error of a degree-6 polynomial. The committed study
# (``docs/results/sample-efficiency``, 5 seeds, 10-substep data) finds the same ordering on this
# problem at Δt = 0.01: model 0.0035 against 0.019 for the best least squares at N = 10⁶.
# Bounds: about twice the errors measured for this seed when this example was written (model
# 0.0061, LSTD 0.0121, PhiBE-2 0.0194: deterministic given the seed, so the factor 2 only absorbs
# other BLAS/XLA builds), and the model-based error below both feature methods.
assert errors["model-based (FEM)"] < 0.0125, errors
assert errors["LSTD"] < 0.025 and errors["PhiBE-2"] < 0.04, errors
assert errors["model-based (FEM)"] < min(errors["LSTD"], errors["PhiBE-2"]), errors

# %%
# The values
# ----------
fig, ax = plt.subplots(figsize=(6, 4))
s = grid[:, 0]
ax.plot(s, exact, "k", lw=3, alpha=0.4, label="exact V^π (FEM)")
for name, v in estimates.items():
    ax.plot(s, v, label=f"{name}: {errors[name]:.3f}")
ax.set(xlabel="s", ylabel="V(s)", title="doublewell1d, 10⁵ transitions at Δt = 0.01")
ax.legend(fontsize=8)
fig.tight_layout()
plt.show()
