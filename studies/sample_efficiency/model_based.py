"""Model-based policy evaluation from samples: fit the SDE, then solve its HJB (issue 18, item 4).

The method beside the model-free losses (docs/DESIGN.md §4.2): from the transitions a critic would
learn from, :func:`hjb_toolkit.identify.fit_drift_diffusion` estimates μ̂ and D̂ on a stated class;
the fitted :class:`~hjb_toolkit.FixedPolicyProblem` (μ̂, D̂, the TRUE reward rate ρ̄ and discount
rate γ, the problem's box) is solved by :func:`pde_solvers.solve_fem`, the same solver that gives
the exact value. The composition lives here because only ``studies`` sees both the model side and
the solvers.

Scoring (:func:`model_based_metrics`) uses exactly the metrics of ``hjbtk evaluate``
(:func:`studies.runtime.values.value_metrics` against :func:`studies.runtime.values.reference`: relative,
centred and H¹ errors on the evaluation grid and weighted by the training states), with the FEM
solution in the place of a network (its gradient by central differences inside each element,
as for the exact FEM value), and beside them the fitted coefficients' relative L² errors on the
box (:func:`hjb_toolkit.identify.coefficient_errors`), the clipping report and the dropped rows.

Tested (tests/studies/test_model_based.py): with the TRUE coefficients (an IdentifiedModel built
from them) the pipeline reproduces ``solve_fem`` on the true problem to round-off; with fitted
ones on ou1d (Δt = 0.01) the error against V^π falls as the number of transitions grows. A slow
test measures it at 10⁶ transitions (10⁴ paths × 100 steps started uniformly in the box, Δt = 0.01,
seed 0, P2 on 200 cells, against the LQ closed form on the inner half of the box): when it was
written it gave a relative L² error of 0.0072 with the linear-Gaussian class and 0.0068 with
quadratic polynomials (the drift's coefficient error there is 0.04, the diffusion's 0.0013–0.0016:
the drift's information grows with the observed time N·Δt, the diffusion's with N). Fit + FEM
took 3–7 s on 2 shared CPU cores.

Compiled once per shape (issue 32): a fitted problem built by ``IdentifiedModel.fixed_policy_problem``
bakes μ̂'s and D̂'s coefficients into the closures that FixedPolicyProblem jits, so every fit compiled
its coefficient program twice (the constructor's validation points, then the FEM's quadrature
points). :func:`fitted_problem` evaluates the same coefficients with one program per model
structure (class, exponents, dimension, reward rate), the coefficients and the eigenvalue floor
its arguments: the second fit of the same shapes compiles nothing
(tests/studies/test_compile_counts.py counts the lowerings).
"""

from __future__ import annotations

import functools
import math
import time
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit.domain import Box
from hjb_toolkit.errors import finite_difference_gradient
from hjb_toolkit.identify import IdentifiedModel, coefficient_errors, fit_drift_diffusion, select_degree
from hjb_toolkit.problem import FixedPolicyProblem, _pointwise
from hjb_toolkit.simulate import Transitions, simulate
from pde_solvers import solve_fem
from pde_solvers.solution import ValueSolution
from studies.runtime.values import Reference, value_metrics

_STATE_SAMPLE = 4096  # training states kept for the training-weighted errors (as rl.evaluation)
_COEFF_POINTS = 4096  # check points of the coefficient errors (a tensor grid of the box)


@functools.lru_cache(maxsize=32)
def _coefficient_program(template: IdentifiedModel, reward_rate):
    """The jitted ``(coefficients, points (m, n)) -> (μ̂, D̂, div D̂, ρ̄)`` of every model with
    ``template``'s structure (:meth:`IdentifiedModel.structure`), ``coefficients`` as
    :meth:`IdentifiedModel.coefficients` gives them: FixedPolicyProblem's pointwise coefficients (div D̂
    by forward-mode Jacobian) of μ̂ = φᵀ·drift_coef and D̂ = clip(D̂_raw) with D̂_raw's upper triangle
    ψᵀ·diffusion_coef, the coefficients traced, not baked in."""

    def coefficients(values, points):
        model = template.with_coefficients(values)
        return jax.vmap(_pointwise(model.drift, model.diffusion, reward_rate))(points)

    return jax.jit(coefficients)


