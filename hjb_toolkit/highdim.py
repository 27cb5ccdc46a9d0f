"""Problems with an exact V^π in any dimension d (DESIGN.md §4.3): two seeded families on Rᵈ.

Named ``lq:d=D[,seed=K]`` and ``sepwell:d=D[,seed=K]`` in :mod:`hjb_toolkit.problems` (seed 0 by
default; the same (d, seed) always gives the same problem, and different d are independent draws).

**``lq``: a random linear-quadratic system** (:func:`random_lq`), on the whole space, no walls.
With a generator ``numpy.random.default_rng([seed, d])`` and k = max(1, d // 2) actuators:

* A = −I + S + 0.3 G, S = (H − Hᵀ)/√(2d) a skew part (rotations, spectral radius ≈ 2), G and H
  with i.i.d. N(0, 1/d) resp. N(0, 1) entries: the symmetric part of A is −I + 0.3 sym(G), within
  ≈ 0.3√2 of −I in spectral norm, so A is dissipative (log-norm ≈ −0.58) and Hurwitz;
* B (d × k) with N(0, 1/k) entries; the policy a = −K s + ξ with K = ½Bᵀ (damping along the
  actuated directions) and ξ ~ N(0, 0.1 I_k);
* σ = ½(I + 0.25 M), M with N(0, 1/d) entries (a full σ; ‖0.25 M‖ ≈ 0.5 < 1, so D = σσᵀ is
  positive definite with off-diagonal entries);
* Q = I + ½ N Nᵀ/d (N with N(0, 1) entries), R = ½ I_k, γ = 1 unless overridden.

A draw is accepted when A and A_cl − γ/2 I (A_cl = A − BK) are Hurwitz and D is positive definite;
otherwise the generator draws again (at most 100 draws, then ValueError; never needed for
d ∈ {1, 2, 5, 10, 20, 50} and seeds 0–9, where the largest log-norm of A is −0.54). V^π(s) = sᵀPs + c is the Lyapunov closed form of :class:`LinearQuadraticProblem`.
The policy's state distribution is the stationary N(0, Σ), A_cl Σ + Σ A_clᵀ + σσᵀ = 0.

**``sepwell``: a separable nonlinear problem, rotated** (:func:`sepwell`). In coordinates y the
problem is d independent 1-D problems with independent noises and additive reward, so
V(y) = Σᵢ V_{f(i)}(yᵢ) with each V_f the value of a 1-D problem at the same γ. Coordinate i uses
factor f(i) = "well" for even i and "statediff" for odd i (d = 1: the well alone):

* ``well``: the doublewell1d problem's policy average, ȳ-drift y − y³ + 0.3(1 − y) (a confining
  double well tilted to the right by the policy a = 0.3(1 − y) + N(0, 0.25)), D = 0.49, reward
  −((y − 1)² + 0.1(0.09(1 − y)² + 0.25)) (= E_π[−((y − 1)² + 0.1a²)]);
* ``statediff``: drift −y, state-dependent D(y) = 0.5 + 0.25 sin 2y (so div D ≠ 0), reward
  −y² + 0.5 cos πy.

Then s = Q y for a seeded Haar-random orthogonal Q (``default_rng([seed, d, 1])``): μ(s) = Q μ_y(Qᵀs),
D(s) = Q diag(D_{f(i)}(yᵢ)) Qᵀ, ρ(s) = Σᵢ ρ_{f(i)}(yᵢ). The generator is invariant under the
rotation, so V(s) = Σᵢ V_{f(i)}((Qᵀs)ᵢ), while no coordinate of s separates. Both drifts are
confining, so there are no walls (RealSpace); each V_f is solved once by the 1-D FEM on
[−L, L] with L = :data:`HALF_WIDTH` (``pde_solvers.reference.separable_reference``, which also
measures the effect of the walls by solving on [−2L, 2L]). The policy's state distribution is the
product of the 1-D stationary densities p_f(y) ∝ exp(∫₀ʸ 2μ_f/D_f)/D_f(y), rotated.

Memory: :func:`family_bytes` estimates what building a family member holds (its matrices and the
coefficient check of :class:`FixedPolicyProblem`) before anything is allocated, and
:func:`check_family_dim` refuses a d that does not fit in half the available memory, naming the
largest that does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit.checks import MEMORY_FRACTION, available_memory, format_bytes
from hjb_toolkit.domain import RealSpace
from hjb_toolkit.lq import LinearQuadraticProblem
from hjb_toolkit.problem import FixedPolicyProblem, validation_bytes

FAMILIES = ("lq", "sepwell")
FAMILY_PARAMS = ("d", "seed")
#: Half-width L of the interval [−L, L] of each 1-D factor (stationary tails there: below e^{-20}).
HALF_WIDTH = 4.0
_GRID = 20001  # points of the 1-D grid of the stationary densities


def action_dim(d: int) -> int:
    """k = max(1, d // 2), the number of actuators of ``lq:d``."""
    return max(1, int(d) // 2)


# ----------------------------------------------------------------------------- the LQ family

def random_lq(d: int, seed: int = 0, discount_rate: float = 1.0) -> LinearQuadraticProblem:
    """The member (d, seed) of the random LQ family (module docstring for the construction)."""
    d = int(d)
    k = action_dim(d)
    rng = np.random.default_rng([int(seed), d])
    eye = np.eye(d)
    for _ in range(100):
        h = rng.standard_normal((d, d))
        g = rng.standard_normal((d, d)) / np.sqrt(d)
        a = -eye + (h - h.T) / np.sqrt(2.0 * d) + 0.3 * g
        b = rng.standard_normal((d, k)) / np.sqrt(k)
        sigma = 0.5 * (eye + 0.25 * rng.standard_normal((d, d)) / np.sqrt(d))
        nq = rng.standard_normal((d, d))
        q = eye + 0.5 * nq @ nq.T / d
        K = 0.5 * b.T
        shifted = a - b @ K - 0.5 * discount_rate * eye
        if (np.max(np.linalg.eigvals(a).real) < 0 and np.max(np.linalg.eigvals(shifted).real) < 0
                and np.linalg.eigvalsh(sigma @ sigma.T)[0] > 0):
            return LinearQuadraticProblem(A=a, B=b, K=K, sigma=sigma, action_cov=0.1 * np.eye(k), Q=q,
                                          R=0.5 * np.eye(k), discount_rate=discount_rate)
    raise ValueError(f"lq:d={d},seed={seed}: no stable draw in 100 tries (A or A_cl − γ/2 I not Hurwitz)")


def gaussian_states(cov, m: int, seed: int = 0) -> np.ndarray:
    """m draws (m, d) of N(0, cov) (the LQ family's stationary law), seeded."""
    c = np.asarray(cov, np.float64)
    chol = np.linalg.cholesky(0.5 * (c + c.T))
    return np.random.default_rng([int(seed), c.shape[0], 2]).standard_normal((int(m), c.shape[0])) @ chol.T


def lq_noise_apply(lq: LinearQuadraticProblem) -> Callable:
    """(s, ξ) ↦ σξ with σ = chol(σσᵀ) (a constant), a jnp function of one state and one normal ξ (d,)."""
    chol = np.linalg.cholesky(lq.diffusion_matrix)
    return lambda s, xi: jnp.asarray(chol) @ xi


# ----------------------------------------------------------------------------- separable factors

@dataclass(frozen=True)
class Factor:
    """A 1-D averaged problem: drift μ(y), diffusion D(y) > 0 and reward rate ρ(y), each an
    elementwise ``jax.numpy`` function (scalar or array in, same shape out)."""

    name: str
    drift: Callable
    diffusion: Callable
    reward_rate: Callable
    description: str

    def problem(self, half_width: float = HALF_WIDTH, discount_rate: float = 1.0) -> FixedPolicyProblem:
        """The factor on the interval [−half_width, half_width] (reflecting walls there)."""
        from hjb_toolkit.domain import Box

        return FixedPolicyProblem(Box([-half_width], [half_width]),
                                  drift=lambda y: jnp.reshape(self.drift(y[0]), (1,)),
                                  diffusion=lambda y: jnp.reshape(self.diffusion(y[0]), (1, 1)),
                                  reward_rate=lambda y: self.reward_rate(y[0]),
                                  discount_rate=discount_rate, name=f"sepwell-{self.name}",
                                  description=self.description)

    def stationary_density(self, y: np.ndarray) -> np.ndarray:
        """p(y) ∝ exp(∫₀ʸ 2μ/D)/D(y) on the increasing grid y (normalised on it by the trapezoid rule)."""
        with jax.enable_x64(True):
            mu = np.asarray(self.drift(jnp.asarray(y)), np.float64)
            dd = np.asarray(self.diffusion(jnp.asarray(y)), np.float64)
        f = 2.0 * mu / dd
        phi = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(y))])
        logp = phi - np.log(dd)
        p = np.exp(logp - logp.max())
        return p / np.trapezoid(p, y)


