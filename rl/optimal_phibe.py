"""Optimal-PhiBE: continuous-time policy iteration from discrete-time data (Zhu, Zhang & Zhang,
arXiv 2506.05208), read from the paper and its authors' code, written anew here.

The control problem is dS = μ(S, A)dt + σ(S, A)dB, reward rate ρ(S, A), discount rate β = γ (the
continuous rate; the data's reward is r = ρΔt, DESIGN.md §4). For a policy π, V^π solves the HJB
βV = ρ(s, π(s)) + μ(s, π(s))·∇V + ½Σ(s, π(s)):∇²V, and the improved policy maximises the
"Q-function" (the Hamiltonian)

    Q^π(s, a) = ρ(s, a) + μ(s, a)·∇V^π(s) + ½Σ(s, a):∇²V^π(s),      π'(s) = argmax_a Q^π(s, a).

Neither μ nor Σ = σσᵀ is known. PhiBE replaces them by the moments of the observed increments
(actions held over each increment), of order 1 or 2:

    order 1:  μ̂ = Δ₁/Δt,                Σ̂ = Δ₁Δ₁ᵀ/Δt,
    order 2:  μ̂ = (2Δ₁ − ½Δ₂)/Δt,       Σ̂ = (2Δ₁Δ₁ᵀ − ½Δ₂Δ₂ᵀ)/Δt,

with Δ₁ = s_{t+1} − s_t and Δ₂ = s_{t+2} − s_t (order 2: the SAME action held over both steps, on
hold-aligned triples, ``rl.least_squares.phibe2_starts``). Each iteration k:

1. **evaluate** π_k by PhiBE from on-policy data: V_θ = θ·φ(s) with quadratic φ, θ solving the
   Galerkin system E[φ(βφ − μ̂·∇φ − ½Σ̂:∇²φ)ᵀ]θ = E[φρ] (:func:`phibe_value_system`; with
   ``diffusion=True`` this is ``rl.least_squares``' phibe1/phibe2 system);
2. **fit Q** by least squares (the Galerkin projection in L² of the data) on quadratic bases ψ(s, a)
   of the targets y = ρ + μ̂·∇V_θ(s) + ½Σ̂:∇²V_θ(s), from exploratory data (:func:`fit_q`);
3. **improve**: π_{k+1}(s) = argmax_a ĉ·ψ(s, a), an affine feedback a = Gs + g when the fitted Q
   is strictly concave in a (:func:`greedy_affine`).

``diffusion=False`` drops the Σ̂ terms in both steps (the authors' "deterministic" PhiBE, which
they recommend for LQR: for constant σ and quadratic V, ½Σ:∇²V is a constant that the basis 1
absorbs, while Σ̂ = Δ₁Δ₁ᵀ/Δt carries a state- and action-dependent O(Δt) term μμᵀΔt, so
dropping it removes a bias of the gain and a lot of variance). The default here.

Bases (``homogeneous=True``, the authors' choice for LQ): V: {1, s_is_j}; Q: {1, z_iz_j} with
z = (s, a); otherwise the linear monomials s_i (resp. z_i) are added (affine policies; problems
whose optimum is not odd in s). On the 1-D LQR (A = B = σ = Q = R = 1, β = 0.01) the fitted Q is
exactly quadratic, and at Δt the fixed point of the iteration is PhiBE's optimal gain: with the
action held, E[μ̂|s, a] = Âs + B̂a with Â = (e^{AΔt} − 1)/Δt, B̂ = ÂB/A at order 1, so the gain is
P̂B̂/R with P̂ the root of B̂²P²/R + (2Â − β)P − Q = 0: −2.4116 at Δt = 2 against the continuous
−2.4057 (:func:`lqr1d_phibe_gains`); the authors' code gives −2.41154 (10 seeds, spread 2e-5),
``tests/data/optimal_phibe_lqr1d.json``.

Everything here is NumPy float64 and pure; the data come in as :class:`PhiBEData` (built from
``hjb_toolkit.simulate.Transitions`` by :func:`phibe_data`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from rl.least_squares import phibe2_starts

ORDERS = (1, 2)


# ---------------------------------------------------------------------------------------------
# Data


@dataclass(frozen=True)
class PhiBEData:
    """Rows (s_t, a_t, ρ_t, s_{t+1}[, s_{t+2}]) of held-action data, float64.

    Fields:
      obs: (R, n) s_t; action: (R, k) a_t (held over the row's increments); reward_rate: (R,) ρ(s_t, a_t)
      = r_t/Δt; next_obs: (R, n) s_{t+1}; next_obs_2step: (R, n) s_{t+2} (order 2) or None; dt: Δt.
    """

    obs: np.ndarray
    action: np.ndarray
    reward_rate: np.ndarray
    next_obs: np.ndarray
    next_obs_2step: np.ndarray | None
    dt: float

    @property
    def order(self) -> int:
        return 1 if self.next_obs_2step is None else 2

    @property
    def n_rows(self) -> int:
        return int(self.obs.shape[0])


def check_order(order) -> int:
    """PhiBE's order, 1 or 2, as an int (ValueError naming ``order`` otherwise)."""
    if isinstance(order, bool) or order not in ORDERS:
        raise ValueError(f"order must be 1 or 2 (PhiBE's order), got {order!r}")
    return int(order)


def phibe_data(transitions, order: int, dt: float | None = None) -> PhiBEData:
    """The rows of ``transitions`` (``hjb_toolkit.simulate.Transitions``, leading shape (P, T); its
    ``action`` is the action the Q-function is written in) for PhiBE of ``order``.

    Order 1: every step. Order 2: the triples of ``rl.least_squares.phibe2_starts`` (hold-aligned
    and non-overlapping when ``transitions.hold`` ≥ 2; on per-step resampled actions the second
    increment runs under a new action and the combination is only first order). Δt from
    ``transitions.dt`` when set.
    """
    order = check_order(order)
    t_dt = float(getattr(transitions, "dt", 0.0) or 0.0)
    dt = t_dt if t_dt > 0 else dt
    if dt is None or not (math.isfinite(float(dt)) and float(dt) > 0):
        raise ValueError(f"dt must be finite and > 0 (these transitions do not carry Δt), got {dt!r}")
    obs = np.asarray(transitions.obs, np.float64)
    act = np.asarray(transitions.action, np.float64)
    nxt = np.asarray(transitions.next_obs, np.float64)
    rate = np.asarray(transitions.reward, np.float64) / float(dt)
    n, k = obs.shape[-1], act.shape[-1]
    if order == 1:
        return PhiBEData(obs.reshape(-1, n), act.reshape(-1, k), rate.reshape(-1), nxt.reshape(-1, n), None,
                         float(dt))
    if obs.shape[1] < 2:
        raise ValueError(f"order 2 needs paths of at least 2 steps, got n_steps={obs.shape[1]}")
    t0 = phibe2_starts(obs.shape[1], int(getattr(transitions, "hold", 1) or 1))
    return PhiBEData(obs[:, t0].reshape(-1, n), act[:, t0].reshape(-1, k), rate[:, t0].reshape(-1),
                     nxt[:, t0].reshape(-1, n), nxt[:, t0 + 1].reshape(-1, n), float(dt))


def increment_moments(data: PhiBEData) -> tuple[np.ndarray, np.ndarray]:
    """(μ̂ (R, n), Σ̂ (R, n, n)) of the rows: order 1 Δ₁/Δt and Δ₁Δ₁ᵀ/Δt; order 2
    (2Δ₁ − ½Δ₂)/Δt and (2Δ₁Δ₁ᵀ − ½Δ₂Δ₂ᵀ)/Δt (module docstring)."""
    d1 = data.next_obs - data.obs
    outer = lambda d: d[:, :, None] * d[:, None, :]  # noqa: E731
    if data.next_obs_2step is None:
        return d1 / data.dt, outer(d1) / data.dt
    d2 = data.next_obs_2step - data.obs
    return (2.0 * d1 - 0.5 * d2) / data.dt, (2.0 * outer(d1) - 0.5 * outer(d2)) / data.dt


# ---------------------------------------------------------------------------------------------
# Quadratic bases


def monomials(dim: int, homogeneous: bool) -> list[tuple[int, ...]]:
    """Index tuples of the basis on R^dim: () = 1, (i,) = x_i (not when homogeneous), (i, j) = x_ix_j, i ≤ j."""
    linear = [] if homogeneous else [(i,) for i in range(dim)]
    return [()] + linear + list(itertools.combinations_with_replacement(range(dim), 2))


def basis_values(x: np.ndarray, terms: Sequence[tuple[int, ...]]) -> np.ndarray:
    """(R, p) the monomials ``terms`` at x (R, d)."""
    cols = [np.ones(x.shape[0]) if not t else (x[:, t[0]] if len(t) == 1 else x[:, t[0]] * x[:, t[1]])
            for t in terms]
    return np.stack(cols, axis=-1)


def basis_gradients(x: np.ndarray, terms: Sequence[tuple[int, ...]]) -> np.ndarray:
    """(R, p, d) ∇ of each monomial at x (R, d)."""
    r, d = x.shape
    g = np.zeros((r, len(terms), d))
    for j, t in enumerate(terms):
        if len(t) == 1:
            g[:, j, t[0]] = 1.0
        elif len(t) == 2:
            g[:, j, t[0]] += x[:, t[1]]
            g[:, j, t[1]] += x[:, t[0]]
    return g


def basis_hessians(dim: int, terms: Sequence[tuple[int, ...]]) -> np.ndarray:
    """(p, d, d) the (constant) Hessians of the monomials."""
    h = np.zeros((len(terms), dim, dim))
    for j, t in enumerate(terms):
        if len(t) == 2:
            h[j, t[0], t[1]] += 1.0
            h[j, t[1], t[0]] += 1.0
    return h


# ---------------------------------------------------------------------------------------------
# Policy evaluation (PhiBE)


def phibe_value_system(data: PhiBEData, terms, discount_rate: float, *, diffusion: bool
                       ) -> tuple[np.ndarray, np.ndarray]:
    """A (p, p), b (p,) of PhiBE's Galerkin system for V = θ·φ (module docstring, step 1), sample means:

        A = E[φ(s)(βφ(s) − μ̂·∇φ(s) − ½Σ̂:∇²φ)ᵀ],   b = E[φ(s)ρ],

    without the Σ̂ term when ``diffusion`` is False."""
    s = data.obs
    phi = basis_values(s, terms)
    grad = basis_gradients(s, terms)
    mu, sig = increment_moments(data)
    gen = -np.einsum("rn,rpn->rp", mu, grad)
    if diffusion:
        gen -= 0.5 * np.einsum("rnm,pnm->rp", sig, basis_hessians(s.shape[1], terms))
    A = phi.T @ (discount_rate * phi + gen) / data.n_rows
    b = phi.T @ data.reward_rate / data.n_rows
    return A, b


def _solve(A: np.ndarray, b: np.ndarray, ridge: float = 0.0) -> np.ndarray:
    M = A + ridge * np.eye(len(b))
    try:
        return np.linalg.solve(M, b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(M, b, rcond=None)[0]


def evaluate_policy(data: PhiBEData, discount_rate: float, *, homogeneous: bool = True, diffusion: bool = False,
                    ridge: float = 0.0) -> np.ndarray:
    """θ of V_θ = θ·φ(s) (φ = :func:`monomials` (n, homogeneous)) from on-policy ``data``."""
    terms = monomials(data.obs.shape[1], homogeneous)
    return _solve(*phibe_value_system(data, terms, discount_rate, diffusion=diffusion), ridge)


# ---------------------------------------------------------------------------------------------
# The Q-function and the greedy policy


def q_targets(data: PhiBEData, theta: np.ndarray, *, homogeneous: bool = True, diffusion: bool = False) -> np.ndarray:
    """y (R,) = ρ + μ̂·∇V_θ(s) + ½Σ̂:∇²V_θ (module docstring, step 2; no Σ̂ term when not ``diffusion``)."""
    n = data.obs.shape[1]
    terms = monomials(n, homogeneous)
    mu, sig = increment_moments(data)
    grad_v = np.einsum("p,rpn->rn", theta, basis_gradients(data.obs, terms))
    y = data.reward_rate + np.einsum("rn,rn->r", mu, grad_v)
    if diffusion:
        hess_v = np.einsum("p,pnm->nm", theta, basis_hessians(n, terms))
        y = y + 0.5 * np.einsum("rnm,nm->r", sig, hess_v)
    return y


def fit_q(data: PhiBEData, theta: np.ndarray, *, homogeneous: bool = True, diffusion: bool = False,
          ridge: float = 0.0) -> np.ndarray:
    """ĉ of Q_ĉ(s, a) = ĉ·ψ(z), z = (s, a), ψ = :func:`monomials` (n + k, homogeneous): the least-squares
    (Galerkin) fit E[ψψᵀ]ĉ = E[ψy] of :func:`q_targets`."""
    z = np.concatenate([data.obs, data.action], axis=-1)
    psi = basis_values(z, monomials(z.shape[1], homogeneous))
    y = q_targets(data, theta, homogeneous=homogeneous, diffusion=diffusion)
    return _solve(psi.T @ psi / data.n_rows, psi.T @ y / data.n_rows, ridge)


@dataclass(frozen=True)
class AffinePolicy:
    """a = G s + g (G (k, n), g (k,))."""

    G: np.ndarray
    g: np.ndarray

    def __call__(self, s: np.ndarray) -> np.ndarray:
        return np.asarray(s, np.float64) @ self.G.T + self.g


def q_blocks(c: np.ndarray, n: int, k: int, homogeneous: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(C_aa (k, k) symmetric, C_as (k, n), c_a (k,)) of Q_c(s, a) = … + aᵀC_aa a + aᵀC_as s + c_a·a."""
    terms = monomials(n + k, homogeneous)
    caa, cas, ca = np.zeros((k, k)), np.zeros((k, n)), np.zeros(k)
    for coef, t in zip(c, terms):
        if len(t) == 1 and t[0] >= n:
            ca[t[0] - n] += coef
        elif len(t) == 2:
            i, j = t
            if i >= n and j >= n:
                if i == j:
                    caa[i - n, i - n] += coef
                else:
                    caa[i - n, j - n] += 0.5 * coef
                    caa[j - n, i - n] += 0.5 * coef
            elif i < n <= j:
                cas[j - n, i] += coef
    return caa, cas, ca


def greedy_affine(c: np.ndarray, n: int, k: int, homogeneous: bool) -> AffinePolicy | None:
    """argmax_a Q_c(s, a) = −(2C_aa)⁻¹(C_as s + c_a), or None when Q_c is not strictly concave in a
    (C_aa not negative definite: no maximiser)."""
    caa, cas, ca = q_blocks(c, n, k, homogeneous)
    if np.any(np.linalg.eigvalsh(caa) >= 0):
        return None
    inv = np.linalg.inv(2.0 * caa)
    return AffinePolicy(G=-inv @ cas, g=-inv @ ca)


# ---------------------------------------------------------------------------------------------
# The iteration


@dataclass(frozen=True)
class OptimalPhiBEResult:
    """What :func:`optimal_phibe` returns: ``policies`` π_0 … π_K (π_0 the initial one), ``thetas``
    the V_θ of π_0 … π_{K−1}, ``q_coefficients`` the fits, ``concave`` whether each improvement had
    a maximiser (where not, the policy was kept), ``env_rows`` the rows of on-policy data used."""

    policies: list
    thetas: list
    q_coefficients: list
    concave: list
    env_rows: int

    @property
    def policy(self) -> AffinePolicy:
        return self.policies[-1]


def optimal_phibe(q_data: PhiBEData, on_policy: Callable[[AffinePolicy, int], PhiBEData], initial: AffinePolicy, *,
                  discount_rate: float, iterations: int, homogeneous: bool = True, diffusion: bool = False,
                  ridge: float = 0.0) -> OptimalPhiBEResult:
    """Optimal-PhiBE's policy iteration (module docstring): for k = 0 … K−1, V_θ of π_k from
    ``on_policy(π_k, k)`` (fresh rows of π_k, as the authors collect them), Q from ``q_data`` (fixed
    exploratory rows, actions varied), π_{k+1} = argmax_a Q."""
    if not (math.isfinite(float(discount_rate)) and discount_rate > 0):
        raise ValueError(f"discount_rate must be finite and > 0 (the continuous rate γ), got {discount_rate!r}")
    if isinstance(iterations, bool) or int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
    n, k = q_data.obs.shape[1], q_data.action.shape[1]
    policies, thetas, coefs, concave, rows = [initial], [], [], [], 0
    for it in range(int(iterations)):
        data = on_policy(policies[-1], it)
        rows += data.n_rows
        theta = evaluate_policy(data, discount_rate, homogeneous=homogeneous, diffusion=diffusion, ridge=ridge)
        c = fit_q(q_data, theta, homogeneous=homogeneous, diffusion=diffusion, ridge=ridge)
        nxt = greedy_affine(c, n, k, homogeneous)
        thetas.append(theta)
        coefs.append(c)
        concave.append(nxt is not None)
        policies.append(nxt if nxt is not None else policies[-1])
    return OptimalPhiBEResult(policies=policies, thetas=thetas, q_coefficients=coefs, concave=concave, env_rows=rows)


# ---------------------------------------------------------------------------------------------
# The 1-D LQR fixed points (closed forms, for tests)


def lqr1d_phibe_gains(A: float, B: float, Q: float, R: float, beta: float, dt: float | None = None,
                      order: int = 1) -> tuple[float, float]:
    """The two fixed points b (a = bs) of Optimal-PhiBE on the 1-D LQR dS = (AS + Ba)dt + σdB,
    ρ = −(Qs² + Ra²), with exact held-action data and ``diffusion=False`` (None: the continuous
    Riccati equation), sorted ascending.

    With the action held over both increments, E[μ̂|s, a] = Âs + B̂a: order 1
    Â = (e^{AΔt} − 1)/Δt, order 2 Â = (2(e^{AΔt} − 1) − ½(e^{2AΔt} − 1))/Δt, and B̂ = ÂB/A. The
    evaluation gives P = −(Q + Rb²)/(β − 2(Â + B̂b)), the Q-fit is exact, −Qs² − Ra² + 2Ps(Âs + B̂a),
    and its maximiser b = PB̂/R; eliminating P: B̂²P²/R + (2Â − β)P − Q = 0, two roots. At order 1
    with Â > 0 the one with P < 0 is the limit (the smaller b); at order 2 and Δt = 2, Â < 0 and the
    iteration from b₀ = −1.2 goes to the smaller b (P > 0 there: the second-order model is not a
    control problem with a negative value at that Δt, but its iteration still settles).
    """
    if dt is None:
        a_hat, b_hat = A, B
    else:
        e1, e2 = math.expm1(A * dt), math.expm1(2 * A * dt)
        a_hat = e1 / dt if check_order(order) == 1 else (2 * e1 - 0.5 * e2) / dt
        b_hat = a_hat * B / A
    qa, qb, qc = b_hat ** 2 / R, 2 * a_hat - beta, -Q
    disc = math.sqrt(qb * qb - 4 * qa * qc)
    roots = sorted(p * b_hat / R for p in ((-qb + disc) / (2 * qa), (-qb - disc) / (2 * qa)))
    return roots[0], roots[1]


__all__ = ["AffinePolicy", "ORDERS", "OptimalPhiBEResult", "PhiBEData", "basis_gradients", "basis_hessians",
           "basis_values", "check_order", "evaluate_policy", "fit_q", "greedy_affine", "increment_moments",
           "lqr1d_phibe_gains", "monomials", "optimal_phibe", "phibe_data", "phibe_value_system", "q_blocks",
           "q_targets"]
