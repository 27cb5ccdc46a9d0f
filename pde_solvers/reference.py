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

In any dimension (the families of :mod:`hjb_toolkit.highdim`, on the whole space, ``region`` a
:class:`hjb_toolkit.RealSpace`, every state weighted 1):

- ``lq:d=…``: :func:`exact_reference` with ``lq`` on a RealSpace problem is the closed form
  everywhere (:data:`LQ_SPACE_METHOD`);
- ``sepwell:d=…``: :func:`separable_reference` solves each distinct 1-D factor once by P2 FEM on
  [−L, L] and sums, V(s) = Σᵢ V_{f(i)}((Qᵀs)ᵢ), ∇V(s) = Q[V'_{f(i)}(yᵢ)]; :func:`wall_effect`
  measures what the walls of the 1-D solves change (solve on [−2L, 2L] at the same mesh size);
- :func:`family_reference` builds either from a problem name.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from hjb_toolkit import Box, LinearQuadraticProblem, RealSpace
from hjb_toolkit import problems as _problems
from hjb_toolkit.highdim import FACTORS, SeparableProblem
from pde_solvers.fem import solve_fem
from pde_solvers.solution import ValueSolution, check_box_problem

#: ``method`` of a reference from the closed form and from the FEM solution.
LQ_METHOD = "lq closed form (inner half)"
FEM_METHOD = "fem P2 (box)"
LQ_SPACE_METHOD = "lq closed form (whole space)"
SEPARABLE_METHOD = "separable: 1-D fem P2 per factor, rotated"
#: Mesh size of the 1-D factor solves of :func:`separable_reference` (P2; measured against h/2 on
#: [−2.5, 2.5]: max |ΔV| = 4e-8 (well) and 2e-8 (statediff), ≈ 1e-8 of max |V|).
SEPARABLE_MESH = 0.01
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
      region: the :class:`hjb_toolkit.Box` where ``exact`` is the truth, or a
        :class:`hjb_toolkit.RealSpace` (the families in any d: true everywhere it is defined).
      method: :data:`LQ_METHOD`, :data:`FEM_METHOD`, :data:`LQ_SPACE_METHOD` or :data:`SEPARABLE_METHOD`.
      solution: the FEM :class:`pde_solvers.ValueSolution` (None for the closed form; for a
        separable reference, a dict factor name → its 1-D solution).
    """

    problem: object
    exact: Callable[[np.ndarray], np.ndarray]
    exact_grad: Callable[[np.ndarray], np.ndarray]
    points: np.ndarray | None
    region: Box
    method: str
    solution: ValueSolution | None = None

    def weights(self, states) -> np.ndarray:
        """Metric weights of ``states`` (m, n): 1 inside ``region``, 0 outside (1 everywhere on a
        RealSpace region)."""
        if isinstance(self.region, RealSpace):
            return np.ones(np.asarray(states).shape[0])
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
    if isinstance(problem.domain, RealSpace):
        if grid_points is not None:
            raise ValueError("grid_points needs a box; on the whole space draw states from the policy's law "
                             "(problems.spec(name).sample_states)")
        return ExactReference(problem, lq.value, lambda x: np.asarray(x, np.float64) @ sym.T, None,
                              problem.domain, LQ_SPACE_METHOD)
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
        closed form on the inner half of the box and nothing is solved (everywhere, for a problem
        on a RealSpace: ``lq:d=…``).
      gradient_step: half-width of the central differences of the FEM gradient, a number or one
        per axis; None: :data:`ELEMENT_STEP` × the smallest cell width.
      solve_problem: the problem to solve (default ``problem``), e.g. the same problem with
        another noise level; ``problem`` is what the record names.
    """
    if lq is not None and isinstance(getattr(problem, "domain", None), RealSpace):
        return _lq_reference(problem, lq, grid_points)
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


def _factor_solution(sep: SeparableProblem, factor: str, half_width: float, mesh: float):
    problem = sep.factor_problem(factor, half_width)
    cells = int(round(2.0 * half_width / mesh))
    return solve_fem(problem, cells, order=2), cells


def separable_reference(sep: SeparableProblem, problem=None, *, mesh: float = SEPARABLE_MESH) -> ExactReference:
    """The exact V^π and ∇V^π of a rotated separable problem (``sepwell:d=…``) in any d.

    Each distinct factor is solved once by P2 FEM on [−L, L] (L = ``sep.half_width``) with cells of
    width ``mesh``; V(s) = Σᵢ V_{f(i)}((Qᵀs)ᵢ) and ∇V(s) = Q[V'_{f(i)}(yᵢ)]ᵢ, the 1-D derivative by
    central differences inside an element (:data:`ELEMENT_STEP` of a cell). A state with a rotated
    coordinate outside [−L, L] is a ValueError (no V was solved there). The walls' effect is
    measured by :func:`wall_effect`.

    Args:
      sep: the :class:`hjb_toolkit.highdim.SeparableProblem` (``problems.spec(name).separable``).
      problem: the FixedPolicyProblem the record names (default ``sep.to_fixed_policy()``).
      mesh: the 1-D cell width.
    """
    if not isinstance(sep, SeparableProblem):
        raise TypeError(f"sep must be a hjb_toolkit.highdim.SeparableProblem, got {type(sep).__name__}")
    if not (np.isfinite(mesh) and 0 < mesh < sep.half_width):
        raise ValueError(f"mesh must be in (0, {sep.half_width:g}) (the 1-D cell width), got {mesh!r}")
    values, derivatives, solutions = {}, {}, {}
    lo, hi = -sep.half_width, sep.half_width
    for f in sep.distinct_factors:
        sol, _ = _factor_solution(sep, f, sep.half_width, mesh)
        solutions[f] = sol
        grad = central_difference_gradient(sol, ELEMENT_STEP * mesh, [lo], [hi])
        values[f] = lambda y, sol=sol: sol(np.asarray(y, np.float64).reshape(-1, 1))
        derivatives[f] = lambda y, grad=grad: grad(np.asarray(y, np.float64).reshape(-1, 1))[:, 0]
    problem = sep.to_fixed_policy() if problem is None else problem
    return ExactReference(problem, lambda x: sep.combine(x, values), lambda x: sep.combine_grad(x, derivatives),
                          None, RealSpace(sep.dim), SEPARABLE_METHOD, solutions)


def wall_effect(sep: SeparableProblem, *, mesh: float = SEPARABLE_MESH, mass: float = 1e-6,
                points: int = 2001) -> dict[str, dict[str, float]]:
    """What the reflecting walls of the 1-D solves change, per factor: V_f solved on [−L, L] and on
    [−2L, 2L] at the same mesh size (the nodes of the first are nodes of the second), compared on
    the region where the policy's states live, the central interval of the factor's stationary
    law holding all but ``mass`` of it.

    Returns {factor: {"region_lo", "region_hi", "max_abs", "rel" (max |ΔV| / max |V| on the
    region), "max_abs_full" (on the whole of [−L, L])}}."""
    out = {}
    half = sep.half_width
    for f in sep.distinct_factors:
        narrow, _ = _factor_solution(sep, f, half, mesh)
        wide, _ = _factor_solution(sep, f, 2.0 * half, mesh)
        grid = np.linspace(-half, half, 20001)
        p = FACTORS[f].stationary_density(grid)
        cdf = np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(grid))])
        cdf /= cdf[-1]
        lo_r, hi_r = np.interp([0.5 * mass, 1.0 - 0.5 * mass], cdf, grid)
        region = np.linspace(lo_r, hi_r, points)[:, None]
        full = np.linspace(-half, half, points)[:, None]
        diff = np.abs(narrow(region) - wide(region))
        out[f] = dict(region_lo=float(lo_r), region_hi=float(hi_r), max_abs=float(diff.max()),
                      rel=float(diff.max() / np.abs(wide(region)).max()),
                      max_abs_full=float(np.abs(narrow(full) - wide(full)).max()))
    return out


