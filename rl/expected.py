"""The expected learning dynamics of a critic loss with linear features, computed exactly.

For a fixed-policy problem, a critic loss of :mod:`rl.losses`, a time step Δt, a linear value
V_θ(s) = θ·φ(s) and a state distribution ν (weighted points), the expected semi-gradient is

    g(θ) = E_{s~ν} E_{s′|s}[∇_θ loss(θ; s, s′)] = A θ − b,

affine in θ because the target is held fixed (stop-gradient) and V_θ is linear in θ. A and b
are computed from the project's REAL loss functions — g(θ) by ``jax.grad`` of the loss, then
b = −g(0) and A e_j = g(e_j) − g(0) (exact for an affine g; ``jax.jacfwd`` would miss the target's
θ, which the loss holds under ``stop_gradient``) — so this module checks the implementation, not a
re-derivation of it.

The expectation over s′ is exact in the increment: one Euler–Maruyama step
s′ = s + μ̄(s)Δt + √Δt·chol(D(s))ξ with Gauss–Hermite nodes in ξ ~ N(0, I_n) (a tensor rule),
mapped through the simulator's own mirror reflection (:func:`hjb_toolkit.simulate.reflect`) on a
box. Without walls the rule is exact for polynomial features once it has (degree + 3)/2 nodes
per axis (the semi-gradient is a polynomial of degree ≤ degree + 2 in ξ); across a wall the
reflected map is only piecewise smooth and the rule is a (very accurate) quadrature.

Each row (s, s′) is one batch of size 1 of the loss, weighted by ν(s) times the node weight, so
the masked means inside the losses are untouched. Batches follow the project-wide keys, built
from ``LossSpec.needs``:

- ``transition``: ``obs``, ``next_obs``, ``reward`` (= ρ̄(s)Δt), ``terminal`` (0), ``successor`` (1);
- ``previous``: also ``prev_obs`` = s_{t−1} (drawn from ν) and ``prev_successor`` (1); the
  expectation is over two independent increments s_{t−1} → s_t → s_{t+1} (so ``obs`` is ν pushed
  one step);
- ``two-successors``: also ``next_obs2``, ``reward2``, ``successor2``: an independent second
  successor of ``obs`` (two independent increments);
- ``model``: also ``drift`` = μ̄(s)Δt (n,) and ``diffusion`` = D(s)Δt (n, n).

Every row also carries the simulator's reflection marks (``reflected``, ``prev_reflected``,
``reflected2``: 1.0 where that increment's Euler–Maruyama point left the box), so a loss's
``mask_reflected`` option is analysed as fit_value runs it. With masking the integrand jumps where
the increment crosses a wall: on point masses next to a wall Gauss–Hermite is then only good to a
few per cent (more nodes do not converge quickly), while over a spread ν (fit_states) the jumps
average out (iv-dTD's rate on ou1d, degree 6, Δt = 0.01: −0.098 with 10 nodes, −0.089 with 20).

:func:`least_squares_system` gives the exact systems of ``rl.least_squares`` (LSTD, PhiBE-1/2,
the iv/ds normal equations); PhiBE-1 is naive-dTD's system rescaled, PhiBE-2 is built from two
increments.

What is reported (:class:`ExpectedDynamics`):

- the fixed point θ* of A θ = b; where A is singular, the one the expected flow reaches from
  θ(0) = 0, with the null spaces of A (dTD: its prediction ∇V·Δs + ½ΔsᵀHΔs does not see the
  constant, so no gradient moves the level of V: A has a zero row, a left null vector that is the
  constant function);
- its errors against V^π through :func:`hjb_toolkit.errors.value_errors` on ν (relative, centred,
  h1);
- the spectrum of A and of G⁻¹A, G = E_ν[φφᵀ] the Gram matrix.

Normalisation (stated once, used everywhere): the loss is in the paper's discrete units
(``rl.losses``, as PPO's critic uses it, NOT fit_value's 1/Δt rescaling), and one update of
unit step is taken per transition, i.e. per Δt of simulated time. The expected update of V is
then V̇ = −Π G⁻¹(Aθ − b)/Δt per unit of simulated time, so

- ``rate`` = min Re λ(G⁻¹A)/Δt over the non-null eigenvalues: the rate of the expected flow
  per unit of simulated time, independent of the basis of the feature span. TD's and dTD's
  rates stay O(1) as Δt → 0 (their expected gradients are O(Δt)); naive-dTD's and the other
  O(Δt²) losses' rates vanish like Δt (their signal per sample is O(Δt²)).
- ``eta_max`` = min 2 Re λ/|λ|² over the eigenvalues λ of A: plain expected SGD
  θ ← θ − η(Aθ − b) in these units is stable iff η < eta_max (0 if some Re λ < 0);
- ``contraction`` = −log max|1 − ηλ| at η = eta_max/2: the e-folds per update of the slowest
  mode at half the largest stable step, independent of how the loss is scaled.

The null directions (eigenvalue 0) neither grow nor decay: they are excluded from the rate and
the step bound and reported separately.
"""

