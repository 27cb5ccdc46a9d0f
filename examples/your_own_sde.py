"""Your own SDE, from definition to ``hjbtk evaluate`` and a study (docs/your-own-sde.md).

A 2-D problem on the box [−1, 1]² with a *known* value function, so that every number below can
be checked. We pick the answer first,

    V(x, y) = cos(πx)·(1 + ½cos(πy)),          ∂V/∂n = 0 on every wall,

a drift μ̄ and a state-dependent diagonal diffusion D (so div D ≠ 0), and define the reward rate
that makes V the value of the fixed policy:

    ρ̄ = γV − μ̄·∇V − ½ D:∇²V        ⟹        (γ − L)V = ρ̄,  n·(D∇V) = 0.

(The Neumann condition holds because D is diagonal and ∂V/∂n = 0 at the walls.) ``jax.grad`` and
``jax.hessian`` give ∇V and ∇²V, so ρ̄ is exact.

Run it as ``python examples/your_own_sde.py [OUT]``: it solves the problem through the API and
compares with V, then runs ``hjbtk solve``, ``rates``, ``evaluate`` and ``study value-error`` on
``examples/your_own_sde.py:make`` with small budgets, writing into OUT (default ./your_own_sde).
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit import Box, FixedPolicyProblem

GAMMA = 1.0
"""The default discount rate γ."""


def exact_value(s):
    """V(s) = cos(πx)·(1 + ½cos(πy)) for s = (x, y) (n,) → ()."""
    return jnp.cos(jnp.pi * s[0]) * (1.0 + 0.5 * jnp.cos(jnp.pi * s[1]))


def make(discount_rate: float = GAMMA) -> FixedPolicyProblem:
    """2-D rotating drift, D = diag(0.3 + 0.1x², 0.2), V = cos(πx)(1 + ½cos πy) known exactly."""
    # Built with jnp inside the factory: hjb_toolkit runs factories under jax.enable_x64(True),
    # so these constants are float64 (0.3 exactly, not 0.30000001192).
    rotation = jnp.asarray([[-0.5, 0.4], [-0.4, -0.5]])
    d_const = jnp.asarray([0.3, 0.2])

    def drift(s):
        return rotation @ s

    def diffusion(s):
        return jnp.diag(d_const + jnp.stack([0.1 * s[0] ** 2, 0.0 * s[1]]))

    def reward_rate(s):
        grad = jax.grad(exact_value)(s)
        hess = jax.hessian(exact_value)(s)
        return discount_rate * exact_value(s) - drift(s) @ grad - 0.5 * jnp.sum(diffusion(s) * hess)

    return FixedPolicyProblem(Box([-1.0, -1.0], [1.0, 1.0]), drift, diffusion, reward_rate, discount_rate,
                              name="your-own-sde", description="2-D rotating drift with a known value")


def exact(points) -> np.ndarray:
    """V on points (m, 2), float64."""
    with jax.enable_x64(True):
        return np.asarray(jax.vmap(exact_value)(jnp.asarray(points, jnp.float64)))


def main(out: str = "your_own_sde") -> dict:
    """Check the problem through the API, then run the command line on it; returns the numbers."""
    from hjb_toolkit import problems, theory
    from pde_solvers import solve_fem
    from studies.cli.main import main as hjbtk

    out = Path(out)
    ref = f"{Path(__file__).resolve()}:make"
    spec = problems.spec(ref)  # the same resolution every command uses
    problem = spec.make()
    alpha = theory.coercivity(problem, refine=False).alpha
    solution = solve_fem(problem, 24, order=2)
    grid = problem.domain.grid(41)
    error = float(np.max(np.abs(np.asarray(solution(grid)) - exact(grid))))
    print(f"P2 FEM, 24x24 cells: max |V_h - V| = {error:.3g} on a 41x41 grid; alpha = {alpha!r}")

    commands = {
        "solve": ["solve", ref, "--order", "2", "--cells", "24", "--out", str(out / "solve")],
        "rates": ["rates", ref, "--cells", "12", "--worst-cells", "6", "--out", str(out / "rates")],
        "evaluate": ["evaluate", ref, "--loss", "dtd", "--dt", "0.01", "--updates", "300", "--paths", "64",
                     "--out", str(out / "evaluate")],
        "value-error": ["study", "value-error", "--quick", "--problems", ref, "--losses", "td", "--seeds", "1",
                        "--updates", "100", "--no-prediction", "--dts", "0.03", "--out", str(out / "value-error")],
    }
    status = {name: hjbtk(argv) for name, argv in commands.items()}
    print("exit status:", status)
    return {"fem_max_error": error, "alpha": alpha, "status": status}


if __name__ == "__main__":
    result = main(*sys.argv[1:2])
    sys.exit(0 if all(rc == 0 for rc in result["status"].values()) else 1)