def _well_drift(y):
    return y - y ** 3 + 0.3 * (1.0 - y)


def _well_reward(y):
    return -((y - 1.0) ** 2 + 0.1 * (0.09 * (1.0 - y) ** 2 + 0.25))


FACTORS = {
    "well": Factor("well", _well_drift, lambda y: 0.49 + 0.0 * y, _well_reward,
                   "double well y - y^3 + 0.3(1 - y), D = 0.49 (doublewell1d's policy average)"),
    "statediff": Factor("statediff", lambda y: -y, lambda y: 0.5 + 0.25 * jnp.sin(2.0 * y),
                        lambda y: -y ** 2 + 0.5 * jnp.cos(np.pi * y),
                        "drift -y, D = 0.5 + 0.25 sin 2y, reward -y^2 + 0.5 cos(pi y)"),
}


def haar_orthogonal(d: int, seed: int = 0) -> np.ndarray:
    """A seeded Haar-random orthogonal (d, d) matrix (QR of a Gaussian matrix, signs fixed)."""
    z = np.random.default_rng([int(seed), int(d), 1]).standard_normal((d, d))
    q, r = np.linalg.qr(z)
    return q * np.sign(np.diag(r))[None, :]


@dataclass(frozen=True, eq=False)
class SeparableProblem:
    """The rotated separable problem ``sepwell:d`` (module docstring).

    Fields:
      dim: d.
      seed: the seed of the rotation.
      discount_rate: γ.
      factors: the factor name of each coordinate yᵢ, a tuple of length d.
      rotation: Q (d, d), s = Q y.
      half_width: L, the 1-D intervals are [−L, L].
    """

    dim: int
    seed: int
    discount_rate: float
    factors: tuple[str, ...]
    rotation: np.ndarray
    half_width: float = HALF_WIDTH

    @property
    def distinct_factors(self) -> tuple[str, ...]:
        """The factor names used, each once (one 1-D solve each)."""
        return tuple(dict.fromkeys(self.factors))

    def factor_problem(self, factor: str, half_width: float | None = None) -> FixedPolicyProblem:
        """The 1-D problem of ``factor`` on [−L, L] (L = ``half_width``, default :attr:`half_width`)."""
        return FACTORS[factor].problem(self.half_width if half_width is None else half_width, self.discount_rate)

    def to_y(self, points) -> np.ndarray:
        """y = Qᵀ s for points s (m, d) → (m, d)."""
        return np.asarray(points, np.float64) @ self.rotation

    def to_s(self, y) -> np.ndarray:
        """s = Q y for points y (m, d) → (m, d)."""
        return np.asarray(y, np.float64) @ self.rotation.T

    def _masks(self):
        return {f: np.asarray([g == f for g in self.factors]) for f in self.distinct_factors}

    def _select(self, y, attr: str):
        out = jnp.zeros_like(y)
        for f, mask in self._masks().items():
            out = jnp.where(jnp.asarray(mask), getattr(FACTORS[f], attr)(y), out)
        return out

    def to_fixed_policy(self, name: str | None = None, description: str = "") -> FixedPolicyProblem:
        """The problem in s on Rᵈ: μ(s) = Qμ_y(Qᵀs), D(s) = Q diag(D_y) Qᵀ, ρ(s) = Σᵢ ρᵢ(yᵢ)."""
        q = self.rotation

        def drift(s):
            qj = jnp.asarray(q)
            return qj @ self._select(qj.T @ s, "drift")

        def diffusion(s):
            qj = jnp.asarray(q)
            return (qj * self._select(qj.T @ s, "diffusion")[None, :]) @ qj.T

        def reward_rate(s):
            return jnp.sum(self._select(jnp.asarray(q).T @ s, "reward_rate"))

        return FixedPolicyProblem(RealSpace(self.dim), drift, diffusion, reward_rate, self.discount_rate,
                                  name=name, description=description)

    def noise_apply(self) -> Callable:
        """(s, ξ) ↦ σ(s)ξ with σ(s) = Q diag(√D_y(Qᵀs)) (σσᵀ = D(s)), without forming σ(s): a jnp
        function of one state and one normal ξ (d,)."""
        q = self.rotation

        def apply(s, xi):
            qj = jnp.asarray(q)
            return qj @ (jnp.sqrt(self._select(qj.T @ s, "diffusion")) * xi)

        return apply

    def stationary_states(self, m: int, seed: int = 0) -> np.ndarray:
        """m states (m, d) from the policy's stationary law: each yᵢ from its factor's 1-D density
        on [−L, L] (inverse CDF on a fine grid), then s = Q y."""
        rng = np.random.default_rng([int(seed), self.dim, 3])
        grid = np.linspace(-self.half_width, self.half_width, _GRID)
        y = np.empty((int(m), self.dim))
        for f, mask in self._masks().items():
            p = FACTORS[f].stationary_density(grid)
            cdf = np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(grid))])
            cdf /= cdf[-1]
            idx = np.flatnonzero(mask)
            y[:, idx] = np.interp(rng.uniform(size=(int(m), idx.size)), cdf, grid)
        return self.to_s(y)

    def combine(self, points, factor_values: dict[str, Callable]) -> np.ndarray:
        """V(s) = Σᵢ V_{f(i)}((Qᵀs)ᵢ) from 1-D callables ``factor_values[f]`` (y (m,) → (m,))."""
        y = self.to_y(points)
        self.check_inside(y)
        total = np.zeros(y.shape[0])
        for f, mask in self._masks().items():
            idx = np.flatnonzero(mask)
            total += factor_values[f](y[:, idx].reshape(-1)).reshape(y.shape[0], idx.size).sum(axis=1)
        return total

    def combine_grad(self, points, factor_derivatives: dict[str, Callable]) -> np.ndarray:
        """∇V(s) = Q [V'_{f(i)}(yᵢ)]ᵢ from 1-D derivative callables (y (m,) → (m,))."""
        y = self.to_y(points)
        self.check_inside(y)
        dv = np.zeros_like(y)
        for f, mask in self._masks().items():
            idx = np.flatnonzero(mask)
            dv[:, idx] = factor_derivatives[f](y[:, idx].reshape(-1)).reshape(y.shape[0], idx.size)
        return dv @ self.rotation.T

    def check_inside(self, y: np.ndarray) -> None:
        """ValueError when a coordinate yᵢ = (Qᵀs)ᵢ lies outside [−L, L], where no V_f was solved."""
        out = np.abs(y) > self.half_width
        if out.any():
            i = int(np.flatnonzero(out.any(axis=1))[0])
            raise ValueError(f"sepwell:d={self.dim}: state {i} has a rotated coordinate y = Qᵀs of size "
                             f"{np.abs(y[i]).max():.3g} outside the solved interval [-{self.half_width:g}, "
                             f"{self.half_width:g}]")