def family_reference(name: str, discount_rate: float | None = None, **kwargs) -> ExactReference:
    """The exact reference of a family member by name (``lq:d=…`` or ``sepwell:d=…``), in any d.

    ``discount_rate`` overrides γ (the problem's default otherwise); ``kwargs`` go to
    :func:`separable_reference` (``mesh``)."""
    sp = _problems.spec(name)
    overrides = {} if discount_rate is None else {"discount_rate": discount_rate}
    if sp.separable is not None:
        sep = sp.separable
        if discount_rate is not None and discount_rate != sep.discount_rate:
            from hjb_toolkit.highdim import sepwell

            sep = sepwell(sep.dim, sep.seed, discount_rate)
        return separable_reference(sep, sp.make(**overrides), **kwargs)
    if sp.lq is not None and isinstance(sp.domain, RealSpace):
        return exact_reference(sp.make(**overrides), lq=sp.make_lq(**overrides))
    raise ValueError(f"problem {name!r} is not a family member with an exact value in any d (lq:d=…, sepwell:d=…)")


__all__ = ["ELEMENT_STEP", "ExactReference", "FEM_METHOD", "LQ_METHOD", "LQ_SPACE_METHOD", "SEPARABLE_MESH",
           "SEPARABLE_METHOD", "central_difference_gradient", "exact_reference", "family_reference",
           "nodal_gradient", "node_grid", "separable_reference", "wall_effect"]
