"""The exact value of a problem and the value errors every value study reports (value-error,
sample-efficiency, ``hjbtk evaluate``): one reference, one set of metric columns."""

from __future__ import annotations

import math

from hjb_toolkit import LinearQuadraticProblem
from hjb_toolkit.errors import METRICS, errors_on
from pde_solvers.reference import ExactReference, exact_reference


#: Metric columns of every row: each error of hjb_toolkit.errors, on the grid and training-weighted.
WEIGHTINGS = ("grid", "train")
COLUMNS = tuple(f"{m}_{w}" for w in WEIGHTINGS for m in METRICS)


#: The exact value, its gradient and where they are valid (pde_solvers.reference); the name is
#: kept for the studies that import it from here.
Reference = ExactReference

#: Total degree of the polynomial features (``rl.expected.polynomial_features``) by dimension: the
#: default of the per-loss expected-dynamics sweep (`studies.convergence.config.DynamicsConfig`) and of
#: the value-error prediction (`studies.value_error.predicted.predicted_degree`).
FEATURE_DEGREES = {1: 6, 2: 4, 3: 2}


def with_noise(problem, noise: float):
    """The problem with D → c²D (what the simulator's noise level c does to the dynamics); c = 1
    returns the problem itself."""
    if noise == 1.0:
        return problem
    d0 = problem.diffusion
    return problem.replace(diffusion=lambda s: noise**2 * d0(s), name=f"{problem.name}@noise{noise:g}")


def reference(spec, noise: float, cells: int, grid_points: int) -> ExactReference:
    """The registered problem (``problem`` of the record: training uses it with the simulator's
    noise multiplier c) and the exact value of its dynamics with D → c²D: the LQ closed form on the
    inner half of the box when ``spec.lq`` is present, else the P2 FEM solution on the box."""
    base = spec.make()
    if spec.lq is not None:
        lq = spec.lq
        lq_c = LinearQuadraticProblem(lq.A, lq.B, lq.K, noise * lq.sigma, lq.action_cov, lq.Q, lq.R, lq.discount_rate)
        return exact_reference(base, grid_points=grid_points, lq=lq_c)
    return exact_reference(base, cells, grid_points, solve_problem=with_noise(base, noise))


def value_metrics(result, ref: ExactReference) -> dict[str, float]:
    """Every error of hjb_toolkit.errors for one fit (rl.evaluation.FitResult, or anything with its
    ``value``, ``gradient`` and ``states``): on the uniform grid (``<metric>_grid``) and weighted
    by ``ref.weights`` over the training states (``_train``: equally inside ``ref.region``)."""
    out = {}
    grid = errors_on(result.value, ref.exact, ref.points, value_grad=result.gradient, exact_grad=ref.exact_grad)
    inside = ref.weights(result.states)
    if inside.sum() > 0:
        train = errors_on(result.value, ref.exact, result.states, inside, value_grad=result.gradient,
                          exact_grad=ref.exact_grad)
    else:  # no training state where the exact value is valid
        train = {m: math.nan for m in METRICS}
    for m in METRICS:
        out[f"{m}_grid"] = float(grid[m])
        out[f"{m}_train"] = float(train[m])
    return out


__all__ = ["COLUMNS", "FEATURE_DEGREES", "Reference", "reference", "value_metrics", "WEIGHTINGS", "with_noise"]