def sepwell(d: int, seed: int = 0, discount_rate: float = 1.0) -> SeparableProblem:
    """The member (d, seed) of the rotated separable family (module docstring)."""
    d = int(d)
    factors = tuple("well" if i % 2 == 0 else "statediff" for i in range(d))
    return SeparableProblem(dim=d, seed=int(seed), discount_rate=float(discount_rate), factors=factors,
                            rotation=haar_orthogonal(d, seed))


# ----------------------------------------------------------------------------- memory

def family_bytes(family: str, d: int) -> int:
    """Estimated bytes a member of ``family`` of dimension d holds while it is built: about 40
    (d, d) float64 matrices (the system, the Lyapunov solves, the rotation) plus the coefficient
    check of :class:`FixedPolicyProblem` (:func:`hjb_toolkit.problem.validation_bytes`)."""
    if family not in FAMILIES:
        raise ValueError(f"unknown problem family {family!r}; families: {', '.join(FAMILIES)}")
    d = int(d)
    return 8 * 40 * d * d + validation_bytes(d)


def max_family_dim(family: str, budget: int | None = None) -> int:
    """The largest d whose :func:`family_bytes` fits in ``budget`` bytes (default: half the
    available memory)."""
    budget = int(MEMORY_FRACTION * available_memory()) if budget is None else int(budget)
    lo, hi = 1, 2
    while family_bytes(family, hi) <= budget:
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if family_bytes(family, mid) <= budget else (lo, mid)
    return lo


def check_family_dim(family: str, d: int, label: str | None = None) -> None:
    """ValueError (one line naming d and the largest that fits) when ``family_bytes(family, d)``
    exceeds half the available memory."""
    budget = int(MEMORY_FRACTION * available_memory())
    need = family_bytes(family, d)
    if need > budget:
        raise ValueError(f"problem {label or family!r}: d={d} needs about {format_bytes(need)}, more than half the "
                         f"available memory ({format_bytes(budget)}); the largest d that fits is "
                         f"{max_family_dim(family, budget)}")


__all__ = ["FACTORS", "FAMILIES", "FAMILY_PARAMS", "Factor", "HALF_WIDTH", "SeparableProblem", "action_dim",
           "check_family_dim", "family_bytes", "gaussian_states", "haar_orthogonal", "lq_noise_apply",
           "max_family_dim", "random_lq", "sepwell"]
