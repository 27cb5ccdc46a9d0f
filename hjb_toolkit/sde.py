"""Controlled SDEs, Gaussian policies, and the policy-averaged (relaxed) problem.

A controlled SDE dS = μ(S, A) dt + σ(S, A) dB with reward rate ρ(S, A), under a stochastic policy
A ~ π(·|S) = N(m(S), Σ(S)), has the averaged coefficients (paper appendix A.1, DESIGN.md §2)

    μ̄(s) = E_π[μ(s, A)],   D(s) = E_π[σσᵀ(s, A)],   ρ̄(s) = E_π[ρ(s, A)].

How :meth:`ControlledSDE.averaged` computes the expectations (one decision per coefficient):

* closed form, exact when the coefficient has the structure:
  μ affine in a → μ̄ = μ(s, m);  σ independent of a → D = σσᵀ(s, m);
  ρ quadratic in a → ρ̄ = ρ(s, m) + ½ tr(∇²_a ρ(s, m) Σ(s));
* otherwise tensor Gauss–Hermite quadrature over A = m + L Z, Z ~ N(0, I_k), LLᵀ = Σ
  (probabilists' nodes, ``numpy.polynomial.hermite_e``; exact for polynomials of degree
  ≤ 2·order − 1 in each action component).

The structure is not declared by the user: it is *checked* by automatic differentiation, in
float64, at a set of states (the box's validation grid, thinned to ≤ 256 points) and of actions
(the policy mean and three fixed draws from the policy): ∂²_a μ = 0, ∂_a σ = 0, ∂³_a ρ = 0 to
round-off. A coefficient that passes at all those points is taken to have the structure
everywhere — an honest numerical test, not a proof (a function that switches its form outside the
checked points, e.g. with ``jnp.where``, would fool it; use ``method="quadrature"`` for those).
``method="closed_form"`` raises if any check fails instead of silently falling back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit.domain import Box, Domain, RealSpace
from hjb_toolkit.problem import FixedPolicyProblem, check_discount_rate

ArrayFn = Callable[..., jax.Array]


def _psd_sqrt(cov: np.ndarray) -> np.ndarray:
    """Symmetric square root L (LLᵀ = cov) of a PSD matrix; works for singular covariances."""
    lam, u = np.linalg.eigh(cov)
    return (u * np.sqrt(np.clip(lam, 0.0, None))) @ u.T


class LinearGaussianPolicy:
    """a = −K s + ξ, ξ ~ N(0, Σ_a) (state-independent action noise).

    Args:
      K: (k, n) feedback gain.
      action_cov: (k, k) covariance Σ_a, symmetric positive semi-definite (0: deterministic).
    """

    def __init__(self, K, action_cov):
        k = np.atleast_2d(np.asarray(K, dtype=np.float64))
        if k.ndim != 2:
            raise ValueError(f"K must be a (k, n) matrix, got shape {np.shape(K)}")
        cov = np.atleast_2d(np.asarray(action_cov, dtype=np.float64))
        if cov.shape != (k.shape[0], k.shape[0]):
            raise ValueError(f"action_cov must have shape ({k.shape[0]}, {k.shape[0]}) to match K {k.shape}, "
                             f"got {cov.shape}")
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(cov))):
            raise ValueError("K and action_cov must be finite")
        if not np.allclose(cov, cov.T, atol=1e-12):
            raise ValueError(f"action_cov must be symmetric, got {cov.tolist()}")
        lam = np.linalg.eigvalsh(cov)[0]
        if lam < -1e-12 * max(1.0, np.abs(cov).max()):
            raise ValueError(f"action_cov must be positive semi-definite; its smallest eigenvalue is {lam:.3g}")
        self.K = k
        self.action_cov = 0.5 * (cov + cov.T)
        self._scale = _psd_sqrt(self.action_cov)
        self.action_dim, self.state_dim = k.shape

    def mean(self, s: jax.Array) -> jax.Array:
        """s (n,) → (k,): −K s."""
        return -jnp.asarray(self.K) @ s

    def cov(self, s: jax.Array) -> jax.Array:
        """s (n,) → (k, k): Σ_a."""
        return jnp.asarray(self.action_cov) + 0.0 * s[0]

    def scale(self, s: jax.Array) -> jax.Array:
        """s (n,) → (k, k): L with LLᵀ = Σ_a (symmetric square root)."""
        return jnp.asarray(self._scale) + 0.0 * s[0]

    def sample(self, key: jax.Array, s: jax.Array) -> jax.Array:
        """A draw a = −Ks + Lε for s (n,) → (k,), or for a batch s (m, n) → (m, k)."""
        return _sample(self, key, s)

    def __repr__(self) -> str:
        return f"LinearGaussianPolicy(K={self.K.tolist()}, action_cov={self.action_cov.tolist()})"


class GaussianPolicy:
    """a ~ N(mean_fn(s), diag(std_fn(s)²)).

    Args:
      mean_fn: s (n,) → (k,) in ``jax.numpy``.
      std_fn: s (n,) → (k,) non-negative standard deviations per action component.
    """

    def __init__(self, mean_fn: ArrayFn, std_fn: ArrayFn):
        for pname, fn in (("mean_fn", mean_fn), ("std_fn", std_fn)):
            if not callable(fn):
                raise TypeError(f"{pname} must be a callable s -> (k,), got {type(fn).__name__}")
        self.mean_fn = mean_fn
        self.std_fn = std_fn

    def mean(self, s: jax.Array) -> jax.Array:
        return jnp.atleast_1d(self.mean_fn(s))

    def std(self, s: jax.Array) -> jax.Array:
        return jnp.atleast_1d(self.std_fn(s))

    def cov(self, s: jax.Array) -> jax.Array:
        return jnp.diag(self.std(s) ** 2)

    def scale(self, s: jax.Array) -> jax.Array:
        return jnp.diag(self.std(s))

    def sample(self, key: jax.Array, s: jax.Array) -> jax.Array:
        """A draw for s (n,) → (k,), or for a batch s (m, n) → (m, k)."""
        return _sample(self, key, s)


Policy = LinearGaussianPolicy | GaussianPolicy


def _sample(policy, key, s):
    s = jnp.asarray(s)

    def one(key, x):
        m = policy.mean(x)
        return m + policy.scale(x) @ jax.random.normal(key, m.shape, dtype=m.dtype)

    if s.ndim == 1:
        return one(key, s)
    if s.ndim == 2:
        return jax.vmap(one)(jax.random.split(key, s.shape[0]), s)
    raise ValueError(f"s must have shape (n,) or (m, n), got {s.shape}")


@dataclass(frozen=True)
class ActionStructure:
    """Which closed forms are exact (checked by autodiff at sample points, see the module doc)."""

    drift_affine: bool  # ∂²_a μ = 0
    diffusion_action_free: bool  # ∂_a σ = 0
    reward_quadratic: bool  # ∂³_a ρ = 0
    points_checked: int  # number of (state, action) pairs


def gauss_hermite(order: int, action_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Tensor Gauss–Hermite rule for E[f(Z)], Z ~ N(0, I_k): nodes (order**k, k), weights (order**k,)
    summing to 1."""
    if not isinstance(order, (int, np.integer)) or order < 1:
        raise ValueError(f"quadrature_order must be an integer >= 1, got {order!r}")
    x, w = np.polynomial.hermite_e.hermegauss(int(order))
    w = w / np.sqrt(2.0 * np.pi)
    grids = np.meshgrid(*([x] * action_dim), indexing="ij")
    wgrids = np.meshgrid(*([w] * action_dim), indexing="ij")
    nodes = np.stack([g.ravel() for g in grids], axis=-1)
    weights = np.prod(np.stack([g.ravel() for g in wgrids], axis=-1), axis=-1)
    return nodes, weights


