"""The optimal control of a controlled SDE on a box: policy iteration on the HJB (Howard's algorithm).

The optimal value V* solves the HJB equation

    γV = max_a [ρ(s, a) + μ(s, a)·∇V + ½ tr(σσᵀ(s, a) ∇²V)]      (reflecting walls, n·∇V = 0).

Howard's algorithm alternates an exact policy evaluation and a pointwise improvement:

1. **evaluate** the current deterministic feedback a_k(s): solve the fixed-policy HJB
   ``(γ − L^{a_k})V_k = ρ(·, a_k)`` by finite elements (:func:`pde_solvers.solve_fem`);
2. **improve**: at every node s of the tensor grid, a_{k+1}(s) = argmax_a H(s, a, ∇V_k, ∇²V_k),
   with the derivatives of V_k by central differences of its nodal values (one-sided at the
   walls). The maximiser is found by a search over a bounded grid of actions followed by Newton
   steps on a (autodiff gradient and Hessian in a), so a Hamiltonian quadratic in a — a
   control-affine drift with quadratic action cost, such as every LQ problem — is maximised
   exactly in one Newton step; a step that does not increase H is rejected;
3. a_{k+1} between nodes is the multilinear interpolation of its nodal values; stop when
   max|V_{k+1} − V_k| ≤ tol·max|V_k|.

With exact evaluation the values increase monotonically (V_{k+1} ≥ V_k) and converge
superlinearly; on a mesh the monotonicity holds up to the discretisation error, and
:class:`PolicyIterationResult` records it (``history[k]["min_gain"]``).

Measured (tests/pde_solvers/test_optimal.py, γ = 1, tol 1e-5–1e-6): lq2d converges in 5
evaluations and matches the whole-space LQR V* to 1.6e-3 (relative, inner third of a 12-std box,
48² P1 cells: the mesh error); the pendulum in 5 (32² cells), its grid-mean value rising at every
step; doublewell1d in 6.

The optimum is a deterministic feedback; :meth:`PolicyIterationResult.gaussian_policy` wraps it
as a :class:`hjb_toolkit.GaussianPolicy` with a chosen action standard deviation, to compare like
with like against a stochastic learner.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.ndimage import map_coordinates

from hjb_toolkit import Box, Coefficients, ControlledSDE, FixedPolicyProblem, GaussianPolicy, check_discount_rate
from hjb_toolkit.sde import ParametricSDE
from pde_solvers.fem import solve_fem
from pde_solvers.solution import ValueSolution, check_cells


@dataclass
class PolicyIterationResult:
    """What :func:`policy_iteration` found.

    Fields:
      value: the last policy evaluation, V ≈ V* (a :class:`ValueSolution`, callable on points).
      axes: the 1-D node coordinates of the tensor grid, one array per state axis.
      actions: (*nodes, k) the improved feedback at the grid nodes.
      iterations: number of policy evaluations done.
      converged: whether the value change fell below ``tol``.
      history: one dict per evaluation: ``iteration``, ``mean_value`` (the grid mean of V_k),
        ``max_change`` (max|V_k − V_{k−1}|/max|V_{k−1}|), ``min_gain`` (min over nodes of
        V_k − V_{k−1}: ≥ 0 up to discretisation error), ``newton_accepted`` (share of nodes whose
        Newton refinement was kept), ``seconds``.
    """

    value: ValueSolution
    axes: tuple[np.ndarray, ...]
    actions: np.ndarray
    iterations: int
    converged: bool
    history: list[dict] = field(default_factory=list)

    def feedback(self) -> Callable[[jax.Array], jax.Array]:
        """a*(s) as a ``jax.numpy`` function of one state (n,) → (k,) (multilinear interpolation)."""
        return interpolator(self.axes, self.actions)

    def gaussian_policy(self, std: float | np.ndarray = 0.0) -> GaussianPolicy:
        """The optimum as a :class:`GaussianPolicy` N(a*(s), diag(std²)); std = 0 is the feedback itself."""
        k = self.actions.shape[-1]
        std = np.broadcast_to(np.asarray(std, dtype=np.float64), (k,))
        if np.any(~np.isfinite(std)) or np.any(std < 0):
            raise ValueError(f"std must be finite and >= 0, got {std.tolist()}")
        mean = self.feedback()
        return GaussianPolicy(mean_fn=mean, std_fn=lambda s: jnp.asarray(std) + 0.0 * s[0])


def interpolator(axes: tuple[np.ndarray, ...], values: np.ndarray) -> Callable[[jax.Array], jax.Array]:
    """Multilinear interpolation of ``values`` (*nodes, k) on a uniform tensor grid, as a jax
    function of one point (n,) → (k,), constant beyond the walls.

    The grid and table are kept in NumPy and cast when ``f`` is called: to float64 where JAX's x64
    mode is on then, else to float32 (what JAX would truncate them to anyway, but without its
    "float64 requested" warning for a table built under ``jax.enable_x64`` and read outside it)."""
    lower = np.asarray([a[0] for a in axes], dtype=np.float64)
    step = np.asarray([a[1] - a[0] for a in axes], dtype=np.float64)
    table = np.moveaxis(np.asarray(values, dtype=np.float64), -1, 0)  # (k, *nodes)

    def f(s):
        dtype = jnp.promote_types(jnp.result_type(s), jax.dtypes.canonicalize_dtype(np.float64))
        coords = (s - lower.astype(dtype)) / step.astype(dtype)
        return jnp.stack([map_coordinates(jnp.asarray(t, dtype), list(coords), order=1, mode="nearest")
                          for t in table.astype(dtype)])

    return f


def _table_value(lower: jax.Array, step: jax.Array, table: jax.Array, s: jax.Array) -> jax.Array:
    """Multilinear interpolation at s (n,) of a nodal table (k, *nodes): the :func:`interpolator`
    with the table as an argument (traced, so one compilation serves every table)."""
    coords = (s - lower) / step
    return jnp.stack([map_coordinates(t, list(coords), order=1, mode="nearest") for t in table])


class _FeedbackProblem(FixedPolicyProblem):
    """The fixed-policy problem of a deterministic feedback a(s) given by a nodal table:
    μ̄(s) = μ(s, a(s)), D(s) = σσᵀ(s, a(s)), ρ̄(s) = ρ(s, a(s)). Its coefficients come from one
    jitted function of (table, points) built once per policy iteration (``fast``), so the
    evaluations of iterations 2, 3, … do not recompile."""

    def __init__(self, sde: ControlledSDE, domain: Box, discount_rate: float, axes, table: np.ndarray, fast,
                 name: str):
        self._fast = fast
        self._table = jnp.asarray(np.moveaxis(table, -1, 0))
        lower = jnp.asarray([a[0] for a in axes])
        step = jnp.asarray([a[1] - a[0] for a in axes])
        a = lambda s: _table_value(lower, step, self._table, s)  # noqa: E731
        sig = lambda s: sde.diffusion(s, a(s))  # noqa: E731
        super().__init__(domain, lambda s: sde.drift(s, a(s)), lambda s: sig(s) @ sig(s).T,
                         lambda s: sde.reward_rate(s, a(s)), discount_rate, name=name)

    def coefficients(self, points, check: bool = True) -> Coefficients:
        p = np.asarray(points, dtype=np.float64)
        with jax.enable_x64(True):
            mu, d, div, rho = (np.asarray(x, dtype=np.float64) for x in self._fast(self._table, jnp.asarray(p)))
        c = Coefficients(points=p, drift=mu, diffusion=d, div_diffusion=div, reward_rate=rho)
        if check and not all(np.all(np.isfinite(x)) for x in (mu, d, div, rho)):
            raise FloatingPointError(f"{self.name}: non-finite coefficients of the improved feedback")
        return c


def _family(sde: ControlledSDE):
    """(key, family, params) of ``sde``: a :class:`~hjb_toolkit.sde.ParametricSDE`'s own, else
    (None, params ↦ sde, ()) — a family of one member, whose programs are not kept."""
    if isinstance(sde, ParametricSDE):
        return sde.key, sde.family, sde.params
    return None, (lambda _params: sde), ()


#: Compiled programs of parametric SDE families, per (kind, family key, grid): every member of a
#: family (e.g. each model fitted from more data) runs them with its own params as arguments.
_PROGRAMS: dict[tuple, Callable] = {}


def _kept(kind: str, key, grid_key: tuple, build: Callable[[], Callable]) -> Callable:
    """``build()``, kept per (kind, key, grid_key) when the family has a key (issue 32: the control
    learner compiled 18 programs per fit before)."""
    if key is None:
        return build()
    full = (kind, key, grid_key)
    if full not in _PROGRAMS:
        _PROGRAMS[full] = build()
    return _PROGRAMS[full]


def _axes_key(axes) -> tuple:
    return tuple((float(a[0]), float(a[1] - a[0]), len(a)) for a in axes)


def _make_feedback_coefficients(sde: ControlledSDE, axes):
    """fast(table (k, *nodes), points (m, n)) -> (μ̄, D, div D, ρ̄) of the table's feedback, jitted
    (for a ParametricSDE, one program per family: its params are an argument)."""
    key, family, params = _family(sde)
    lower = jnp.asarray([a[0] for a in axes])
    step = jnp.asarray([a[1] - a[0] for a in axes])

    def build():
        def fast(params, table, points):
            member = family(params)

            def a(s):
                return _table_value(lower, step, table, s)

            def diffusion(s):
                sig = member.diffusion(s, a(s))
                return sig @ sig.T

            def one(s):
                jac = jax.jacfwd(diffusion)(s)
                return member.drift(s, a(s)), diffusion(s), jnp.einsum("iji->j", jac), member.reward_rate(s, a(s))

            return jax.vmap(one)(points)

        return jax.jit(fast)

    return functools.partial(_kept("feedback", key, _axes_key(axes), build), params)


def feedback_evaluator(sde: ControlledSDE, domain: Box, discount_rate: float, axes: tuple[np.ndarray, ...],
                       *, order: int = 1) -> Callable[[np.ndarray, int], ValueSolution]:
    """``evaluate(table, cells)``: V of the deterministic feedback a(s) = multilinear interpolation
    of ``table`` (*nodes, k) on ``axes`` (constant beyond the walls), by FEM with ``cells`` per axis
    on ``domain``: (γ − L^a)V = ρ(·, a(·)), μ̄ = μ(s, a(s)), D = σσᵀ(s, a(s)). One compilation
    serves every table on these axes (e.g. the feedbacks of models fitted from more and more data,
    each evaluated on the true SDE)."""
    check_discount_rate(discount_rate)
    fast = _make_feedback_coefficients(sde, axes)

    def evaluate(table: np.ndarray, cells: int | tuple[int, ...]) -> ValueSolution:
        with jax.enable_x64(True):
            problem = _FeedbackProblem(sde, domain, discount_rate, axes, np.asarray(table, np.float64), fast,
                                       name="feedback")
            return solve_fem(problem, cells, order=order)

    return evaluate


def _grid(box: Box, cells: tuple[int, ...]) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    axes = tuple(np.linspace(lo, hi, c + 1) for lo, hi, c in zip(box.lower, box.upper, cells))
    mesh = np.meshgrid(*axes, indexing="ij")
    return axes, np.stack([m.ravel() for m in mesh], axis=-1)


def _derivatives(v: np.ndarray, axes: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray]:
    """∇V (N, n) and ∇²V (N, n, n) of nodal values ``v`` (*nodes) by second-order differences;
    the normal derivative at a wall is the Neumann condition's zero."""
    n = len(axes)
    grads = np.gradient(v, *axes, edge_order=2) if n > 1 else [np.gradient(v, axes[0], edge_order=2)]
    grads = [g.copy() for g in grads]
    for i, g in enumerate(grads):
        index = [slice(None)] * n
        for end in (0, -1):
            index[i] = end
            g[tuple(index)] = 0.0
    hess = np.empty(v.shape + (n, n))
    for i, g in enumerate(grads):
        second = np.gradient(g, *axes, edge_order=2) if n > 1 else [np.gradient(g, axes[0], edge_order=2)]
        for j in range(n):
            hess[..., i, j] = second[j]
    hess = 0.5 * (hess + np.swapaxes(hess, -1, -2))
    return np.stack(grads, axis=-1).reshape(-1, n), hess.reshape(-1, n, n)


