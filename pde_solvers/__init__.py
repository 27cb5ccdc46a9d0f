"""pde_solvers — ground truth V^π by discretising the fixed-policy HJB ``(γ − L)V = ρ̄`` on a box.

- :func:`solve_fem`: scikit-fem, P1/P2 (Q1/Q2 on rectangles and hexahedra), natural Neumann walls.
- :func:`solve_fd`: second-order central finite differences with ghost-point walls (a cross-check).
- :func:`convergence_rates` (:mod:`pde_solvers.rates`): the paper's rate c/γ against the discretised
  operator's numerical and spectral abscissae (eigensolvers: :mod:`pde_solvers.spectrum`) and the
  measured decay of ∂V/∂t = TV − V; :func:`max_stable_step` (:mod:`pde_solvers.step_bound`) for the
  discrete iteration V_{k+1} = V_k + η(TV_k − V_k).
- :func:`assemble_fem`: the FEM matrices ``K``, ``M``, ``F`` (:class:`FEMSystem`) for the dynamics
  ``M dV/dt = −(1/γ)(K V − F)``.

- :func:`exact_reference` (:mod:`pde_solvers.reference`): the exact V^π and ∇V^π a learned value is
  scored against (:class:`ExactReference`: the LQ closed form or the P2 FEM solution, where it is
  valid, and the metric weights).

- :func:`solve_features`, :func:`solve_network` (:mod:`pde_solvers.meshfree`): mesh-free solves in
  any dimension on states from a distribution: least squares with monomial features, and residual
  minimisation with an MLP (exact or Hutchinson trace), for a true or a fitted problem.

- :func:`policy_iteration`: the optimal value V* and feedback a*(s) of a controlled SDE, by
  Howard's algorithm with FEM policy evaluations (:mod:`pde_solvers.optimal`).

Both solvers return a :class:`ValueSolution`, callable on points (m, n) → (m,).
"""

from pde_solvers.fd import solve_fd
from pde_solvers.fem import FEMSystem, assemble_fem, solve_fem
from pde_solvers.solution import ValueSolution

__all__ = ["ValueSolution", "solve_fem", "solve_fd", "assemble_fem", "FEMSystem"]
from pde_solvers.rates import ConvergenceRates, convergence_rates
from pde_solvers.step_bound import demonstrate_step_bound, max_stable_step, step_bound_scaling

__all__ += ["ConvergenceRates", "convergence_rates", "demonstrate_step_bound", "max_stable_step",
            "step_bound_scaling"]
from pde_solvers.optimal import PolicyIterationResult, policy_iteration

__all__ += ["PolicyIterationResult", "policy_iteration"]
from pde_solvers.reference import ExactReference, exact_reference

__all__ += ["ExactReference", "exact_reference"]
from pde_solvers.meshfree import FeatureSolution, NetworkSolution, hjb_residual, solve_features, solve_network

__all__ += ["FeatureSolution", "NetworkSolution", "hjb_residual", "solve_features", "solve_network"]
