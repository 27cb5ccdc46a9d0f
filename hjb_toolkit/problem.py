"""The fixed-policy problem: policy-averaged coefficients μ̄, D, ρ̄ and a discount rate γ.

The value V^π of a stochastic policy π solves the fixed-policy HJB (paper §3, appendix A.3)

    (γ I − L^π) V = ρ̄,     L^π V = μ̄·∇V + ½ D:∇²V,

with the reflecting (Neumann) condition n·(D∇V) = 0 on the walls of a box. Everything
downstream (FEM/FD solvers, theory constants, simulator, studies) reads a problem through
this one class.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit.checks import check_positive_real
from hjb_toolkit.domain import Box, Domain, RealSpace

ArrayFn = Callable[[jax.Array], jax.Array]

#: Memory the constructor's coefficient check may use (its points' Jacobians of D, n³ floats each).
VALIDATION_BYTES = 2 ** 27


def validation_bytes(n: int, max_points: int = 4096) -> int:
    """Bytes the coefficient check of a problem of dimension n holds (the cap of
    :meth:`FixedPolicyProblem.validation_points`, at least one point)."""
    per_point = 8 * (n ** 3 + n ** 2 + 2 * n + 1)
    return per_point * max(1, min(max_points, VALIDATION_BYTES // per_point))


def check_discount_rate(discount_rate) -> float:
    """γ must be a finite positive number: returns it as a float or raises ``ValueError``
    (``TypeError`` when it is not a number)."""
    return check_positive_real("discount_rate", discount_rate, "a continuous discount rate γ")


@dataclass(frozen=True)
class Coefficients:
    """Policy-averaged coefficients evaluated on points (m, n), float64 NumPy arrays."""

    points: np.ndarray  # (m, n)
    drift: np.ndarray  # (m, n)          μ̄
    diffusion: np.ndarray  # (m, n, n)   D = E_π[σσᵀ]
    div_diffusion: np.ndarray  # (m, n)  (div D)_j = Σ_i ∂_i D^{ij}
    reward_rate: np.ndarray  # (m,)      ρ̄


def _pointwise(drift: ArrayFn, diffusion: ArrayFn, reward_rate: ArrayFn):
    def f(s):
        jac = jax.jacfwd(diffusion)(s)  # (n, n, n): jac[i, j, k] = ∂_k D^{ij}
        div = jnp.einsum("iji->j", jac)
        return drift(s), diffusion(s), div, reward_rate(s)

    return f


class FixedPolicyProblem:
    """A controlled SDE averaged over a fixed stochastic policy.

    Args:
      domain: a :class:`Box` (reflecting walls) or :class:`RealSpace` (no walls).
      drift: ``s (n,) -> (n,)``, the averaged drift μ̄(s) = E_π[μ(s, A)], in ``jax.numpy``.
      diffusion: ``s (n,) -> (n, n)``, D(s) = E_π[σσᵀ(s, A)], symmetric positive definite.
      reward_rate: ``s (n,) -> ()``, ρ̄(s) = E_π[ρ(s, A)].
      discount_rate: γ > 0, a continuous discount rate (not the discrete factor e^{−γΔt}).
      name: optional label.
      description: optional one-line description.
    """

    def __init__(self, domain: Domain, drift: ArrayFn, diffusion: ArrayFn, reward_rate: ArrayFn,
                 discount_rate: float, name: str | None = None, description: str = ""):
        if not isinstance(domain, (Box, RealSpace)):
            raise TypeError(f"domain must be a Box or RealSpace, got {type(domain).__name__}")
        for pname, fn in (("drift", drift), ("diffusion", diffusion), ("reward_rate", reward_rate)):
            if not callable(fn):
                raise TypeError(f"{pname} must be a callable s -> array, got {type(fn).__name__}")
        self.domain = domain
        self.drift = drift
        self.diffusion = diffusion
        self.reward_rate = reward_rate
        self.discount_rate = check_discount_rate(discount_rate)
        self.name = name
        self.description = description
        self._check_shapes()
        self._eval = jax.jit(jax.vmap(_pointwise(drift, diffusion, reward_rate)))
        self.validate()

    @property
    def dim(self) -> int:
        return self.domain.dim

    def replace(self, **changes) -> "FixedPolicyProblem":
        """A copy with some constructor arguments changed (e.g. ``discount_rate=...``)."""
        kw = dict(domain=self.domain, drift=self.drift, diffusion=self.diffusion,
                  reward_rate=self.reward_rate, discount_rate=self.discount_rate,
                  name=self.name, description=self.description)
        kw.update(changes)
        return FixedPolicyProblem(**kw)

    def _check_shapes(self) -> None:
        n = self.dim
        s = jax.ShapeDtypeStruct((n,), jnp.float64)
        expected = {"drift": (self.drift, (n,)), "diffusion": (self.diffusion, (n, n)), "reward_rate": (self.reward_rate, ())}
        with jax.enable_x64(True):
            for pname, (fn, shape) in expected.items():
                try:
                    out = jax.eval_shape(fn, s)
                except Exception as e:  # a shape error inside the user's function
                    raise ValueError(f"{pname} could not be evaluated on a state of shape ({n},) "
                                     f"(the domain's dimension): {type(e).__name__}: {e}") from None
                if tuple(out.shape) != shape:
                    raise ValueError(f"{pname}(s) must return shape {shape} for a state of shape ({n},) "
                                     f"(domain dimension {n}), got {tuple(out.shape)}")

    def coefficients(self, points, check: bool = True) -> Coefficients:
        """Evaluate μ̄, D, div D and ρ̄ on points (m, n) in float64.

        With ``check``, raise ``ValueError`` naming the first point where a coefficient is not
        finite or D is not symmetric positive definite.
        """
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != self.dim:
            raise ValueError(f"points must have shape (m, {self.dim}), got {p.shape}")
        with jax.enable_x64(True):
            mu, d, div, rho = (np.asarray(a, dtype=np.float64) for a in self._eval(jnp.asarray(p)))
        c = Coefficients(points=p, drift=mu, diffusion=d, div_diffusion=div, reward_rate=rho)
        if check:
            _check_coefficients(c, self.name)
        return c

    def validation_points(self, max_points: int = 4096) -> np.ndarray:
        """Where the constructor checks the coefficients: a tensor grid (corners included) of the
        box, or of [−1, 1]ⁿ on Rⁿ, thinned to at most ``max_points`` (and to fewer in high
        dimension, where each point's Jacobian of D costs n³ floats: :data:`VALIDATION_BYTES`)."""
        n = self.dim
        # each point holds the Jacobian of D (n³ floats) while it is checked: cap the points so that
        # those stay under VALIDATION_BYTES (unchanged for n ≤ 10; 131 points at n = 50)
        max_points = max(1, min(max_points, VALIDATION_BYTES // (8 * (n ** 3 + n ** 2 + 2 * n + 1))))
        box = self.domain if isinstance(self.domain, Box) else Box(-np.ones(n), np.ones(n))
        per_axis = max(2, int(np.floor(max_points ** (1.0 / n))))
        per_axis = min(per_axis, 33)
        if per_axis ** n <= max_points:
            return box.grid(per_axis)
        # High dimension: corners of a coarse grid are too many; use the centre and random points.
        rng = np.random.default_rng(0)
        return np.vstack([box.center[None], box.sample(rng, max_points - 1)])

    def validate(self, points=None) -> None:
        """Check shapes, finiteness and ellipticity of D on ``points`` (default: validation_points)."""
        self.coefficients(self.validation_points() if points is None else points, check=True)

    def __repr__(self) -> str:
        return f"FixedPolicyProblem(name={self.name!r}, dim={self.dim}, discount_rate={self.discount_rate}, domain={self.domain!r})"


def _check_coefficients(c: Coefficients, name: str | None) -> None:
    label = f" of problem {name!r}" if name else ""
    for pname, arr in (("drift", c.drift), ("diffusion", c.diffusion), ("reward_rate", c.reward_rate),
                       ("div diffusion", c.div_diffusion)):
        bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"{pname}{label} is not finite (NaN or inf) at the point s={c.points[i].tolist()}")
    d = c.diffusion
    scale = np.maximum(np.abs(d).max(axis=(1, 2)), 1e-300)
    asym = np.abs(d - np.swapaxes(d, 1, 2)).max(axis=(1, 2)) / scale
    bad = asym > 1e-10
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"diffusion{label} must be symmetric; D(s) is not at s={c.points[i].tolist()}: D={d[i].tolist()}")
    eig_min = np.linalg.eigvalsh(d)[:, 0]
    bad = eig_min <= 0.0
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"diffusion{label} must be positive definite (uniformly elliptic) in the domain; at "
                         f"s={c.points[i].tolist()} its smallest eigenvalue is {eig_min[i]:.3g} (need > 0)")


__all__ = ["Coefficients", "FixedPolicyProblem", "VALIDATION_BYTES", "check_discount_rate", "validation_bytes"]