from __future__ import annotations

import functools
import itertools
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit.domain import Box, RealSpace
from hjb_toolkit.errors import value_errors
from hjb_toolkit.identify import monomial_exponents
from hjb_toolkit.problem import FixedPolicyProblem
from hjb_toolkit.sde import gauss_hermite
from hjb_toolkit.simulate import check_dt, make_kernel, reflect
from rl import losses as L
from rl.evaluation import FitConfig

_DEFAULT_NODES = {1: 10, 2: 6, 3: 4}
"""Gauss–Hermite nodes per axis by dimension (exact for polynomial features of degree ≤ 2q − 3
without walls: 17 in 1-D, 9 in 2-D, 5 in 3-D)."""
_NULL_RTOL = 1e-9
"""A singular value (or |eigenvalue|) below this times the largest counts as zero."""
_CACHE_SIZE = 64
"""Compiled row builders and chunk programs kept (per problem/loss/features; Δt is traced)."""
_CHUNK_ENTRIES = 4_000_000
"""Rows per jitted chunk ≈ this / p²: bounds the (p + 1, rows, p) per-row gradients held at once."""


# ---------------------------------------------------------------------------------------------
# Inputs: features and states


@dataclass(frozen=True)
class FeatureMap:
    """A linear feature map V_θ(s) = θ·φ(s).

    Fields:
      fn: ``s (n,) -> (p,)`` in ``jax.numpy``, twice differentiable in s where the losses need it
        (the dTD terms use ∇φ and ∇²φ along Δs).
      size: p.
      dim: n.
      label: a short description (e.g. "polynomials, degree 4").
    """

    fn: Callable[[jax.Array], jax.Array]
    size: int
    dim: int
    label: str = ""

    def __call__(self, points) -> np.ndarray:
        """φ at points (m, n) → (m, p) float64 NumPy."""
        p = _check_points(points, self.dim, "points")
        with jax.enable_x64(True):
            return np.asarray(jax.vmap(self.fn)(jnp.asarray(p)), np.float64)


def polynomial_features(domain, degree: int) -> FeatureMap:
    """All monomials of total degree ≤ ``degree`` in the scaled coordinates x = (s − centre)/half-width
    of a box (x ∈ [−1, 1]ⁿ, for conditioning), constant first.

    Args:
      domain: a :class:`Box` (its centre and half-widths scale the coordinates) or
        :class:`RealSpace` (unscaled coordinates).
      degree: ≥ 1.
    """
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 1:
        raise ValueError(f"degree must be an integer >= 1, got {degree!r}")
    if not isinstance(domain, (Box, RealSpace)):
        raise TypeError(f"domain must be a Box or RealSpace, got {type(domain).__name__}")
    n = domain.dim
    exps = monomial_exponents(n, degree)  # the model side's one list of monomials (graded order)
    powers = exps.astype(np.float64)  # (p, n)
    if isinstance(domain, Box):
        centre, half = np.asarray(domain.center), 0.5 * np.asarray(domain.widths)
    else:
        centre, half = np.zeros(n), np.ones(n)

    def fn(s):
        x = (s - jnp.asarray(centre, s.dtype)) / jnp.asarray(half, s.dtype)
        # x**0 = 1 also at x = 0, and its derivative is 0 there (jnp.power is not).
        return jnp.prod(jnp.stack([_int_power(x[i], powers[:, i]) for i in range(n)]), axis=0)

    return FeatureMap(fn=fn, size=len(exps), dim=n, label=f"polynomials, degree {degree}")


def _int_power(x, exponents: np.ndarray):
    """x^k for each integer k in ``exponents`` (p,), by repeated products (smooth at x = 0)."""
    top = int(exponents.max())
    pows = [jnp.ones_like(x)]
    for _ in range(top):
        pows.append(pows[-1] * x)
    return jnp.stack([pows[int(k)] for k in exponents])


@dataclass(frozen=True)
class StateDistribution:
    """ν as weighted points: ``points`` (m, n) float64, ``weights`` (m,) non-negative, summing to 1."""

    points: np.ndarray
    weights: np.ndarray
    source: str = ""

    def __post_init__(self):
        p = np.asarray(self.points, np.float64)
        if p.ndim != 2 or p.shape[0] < 1:
            raise ValueError(f"points must have shape (m, n) with m >= 1, got {p.shape}")
        w = np.asarray(self.weights, np.float64).reshape(-1)
        if w.shape != (p.shape[0],) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError(f"weights must be {p.shape[0]} finite non-negative numbers, not all zero")
        if not np.all(np.isfinite(p)):
            raise ValueError("points must be finite")
        object.__setattr__(self, "points", p)
        object.__setattr__(self, "weights", w / w.sum())


