"""
Your own SDE: from a factory to FEM, model-free critics and a model-based learner
=================================================================================

A 2-D problem on the box [−1, 1]² whose value function we choose first, so that every method can
be scored against the exact answer:

.. code-block:: text

    V(x, y) = cos(πx)·(1 + ½cos(πy)),          ∂V/∂n = 0 on every wall,

with a rotating drift μ̄(s) = Ms and a state-dependent diagonal diffusion D = diag(0.3 + 0.1x², 0.2)
(so div D ≠ 0). The reward rate that makes V the value of the fixed policy is
ρ̄ = γV − μ̄·∇V − ½ D:∇²V, i.e. (γ − L)V = ρ̄ with n·(D∇V) = 0. This is the problem of
``examples/your_own_sde.py`` and the guide "Your own SDE", which takes it through the command line.
"""

# %%
# 1. The factory
# --------------
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from hjb_toolkit import Box, FixedPolicyProblem, simulate
from hjb_toolkit.identify import fit_drift_diffusion
from pde_solvers import solve_fem
from rl import fit_value, least_squares
from rl.expected import polynomial_features


def exact_value(s):
    return jnp.cos(jnp.pi * s[0]) * (1.0 + 0.5 * jnp.cos(jnp.pi * s[1]))


def make(discount_rate: float = 1.0) -> FixedPolicyProblem:
    rotation = jnp.asarray([[-0.5, 0.4], [-0.4, -0.5]])

    def drift(s):
        return rotation @ s

    def diffusion(s):
        return jnp.diag(jnp.asarray([0.3, 0.2]) + jnp.stack([0.1 * s[0] ** 2, 0.0 * s[1]]))

    def reward_rate(s):  # ρ̄ = γV − μ̄·∇V − ½D:∇²V makes V the value
        g, h = jax.grad(exact_value)(s), jax.hessian(exact_value)(s)
        gamma_v = discount_rate * exact_value(s)
        return gamma_v - drift(s) @ g - 0.5 * jnp.sum(diffusion(s) * h)

    box = Box([-1.0, -1.0], [1.0, 1.0])
    return FixedPolicyProblem(box, drift, diffusion, reward_rate, discount_rate, name="your-own-sde")


# Ground truth in float64: the constants of the factory become float64 too.
with jax.enable_x64(True):
    problem = make()
    grid = problem.domain.grid(41)
    exact = np.asarray(jax.vmap(exact_value)(jnp.asarray(grid)))


def relative_error(values) -> float:
    """Relative L² error on the 41 × 41 grid against the chosen V."""
    return float(np.linalg.norm(np.asarray(values) - exact) / np.linalg.norm(exact))


# %%
# 2. Finite elements: the ground truth the toolkit computes
# ---------------------------------------------------------
# P2 elements on 24 × 24 cells; the error is O(h³) (2.1·10⁻⁴ in the maximum norm, as the guide
# states).
with jax.enable_x64(True):
    fem = solve_fem(problem, 24, order=2)
fem_max_error = float(np.max(np.abs(np.asarray(fem(grid)) - exact)))
print(f"P2 FEM, 24x24 cells: max |V_h - V| = {fem_max_error:.2e}")
assert fem_max_error < 5e-4  # measured 2.1e-4; P2 at h = 1/12 of a cos(πx) solution

# %%
# 3. Model-free critics from simulated transitions
# ------------------------------------------------
# Two critics: TD with an MLP (``rl.fit_value``: it simulates its own 10⁵ transitions at
# Δt = 0.01, 1000 Euler–Maruyama paths of 100 steps reflected at the walls, and trains for a small
# budget of 1500 Adam updates), and LSTD with polynomial features of degree 6 on 5·10⁵ transitions
# (5000 paths of 100 steps), the data the model-based learner uses below.
dt = 0.01
td = fit_value(problem, "td", dt, n_paths=1000, n_steps=100, n_updates=1500, seed=0)
with jax.enable_x64(True):
    data = simulate(problem, dt, 5000, 100, seed=0, dtype=jnp.float64)
    lstd = least_squares.solve("lstd", data, polynomial_features(problem.domain, 6),
                               discount_rate=problem.discount_rate)
errors = {"TD (MLP)": relative_error(td.value(grid)),
          "LSTD (degree 6)": relative_error(lstd.value(grid))}

# %%
# 4. The model-based learner on the same transitions
# --------------------------------------------------
# Fit μ̂ and D̂ as quadratic polynomials (the class contains the truth), then solve the fitted
# HJB with the known reward rate by the same FEM. The rows whose step met a wall are kept with the
# sample-efficiency study's treatment, ``walls="bridge"`` (each counted observed and mirrored back,
# weighted by the Gaussian probability that the step crossed: hjb_toolkit.identify). Measured on
# these data (model-based error): bridge 0.023, drop 0.047, the library's default unmirror 0.053,
# split 0.19; LSTD 0.053.
with jax.enable_x64(True):
    model = fit_drift_diffusion(data, degree=2, use_actions=False, domain=problem.domain, walls="bridge")
    gamma = problem.discount_rate
    fitted = model.fixed_policy_problem(problem.reward_rate, gamma, problem.domain)
    learned = solve_fem(fitted, 24, order=2)
errors["model-based"] = relative_error(learned(grid))
for name, e in errors.items():
    print(f"{name:>16}: relative L² error {e:.3f}")

# %%
# The checks. Measured when this example was written (deterministic given the seeds): TD 0.171
# (an MLP after only 1500 updates), LSTD 0.053, model-based 0.047 with near-wall rows dropped (its
# drift fit is 6 % off in L² at this N) and 0.023 with walls="bridge". The bounds are 1.5 times those, and
# the model-based learner, whose class holds the truth, must beat both model-free critics here.
assert errors["TD (MLP)"] < 0.26 and errors["LSTD (degree 6)"] < 0.08, errors
best_model_free = min(errors["TD (MLP)"], errors["LSTD (degree 6)"])
assert errors["model-based"] < min(best_model_free, 0.07), errors

# %%
# The figure: V along y = 0
# -------------------------
line = np.stack([np.linspace(-1, 1, 201), np.zeros(201)], axis=1)
fig, ax = plt.subplots(figsize=(6, 4))
v_line = np.asarray(jax.vmap(exact_value)(jnp.asarray(line)))
ax.plot(line[:, 0], v_line, "k", lw=3, alpha=0.4, label="exact V")
ax.plot(line[:, 0], np.asarray(fem(line)), "--", label="P2 FEM")
ax.plot(line[:, 0], td.value(line), label=f"TD (MLP): {errors['TD (MLP)']:.3f}")
ax.plot(line[:, 0], lstd.value(line), label=f"LSTD: {errors['LSTD (degree 6)']:.3f}")
ax.plot(line[:, 0], np.asarray(learned(line)), label=f"model-based: {errors['model-based']:.3f}")
ax.set(xlabel="x (y = 0)", ylabel="V", title="your own SDE: each method against the chosen V")
ax.legend(fontsize=8)
fig.tight_layout()
plt.show()