_TEMPLATES: dict[tuple, IdentifiedModel] = {}


class _FittedProblem(FixedPolicyProblem):
    """The fitted FixedPolicyProblem whose ``coefficients`` run the shared program of its model's
    structure on this fit's coefficients (what FixedPolicyProblem's constructor would compile anew
    per fit). Everything else (checks, validation, ``drift``/``diffusion``/``reward_rate``) is the
    base class's."""

    def __init__(self, model: IdentifiedModel, reward_rate, discount_rate: float, domain, name: str):
        template = _TEMPLATES.setdefault(model.structure(), model)
        self._shared = functools.partial(_coefficient_program(template, reward_rate), model.coefficients())
        if model.action_dim:  # as IdentifiedModel.fixed_policy_problem
            raise ValueError("model-based evaluation needs a model fitted on states only (use_actions=False)")
        if domain.dim != model.state_dim:
            raise ValueError(f"domain has dimension {domain.dim}, the model's state has {model.state_dim}")
        super().__init__(domain, lambda s: model.drift(jnp.asarray(s)), lambda s: model.diffusion(jnp.asarray(s)),
                         reward_rate, discount_rate, name=name,
                         description=f"identified from {model.n_rows_used} transitions (Δt={model.dt:g}): "
                                     f"{model.model_class} degree {model.degree}, order {model.order}")

    # the base constructor assigns its own (never called) per-fit jit here; the shared one is used
    _eval = property(lambda self: self._shared, lambda self, _unused: None)


def fitted_problem(problem, model: IdentifiedModel) -> FixedPolicyProblem:
    """μ̂, D̂ (clipped) of ``model`` with ``problem``'s reward rate, discount rate and box, as
    ``model.fixed_policy_problem`` gives it, its coefficient program shared by fits of one structure."""
    if not isinstance(problem.domain, Box):
        raise ValueError("model-based evaluation solves on the problem's box; this problem is on RealSpace")
    return _FittedProblem(model, problem.reward_rate, problem.discount_rate, problem.domain,
                          name=f"{problem.name}-identified")


def solve_identified(problem, model: IdentifiedModel, cells, fem_order: int = 2) -> ValueSolution:
    """solve_fem on the fitted problem (:func:`fitted_problem`): μ̂, D̂ (clipped) of ``model`` with
    ``problem``'s reward rate, discount rate and box."""
    return solve_fem(fitted_problem(problem, model), cells, order=fem_order)


def model_based_value(problem, transitions: Transitions, *, model_class: str = "polynomial", degree: int = 2,
                      order: int = 1, cells=200, fem_order: int = 2, **fit_options
                      ) -> tuple[ValueSolution, IdentifiedModel]:
    """Fit μ̂, D̂ from ``transitions`` and solve the fitted HJB by FEM on ``problem``'s box.

    Args:
      problem: the true FixedPolicyProblem (its reward rate, discount rate and box are known;
        its drift and diffusion are not used).
      transitions: the samples (hjb_toolkit.simulate.Transitions).
      model_class, degree, order: the class and the estimator of fit_drift_diffusion.
      cells, fem_order: FEM cells per axis and element order.
      fit_options: further keywords of fit_drift_diffusion (e.g. ``wall_margin``, ``dt``); the
        problem's box is passed as ``domain`` (the check box and the walls).

    Returns:
      (the FEM ValueSolution of the fitted problem, the IdentifiedModel).
    """
    fit_options.setdefault("domain", problem.domain)
    fit_options.setdefault("use_actions", False)
    model = fit_drift_diffusion(transitions, model_class=model_class, degree=degree, order=order, **fit_options)
    return solve_identified(problem, model, cells, fem_order), model