def _hamiltonian(sde: ControlledSDE):
    def h(s, a, p, hess):
        sig = sde.diffusion(s, a)
        return sde.reward_rate(s, a) + jnp.dot(sde.drift(s, a), p) + 0.5 * jnp.sum((sig @ sig.T) * hess)

    return h


def _make_improve(sde: ControlledSDE, candidates: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                  newton_steps: int):
    """improve(nodes, ∇V, ∇²V) -> (actions, accepted), jitted (for a ParametricSDE, one program per
    family and search grid: its params are an argument)."""
    key, family, params = _family(sde)
    cand = jnp.asarray(candidates)
    lo, hi = jnp.asarray(lower), jnp.asarray(upper)

    def build():
        def improve(params, nodes, grads, hessians):
            h = _hamiltonian(family(params))
            grad_a, hess_a = jax.grad(h, argnums=1), jax.hessian(h, argnums=1)

            def one(s, p, hess):
                values = jax.vmap(lambda a: h(s, a, p, hess))(cand)
                a = cand[jnp.argmax(values)]
                best = jnp.max(values)

                def newton(carry, _):
                    a, best, accepted = carry
                    g, hh = grad_a(s, a, p, hess), hess_a(s, a, p, hess)
                    # ascent direction: −H⁻¹g where H is negative definite; otherwise a gradient step
                    k = g.shape[0]
                    concave = jnp.all(jnp.linalg.eigvalsh(hh) < 0)
                    step = jnp.where(concave, -jnp.linalg.solve(hh - 1e-12 * jnp.eye(k), g), 0.0 * g)
                    trial = jnp.clip(a + step, lo, hi)
                    value = h(s, trial, p, hess)
                    better = value > best
                    return (jnp.where(better, trial, a), jnp.maximum(value, best), accepted | better), None

                (a, best, accepted), _ = jax.lax.scan(newton, (a, best, False), None, length=newton_steps)
                return a, accepted

            return jax.vmap(one)(nodes, grads, hessians)

        return jax.jit(improve)

    grid_key = (np.asarray(candidates, np.float64).tobytes(), np.asarray(candidates).shape,
                np.asarray(lower, np.float64).tobytes(), np.asarray(upper, np.float64).tobytes(), int(newton_steps))
    return functools.partial(_kept("improve", key, grid_key, build), params)