def fit_states(problem: FixedPolicyProblem, dt: float, *, seed: int = 0, config: FitConfig | None = None,
               max_points: int = 2000) -> StateDistribution:
    """The states ``rl.evaluation.fit_value`` trains on, thinned to at most ``max_points``.

    fit_value simulates ``config.n_paths`` paths of ``config.n_steps`` steps started uniformly in
    the box and draws its minibatches uniformly from every transition; this reproduces that
    collection (same keys, float32 as there) and keeps a uniform random subset of ``max_points``
    of its states (:func:`thinned_indices`), equally weighted: an unbiased sample of the law the
    minibatches are drawn from.
    """
    dt = check_dt(dt)
    if not isinstance(problem, FixedPolicyProblem) or not isinstance(problem.domain, Box):
        raise ValueError("fit_states needs a FixedPolicyProblem on a Box (fit_value starts paths uniformly in the box)")
    if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)) or max_points < 1:
        raise ValueError(f"max_points must be an integer >= 1, got {max_points!r}")
    config = FitConfig() if config is None else config
    box = problem.domain
    kernel = _kernel(problem, config.n_steps)
    # float32 as in fit_value (whatever the caller's x64 setting); JAX warns once per float64
    # constant of the problem that it truncates, which is intended here as there.
    with jax.enable_x64(False), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Explicitly requested dtype float64")
        k_init, k_data, _, _ = jax.random.split(jax.random.PRNGKey(int(seed)), 4)
        lower = jnp.asarray(box.lower, jnp.float32)
        width = jnp.asarray(box.widths, jnp.float32)
        s0 = lower + width * jax.random.uniform(k_init, (config.n_paths, box.dim), jnp.float32)
        obs = np.asarray(kernel(k_data, s0, jnp.float32(dt)).as_batch()["obs"], np.float64)
    pts = obs[thinned_indices(obs.shape[0], max_points, seed)]
    return StateDistribution(pts, np.ones(len(pts)), source=f"fit_value states (seed {seed}, Δt={dt:g}, "
                                                            f"{config.n_paths}×{config.n_steps}, {len(pts)} at random)")