def fit_like(solution: ValueSolution, states) -> SimpleNamespace:
    """What value_metrics reads from a fit (rl.evaluation.FitResult): ``value``, ``gradient`` and
    the training ``states``, for a FEM solution (gradient: central differences well inside an
    element, as studies.runtime.values.reference does for the exact FEM value)."""
    box = solution.domain
    step = 0.05 * float(np.min(np.asarray(box.widths))) / max(solution.cells)
    return SimpleNamespace(value=solution, gradient=finite_difference_gradient(solution, step, box.lower, box.upper),
                           states=np.asarray(states, np.float64))


def training_states(transitions: Transitions, n: int = _STATE_SAMPLE, seed: int = 0) -> np.ndarray:
    """A uniform subsample (≤ n) of the transitions' states: the training-weighted errors' sample."""
    s = np.asarray(transitions.obs, np.float64).reshape(-1, transitions.obs.shape[-1])
    idx = np.random.default_rng(seed).choice(s.shape[0], size=min(n, s.shape[0]), replace=False)
    return s[idx]


def model_based_metrics(solution: ValueSolution, model: IdentifiedModel, ref: Reference, states) -> dict:
    """The errors of ``hjbtk evaluate`` (value_metrics: ``<metric>_grid``, ``<metric>_train``) of the
    model-based solution, and ``coefficients``: relative L² errors of μ̂, D̂ (clipped) and D̂_raw
    against the true problem's μ̄, D on a tensor grid of its box."""
    errors = value_metrics(fit_like(solution, states), ref)
    box = ref.problem.domain
    points = box.grid(max(2, int(math.floor(_COEFF_POINTS ** (1.0 / box.dim)))))
    coeffs = coefficient_errors(model, ref.problem.drift, ref.problem.diffusion, points)
    return dict(errors, coefficients=coeffs)


def simulate_transitions(problem, dt: float, n_paths: int, n_steps: int, seed: int = 0) -> Transitions:
    """Euler–Maruyama paths of the (policy-averaged) problem started uniformly in its box, as
    rl.evaluation.fit_value collects them, in float64."""
    with jax.enable_x64(True):
        return simulate(problem, dt, n_paths, n_steps, seed=seed, dtype=jnp.float64)


def evaluate_model_based(ref: Reference, dt: float, *, n_paths: int, n_steps: int, seed: int = 0,
                         model_class: str = "polynomial", degree: int | str = 2, order: int = 1, cells=None,
                         fem_order: int = 2) -> dict:
    """Simulate, fit, solve and score one model-based evaluation (``degree="auto"``: chosen from the
    data by :func:`hjb_toolkit.identify.select_degree`, ``degree`` and ``degree_scores`` in the
    record); returns a JSON-ready record
    (the metrics of :func:`model_based_metrics`, the fitted model's summary, timings) and the
    solution under ``"solution"`` (not JSON)."""
    problem = ref.problem
    if cells is None:
        cells = 400 if problem.dim == 1 else max(8, int(round(40000 ** (1 / problem.dim))))
    t0 = time.perf_counter()
    data = simulate_transitions(problem, dt, n_paths, n_steps, seed)
    scores = None
    if degree == "auto" and model_class == "polynomial":  # identify.select_degree: held-out drift error
        degree, scores = select_degree(data, order=order, domain=problem.domain, use_actions=False)
    elif degree == "auto":  # the linear-Gaussian class has no degree
        degree = 1
    t1 = time.perf_counter()
    solution, model = model_based_value(problem, data, model_class=model_class, degree=degree, order=order,
                                        cells=cells, fem_order=fem_order)
    t2 = time.perf_counter()
    metrics = model_based_metrics(solution, model, ref, training_states(data, seed=seed))
    fit = model.summary()
    return dict(metrics=metrics, model=fit, degree=int(degree), degree_scores=scores, n_transitions=n_paths * n_steps,
                cells=list(solution.cells),
                fem_order=fem_order, seconds=dict(simulate=t1 - t0, fit_and_solve=t2 - t1,
                                                  fem=solution.seconds["total"]),
                solution=solution)


__all__ = ["evaluate_model_based", "fit_like", "fitted_problem", "model_based_metrics", "model_based_value", "simulate_transitions",
           "solve_identified", "training_states"]