def default_quadrature_order(action_dim: int) -> int:
    """16 nodes per axis for k = 1, 8 for k = 2, 5 for k = 3, 4 beyond (≤ 4^k evaluations)."""
    return {1: 16, 2: 8, 3: 5}.get(action_dim, 4)


class ControlledSDE:
    """dS = μ(S, A) dt + σ(S, A) dB with reward rate ρ(S, A).

    Args:
      drift: μ(s (n,), a (k,)) → (n,), in ``jax.numpy``.
      diffusion: σ(s, a) → (n, m).
      reward_rate: ρ(s, a) → ().
    """

    def __init__(self, drift: ArrayFn, diffusion: ArrayFn, reward_rate: ArrayFn):
        for pname, fn in (("drift", drift), ("diffusion", diffusion), ("reward_rate", reward_rate)):
            if not callable(fn):
                raise TypeError(f"{pname} must be a callable (s, a) -> array, got {type(fn).__name__}")
        self.drift = drift
        self.diffusion = diffusion
        self.reward_rate = reward_rate

    # --- shapes --------------------------------------------------------------------------------
    def _shapes(self, policy: Policy, n: int) -> tuple[int, int]:
        """(k, m): action and noise dimensions; ValueError on inconsistent shapes."""
        s = jax.ShapeDtypeStruct((n,), jnp.float64)
        with jax.enable_x64(True):
            try:
                mean = jax.eval_shape(policy.mean, s)
                scale = jax.eval_shape(policy.scale, s)
            except Exception as e:
                raise ValueError(f"policy could not be evaluated on a state of shape ({n},): "
                                 f"{type(e).__name__}: {e}") from None
            if len(mean.shape) != 1:
                raise ValueError(f"policy mean must return shape (k,), got {tuple(mean.shape)}")
            k = mean.shape[0]
            if tuple(scale.shape) != (k, k):
                raise ValueError(f"policy std/scale must match the action dimension {k}, got {tuple(scale.shape)}")
            a = jax.ShapeDtypeStruct((k,), jnp.float64)
            outs = {}
            for pname, fn in (("drift", self.drift), ("diffusion", self.diffusion), ("reward_rate", self.reward_rate)):
                try:
                    outs[pname] = tuple(jax.eval_shape(fn, s, a).shape)
                except Exception as e:
                    raise ValueError(f"{pname} could not be evaluated on a state ({n},) and an action ({k},): "
                                     f"{type(e).__name__}: {e}") from None
        if outs["drift"] != (n,):
            raise ValueError(f"drift(s, a) must return shape ({n},) (the domain's dimension), got {outs['drift']}")
        if len(outs["diffusion"]) != 2 or outs["diffusion"][0] != n:
            raise ValueError(f"diffusion(s, a) must return shape ({n}, m), got {outs['diffusion']}")
        if outs["reward_rate"] != ():
            raise ValueError(f"reward_rate(s, a) must return a scalar, got shape {outs['reward_rate']}")
        return k, outs["diffusion"][1]

    # --- structure check ---------------------------------------------------------------------
    def structure(self, policy: Policy, domain: Domain, max_states: int = 256, seed: int = 0) -> ActionStructure:
        """Check by autodiff which closed forms are exact (see the module docstring)."""
        n = domain.dim
        k, _ = self._shapes(policy, n)
        box = domain if isinstance(domain, Box) else Box(-np.ones(n), np.ones(n))
        per_axis = max(2, int(np.floor(max_states ** (1.0 / n))))
        states = box.grid(per_axis)
        z = np.vstack([np.zeros(k), np.random.default_rng(seed).standard_normal((3, k))])

        def at(s, zi):
            a = policy.mean(s) + policy.scale(s) @ zi
            d2mu = jax.hessian(self.drift, argnums=1)(s, a)
            dsig = jax.jacfwd(self.diffusion, argnums=1)(s, a)
            d3rho = jax.jacfwd(jax.hessian(self.reward_rate, argnums=1), argnums=1)(s, a)
            # scales so that "zero" means round-off relative to the size of the function
            mu_scale = 1.0 + jnp.max(jnp.abs(jax.jacfwd(self.drift, argnums=1)(s, a)))
            sig_scale = 1.0 + jnp.max(jnp.abs(self.diffusion(s, a)))
            rho_scale = 1.0 + jnp.max(jnp.abs(jax.hessian(self.reward_rate, argnums=1)(s, a)))
            return (jnp.max(jnp.abs(d2mu)) / mu_scale, jnp.max(jnp.abs(dsig)) / sig_scale,
                    jnp.max(jnp.abs(d3rho)) / rho_scale)

        with jax.enable_x64(True):
            f = jax.jit(jax.vmap(jax.vmap(at, in_axes=(None, 0)), in_axes=(0, None)))
            e_mu, e_sig, e_rho = (np.asarray(x) for x in f(jnp.asarray(states), jnp.asarray(z)))
        tol = 1e-9
        return ActionStructure(drift_affine=bool(np.all(e_mu <= tol)),
                               diffusion_action_free=bool(np.all(e_sig <= tol)),
                               reward_quadratic=bool(np.all(e_rho <= tol)),
                               points_checked=int(e_mu.size))

    def averaging_methods(self, policy: Policy, domain: Domain, method: str = "auto") -> dict[str, str]:
        """{'drift' | 'diffusion' | 'reward_rate': 'closed_form' | 'quadrature'} as
        :meth:`averaged` would choose them."""
        if method not in ("auto", "closed_form", "quadrature"):
            raise ValueError(f"method must be 'auto', 'closed_form' or 'quadrature', got {method!r}")
        if method == "quadrature":
            self._shapes(policy, domain.dim)
            return dict(drift="quadrature", diffusion="quadrature", reward_rate="quadrature")
        st = self.structure(policy, domain)
        ok = dict(drift=st.drift_affine, diffusion=st.diffusion_action_free, reward_rate=st.reward_quadratic)
        if method == "closed_form" and not all(ok.values()):
            what = dict(drift="drift affine in a", diffusion="diffusion independent of a",
                        reward_rate="reward_rate quadratic in a")
            failed = [what[c] for c, good in ok.items() if not good]
            raise ValueError(f"method='closed_form' needs {', '.join(failed)}, which the autodiff check at "
                             f"{st.points_checked} (state, action) points found false; use method='quadrature' "
                             "or 'auto'")
        return {c: ("closed_form" if good else "quadrature") for c, good in ok.items()}

    # --- averaging -----------------------------------------------------------------------------
    def averaged(self, policy: Policy, discount_rate: float, domain: Domain, method: str = "auto",
                 quadrature_order: int | None = None, name: str | None = None,
                 description: str = "") -> FixedPolicyProblem:
        """The policy-averaged :class:`FixedPolicyProblem` (μ̄, D, ρ̄) of this SDE under ``policy``.

        Args:
          policy: a :class:`LinearGaussianPolicy` or :class:`GaussianPolicy`.
          discount_rate: γ > 0.
          domain: Box or RealSpace.
          method: "auto" (closed form for each coefficient whose structure check passes,
            quadrature for the others), "closed_form" (all three; ValueError if a check fails),
            or "quadrature" (all three).
          quadrature_order: Gauss–Hermite nodes per action axis (default
            :func:`default_quadrature_order`).
        """
        check_discount_rate(discount_rate)
        if not isinstance(domain, (Box, RealSpace)):
            raise TypeError(f"domain must be a Box or RealSpace, got {type(domain).__name__}")
        k, _ = self._shapes(policy, domain.dim)
        methods = self.averaging_methods(policy, domain, method)
        order = default_quadrature_order(k) if quadrature_order is None else quadrature_order
        nodes, weights = gauss_hermite(order, k)
        mu, sig, rho = self.drift, self.diffusion, self.reward_rate

        def actions(s):  # (q, k) quadrature actions m(s) + L(s) z_i
            return policy.mean(s)[None, :] + jnp.asarray(nodes) @ policy.scale(s).T

        def expect(fn, s):
            vals = jax.vmap(lambda a: fn(s, a))(actions(s))
            return jnp.tensordot(jnp.asarray(weights), vals, axes=1)

        def sigsig(s, a):
            x = sig(s, a)
            return x @ x.T

        if methods["drift"] == "closed_form":
            def drift(s):
                return mu(s, policy.mean(s))
        else:
            def drift(s):
                return expect(mu, s)

        if methods["diffusion"] == "closed_form":
            def diffusion(s):
                return sigsig(s, policy.mean(s))
        else:
            def diffusion(s):
                return expect(sigsig, s)

        if methods["reward_rate"] == "closed_form":
            def reward_rate(s):
                m = policy.mean(s)
                h = jax.hessian(rho, argnums=1)(s, m)
                return rho(s, m) + 0.5 * jnp.sum(h * policy.cov(s))
        else:
            def reward_rate(s):
                return expect(rho, s)

        if not description:
            description = "averaged: " + ", ".join(f"{c} {m.replace('_', ' ')}" for c, m in methods.items())
        return FixedPolicyProblem(domain, drift, diffusion, reward_rate, discount_rate, name=name,
                                  description=description)


