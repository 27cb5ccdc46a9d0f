"""Mesh-free solvers of the fixed-policy HJB ``(γ − L)V = ρ̄`` in any dimension (DESIGN.md §4.3).

``L V = μ̄·∇V + ½ D:∇²V`` with the coefficients of a :class:`hjb_toolkit.FixedPolicyProblem` (jax
functions of one state), so the same call solves the true model and a fitted one
(:meth:`hjb_toolkit.identify.IdentifiedModel.fixed_policy_problem`). Both solvers minimise the
squared residual over states s_1 … s_m drawn from a distribution ν (an array (m, d), or a sampler
``key -> (m, d)``):

    min_θ  (1/m) Σ_i ((γ − L)V_θ(s_i) − ρ̄(s_i))²   [+ w · (1/m_w) Σ_j (n_j·D(b_j)∇V_θ(b_j))²]

The bracket is the Neumann condition n·(D∇V) = 0 of a problem on a :class:`hjb_toolkit.Box`, as a
penalty on points b_j of the walls with outer normals n_j (faces drawn with equal probability, the
point uniform on the face); on :class:`hjb_toolkit.RealSpace` there is none. The solution is only
determined where ν puts mass: score it on states from ν.

**The trace term without a Hessian.** With the Cholesky factor D = σσᵀ (σ lower triangular,
columns σ_l), ½ D:∇²V = ½ Σ_l σ_lᵀ∇²V σ_l = ½ Σ_l (σ_l·∇)²V: d second directional derivatives.

* :func:`solve_features` (least squares, V_θ = Σ_k θ_k φ_k, monomials of total degree ≤ k from
  :func:`hjb_toolkit.identify.monomial_exponents`): the residual is linear in θ, row i of the design
  is (γ − L)φ(s_i) ∈ Rᵖ. (σ_l·∇)²φ for the whole feature vector φ is a jvp of a jvp (a second-order
  forward jet) of φ along σ_l. Each monomial of degree ≤ k is evaluated as a product of k factors of
  (1, s_1, …, s_d), so a jet costs O(p·k), and one row costs O(d·p·k) + O(d³) (the Cholesky factor)
  + one evaluation of μ̄, D, ρ̄; p = C(d + k, k) (1326 at d = 50, k = 2). No Hessian of any feature is
  formed. θ comes from a column-scaled, pivoted-QR least-squares solve (LAPACK ``gelsy``) in float64.
  A design that does not fit in memory is refused before it is allocated (:func:`feature_count`,
  :func:`feature_memory_bytes`).
* :func:`solve_network` (residual minimisation, DGM/PINN style): V_θ = v₀ + v_s·MLP_θ((s − c)/w), a
  smooth (tanh or softplus) flax MLP with a fixed input normalisation (mean and std of the states)
  and output scale (v₀, v_s: the mean and std of ρ̄/γ on the states). Adam (optax), then optionally
  L-BFGS (optax.lbfgs) on a fixed set of states. The trace is

  - ``"exact"``: forward-over-reverse, ∇V linearised once (one reverse pass) and its jvp along the d
    columns σ_l: (1 + d) gradient-sized passes per state, i.e. O(d·C_V) with C_V the cost of one
    evaluation of V (O(d·h + h²) for width h), so O(d²h + dh²) per state;
  - ``"hutchinson"``: ½ tr(σᵀ∇²Vσ) = ½ E_z[(σz)ᵀ∇²V(σz)] with Rademacher z (E zzᵀ = I: unbiased),
    ``probes`` Hessian-vector products per estimate, O(probes·C_V) per state whatever d. The squared
    residual of an unbiased estimate is a biased estimate of r² (it adds the estimate's variance), so
    the loss is the product r̂_a·r̂_b of two estimates from independent probes: E[r̂_a r̂_b] = r²
    and its gradient is unbiased for ∇(r²) (double sampling). 2·``probes`` HVPs per state.
  - ``"auto"``: exact up to d = :data:`EXACT_TRACE_MAX_DIM`, Hutchinson beyond.

**Walls: measured limits.** On a box the Neumann penalty is enough where the solution's wall
layers are wide: ou1d (relative L² error 7.4e-3 against FEM, defaults). Where the drift is strong at
a wall the Neumann solution bends within a layer of width ≈ D/|μ̄·n| that these budgets do not
resolve: doublewell1d 6.6e-3 (2000 Adam + 250 L-BFGS steps), statediff2d 2.0e-2 to 2.4e-2,
lq2d 7.0e-2 (2000 to 3000 Adam steps; wall weight 10 did not help: 2.7e-2 on statediff2d). For a
confining drift, solve on :class:`hjb_toolkit.RealSpace` instead and score where the walls do not
matter: doublewell2d on the plane, against FEM on a wider box in the inner 60 % of its registered
box (walls' effect there 3.4e-4), has error 1.5e-3 (tests/pde_solvers/test_meshfree.py).

**Uniqueness.** Without walls, the residual on ν's support does not by itself pin V down
(solutions of (γ − L)h = 0 that grow away from ν exist); a network with few states per parameter
can drive the training residual to 0 away from V^π. Measured on the d = 10 LQ test problem: 300
L-BFGS steps on 1024 fixed states after 1000 Adam steps lowered the loss 200-fold, to 1.4e-4, and
ended at an error of 2.7e-2, against 1.7e-2 for 3000 Adam steps alone (no quadratic head in either). Hence fresh minibatches (Adam) by default, and L-BFGS only with many states.

Measured costs (d = 1 … 100) and the d = 50 errors and wall times are in BENCHMARKS.md
(``python benchmarks/bench_meshfree.py``).

Layering: this module imports hjb_toolkit only (the problem, the monomial exponents); the
"fit, then solve" composition belongs to ``studies``.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.linalg

from hjb_toolkit import Box, FixedPolicyProblem, RealSpace
from hjb_toolkit.identify import monomial_exponents

TRACES = ("auto", "exact", "hutchinson")
ACTIVATIONS = {"tanh": jnp.tanh, "softplus": jax.nn.softplus}
EXACT_TRACE_MAX_DIM = 64
"""``trace="auto"`` is exact (d HVPs per state) up to this d and Hutchinson beyond: at d = 50 the
exact trace of a (64, 64) network costs ≈ 10× one Hutchinson estimate with 2×2 probes
(BENCHMARKS.md), still affordable, and it has no variance."""
MEMORY_FRACTION = 0.5
"""Share of the available memory a feature design may use (the QR solve copies it once)."""
BLOCK_BYTES = 64 << 20
"""Bytes of temporaries per block of states when the design rows are computed."""


# ----------------------------------------------------------------------------- inputs

def available_bytes() -> int:
    """MemAvailable of /proc/meminfo in bytes; ``HJBTK_MEMORY_LIMIT`` (bytes, e.g. ``4e9``) overrides
    it, as in ``studies.resources`` (which this layer may not import)."""
    override = os.environ.get("HJBTK_MEMORY_LIMIT")
    if override:
        return int(float(override))
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def _check_problem(problem) -> FixedPolicyProblem:
    if not isinstance(problem, FixedPolicyProblem):
        raise TypeError(f"problem must be a hjb_toolkit FixedPolicyProblem, got {type(problem).__name__}")
    return problem


def _check_int(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _check_real(name: str, value, low: float = 0.0, strict: bool = True) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v) or (v <= low if strict else v < low):
        raise ValueError(f"{name} must be finite and {'>' if strict else '>='} {low:g}, got {value!r}")
    return v


def check_states(states, dim: int, name: str = "states") -> np.ndarray:
    """``states`` as a finite float64 array (m, dim), m ≥ 1; ValueError naming ``name`` otherwise."""
    s = np.asarray(states, dtype=np.float64)
    if s.ndim == 1 and dim == 1:
        s = s[:, None]
    if s.ndim != 2 or s.shape[1] != dim or s.shape[0] < 1:
        raise ValueError(f"{name} must have shape (m, {dim}) with m >= 1 (the problem's dimension is {dim}), "
                         f"got {np.shape(states)}")
    if not np.all(np.isfinite(s)):
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return s


def draw_states(states, key: jax.Array | None, dim: int) -> np.ndarray:
    """The states (m, dim) float64: ``states`` itself (an array), or ``states(key)`` (a sampler)."""
    if callable(states):
        if key is None:
            raise ValueError("key must be a jax PRNG key when states is a sampler function of a key")
        with jax.enable_x64(True):
            drawn = states(key)
        return check_states(drawn, dim, "states(key)")
    return check_states(states, dim)


def wall_points(domain, key: jax.Array, m: int, dtype=jnp.float64) -> tuple[jax.Array, jax.Array]:
    """m points on the walls of a Box and their outer unit normals, (m, d) each (jax, traceable):
    a face (axis i, lower or upper) with equal probability, the point uniform on that face."""
    lo, hi = jnp.asarray(domain.lower, dtype), jnp.asarray(domain.upper, dtype)
    d = domain.dim
    k_pt, k_axis, k_side = jax.random.split(key, 3)
    pts = jax.random.uniform(k_pt, (m, d), dtype, lo, hi)
    axis = jax.random.randint(k_axis, (m,), 0, d)
    upper = jax.random.bernoulli(k_side, 0.5, (m,))
    onehot = jax.nn.one_hot(axis, d, dtype=dtype)
    wall = jnp.where(upper[:, None], hi, lo)
    pts = pts * (1 - onehot) + wall * onehot
    normals = onehot * jnp.where(upper, 1.0, -1.0).astype(dtype)[:, None]
    return pts, normals


def _default_wall_points(domain, m: int) -> int:
    return 0 if isinstance(domain, RealSpace) else max(64, m // 4)


def _cholesky(d_matrix: jax.Array) -> jax.Array:
    """σ with σσᵀ = D (lower triangular); D is symmetrised first (round-off)."""
    return jnp.linalg.cholesky(0.5 * (d_matrix + d_matrix.T))


# ----------------------------------------------------------------------------- features

def feature_count(dim: int, degree: int) -> int:
    """p = C(dim + degree, degree): the number of monomials of total degree ≤ ``degree`` in ``dim``
    variables (the columns of :func:`hjb_toolkit.identify.monomial_exponents`), computed without
    building them."""
    return math.comb(int(dim) + int(degree), int(degree))


def feature_memory_bytes(n_rows: int, dim: int, degree: int) -> int:
    """Bytes the feature least squares needs for ``n_rows`` rows (states + wall points): the float64
    design (rows, p), its column-scaled copy that LAPACK factorises, and the monomials' exponents
    and factor indices (p, d + degree) as int64."""
    p = feature_count(dim, degree)
    return 8 * (2 * n_rows * p + p * (dim + degree)) + 8 * n_rows


def _largest_fitting_degree(n_rows: int, dim: int, budget: float) -> int:
    k = -1
    while feature_memory_bytes(n_rows, dim, k + 1) <= budget and feature_count(dim, k + 1) <= n_rows and k < 64:
        k += 1
    return k


def check_feature_design(n_states: int, n_wall: int, dim: int, degree: int, max_bytes: float | None = None) -> int:
    """Refuse, before anything is allocated, a design that is under-determined or too big.

    Returns p. Raises ValueError (one line, naming ``degree`` and the largest degree that fits, or
    ``states`` and the number needed)."""
    p = feature_count(dim, degree)
    if n_states < p:
        raise ValueError(f"states: degree {degree} in d={dim} has p={p} features and needs at least {p} states "
                         f"(better 2p = {2 * p}), got {n_states}")
    budget = MEMORY_FRACTION * (available_bytes() if max_bytes is None else float(max_bytes))
    need = feature_memory_bytes(n_states + n_wall, dim, degree)
    if need > budget:
        best = _largest_fitting_degree(n_states + n_wall, dim, budget)
        raise ValueError(f"degree={degree} needs {need / 1e9:.3g} GB for {n_states + n_wall} rows x p={p} features "
                         f"in d={dim}, over the {budget / 1e9:.3g} GB allowed ({MEMORY_FRACTION:g} of the memory "
                         f"available); the largest degree that fits with these states is {best}")
    return p


@dataclass(frozen=True, eq=False)
class MonomialFeatures:
    """φ(s) = (Π_j s_j^{e_kj})_k for the exponents e (p, d) of
    :func:`hjb_toolkit.identify.monomial_exponents`; evaluated as Π_{r<k} x̃[f_kr] with
    x̃ = (1, s_1, …, s_d) and f (p, degree) the factor indices of each monomial (0: the constant
    factor), a polynomial in s, so that its jets are exact everywhere (also at 0)."""

    exponents: np.ndarray  # (p, d)
    factors: np.ndarray  # (p, degree)

    @property
    def count(self) -> int:
        return int(self.exponents.shape[0])

    def __call__(self, s: jax.Array) -> jax.Array:
        """s (d,) → φ(s) (p,)."""
        x = jnp.concatenate([jnp.ones((1,), s.dtype), s])
        return jnp.prod(x[jnp.asarray(self.factors)], axis=1)


def monomial_features(dim: int, degree: int) -> MonomialFeatures:
    """The monomials of total degree ≤ ``degree`` in ``dim`` variables (graded order, as
    :func:`hjb_toolkit.identify.monomial_exponents`)."""
    e = monomial_exponents(dim, degree)
    factors = np.zeros((e.shape[0], degree), dtype=np.int64)
    for k, row in enumerate(e):
        idx = np.repeat(np.arange(1, dim + 1), row)  # variable j appears e_j times
        factors[k, :idx.size] = idx
    return MonomialFeatures(e, factors)


def _second_directional(fn: Callable, s: jax.Array, v: jax.Array) -> jax.Array:
    """(v·∇)² fn(s): a jvp of a jvp (second-order forward jet), no Hessian."""
    return jax.jvp(lambda x: jax.jvp(fn, (x,), (v,))[1], (s,), (v,))[1]


def _feature_row(problem: FixedPolicyProblem, phi: Callable):
    """s → ((γ − L)φ(s) (p,), ρ̄(s)): one jvp along μ̄ and d second-order jets along the columns of
    σ = chol D(s), summed in a scan (memory O(p) per state)."""
    g = problem.discount_rate

    def row(s):
        value, drift_term = jax.jvp(phi, (s,), (problem.drift(s),))
        sigma = _cholesky(problem.diffusion(s))

        def add(acc, col):
            return acc + _second_directional(phi, s, col), None

        trace, _ = jax.lax.scan(add, jnp.zeros_like(value), sigma.T)
        return g * value - drift_term - 0.5 * trace, problem.reward_rate(s)

    return row


def _wall_row(problem: FixedPolicyProblem, phi: Callable):
    """(b, n) → n·D(b)∇φ(b) (p,): one jvp of φ along D n (D symmetric)."""
    def row(b, n):
        return jax.jvp(phi, (b,), (problem.diffusion(b) @ n,))[1]

    return row


def _blocked(fn: Callable, arrays: Sequence[np.ndarray], block: int,
             out: Sequence[np.ndarray] | None = None) -> list[np.ndarray]:
    """jit(vmap(fn)) over the leading axis in blocks of exactly ``block`` rows (the last padded with
    copies of row 0, so one compilation), float64 NumPy outputs; written into ``out`` (one array
    per output, leading axis m) when given, so that no second copy of a large result is made."""
    m = arrays[0].shape[0]
    f = jax.jit(jax.vmap(fn))
    results: list[np.ndarray] | None = None if out is None else list(out)
    for start in range(0, m, block):
        chunk = [a[start:start + block] for a in arrays]
        k = chunk[0].shape[0]
        if k < block:
            chunk = [np.concatenate([c, np.broadcast_to(a[:1], (block - k,) + a.shape[1:])])
                     for c, a in zip(chunk, arrays)]
        res = f(*(jnp.asarray(c, jnp.float64) for c in chunk))
        res = res if isinstance(res, tuple) else (res,)
        if results is None:
            results = [np.empty((m,) + r.shape[1:], np.float64) for r in res]
        for target, r in zip(results, res):
            target[start:start + k] = np.asarray(r)[:k]
    return results


@dataclass(frozen=True, eq=False)
class FeatureSolution:
    """V(s) = Σ_k θ_k φ_k(s), the feature least-squares solution; call it on points (m, d) → (m,).

    Fields:
      problem: the problem solved.
      features: the :class:`MonomialFeatures` φ (``features.exponents``: the monomials).
      degree: their total degree.
      coef: θ (p,), float64.
      n_states, n_wall: residual rows and Neumann rows used.
      residual_rms: √(mean over the states of ((γ − L)V − ρ̄)²) at θ (the fit's own residual).
      rank: numerical rank of the (column-scaled) design found by the pivoted QR.
      seconds: ``rows`` (design), ``solve`` (least squares), ``total``.
    """

    problem: FixedPolicyProblem
    features: MonomialFeatures
    degree: int
    coef: np.ndarray
    n_states: int
    n_wall: int
    residual_rms: float
    rank: int
    seconds: dict

    def value_fn(self) -> Callable[[jax.Array], jax.Array]:
        """V as a jax function of one state s (d,) → () (for autodiff)."""
        coef, phi = jnp.asarray(self.coef), self.features
        return lambda s: jnp.dot(phi(s), coef.astype(s.dtype))

    def __call__(self, points) -> np.ndarray:
        p = check_states(points, self.problem.dim, "points")
        with jax.enable_x64(True):
            return _blocked(self.value_fn(), [p], min(len(p), _block_rows(self.features.count * 4)))[0]


def _block_rows(floats_per_row: int) -> int:
    return int(max(1, min(4096, BLOCK_BYTES // (8 * max(1, floats_per_row)))))


def solve_features(problem, states, degree: int = 2, *, key: jax.Array | None = None,
                   wall_points_count: int | None = None, wall_weight: float = 1.0,
                   max_bytes: float | None = None) -> FeatureSolution:
    """Least squares with monomial features: min_θ Σ_i ((γ − L)V_θ(s_i) − ρ̄(s_i))² (+ the Neumann
    rows w·n_j·D∇V_θ(b_j) on a Box), V_θ = θᵀφ, φ the monomials of total degree ≤ ``degree``.

    Quadratic features contain the LQ value sᵀPs + c, so on an LQ problem the residual vanishes and θ
    is the closed form up to round-off (tested at d = 50).

    Args:
      problem: a :class:`hjb_toolkit.FixedPolicyProblem` (true or fitted).
      states: (m, d) states from ν, or a sampler ``key -> (m, d)`` (then ``key`` is needed).
      degree: total degree k ≥ 0 of the monomials (p = C(d + k, k) features, m ≥ p needed).
      key: jax PRNG key, for a sampler and for the wall points.
      wall_points_count: Neumann rows on a Box (default max(64, m/4); ignored on RealSpace).
      wall_weight: weight w > 0 of the Neumann rows.
      max_bytes: memory allowed to the design (default: the available memory, :func:`available_bytes`).

    Raises:
      ValueError: a degree or state count that does not fit (one line, before allocating), bad shapes.
    """
    t0 = time.perf_counter()
    problem = _check_problem(problem)
    degree = _check_int("degree", degree, 0)
    wall_weight = _check_real("wall_weight", wall_weight)
    d = problem.dim
    p_count = feature_count(d, degree)
    if p_count > 10 ** 8:  # the exponents alone would not fit; refuse before drawing anything
        check_feature_design(p_count, 0, d, degree, max_bytes)
    s = draw_states(states, key, d)
    m = s.shape[0]
    on_box = isinstance(problem.domain, Box)
    n_wall = 0
    if on_box:
        n_wall = _default_wall_points(problem.domain, m) if wall_points_count is None else \
            _check_int("wall_points_count", wall_points_count, 0)
    check_feature_design(m, n_wall, d, degree, max_bytes)
    phi = monomial_features(d, degree)
    p = phi.count
    block = _block_rows(p * (degree + 4))
    a = np.empty((m + n_wall, p), np.float64)  # the design, filled in place (checked above)
    y = np.zeros(m + n_wall, np.float64)
    with jax.enable_x64(True):
        _blocked(_feature_row(problem, phi), [s], min(m, block), out=[a[:m], y[:m]])
        if n_wall:
            wkey = jax.random.PRNGKey(0) if key is None else jax.random.fold_in(key, 1)
            b, n = (np.asarray(v) for v in wall_points(problem.domain, wkey, n_wall))
            _blocked(_wall_row(problem, phi), [b, n], min(n_wall, block), out=[a[m:]])
            a[m:] *= wall_weight
    t_rows = time.perf_counter()
    if not np.all(np.isfinite(a)) or not np.all(np.isfinite(y)):
        raise ValueError("the design is not finite at some state: the coefficients (or chol D) are NaN or inf there")
    scale = np.sqrt(np.maximum((a * a).sum(axis=0), 1e-300))
    a /= scale  # column scaling (monomials of different degree differ by orders of magnitude)
    coef, _, rank, _ = scipy.linalg.lstsq(a, y, lapack_driver="gelsy", check_finite=False)
    resid = a[:m] @ coef - y[:m]
    coef = coef / scale
    t1 = time.perf_counter()
    return FeatureSolution(problem=problem, features=phi, degree=degree, coef=np.asarray(coef, np.float64),
                           n_states=m, n_wall=n_wall, residual_rms=float(np.sqrt(np.mean(resid ** 2))),
                           rank=int(rank), seconds=dict(rows=t_rows - t0, solve=t1 - t_rows, total=t1 - t0))


# ----------------------------------------------------------------------------- traces and residuals

def exact_half_trace(value: Callable, s: jax.Array, sigma: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(∇V(s), ½ tr(σᵀ∇²V(s)σ)) by forward-over-reverse: ∇V linearised once, then d jvps of ∇V along
    the columns σ_l; (1 + d) gradient-sized passes, no d×d Hessian of V is formed beyond σᵀ∇²Vσ's
    diagonal terms."""
    grad, hvp = jax.linearize(jax.grad(value), s)
    h_sigma = jax.vmap(hvp)(sigma.T)  # (d, d): row l = ∇²V σ_l
    return grad, 0.5 * jnp.sum(h_sigma * sigma.T)


def hutchinson_half_trace(value: Callable, s: jax.Array, sigma: jax.Array, key: jax.Array,
                          probes: int) -> tuple[jax.Array, jax.Array]:
    """(∇V(s), an unbiased estimate of ½ tr(σᵀ∇²Vσ)): ½ mean_k (σz_k)ᵀ∇²V(σz_k), z_k Rademacher
    (E zzᵀ = I); ``probes`` Hessian-vector products."""
    grad, hvp = jax.linearize(jax.grad(value), s)
    z = jax.random.rademacher(key, (probes, s.shape[0]), dtype=s.dtype)
    u = z @ sigma.T  # rows σ z_k
    return grad, 0.5 * jnp.mean(jnp.sum(jax.vmap(hvp)(u) * u, axis=1))


def _resolve_trace(trace: str, dim: int) -> str:
    if trace not in TRACES:
        raise ValueError(f"trace must be one of {', '.join(TRACES)}, got {trace!r}")
    if trace == "auto":
        return "exact" if dim <= EXACT_TRACE_MAX_DIM else "hutchinson"
    return trace


def hjb_residual(problem, value: Callable, points, *, trace: str = "exact", key: jax.Array | None = None,
                 probes: int = 4) -> np.ndarray:
    """(γ − L)V − ρ̄ at points (m, d) → (m,) float64, for V a jax function of one state, with the
    trace term exact (forward-over-reverse) or a Hutchinson estimate (``key``, ``probes``)."""
    problem = _check_problem(problem)
    p = check_states(points, problem.dim, "points")
    mode = _resolve_trace(trace, problem.dim)
    if mode == "hutchinson" and key is None:
        raise ValueError("key must be a jax PRNG key for trace='hutchinson'")
    probes = _check_int("probes", probes, 1)
    with jax.enable_x64(True):
        keys = jax.random.split(jax.random.PRNGKey(0) if key is None else key, p.shape[0])
        r = jax.jit(jax.vmap(_pointwise_residual(problem, value, mode, probes)))(jnp.asarray(p), keys)
        return np.asarray(r, np.float64)


def _pointwise_residual(problem: FixedPolicyProblem, value: Callable, mode: str, probes: int):
    g = problem.discount_rate

    def r(s, k):
        sigma = _cholesky(problem.diffusion(s))
        if mode == "exact":
            grad, half_tr = exact_half_trace(value, s, sigma)
        else:
            grad, half_tr = hutchinson_half_trace(value, s, sigma, k, probes)
        return g * value(s) - jnp.dot(problem.drift(s), grad) - half_tr - problem.reward_rate(s)

    return r


# ----------------------------------------------------------------------------- network

class ValueMLP(nn.Module):
    """z (d,) → (): Dense layers of ``hidden`` widths with a smooth ``activation``, then Dense(1);
    with ``quadratic``, plus a trainable quadratic form zᵀWz (W (d, d), initialised to 0): the
    growth of a value under a confining drift, which a tanh MLP only approximates on ν's support."""

    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"
    dtype: Any = jnp.float64
    quadratic: bool = False

    @nn.compact
    def __call__(self, z):
        act = ACTIVATIONS[self.activation]
        x = z
        for width in self.hidden:
            x = act(nn.Dense(width, dtype=self.dtype, param_dtype=self.dtype)(x))
        out = nn.Dense(1, dtype=self.dtype, param_dtype=self.dtype)(x)[..., 0]
        if self.quadratic:
            w = self.param("quadratic", nn.initializers.zeros, (z.shape[-1], z.shape[-1]), self.dtype)
            out = out + jnp.einsum("...i,ij,...j->...", z, w, z)
        return out


@dataclass(frozen=True, eq=False)
class NetworkSolution:
    """V_θ(s) = v₀ + v_s·MLP_θ((s − c)/w), the residual-minimisation solution; call it on points
    (m, d) → (m,) float64.

    Fields:
      problem: the problem solved.
      module: the :class:`ValueMLP`; params: its parameters θ.
      center c, width w (d,), offset v₀, scale v_s: the fixed normalisations.
      trace: ``"exact"`` or ``"hutchinson"`` (the mode used; ``probes`` per estimate).
      history: ``{"step", "loss", "phase"}`` lists, one entry per chunk (loss: the normalised
        objective mean r²/v_s² (+ walls), for Hutchinson its unbiased estimate).
      seconds: ``adam``, ``lbfgs``, ``total`` (compilation included).
      dtype: ``"float64"`` or ``"float32"``.
    """

    problem: FixedPolicyProblem
    module: ValueMLP
    params: Any
    center: np.ndarray
    width: np.ndarray
    offset: float
    scale: float
    trace: str
    probes: int
    history: dict
    seconds: dict
    dtype: str = "float64"
    info: dict = field(default_factory=dict)

    def value_fn(self) -> Callable[[jax.Array], jax.Array]:
        """V_θ as a jax function of one state s (d,) → () (float64 under x64)."""
        return _value_fn(self.module, self.params, self.center, self.width, self.offset, self.scale)

    def __call__(self, points) -> np.ndarray:
        p = check_states(points, self.problem.dim, "points")
        with jax.enable_x64(self.dtype == "float64"):
            dt = jnp.float64 if self.dtype == "float64" else jnp.float32
            f = jax.jit(jax.vmap(self.value_fn()))
            return np.concatenate([np.asarray(f(jnp.asarray(p[i:i + 8192], dt)), np.float64)
                                   for i in range(0, len(p), 8192)])


def _value_fn(module, params, center, width, offset, scale):
    def v(s):
        c = jnp.asarray(center, s.dtype)
        w = jnp.asarray(width, s.dtype)
        return offset + scale * module.apply(params, (s - c) / w)

    return v


def _normalisation(problem: FixedPolicyProblem, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Input centre/width (the states' mean and std, floored) and output offset/scale (the mean and
    std of ρ̄/γ on the states, the value of "staying put"; its std floored at 1e-3·(|mean| + 1e-12))."""
    center = s.mean(axis=0)
    width = np.maximum(s.std(axis=0), 1e-6 * (np.abs(center) + 1.0))
    with jax.enable_x64(True):  # ρ̄ alone (problem.coefficients would also build div D: d³ per state)
        rho = np.asarray(jax.jit(jax.vmap(problem.reward_rate))(jnp.asarray(s[:4096], jnp.float64)))
    rho = rho / problem.discount_rate
    offset = float(rho.mean())
    scale = float(max(rho.std(), 1e-3 * (abs(offset) + 1e-12), 1e-12))
    return center, width, offset, scale


def solve_network(problem, states, *, key: jax.Array, hidden: Sequence[int] = (64, 64), activation: str = "tanh",
                  quadratic: bool = True,
                  steps: int = 2000, batch_size: int = 256, learning_rate: float = 3e-3,
                  final_learning_rate: float = 3e-5, lbfgs_steps: int = 0, lbfgs_states: int = 2048,
                  trace: str = "auto", probes: int = 4, wall_points_count: int | None = None,
                  wall_weight: float = 1.0, dtype: str = "float64", chunk: int = 250,
                  callback: Callable[[dict], None] | None = None) -> NetworkSolution:
    """Residual minimisation E_ν[((γ − L)V_θ − ρ̄)²] (+ w·E[(n·D∇V_θ)²] on the walls of a Box) with
    an MLP V_θ: Adam with a cosine-decayed step size, then L-BFGS on a fixed set of states.

    Args:
      problem: a :class:`hjb_toolkit.FixedPolicyProblem` (true or fitted).
      states: (m, d) states from ν (each Adam step takes ``batch_size`` of them at random), or a
        jax-traceable sampler ``key -> (b, d)`` (called afresh at every step: its b is the batch).
      key: jax PRNG key (initialisation, batches, probes, wall points): same key, same result.
      hidden, activation: the MLP (``tanh`` or ``softplus``: twice differentiable).
      quadratic: add a trainable quadratic form zᵀWz of the normalised state to the MLP (default):
        on the d = 10 LQ test problem 2000 Adam steps reach a relative error 1.3e-3 with it and
        1.7e-2 (3000 steps) without.
      steps: Adam steps (≥ 0); learning_rate → final_learning_rate by cosine decay.
      lbfgs_steps: L-BFGS iterations after Adam (0, the default: none) on ``lbfgs_states`` states
        (the first ones of the array, or one draw of the sampler) and fixed wall points and probes.
        Measured: on the d = 10 LQ problem 300 L-BFGS steps on 1024 fixed states drove the training
        loss from 3e-2 to 1.4e-4 and ended at an error of 2.7e-2 against the closed form, worse than
        3000 Adam steps alone (1.7e-2): the network fits the residual on the fixed states, not V
        elsewhere; on statediff2d they did not lower the loss below Adam's plateau. Use it with many states (≫ the parameter count).
      trace: ``"exact"``, ``"hutchinson"`` or ``"auto"`` (exact up to d = :data:`EXACT_TRACE_MAX_DIM`).
      probes: Rademacher probes per Hutchinson estimate (two independent estimates per state).
      wall_points_count: Neumann penalty points per step on a Box (default max(64, batch/4)).
      wall_weight: weight w > 0 of the Neumann penalty.
      dtype: ``"float64"`` (default) or ``"float32"`` (faster, for timing; the accuracy floor is
        then ≈ 1e-4 relative).
      chunk: steps per jitted scan; ``callback`` gets ``{"phase", "step", "loss", "seconds"}`` after
        each chunk (progress of long fits).

    Returns:
      A :class:`NetworkSolution`.
    """
    t0 = time.perf_counter()
    problem = _check_problem(problem)
    d = problem.dim
    try:
        hidden = tuple(int(h) for h in hidden)
    except (TypeError, ValueError):
        raise ValueError(f"hidden must be a sequence of positive integers, got {hidden!r}") from None
    if not hidden or min(hidden) < 1:
        raise ValueError(f"hidden must be a non-empty sequence of positive integers, got {hidden!r}")
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)} (smooth), got {activation!r}")
    if dtype not in ("float64", "float32"):
        raise ValueError(f"dtype must be 'float64' or 'float32', got {dtype!r}")
    steps = _check_int("steps", steps, 0)
    lbfgs_steps = _check_int("lbfgs_steps", lbfgs_steps, 0)
    batch_size = _check_int("batch_size", batch_size, 1)
    lbfgs_states = _check_int("lbfgs_states", lbfgs_states, 1)
    probes = _check_int("probes", probes, 1)
    chunk = _check_int("chunk", chunk, 1)
    learning_rate = _check_real("learning_rate", learning_rate)
    final_learning_rate = _check_real("final_learning_rate", final_learning_rate)
    wall_weight = _check_real("wall_weight", wall_weight)
    mode = _resolve_trace(trace, d)
    x64 = dtype == "float64"
    dt = jnp.float64 if x64 else jnp.float32
    sampler = states if callable(states) else None
    k_init, k_norm, k_train, k_lbfgs = jax.random.split(key, 4)
    s_all = draw_states(states, k_norm, d)  # the array, or one draw of the sampler (normalisation, L-BFGS)
    center, width, offset, scale = _normalisation(problem, s_all)
    on_box = isinstance(problem.domain, Box)
    batch = batch_size if sampler is None else s_all.shape[0]
    n_wall = 0
    if on_box:
        n_wall = _default_wall_points(problem.domain, batch) if wall_points_count is None else \
            _check_int("wall_points_count", wall_points_count, 0)
    module = ValueMLP(hidden, activation, dt, bool(quadratic))
    g = problem.discount_rate
    inv_scale2 = 1.0 / scale ** 2

    with jax.enable_x64(x64):
        params = module.init(k_init, jnp.zeros((d,), dt))
        data = jnp.asarray(s_all, dt)

        def value_of(prm):
            return _value_fn(module, prm, center, width, offset, scale)

        def residual_terms(prm, s, k):
            v = value_of(prm)
            sigma = _cholesky(problem.diffusion(s))
            base = g * v(s) - problem.reward_rate(s)
            if mode == "exact":
                grad, half_tr = exact_half_trace(v, s, sigma)
                r = base - jnp.dot(problem.drift(s), grad) - half_tr
                return r * r
            ka, kb = jax.random.split(k)
            grad, tr_a = hutchinson_half_trace(v, s, sigma, ka, probes)
            _, tr_b = hutchinson_half_trace(v, s, sigma, kb, probes)
            r0 = base - jnp.dot(problem.drift(s), grad)
            return (r0 - tr_a) * (r0 - tr_b)  # E = r² (independent probes)

        def wall_term(prm, b, n):
            flux = jnp.dot(n, problem.diffusion(b) @ jax.grad(value_of(prm))(b))
            return flux * flux

        def loss(prm, s, keys, b, n):
            out = jnp.mean(jax.vmap(residual_terms, (None, 0, 0))(prm, s, keys)) * inv_scale2
            if n_wall:
                out = out + wall_weight * jnp.mean(jax.vmap(wall_term, (None, 0, 0))(prm, b, n)) * inv_scale2
            return out

        def draw(k):
            ks, kp, kw = jax.random.split(k, 3)
            if sampler is None:
                s = data[jax.random.randint(ks, (batch,), 0, data.shape[0])]
            else:
                s = jnp.asarray(sampler(ks), dt)
            keys = jax.random.split(kp, s.shape[0])
            if n_wall:
                b, n = wall_points(problem.domain, kw, n_wall, dt)
            else:
                b = n = jnp.zeros((0, d), dt)
            return s, keys, b, n

        history = {"phase": [], "step": [], "loss": []}

        def record(phase, step, value):
            history["phase"].append(phase)
            history["step"].append(int(step))
            history["loss"].append(float(value))
            if callback is not None:
                callback({"phase": phase, "step": int(step), "loss": float(value),
                          "seconds": time.perf_counter() - t0})

        # --- Adam
        schedule = optax.cosine_decay_schedule(learning_rate, max(steps, 1), final_learning_rate / learning_rate)
        adam = optax.adam(schedule)
        opt_state = adam.init(params)

        @jax.jit
        def adam_chunk(prm, st, k, n_steps):
            # fori_loop with a traced trip count: one compilation whatever the chunk's length
            def body(i, carry):
                prm_, st_, total = carry
                val, grads = jax.value_and_grad(loss)(prm_, *draw(jax.random.fold_in(k, i)))
                upd, st_ = adam.update(grads, st_, prm_)
                return optax.apply_updates(prm_, upd), st_, total + val
            prm, st, total = jax.lax.fori_loop(0, n_steps, body, (prm, st, jnp.zeros((), dt)))
            return prm, st, total / n_steps

        done = 0
        while done < steps:
            n = min(chunk, steps - done)
            params, opt_state, val = adam_chunk(params, opt_state, jax.random.fold_in(k_train, done), n)
            done += n
            record("adam", done, val)
            if not np.isfinite(float(val)):
                raise FloatingPointError(f"the residual loss is not finite after {done} Adam steps; lower "
                                         f"learning_rate (got {learning_rate:g})")
        t_adam = time.perf_counter()

        # --- L-BFGS on fixed states, probes and wall points
        if lbfgs_steps:
            s_fix = data[:lbfgs_states]
            kp, kw = jax.random.split(k_lbfgs)
            keys_fix = jax.random.split(kp, s_fix.shape[0])
            if n_wall:
                b_fix, n_fix = wall_points(problem.domain, kw, max(n_wall, s_fix.shape[0] // 4), dt)
            else:
                b_fix = n_fix = jnp.zeros((0, d), dt)

            def fixed_loss(prm):
                return loss(prm, s_fix, keys_fix, b_fix, n_fix)

            lbfgs = optax.lbfgs()
            lstate = lbfgs.init(params)
            vg = optax.value_and_grad_from_state(fixed_loss)

            @jax.jit
            def lbfgs_chunk(prm, st, n_steps):
                def body(i, carry):
                    prm_, st_, _ = carry
                    val, grads = vg(prm_, state=st_)
                    upd, st_ = lbfgs.update(grads, st_, prm_, value=val, grad=grads, value_fn=fixed_loss)
                    return optax.apply_updates(prm_, upd), st_, val
                return jax.lax.fori_loop(0, n_steps, body, (prm, st, jnp.zeros((), dt)))

            done = 0
            while done < lbfgs_steps:
                n = min(chunk, lbfgs_steps - done)
                new_params, new_state, val = lbfgs_chunk(params, lstate, n)
                if not np.isfinite(float(val)):
                    break  # keep the last finite iterate (a line search that failed)
                params, lstate = new_params, new_state
                done += n
                record("lbfgs", done, val)
        t_end = time.perf_counter()

    return NetworkSolution(problem=problem, module=module, params=params, center=center, width=width,
                           offset=offset, scale=scale, trace=mode, probes=probes, history=history,
                           seconds=dict(adam=t_adam - t0, lbfgs=t_end - t_adam, total=t_end - t0), dtype=dtype,
                           info=dict(batch=batch, wall_points=n_wall, steps=steps, lbfgs_steps=lbfgs_steps))


__all__ = ["ACTIVATIONS", "EXACT_TRACE_MAX_DIM", "FeatureSolution", "MonomialFeatures", "NetworkSolution", "TRACES",
           "ValueMLP", "available_bytes", "check_feature_design", "check_states", "draw_states",
           "exact_half_trace", "feature_count", "feature_memory_bytes", "hjb_residual", "hutchinson_half_trace",
           "monomial_features", "solve_features", "solve_network", "wall_points"]