def thinned_indices(n: int, max_points: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of a uniform random subset of ``min(n, max_points)`` of ``range(n)``.

    Not every k-th row: the rows are path-major (`hjb_toolkit.simulate`), so a stride that divides
    the steps per path keeps the same few times of every path (k = 100 of 1000 × 100 kept only
    the initial, uniform states) and ν would not be the law fit_value trains on.
    """
    if n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng(int(seed)).choice(n, size=max_points, replace=False))


@functools.lru_cache(maxsize=_CACHE_SIZE)
def _kernel(problem: FixedPolicyProblem, n_steps: int):
    """fit_value's jitted simulation kernel (Δt traced: one compilation per problem and shape)."""
    return jax.jit(make_kernel(problem, n_steps))


def uniform_states(domain: Box, points_per_axis: int) -> StateDistribution:
    """ν = the uniform law on a box, as a tensor midpoint rule with ``points_per_axis`` points per axis."""
    if not isinstance(domain, Box):
        raise TypeError(f"domain must be a Box, got {type(domain).__name__}")
    if isinstance(points_per_axis, bool) or not isinstance(points_per_axis, (int, np.integer)) or points_per_axis < 1:
        raise ValueError(f"points_per_axis must be an integer >= 1, got {points_per_axis!r}")
    axes = [lo + (np.arange(points_per_axis) + 0.5) * (hi - lo) / points_per_axis
            for lo, hi in zip(domain.lower, domain.upper)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, domain.dim)
    return StateDistribution(pts, np.ones(len(pts)), source=f"uniform midpoint rule, {points_per_axis}^{domain.dim}")


# ---------------------------------------------------------------------------------------------
# Quadrature rows


def _step(problem: FixedPolicyProblem, s, xi, dt):
    """One Euler–Maruyama step of the simulator (hjb_toolkit.simulate), reflected on a box:
    (s′, 1.0 where the raw point left the box and was mirrored back, else 0.0)."""
    chol = jnp.linalg.cholesky(problem.diffusion(s))
    s_next = s + problem.drift(s) * dt + jnp.sqrt(dt) * (chol @ xi)
    if isinstance(problem.domain, Box):
        lo, hi = jnp.asarray(problem.domain.lower), jnp.asarray(problem.domain.upper)
        hit = jnp.any((s_next < lo) | (s_next > hi))
        return reflect(s_next, lo, hi), hit.astype(s.dtype)
    return s_next, jnp.zeros((), s.dtype)


def _row(problem: FixedPolicyProblem, needs: str, x, xis, dt) -> dict:
    """One batch row (every key the loss needs, and the reflection marks of rl.losses) from a state
    x of ν and its increments."""
    zero = jnp.zeros((), x.dtype)
    if needs == "previous":
        prev, (s, prev_hit) = x, _step(problem, x, xis[0], dt)
        s_next, hit = _step(problem, s, xis[1], dt)
    else:
        prev, s, prev_hit = None, x, zero
        s_next, hit = _step(problem, s, xis[0], dt)
    one = jnp.ones((), x.dtype)
    row = {"obs": s, "next_obs": s_next, "reward": problem.reward_rate(s) * dt, "terminal": zero, "successor": one,
           "reflected": hit, "prev_reflected": prev_hit}
    if needs == "previous":
        row.update(prev_obs=prev, prev_successor=one)
    elif needs == "two-successors":
        s2, hit2 = _step(problem, s, xis[1], dt)
        row.update(next_obs2=s2, reward2=row["reward"], successor2=one, reflected2=hit2)
    elif needs == "model":
        row.update(drift=problem.drift(s) * dt, diffusion=problem.diffusion(s) * dt)
    return row


def increments_per_row(needs: str) -> int:
    """How many independent increments one row of a loss with these ``needs`` uses (1 or 2)."""
    if needs not in L.NEEDS:
        raise ValueError(f"needs must be one of {L.NEEDS}, got {needs!r}")
    return 2 if needs in ("previous", "two-successors") else 1


def build_rows(problem: FixedPolicyProblem, needs: str, states: StateDistribution, dt: float,
               nodes_per_axis: int | None = None) -> tuple[dict, np.ndarray]:
    """Every quadrature row: (batch dict of arrays with leading dimension R, weights (R,)).

    R = m·Q^k with m states, Q = q^n Gauss–Hermite nodes and k = :func:`increments_per_row`.
    """
    dt = check_dt(dt)
    n = problem.dim
    q = _nodes(n, nodes_per_axis)
    xi, wq = gauss_hermite(q, n)  # the averaging's tensor rule (hjb_toolkit.sde), in the increment
    k = increments_per_row(needs)
    combos = list(itertools.product(range(len(wq)), repeat=k))
    xis = np.stack([np.stack([xi[c] for c in combo]) for combo in combos])  # (Q^k, k, n)
    wx = np.array([np.prod([wq[c] for c in combo]) for combo in combos])
    m = states.points.shape[0]
    X = np.repeat(states.points, len(wx), axis=0)
    XI = np.tile(xis, (m, 1, 1))
    W = np.outer(states.weights, wx).reshape(-1)
    with jax.enable_x64(True):
        rows = _row_fn(problem, needs)(jnp.asarray(X), jnp.asarray(XI), jnp.asarray(dt))
        rows = {key: np.asarray(v, np.float64) for key, v in rows.items()}
    return rows, W


@functools.lru_cache(maxsize=_CACHE_SIZE)
def _row_fn(problem: FixedPolicyProblem, needs: str):
    """The jitted, vmapped :func:`_row` (Δt traced: one compilation per problem, needs and shape)."""
    return jax.jit(jax.vmap(lambda x, z, dt: _row(problem, needs, x, z, dt), in_axes=(0, 0, None)))


# ---------------------------------------------------------------------------------------------
# The expected system A θ − b


def _resolve_loss(loss, beta) -> tuple[str, Callable, str]:
    """(name, loss function, needs) from a registry name or an unregistered :class:`LossSpec`."""
    if isinstance(loss, L.LossSpec):
        if loss.takes_beta and beta is None:
            raise ValueError(f"loss {loss.name!r} needs beta in [0, 1] (the dTD weight)")
        return loss.name, loss.build(beta if loss.takes_beta else None), loss.needs
    if not isinstance(loss, str):
        raise TypeError(f"loss must be a registered loss name or an rl.losses.LossSpec, got {type(loss).__name__}")
    spec = L.spec(loss)  # ValueError listing the valid names
    return loss, L.get(loss, beta), spec.needs


def expected_system(problem: FixedPolicyProblem, loss, dt: float, features: FeatureMap, states: StateDistribution,
                    *, beta: float | None = None, nodes_per_axis: int | None = None,
                    options: Mapping | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A (p, p), b (p,) with E[∇_θ loss] = Aθ − b, and the Gram matrix G = E[φ(obs)φ(obs)ᵀ] (p, p).

    Args:
      problem: a :class:`FixedPolicyProblem` (Box: reflecting walls; RealSpace: none).
      loss: a registered name (``rl.losses.LOSSES``) or an :class:`rl.losses.LossSpec`.
      dt: Δt > 0; the loss sees ``discount`` γ_d = e^{−γΔt} and ``reward`` = ρ̄Δt.
      features: the linear feature map.
      states: ν (for ``needs="previous"``: the law of s_{t−1}).
      beta: for the β-losses.
      nodes_per_axis: Gauss–Hermite nodes per axis (default 10 / 6 / 4 in 1-D / 2-D / 3-D).
      options: keyword options of the loss (e.g. ``second_order=False``).
    """
    if not isinstance(problem, FixedPolicyProblem):
        raise TypeError(f"problem must be a FixedPolicyProblem, got {type(problem).__name__}")
    if not isinstance(features, FeatureMap) or features.dim != problem.dim:
        raise ValueError(f"features must be a FeatureMap of dimension {problem.dim} (the problem's)")
    if states.points.shape[1] != problem.dim:
        raise ValueError(f"states must have points of dimension {problem.dim}, got {states.points.shape[1]}")
    dt = check_dt(dt)
    _, loss_fn, needs = _resolve_loss(loss, beta)
    rows, weights = build_rows(problem, needs, states, dt, nodes_per_axis)
    opts = tuple(sorted(dict(options or {}).items()))
    p = features.size
    run = _chunk_fn(loss if isinstance(loss, L.LossSpec) else L.spec(loss), beta, features, opts)
    size = max(1, min(len(weights), _CHUNK_ENTRIES // (p * p)))
    n_chunks = -(-len(weights) // size)
    pad = n_chunks * size - len(weights)
    # Padding rows repeat row 0 with weight 0, so every chunk has one shape (one compilation).
    rows = {key: np.concatenate([v, np.repeat(v[:1], pad, axis=0)]) for key, v in rows.items()}
    weights = np.concatenate([weights, np.zeros(pad)])
    A = np.zeros((p, p))
    g0 = np.zeros(p)
    G = np.zeros((p, p))
    with jax.enable_x64(True):
        # γ_d in float64 whatever the caller's setting (a float32 γ_d moves TD's fixed point by ~1e-7/(1 − γ_d))
        discount = jnp.asarray(math.exp(-problem.discount_rate * dt))
        for c in range(n_chunks):
            sl = slice(c * size, (c + 1) * size)
            a, g, gram = run({key: jnp.asarray(v[sl]) for key, v in rows.items()}, jnp.asarray(weights[sl]), discount)
            A += np.asarray(a)
            g0 += np.asarray(g)
            G += np.asarray(gram)
    return A, -g0, G


@functools.lru_cache(maxsize=_CACHE_SIZE)
def _chunk_fn(spec: L.LossSpec, beta, features: FeatureMap, opts: tuple):
    """The jitted ``(rows, weights, discount) -> (A, g(0), G)`` of one chunk of rows.

    Cached per loss, β, features and options, with γ_d traced, so a Δt sweep compiles once per
    loss (per chunk shape).
    """
    loss_fn = spec.build(beta if spec.takes_beta else None)
    options = dict(opts)
    p = features.size

    def value_fn(theta, s):
        return jnp.dot(theta, features.fn(s))

    def row_grad(theta, row, discount):
        batch = {key: v[None] for key, v in row.items()}
        return jax.grad(lambda th: loss_fn(value_fn, th, batch, discount=discount, **options)[0])(theta)

    def chunk(rows_c, w_c, discount):
        def g(th):
            return jnp.einsum("r,rp->p", w_c, jax.vmap(row_grad, in_axes=(None, 0, None))(th, rows_c, discount))

        # g is affine in θ, so its values at 0 and at the unit vectors give b and A exactly. (Not
        # jax.jacfwd: it would not see the target's θ, which the loss holds under stop_gradient.)
        g_all = jax.vmap(g)(jnp.concatenate([jnp.zeros((1, p)), jnp.eye(p)]))
        phi = jax.vmap(features.fn)(rows_c["obs"])
        return (g_all[1:] - g_all[0]).T, g_all[0], jnp.einsum("r,rp,rq->pq", w_c, phi, phi)

    return jax.jit(chunk)


# ---------------------------------------------------------------------------------------------
# The least-squares solvers' systems (rl.least_squares), exactly

#: The loss whose expected system each method of rl.least_squares is, and the factor that turns that
#: system into the method's normalisation (rl.least_squares module docstring): TD's gradient is
#: 2Δt·(A_lstd θ − b), naive-dTD's 2γΔt²·(A_phibe1 θ − b) (PhiBE-1 IS naive-dTD's system, so it is
#: reused, not rebuilt), iv-dTD's Δt²·(Aθ − b) and ds-dTD's 2Δt²·(Aθ − b).
LEAST_SQUARES_LOSS = {"lstd": ("td", lambda gamma, dt: 1.0 / (2.0 * dt)),
                      "phibe1": ("naive-dtd", lambda gamma, dt: 1.0 / (2.0 * gamma * dt * dt)),
                      "iv-dtd": ("iv-dtd", lambda gamma, dt: 1.0 / (dt * dt)),
                      "ds-dtd": ("ds-dtd", lambda gamma, dt: 1.0 / (2.0 * dt * dt))}


def least_squares_system(problem: FixedPolicyProblem, method: str, dt: float, features: FeatureMap,
                         states: StateDistribution, *, mask_reflected: bool = False,
                         nodes_per_axis: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The exact A (p, p), b (p,) of ``rl.least_squares.solve(method, …)``: the sample means replaced by
    expectations over ν and the Euler–Maruyama increments (reflected as in the simulator).

    ``lstd``, ``phibe1``, ``iv-dtd``, ``ds-dtd``: :func:`expected_system` of the loss in
    :data:`LEAST_SQUARES_LOSS`, rescaled (and, with ``mask_reflected``, divided by the probability
    of a clean row, as the sample solve divides by the clean rows' count). ``phibe2`` has no loss:
    its rows are two increments s_t → s_{t+1} → s_{t+2} from s_t ~ ν (the ``"previous"`` rows of
    :func:`build_rows`) fed to ``rl.least_squares.weighted_system`` with the quadrature weights.

    ``states`` is ν, the law of the rows' first state: s_t (lstd, phibe1, phibe2, ds-dtd) or s_{t−1}
    (iv-dtd). TD's rows are never masked (rl.least_squares).
    """
    from rl import least_squares as LS  # rl.least_squares uses this module's FeatureMap

    LS.check_method(method)
    dt = check_dt(dt)
    gamma = problem.discount_rate
    mask = bool(mask_reflected) and method != "lstd"
    if method == "phibe2":
        rows, w = build_rows(problem, "previous", states, dt, nodes_per_axis)
        if mask:
            w = w * (1.0 - rows["prev_reflected"]) * (1.0 - rows["reflected"])
        with jax.enable_x64(True):
            reward = np.asarray(jax.vmap(problem.reward_rate)(jnp.asarray(rows["prev_obs"])), np.float64) * dt
        r = {"obs": rows["prev_obs"], "next_obs": rows["obs"], "next_obs_2step": rows["next_obs"], "reward": reward}
        return LS.weighted_system("phibe2", r, w / w.sum(), features, discount_rate=gamma, dt=dt)
    loss, factor = LEAST_SQUARES_LOSS[method]
    options = {"mask_reflected": True} if mask else None
    A, b, _ = expected_system(problem, loss, dt, features, states, nodes_per_axis=nodes_per_axis, options=options)
    f = factor(gamma, dt)
    if mask:
        rows, w = build_rows(problem, L.spec(loss).needs, states, dt, nodes_per_axis)
        keys = {"phibe1": ("reflected",), "iv-dtd": ("reflected", "prev_reflected"),
                "ds-dtd": ("reflected", "reflected2")}[method]
        f /= float(w @ np.prod([1.0 - rows[k] for k in keys], axis=0))
    return A * f, b * f


# ---------------------------------------------------------------------------------------------
# Analysis


def largest_stable_step(eigenvalues) -> float:
    """min 2 Re λ/|λ|² over the eigenvalues of the iteration's matrix: x ← x − ηAx is stable iff
    |1 − ηλ| < 1 for every λ, i.e. η < this (0 if some Re λ ≤ 0). An empty spectrum gives inf."""
    lam = np.asarray(eigenvalues, np.complex128).reshape(-1)
    if lam.size == 0:
        return math.inf
    if np.any(lam.real <= 0.0):
        return 0.0
    return float(np.min(2.0 * lam.real / np.abs(lam) ** 2))


def _non_null(lam: np.ndarray, null_dim: int) -> np.ndarray:
    """Drop the ``null_dim`` eigenvalues of smallest modulus (the null space of A)."""
    order = np.argsort(np.abs(lam), kind="stable")
    return lam[np.sort(order[null_dim:])]


@dataclass(frozen=True, eq=False)
class ExpectedDynamics:
    """What :func:`analyse` returns (see the module docstring for the normalisation).

    Fields:
      problem, loss, beta, dt, discount_rate: what was analysed.
      features: the :class:`FeatureMap`; states: the :class:`StateDistribution` ν.
      A (p, p), b (p,), gram (p, p): E[∇_θ loss] = Aθ − b and G = E_ν[φφᵀ].
      theta: (p,) the fixed point the expected flow θ̇ = −(Aθ − b) reaches from θ(0) = 0: Aθ = b
        with Uᵀθ = 0, U the left null space (least squares where that is singular too).
      residual: ‖Aθ* − b‖/‖b‖ (0 unless b has a part outside the range of A).
      null_space: (p, k) orthonormal basis of the (right) null space of A: θ* + null_space·t are
        fixed points too (k = 0 when A is regular).
      conserved: (p, k) the left null space U: the flow conserves Uᵀθ (what no gradient moves).
      null_constness: for each conserved direction u, ‖u·φ − mean‖_ν/‖u·φ‖_ν: 0 when u·φ is the
        constant function, as for dTD, whose prediction ∇V·Δs + ½ΔsᵀHΔs gives the level of V no
        gradient (so the level stays where it started).
      eigenvalues: (p,) eigenvalues of A, ascending real part.
      flow_eigenvalues: (p,) eigenvalues of G⁻¹A divided by Δt (per unit of simulated time).
      rate: min Re of the non-null flow eigenvalues; stable: every non-null Re λ(A) > 0.
      eta_max: the largest stable step of θ ← θ − η(Aθ − b) (non-null eigenvalues of A).
      contraction: −log max|1 − ηλ| at η = eta_max/2 (e-folds per update; NaN if unstable).
      errors: ``value_errors`` of V_θ* against V^π on ν ({} without ``exact``).
      projection_errors: the same for the L²(ν) projection of V^π onto the features: the
        approximation floor, so that errors − floor is the loss's own bias.
      n_rows, nodes_per_axis: the quadrature; seconds: wall time.
    """

    problem: str | None
    loss: str
    beta: float | None
    dt: float
    discount_rate: float
    features: FeatureMap
    states: StateDistribution
    A: np.ndarray
    b: np.ndarray
    gram: np.ndarray
    theta: np.ndarray
    residual: float
    null_space: np.ndarray
    conserved: np.ndarray
    null_constness: np.ndarray
    eigenvalues: np.ndarray
    flow_eigenvalues: np.ndarray
    rate: float
    stable: bool
    eta_max: float
    contraction: float
    errors: dict = field(default_factory=dict)
    projection_errors: dict = field(default_factory=dict)
    n_rows: int = 0
    nodes_per_axis: int | None = None
    seconds: float = 0.0

    def value(self, points) -> np.ndarray:
        """V_θ* at points (m, n) → (m,)."""
        return self.features(points) @ self.theta

    def value_grad(self, points) -> np.ndarray:
        """∇V_θ* at points (m, n) → (m, n)."""
        return _grad_at(self.features, self.theta, _check_points(points, self.features.dim, "points"))

    @property
    def null_dim(self) -> int:
        return int(self.null_space.shape[1])

    def summary(self) -> dict:
        """The scalar results, JSON/CSV-ready."""
        return {"problem": self.problem, "loss": self.loss, "beta": self.beta, "dt": self.dt,
                "discount_rate": self.discount_rate, "features": self.features.label, "p": self.features.size,
                "rate": self.rate, "stable": self.stable, "eta_max": self.eta_max, "contraction": self.contraction,
                "null_dim": self.null_dim,
                "null_constness": float(self.null_constness.min()) if self.null_dim else math.nan,
                "residual": self.residual,
                **{f"error_{k}": v for k, v in self.errors.items()},
                **{f"projection_{k}": v for k, v in self.projection_errors.items()},
                "n_rows": self.n_rows, "nodes_per_axis": self.nodes_per_axis, "seconds": self.seconds}


def gram_rank(G: np.ndarray) -> int:
    """The numerical rank of the Gram matrix G = E_ν[φφᵀ] (symmetric, positive semi-definite): its
    eigenvalues above p·ε·λ_max (NumPy's ``matrix_rank`` tolerance: below it, G⁻¹ is rounding noise)."""
    lam = np.linalg.eigvalsh(0.5 * (G + G.T))
    top = float(lam[-1]) if lam.size else 0.0
    return int(np.sum(lam > max(top, 0.0) * G.shape[0] * np.finfo(np.float64).eps)) if top > 0 else 0


def _gram_solve(G: np.ndarray, A: np.ndarray, features: FeatureMap, states: StateDistribution) -> np.ndarray:
    """G⁻¹A, the flow's matrix in the metric of ν; a singular G is refused with what to change.

    G = E_ν[φφᵀ] is singular when some combination of the features vanishes at every state of ν:
    a FEM basis function whose support holds no state (cells finer than ν fills, e.g. the corners
    of the box, which the paths leave), or more polynomial features than distinct states. Then
    the rate of the flow in L²(ν) is undefined (G⁻¹A does not exist).
    """
    p = G.shape[0]
    rank = gram_rank(G)
    if rank < p:
        empty = int(np.sum(np.diag(G) <= 0.0))
        where = (f"; {empty} of the {p} features vanish at every state of ν (no state in their support)"
                 if empty else "")
        raise ValueError(
            f"the Gram matrix G = E_ν[φφᵀ] of the features ({features.label or 'linear features'}, p={p}) is "
            f"singular on the {states.points.shape[0]} states of ν (rank {rank} < {p}{where}), so the flow's rate "
            f"(the spectrum of G⁻¹A) is undefined; use fewer features (fewer FEM cells per axis: --fem-cells, or a "
            f"lower --degree) or more states of ν (--max-points)")
    try:
        return np.linalg.solve(G, A)
    except np.linalg.LinAlgError:  # singular in the LU although above the rank tolerance: the same cause
        raise ValueError(
            f"the Gram matrix G = E_ν[φφᵀ] of the features ({features.label or 'linear features'}, p={p}) is "
            f"numerically singular on the {states.points.shape[0]} states of ν; use fewer features (--fem-cells, "
            f"--degree) or more states of ν (--max-points)") from None


def analyse(problem: FixedPolicyProblem, loss, dt: float, features: FeatureMap, *, beta: float | None = None,
            states: StateDistribution | None = None, exact: Callable | None = None,
            exact_grad: Callable | None = None, nodes_per_axis: int | None = None,
            options: Mapping | None = None, seed: int = 0) -> ExpectedDynamics:
    """The expected dynamics of ``loss`` with linear ``features``: fixed point, errors, spectrum.

    Args:
      problem, loss, dt, features, beta, nodes_per_axis, options: as in :func:`expected_system`.
      states: ν (default: :func:`fit_states` of the problem at this Δt and ``seed``).
      exact: V^π as a callable points (m, n) → (m,) (e.g. a FEM solution), for the errors.
      exact_grad: ∇V^π, points (m, n) → (m, n), for the h1 error (optional).
    """
    t0 = time.perf_counter()
    dt = check_dt(dt)
    name, _, needs = _resolve_loss(loss, beta)
    if states is None:
        states = fit_states(problem, dt, seed=seed)
    A, b, G = expected_system(problem, loss, dt, features, states, beta=beta, nodes_per_axis=nodes_per_axis,
                              options=options)
    p = features.size
    u, sv, vt = np.linalg.svd(A)
    null_dim = int(np.sum(sv <= _NULL_RTOL * max(sv[0], 1e-300)))
    null_space = vt[p - null_dim:].T if null_dim else np.zeros((p, 0))
    conserved = u[:, p - null_dim:] if null_dim else np.zeros((p, 0))
    # The flow θ̇ = −(Aθ − b) conserves Uᵀθ for the left null space U (Uᵀ(Aθ − b) = −Uᵀb = 0 when b is
    # in the range): the fixed point it reaches from θ(0) = 0 solves Aθ = b with Uᵀθ = 0.
    theta = np.linalg.lstsq(np.vstack([A, conserved.T]), np.concatenate([b, np.zeros(null_dim)]),
                            rcond=_NULL_RTOL)[0]
    b_norm = float(np.linalg.norm(b))
    residual = float(np.linalg.norm(A @ theta - b)) / b_norm if b_norm > 0 else 0.0
    lam = _sorted(np.linalg.eigvals(A))
    flow = _sorted(np.linalg.eigvals(_gram_solve(G, A, features, states))) / dt
    lam_active = _non_null(lam, null_dim)
    flow_active = _non_null(flow, null_dim)
    stable = bool(np.all(lam_active.real > 0))
    eta = largest_stable_step(lam_active)
    contraction = (float(-np.log(np.max(np.abs(1.0 - 0.5 * eta * lam_active)))) if stable and lam_active.size
                   else math.nan)
    phi = features(states.points)
    errors, best = {}, {}
    if exact is not None:
        v_exact = np.asarray(exact(states.points), np.float64).reshape(-1)
        g_exact = None if exact_grad is None else np.asarray(exact_grad(states.points), np.float64)
        # The best the features can do: the L²(ν) projection of V^π onto their span.
        w = states.weights
        theta_best = np.linalg.lstsq((phi * w[:, None]).T @ phi, (phi * w[:, None]).T @ v_exact, rcond=_NULL_RTOL)[0]
        for out, th in ((errors, theta), (best, theta_best)):
            grads = {} if g_exact is None else dict(value_grad=_grad_at(features, th, states.points), exact_grad=g_exact)
            out.update(value_errors(phi @ th, v_exact, w, **grads))
    return ExpectedDynamics(
        problem=problem.name, loss=name, beta=beta, dt=dt, discount_rate=problem.discount_rate, features=features,
        states=states, A=A, b=b, gram=G, theta=theta, residual=residual, null_space=null_space,
        conserved=conserved, null_constness=np.array([_constness(phi @ v, states.weights) for v in conserved.T]),
        eigenvalues=lam, flow_eigenvalues=flow, rate=float(flow_active.real.min()) if flow_active.size else math.nan,
        stable=stable, eta_max=eta, contraction=contraction, errors=errors, projection_errors=best,
        n_rows=int(states.points.shape[0] * _nodes(problem.dim, nodes_per_axis) ** (problem.dim * increments_per_row(needs))),
        nodes_per_axis=_nodes(problem.dim, nodes_per_axis), seconds=time.perf_counter() - t0)


def _nodes(dim: int, nodes_per_axis: int | None) -> int:
    if nodes_per_axis is None:
        return _DEFAULT_NODES.get(dim, 3)
    if isinstance(nodes_per_axis, bool) or not isinstance(nodes_per_axis, (int, np.integer)) or nodes_per_axis < 1:
        raise ValueError(f"nodes_per_axis must be an integer >= 1, got {nodes_per_axis!r}")
    return int(nodes_per_axis)


def _sorted(lam: np.ndarray) -> np.ndarray:
    lam = np.asarray(lam, np.complex128)
    return lam[np.lexsort((lam.imag, lam.real))]


def _constness(f: np.ndarray, w: np.ndarray) -> float:
    """‖f − w̄f‖_w/‖f‖_w: 0 for a constant function."""
    norm = math.sqrt(float(w @ f**2))
    return math.sqrt(float(w @ (f - w @ f) ** 2)) / norm if norm > 0 else math.nan


def _grad_at(features: FeatureMap, theta: np.ndarray, points: np.ndarray) -> np.ndarray:
    with jax.enable_x64(True):
        th = jnp.asarray(theta)
        return np.asarray(jax.vmap(jax.grad(lambda s: jnp.dot(th, features.fn(s))))(jnp.asarray(points)), np.float64)


def _check_points(points, dim: int, name: str) -> np.ndarray:
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != dim:
        raise ValueError(f"{name} must have shape (m, {dim}), got {p.shape}")
    return p


__all__ = ["ExpectedDynamics", "FeatureMap", "LEAST_SQUARES_LOSS", "StateDistribution", "analyse", "build_rows",
           "expected_system", "fit_states", "thinned_indices", "increments_per_row", "largest_stable_step", "least_squares_system",
           "polynomial_features", "uniform_states"]