class ParametricSDE(ControlledSDE):
    """One member of a family of controlled SDEs: the SDE ``family(params)``.

    ``params`` is a pytree of arrays (e.g. a fitted model's coefficients) and ``key`` a hashable that
    names the family: everything that fixes ``family`` but the values of ``params`` (a model's class,
    exponents and dimensions, the reward's kind). Two members with equal keys must be the same
    family. A solver that compiles (``pde_solvers.optimal.policy_iteration``) traces ``params`` as an
    argument of its programs and keeps them per key, so that the members of one family — the models
    fitted from more and more data — share one compilation instead of compiling their coefficients
    as constants each time. Otherwise it is the ControlledSDE ``family(params)``.
    """

    def __init__(self, family: Callable[[object], ControlledSDE], params, key):
        try:
            hash(key)
        except TypeError:
            raise TypeError(f"key must be hashable (it names the family), got {type(key).__name__}") from None
        member = family(params)
        if not isinstance(member, ControlledSDE):
            raise TypeError(f"family(params) must return a ControlledSDE, got {type(member).__name__}")
        super().__init__(member.drift, member.diffusion, member.reward_rate)
        self.family, self.params, self.key = family, params, key


__all__ = ["ActionStructure", "ControlledSDE", "GaussianPolicy", "LinearGaussianPolicy", "ParametricSDE", "Policy",
           "default_quadrature_order", "gauss_hermite"]