def _candidates(lower: np.ndarray, upper: np.ndarray, search_points: int) -> np.ndarray:
    grids = np.meshgrid(*[np.linspace(lo, hi, search_points) for lo, hi in zip(lower, upper)], indexing="ij")
    return np.stack([g.ravel() for g in grids], axis=-1)


def policy_iteration(sde: ControlledSDE, initial_policy, domain: Box, discount_rate: float,
                     cells: int | tuple[int, ...], *, action_bounds: tuple | None = None, tol: float = 1e-6,
                     max_iterations: int = 30, search_points: int | None = None, newton_steps: int = 8,
                     order: int = 1, averaging: str = "auto", initial_actions: np.ndarray | None = None,
                     progress: Callable[[str], None] | None = None) -> PolicyIterationResult:
    """Howard's policy iteration for the optimal feedback of ``sde`` on ``domain`` (see module doc).

    Args:
      sde: the controlled SDE (μ(s, a), σ(s, a), ρ(s, a)).
      initial_policy: the first policy evaluated (anything with ``mean``, ``scale``, ``cov``: a
        :class:`LinearGaussianPolicy` or :class:`GaussianPolicy`); its noise is used in the first
        evaluation only.
      domain: a :class:`Box` (reflecting walls), 1-D to 3-D.
      discount_rate: γ > 0.
      cells: FEM cells per axis (the improvement works on the cells + 1 nodes per axis).
      action_bounds: ``(lower, upper)`` of the action search, each a number or a (k,) array.
        Default: the range of the initial policy's mean over the grid, widened by 3 times its
        width plus its noise on each side.
      tol: stop when max|V_{k+1} − V_k| ≤ tol·max|V_k|.
      max_iterations: most policy evaluations.
      search_points: action grid points per action axis (default 41 for k = 1, 15 for k = 2,
        7 beyond).
      newton_steps: Newton refinements after the grid search.
      order: FEM order of the evaluations (1 or 2).
      averaging: how the initial policy is averaged (`ControlledSDE.averaged`'s ``method``):
        "quadrature" for an SDE whose structure check would be fooled (e.g. a clipped action).
        The later iterations evaluate deterministic feedbacks, μ(s, a(s)) directly.
      initial_actions: None, or a deterministic first feedback as its values (*nodes, k) on the
        grid (cells + 1 nodes per axis): evaluated like the later iterations (no averaging, one
        compilation less); ``initial_policy`` then only sets the default ``action_bounds``.
      progress: called with a line per iteration (e.g. ``print``).

    Returns:
      A :class:`PolicyIterationResult`.
    """
    with jax.enable_x64(True):  # ground truth: float64 throughout, whatever the caller's setting
        return _policy_iteration(sde, initial_policy, domain, discount_rate, cells, action_bounds, tol,
                                 max_iterations, search_points, newton_steps, order, averaging, initial_actions,
                                 progress)


