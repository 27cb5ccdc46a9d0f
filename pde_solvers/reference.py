"""The exact V^π and ∇V^π a learned value is scored against: one frozen record, one constructor.

:func:`exact_reference` gives an :class:`ExactReference`:

- with a linear-quadratic closed form (``lq``, a :class:`hjb_toolkit.LinearQuadraticProblem`):
  V = sᵀPs + c and ∇V = (P + Pᵀ)s, valid on the INNER HALF of the box, where the reflecting walls
  do not matter (docs/DESIGN.md §3);
- otherwise the P2 FEM solution on the box (:func:`pde_solvers.solve_fem`) and its gradient by
  central differences (one-sided at the walls). With a step well below the cell width, the central
  difference of a piecewise quadratic is the derivative of the element the point lies in (exact up
  to round-off), averaged across an element face where the point lies on one.

The gradient is not the FEM basis gradient (``elem.gbasis(...)[0].grad`` in scikit-fem would give
it): on a face (the evaluation grid's points are mesh nodes when the grid and the mesh line up) the
basis gradient takes one element's derivative where the central difference averages both, and the
studies' numbers were measured with the central difference.

The record also says where the exact value is valid (``region``) and how training states are
weighted (:meth:`ExactReference.weights`: equally inside ``region``, 0 outside), so every study
weights the errors of :mod:`hjb_toolkit.errors` the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from hjb_toolkit import Box, LinearQuadraticProblem
from pde_solvers.fem import solve_fem
from pde_solvers.solution import ValueSolution, check_box_problem

#: ``method`` of a reference from the closed form and from the FEM solution.
LQ_METHOD = "lq closed form (inner half)"
FEM_METHOD = "fem P2 (box)"
#: Central-difference step of the FEM gradient, as a fraction of the smallest cell width.
ELEMENT_STEP = 0.05


@dataclass(frozen=True, eq=False)
class ExactReference:
    """The exact value of a problem, its gradient, and where they are valid.

    Fields:
      problem: the :class:`hjb_toolkit.FixedPolicyProblem` the reference is for.
      exact: V^π, points (m, n) → (m,) float64.
      exact_grad: ∇V^π, points (m, n) → (m, n) float64.
      points: the uniform evaluation grid of ``region`` ((m, n)), or None if none was asked for.
      region: the :class:`hjb_toolkit.Box` where ``exact`` is the truth.
      method: :data:`LQ_METHOD` or :data:`FEM_METHOD`.
      solution: the FEM :class:`pde_solvers.ValueSolution` (None for the closed form).
    """

    problem: object
    exact: Callable[[np.ndarray], np.ndarray]
    exact_grad: Callable[[np.ndarray], np.ndarray]
    points: np.ndarray | None
    region: Box
    method: str
    solution: ValueSolution | None = None

    def weights(self, states) -> np.ndarray:
        """Metric weights of ``states`` (m, n): 1 inside ``region``, 0 outside."""
        return np.asarray(self.region.contains(states), np.float64)


def central_difference_gradient(fn: Callable, steps, lower, upper) -> Callable:
    """∇fn by central differences of half-width ``steps`` (a number, or one per axis), one-sided
    where a central point would leave [lower, upper] (fn is only defined in the box)."""
    lo = np.asarray(lower, np.float64)
    hi = np.asarray(upper, np.float64)
    h = np.broadcast_to(np.asarray(steps, np.float64), lo.shape)
    if not np.all(np.isfinite(h) & (h > 0)):
        raise ValueError(f"steps must be finite and > 0, got {steps!r}")

    def gradient(points) -> np.ndarray:
        p = np.asarray(points, np.float64)
        if p.ndim != 2 or p.shape[1] != lo.size:
            raise ValueError(f"points must have shape (m, {lo.size}), got {p.shape}")
        out = np.empty_like(p)
        for d in range(p.shape[1]):
            plus, minus = p.copy(), p.copy()
            plus[:, d] = np.minimum(p[:, d] + h[d], hi[d])
            minus[:, d] = np.maximum(p[:, d] - h[d], lo[d])
            out[:, d] = (fn(plus) - fn(minus)) / (plus[:, d] - minus[:, d])
        return out

    return gradient


def node_grid(box, cells: int) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """The tensor grid of a P1 mesh with ``cells`` per axis on ``box``: its axes and its nodes (N, n)."""
    axes = tuple(np.linspace(lo, hi, cells + 1) for lo, hi in zip(box.lower, box.upper))
    mesh = np.meshgrid(*axes, indexing="ij")
    return axes, np.stack([m.ravel() for m in mesh], axis=-1)


def nodal_gradient(values: np.ndarray, axes: tuple[np.ndarray, ...]) -> np.ndarray:
    """∇V (N, n) from nodal values V (shape ``*nodes``) on the grid ``axes``, by second-order
    differences (one-sided at the walls): the gradient where V is known only at mesh nodes (the
    control study's V^{π_k}); :func:`central_difference_gradient` is the one for a V evaluable anywhere."""
    grads = np.gradient(values, *axes, edge_order=2)
    grads = grads if isinstance(grads, (list, tuple)) else [grads]
    return np.stack([g.ravel() for g in grads], axis=-1)


def _lq_reference(problem, lq: LinearQuadraticProblem, grid_points: int | None) -> ExactReference:
    sym = lq.P + lq.P.T
    inner = problem.domain.shrink(0.5)
    points = None if grid_points is None else inner.grid(grid_points)
    return ExactReference(problem, lq.value, lambda x: np.asarray(x, np.float64) @ sym.T, points, inner, LQ_METHOD)


def exact_reference(problem, cells: int | None = None, grid_points: int | None = None, *,
                    lq: LinearQuadraticProblem | None = None, gradient_step=None,
                    solve_problem=None) -> ExactReference:
    """The exact value of ``problem`` (a FixedPolicyProblem on a Box).

    Args:
      problem: the problem; its ``domain`` is the box.
      cells: FEM cells per axis (an int; needed without ``lq``).
      grid_points: points per axis of the evaluation grid (None: no grid).
      lq: the closed form of the same dynamics on the whole space; given, the reference is the
        closed form on the inner half of the box and nothing is solved.
      gradient_step: half-width of the central differences of the FEM gradient, a number or one
        per axis; None: :data:`ELEMENT_STEP` × the smallest cell width.
      solve_problem: the problem to solve (default ``problem``), e.g. the same problem with
        another noise level; ``problem`` is what the record names.
    """
    box = check_box_problem(problem)
    if lq is not None:
        return _lq_reference(problem, lq, grid_points)
    if isinstance(cells, bool) or not isinstance(cells, (int, np.integer)) or cells < 1:
        raise ValueError(f"cells must be an integer >= 1 (FEM cells per axis), got {cells!r}")
    sol = solve_fem(problem if solve_problem is None else solve_problem, cells, order=2)
    # well inside a P2 element (width/cells): the derivative of the element the point lies in
    step = ELEMENT_STEP * float(np.min(np.asarray(box.widths))) / cells if gradient_step is None else gradient_step
    grad = central_difference_gradient(sol, step, box.lower, box.upper)
    points = None if grid_points is None else box.grid(grid_points)
    return ExactReference(problem, sol, grad, points, box, FEM_METHOD, sol)


__all__ = ["ELEMENT_STEP", "ExactReference", "FEM_METHOD", "LQ_METHOD", "central_difference_gradient",
           "exact_reference", "nodal_gradient", "node_grid"]