def _policy_iteration(sde, initial_policy, domain, discount_rate, cells, action_bounds, tol, max_iterations,
                      search_points, newton_steps, order, averaging, initial_actions,
                      progress) -> PolicyIterationResult:
    check_discount_rate(discount_rate)
    if not isinstance(domain, Box):
        raise TypeError(f"domain must be a Box (policy iteration runs on a mesh), got {type(domain).__name__}")
    cells = check_cells(cells, domain.dim)
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be finite and > 0, got {tol!r}")
    if int(max_iterations) != max_iterations or max_iterations < 1:
        raise ValueError(f"max_iterations must be an integer >= 1, got {max_iterations!r}")
    if int(newton_steps) != newton_steps or newton_steps < 0:
        raise ValueError(f"newton_steps must be an integer >= 0, got {newton_steps!r}")
    axes, nodes = _grid(domain, cells)
    means = np.asarray(jax.vmap(initial_policy.mean)(jnp.asarray(nodes)), dtype=np.float64)
    k = means.shape[1]
    if action_bounds is None:
        noise = np.sqrt(np.max(np.asarray(jax.vmap(lambda s: jnp.diag(initial_policy.cov(s)))(jnp.asarray(nodes))),
                               axis=0))
        width = means.max(axis=0) - means.min(axis=0)
        lower, upper = means.min(axis=0) - 3 * width - 3 * noise, means.max(axis=0) + 3 * width + 3 * noise
    else:
        lower, upper = (np.broadcast_to(np.asarray(b, dtype=np.float64), (k,)).copy() for b in action_bounds)
    if np.any(~np.isfinite(lower)) or np.any(~np.isfinite(upper)) or np.any(lower >= upper):
        raise ValueError(f"action_bounds must be finite with lower < upper per action axis, got {lower}, {upper}")
    if search_points is None:
        search_points = {1: 41, 2: 15}.get(k, 7)
    if int(search_points) != search_points or search_points < 2:
        raise ValueError(f"search_points must be an integer >= 2, got {search_points!r}")
    improve = _make_improve(sde, _candidates(lower, upper, int(search_points)), lower, upper, int(newton_steps))

    previous, history, table = None, [], None
    if initial_actions is not None:
        table = np.asarray(initial_actions, dtype=np.float64)
        if table.shape != tuple(c + 1 for c in cells) + (k,):
            raise ValueError(f"initial_actions must have shape {tuple(c + 1 for c in cells) + (k,)} (nodes, k), "
                             f"got {table.shape}")
    converged = False
    shape = tuple(c + 1 for c in cells)
    fast = _make_feedback_coefficients(sde, axes)
    for it in range(1, int(max_iterations) + 1):
        t = time.perf_counter()
        if table is None:
            problem = sde.averaged(initial_policy, discount_rate, domain, method=averaging, name="policy-iteration-1")
        else:
            problem = _FeedbackProblem(sde, domain, discount_rate, axes, table, fast, name=f"policy-iteration-{it}")
        solution = solve_fem(problem, cells, order=order)
        v = solution(nodes)
        grad, hess = _derivatives(v.reshape(shape), axes)
        actions, accepted = improve(jnp.asarray(nodes), jnp.asarray(grad), jnp.asarray(hess))
        actions = np.asarray(actions, dtype=np.float64)
        change = np.inf if previous is None else float(np.max(np.abs(v - previous)) / np.max(np.abs(previous)))
        gain = np.nan if previous is None else float(np.min(v - previous))
        history.append({"iteration": it, "mean_value": float(np.mean(v)), "max_change": change, "min_gain": gain,
                        "newton_accepted": float(np.mean(np.asarray(accepted))), "seconds": time.perf_counter() - t})
        if progress is not None:
            progress(f"policy iteration {it}: mean V {np.mean(v):.6g}, change {change:.2e}, "
                     f"min gain {gain:.2e} ({history[-1]['seconds']:.1f} s)")
        if not np.all(np.isfinite(v)):
            raise FloatingPointError(f"policy iteration {it}: the policy evaluation is not finite")
        if previous is not None and change <= tol:
            converged = True
            break
        previous = v
        table = actions.reshape(shape + (k,))
    return PolicyIterationResult(value=solution, axes=axes, actions=actions.reshape(shape + (k,)), iterations=it,
                                 converged=converged, history=history)


__all__ = ["PolicyIterationResult", "feedback_evaluator", "interpolator", "policy_iteration"]
