"""Least-squares policy evaluation from sample transitions with linear features V_θ = θ·φ.

Each method solves one linear system θ̂ = (Â + λI)⁻¹b̂ (λ = ``ridge``, default 0) whose matrices are
sample means over the transitions. Notation: Δt the time step, γ the discount RATE, γ_d = e^{−γΔt},
r = ρΔt the per-step reward (``Transitions.reward``), and for an increment Δ at a state s

    Gφ(s; Δ) = ∇φ(s)·Δ + ½ΔᵀH_φ(s)Δ        (p,), H_φ the Hessian of each feature,
    ψ(s; Δ)  = γφ(s) − Gφ(s; Δ)/Δt           the sample HJB operator (γ − L̂) applied to φ.

Methods (:data:`METHODS`), each a row average E over the transitions used:

- ``lstd``: A = E[φ(s)(φ(s) − γ_dφ(s′))ᵀ]/Δt, b = E[φ(s)r]/Δt: LSTD(0), the fixed point of TD's
  semi-gradient (``rl.losses.td``); it solves the discrete chain's Bellman equation, an O(Δt)
  bias. Reflection is never masked here: s′ is the successor of s in the reflected chain whose
  value TD learns (``mask_reflected`` does not apply; ``n_masked`` is 0).
- ``phibe1``: A = E[φ(s)ψ(s; Δs)ᵀ], b = E[φ(s)r]/Δt: PhiBE of first order (Zhu, arXiv
  2405.12535), the Galerkin system of the HJB (γ − L̂)V = ρ with the generator L̂ estimated from
  one-step increments, μ̂ = E[Δs | s]/Δt and Σ̂ = E[ΔsΔsᵀ | s]/Δt (uncentred). It is the fixed
  point of naive-dTD's semi-gradient (DESIGN.md §4.1/4.2): naive-dTD's expected gradient is
  2γΔt²·(Aθ − b). Bias O(Δt).
- ``phibe2``: PhiBE of second order, with Δ₁ = s_{t+1} − s_t and Δ₂ = s_{t+2} − s_t on the same
  path: A = E[φ(s)ψ₂(s)ᵀ], ψ₂ = γφ − (2Gφ(s; Δ₁) − ½Gφ(s; Δ₂))/Δt, b = E[φ(s)r]/Δt. Derivation: for a
  smooth f, E[f(s_{kΔt}) − f(s)] = kΔt·Lf + ½(kΔt)²L²f + O(Δt³), so (4E[f(s_Δt) − f] − E[f(s_2Δt) − f])/(2Δt)
  = Lf + O(Δt²). Applied to f = x − s and f = (x − s)(x − s)ᵀ (whose generators at x = s are μ̄ and
  D) it gives μ̂₂ = (4E[Δ₁] − E[Δ₂])/(2Δt) and Σ̂₂ = (4E[Δ₁Δ₁ᵀ] − E[Δ₂Δ₂ᵀ])/(2Δt), each with bias
  O(Δt²): PhiBE's coefficients (2, −½) of the second order. L̂₂V = μ̂₂·∇V + ½Σ̂₂:∇²V is then
  exactly (2Gφ(Δ₁) − ½Gφ(Δ₂))/Δt in the sample. The rows are t = 0 … T − 2 of each path.
- ``iv-dtd``: A = E[ψ(s_t; Δs_{t−1})ψ(s_t; Δs_t)ᵀ], b = E[ψ(s_t; Δs_{t−1})r_t]/Δt: the normal
  equations of the lagged-instrument loss ``rl.losses.iv_dtd`` (its expected gradient is
  Δt²·(Aθ − b): δ_t = r_t − Δtψ(Δs_t)ᵀθ, z_t = −Δtψ(Δs_{t−1})ᵀθ). Rows t = 1 … T − 1.
- ``ds-dtd``: A = ½E[ψ₁ψ₂ᵀ + ψ₂ψ₁ᵀ], b = ½E[ψ₁r₂ + ψ₂r₁]/Δt, ψ_i = ψ(s; s′_i − s): the normal
  equations of the double-sampled loss ``rl.losses.ds_dtd`` (expected gradient 2Δt²·(Aθ − b));
  needs the branched successor (``Transitions.next_obs2``).

Every A is normalised so that as Δt → 0 it tends to the Galerkin matrix E_ν[φ(γ − L)φᵀ] (or, for
iv/ds, its Petrov–Galerkin/least-squares analogue) and b to E_ν[φρ̄]. ``rl.expected.least_squares_system``
computes the same A and b exactly (quadrature in the increment, the same reflection), so as N
grows θ̂ converges to its fixed point.

Walls (``mask_reflected``, default False): with it, a row whose increment(s) were reflected at a
wall (``Transitions.reflected``/``reflected2``) is dropped: for phibe2 and iv-dtd both increments
must be clean, for ds-dtd both successors (the system is then the conditional one given clean
increments). It is off by default because it makes every fixed point worse (rl.expected, ou1d,
degree 6, relative error against the FEM V^π on fit_value's ν, unmasked → masked: Δt = 0.1
phibe1 0.0084 → 0.0111, phibe2 0.0089 → 0.0206, iv-dtd 0.037 → 0.068, ds-dtd 0.0102 → 0.0125;
Δt = 0.01 phibe1 0.0113 → 0.0137, phibe2 0.0113 → 0.0210, iv-dtd 0.0358 → 0.0399). Why: a
reflected increment is not an SDE increment, but its mean carries the wall's local time, which is
what turns the Galerkin system of the strong form into the weak (Neumann) one; a clean increment
from within ≈ √Δt of a wall is biased just as much the other way (a truncated Gaussian), so
dropping the reflected ones does not remove the wall's O(1) contribution and adds an O(√Δt) one.

Order of PhiBE-2 and the action hold: its O(Δt²) bias needs the SAME action over both increments
of a triple. On data whose actions are held for k ≥ 2 steps (``Transitions.hold``, sample-and-hold,
the convention of PhiBE's authors) the rows are the hold-aligned, non-overlapping triples
t = 0, k, 2k, … (:func:`phibe2_starts`). On the toolkit's default data (actions resampled every
step, overlapping triples) phibe2 is only FIRST order: the action noise of the second step is
independent of the first's, so 2Δ₁Δ₁ᵀ − ½Δ₂Δ₂ᵀ keeps BΣ_aBᵀΔt² of it, an O(Δt) bias of the
diffusion (and of the drift where μ is nonlinear in a). Measured on the exact expected system of a
1-D linear SDE sampled exactly (A = −0.5, B = 1, K = 0.5, σ = 0.5, Σ_a = 0.25, γ = 1; relative
error of θ against V^π over Δt = 0.2 … 0.025, tests/rl/test_phibe_hold.py): fitted slope 0.96 on
resampled actions (0.051 → 0.0069), 1.94 on hold-2 triples (0.012 → 0.00022); phibe1 1.01.

Caveat on PhiBE-2 with this toolkit's data: its O(Δt²) bias holds for transitions of the SDE
itself. The simulator's transitions are Euler–Maruyama steps of the same Δt, whose one-step
moments are E[Δ₁] = μ̄Δt exactly and E[Δ₁Δ₁ᵀ] = DΔt + μ̄μ̄ᵀΔt²; then the two-step combination gives
μ̂₂ = μ̄ − ½Δt(∇μ̄)μ̄ + …, an O(Δt) bias that PhiBE-1's μ̂₁ = μ̄ does not have (measured on
doublewell1d at Δt = 0.1: PhiBE-2's fixed point is further from V^π than PhiBE-1's).
The exact sampler of linear SDEs (``hjb_toolkit.simulate``, ``scheme="exact"``) has the true
transition law instead, on which PhiBE-2's second order is observable (above).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit.simulate import Transitions, check_dt

#: The methods of :func:`solve`.
METHODS = ("lstd", "phibe1", "phibe2", "iv-dtd", "ds-dtd")

#: The row keys each method's system reads (besides ``reward`` (R,) = r and the weights):
#: obs = s (R, n); next_obs = s′; next_obs_2step = s_{t+2} (phibe2); prev_obs = s_{t−1} (iv-dtd);
#: next_obs2 and reward2 = the second successor (ds-dtd).
ROW_KEYS = {"lstd": ("obs", "next_obs"), "phibe1": ("obs", "next_obs"),
            "phibe2": ("obs", "next_obs", "next_obs_2step"), "iv-dtd": ("prev_obs", "obs", "next_obs"),
            "ds-dtd": ("obs", "next_obs", "next_obs2", "reward2")}

_CHUNK_ROWS = 1 << 16
"""Rows per jitted chunk (bounds the (rows, p) arrays held at once)."""


@dataclass(frozen=True, eq=False)
class LeastSquaresFit:
    """What :func:`solve` returns.

    Fields:
      method: one of :data:`METHODS`.
      theta: (p,) the solution of (A + ridge·I)θ = b.
      A: (p, p), b: (p,) the sample system (module docstring; ridge not included).
      n_rows: rows used; n_masked: rows dropped because an increment was reflected.
      features: the feature map (``rl.expected.FeatureMap``); dt, discount_rate, ridge: as solved.
    """

    method: str
    theta: np.ndarray
    A: np.ndarray
    b: np.ndarray
    n_rows: int
    n_masked: int
    features: object
    dt: float
    discount_rate: float
    ridge: float = 0.0

    def value(self, points) -> np.ndarray:
        """V_θ̂ at points (m, n) → (m,)."""
        return self.features(points) @ self.theta

    def value_grad(self, points) -> np.ndarray:
        """∇V_θ̂ at points (m, n) → (m, n)."""
        p = np.asarray(points, np.float64)
        if p.ndim != 2 or p.shape[1] != self.features.dim:
            raise ValueError(f"points must have shape (m, {self.features.dim}), got {p.shape}")
        with jax.enable_x64(True):
            grad = _value_grad_fn(self.features)(jnp.asarray(self.theta), jnp.asarray(p))
            return np.asarray(grad, np.float64)


_VALUE_GRAD_TRACES = [0]


def value_grad_trace_count() -> int:
    """How many times this process has traced the program of :meth:`LeastSquaresFit.value_grad`
    (once per feature map and points shape: θ is an argument, so fits of one feature map share it)."""
    return _VALUE_GRAD_TRACES[0]


@functools.lru_cache(maxsize=32)
def _value_grad_fn(features):
    """The jitted ``(θ (p,), points (m, n)) -> ∇(θ·φ) (m, n)`` of one feature map (float64 under the
    caller's ``jax.enable_x64``), cached per feature map."""

    def gradients(theta, points):
        _VALUE_GRAD_TRACES[0] += 1  # runs only while tracing
        return jax.vmap(jax.grad(lambda s: jnp.dot(theta, features.fn(s))))(points)

    return jax.jit(gradients)


def check_method(method: str) -> str:
    """``method`` if it is one of :data:`METHODS`, else a ValueError naming the valid ones."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    return method


# ---------------------------------------------------------------------------------------------
# Rows from transitions


def phibe2_starts(n_steps: int, hold: int = 1) -> np.ndarray:
    """The start times t of phibe2's two-step triples (s_t, s_{t+1}, s_{t+2}) on paths of
    ``n_steps`` transitions.

    - ``hold = 1`` (the action resampled every step): every t = 0 … T − 2 (overlapping triples).
    - ``hold = k ≥ 2`` (sample-and-hold, ``Transitions.hold``): t = 0, k, 2k, … with t + 2 ≤ T,
      hold-aligned and non-overlapping (PhiBE's authors' convention): both increments of a triple
      then carry the SAME action a_t, which is what the two-step combination 2Δ₁ − ½Δ₂ needs to
      cancel the O(Δt) term of the law of the held-action SDE. Overlapping rows would mix triples
      whose second step runs under a new action.
    """
    n_steps, hold = int(n_steps), int(hold)
    if hold < 1:
        raise ValueError(f"hold must be an integer >= 1, got {hold}")
    if hold == 1:
        return np.arange(max(n_steps - 1, 0))
    return np.arange(0, max(n_steps - 1, 0), hold)



def transition_rows(method: str, transitions: Transitions, *, mask_reflected: bool = False
                    ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The rows ``method`` uses, as float64 NumPy arrays with leading dimension R, and the clean
    mask (R,) (1.0 where no increment of the row was reflected, or everywhere when not masking).

    Rows are path-major. ``phibe2`` uses the triples of :func:`phibe2_starts` (t = 0 … T − 2, or
    t = 0, k, 2k, … on data whose actions are held for k steps), ``iv-dtd`` t = 1 … T − 1; both need
    T ≥ 2; ``ds-dtd`` needs the branched successor.
    """
    check_method(method)
    if not isinstance(transitions, Transitions):
        raise TypeError(f"transitions must be hjb_toolkit.simulate.Transitions, got {type(transitions).__name__}")
    obs = np.asarray(transitions.obs, np.float64)
    if obs.ndim != 3:
        raise ValueError(f"transitions must have leading shape (n_paths, n_steps), got obs of shape {obs.shape}")
    n = obs.shape[-1]
    nxt = np.asarray(transitions.next_obs, np.float64)
    rew = np.asarray(transitions.reward, np.float64)
    refl = (np.zeros(rew.shape, bool) if transitions.reflected is None
            else np.asarray(transitions.reflected, bool))
    flat = lambda x: x.reshape(-1, n) if x.ndim == 3 else x.reshape(-1)  # noqa: E731
    if method in ("lstd", "phibe1"):
        rows = {"obs": obs, "next_obs": nxt, "reward": rew}
        dirty = refl if method == "phibe1" else np.zeros_like(refl)
    elif method in ("phibe2", "iv-dtd"):
        if obs.shape[1] < 2:
            raise ValueError(f"method {method!r} needs paths of at least 2 steps, got n_steps={obs.shape[1]}")
        if method == "phibe2":
            t0 = phibe2_starts(obs.shape[1], int(getattr(transitions, "hold", 1) or 1))
            rows = {"obs": obs[:, t0], "next_obs": nxt[:, t0], "next_obs_2step": nxt[:, t0 + 1], "reward": rew[:, t0]}
            dirty = refl[:, t0] | refl[:, t0 + 1]
        else:
            rows = {"prev_obs": obs[:, :-1], "obs": obs[:, 1:], "next_obs": nxt[:, 1:], "reward": rew[:, 1:]}
            dirty = refl[:, :-1] | refl[:, 1:]
    else:
        if transitions.next_obs2 is None:
            raise ValueError("method 'ds-dtd' needs a second, independent successor of every state: "
                             "simulate with branch=True")
        refl2 = (np.zeros(rew.shape, bool) if transitions.reflected2 is None
                 else np.asarray(transitions.reflected2, bool))
        rows = {"obs": obs, "next_obs": nxt, "next_obs2": np.asarray(transitions.next_obs2, np.float64),
                "reward": rew, "reward2": np.asarray(transitions.reward2, np.float64)}
        dirty = refl | refl2
    clean = np.ones(dirty.shape) if not mask_reflected else (~dirty).astype(np.float64)
    return {k: flat(v) for k, v in rows.items()}, flat(clean)


# ---------------------------------------------------------------------------------------------
# The weighted system


def weighted_system(method: str, rows: Mapping[str, np.ndarray], weights: np.ndarray, features, *,
                    discount_rate: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A (p, p), b (p,) = Σ_r w_r·(A_r, b_r) over the rows (module docstring), float64.

    With w = 1/R this is the sample mean (:func:`solve`); ``rl.expected`` passes quadrature weights.
    """
    check_method(method)
    dt = check_dt(dt)
    gamma = float(discount_rate)
    if not (math.isfinite(gamma) and gamma > 0):
        raise ValueError(f"discount_rate must be finite and > 0 (the continuous rate γ), got {discount_rate!r}")
    w = np.asarray(weights, np.float64).reshape(-1)
    keys = ROW_KEYS[method] + ("reward",)
    missing = [k for k in keys if k not in rows]
    if missing:
        raise ValueError(f"method {method!r} needs row key(s) {missing}; the rows have {sorted(rows)}")
    rows = {k: np.asarray(rows[k], np.float64) for k in keys}
    if any(v.shape[0] != w.shape[0] for v in rows.values()):
        raise ValueError(f"every row array must have {w.shape[0]} rows (the weights)")
    p = features.size
    run = _chunk_fn(method, features)
    size = max(1, min(len(w), _CHUNK_ROWS))
    n_chunks = -(-len(w) // size)
    pad = n_chunks * size - len(w)
    rows = {k: np.concatenate([v, np.repeat(v[:1], pad, axis=0)]) for k, v in rows.items()}
    w = np.concatenate([w, np.zeros(pad)])
    A, b = np.zeros((p, p)), np.zeros(p)
    with jax.enable_x64(True):
        consts = (jnp.asarray(gamma), jnp.asarray(dt), jnp.asarray(math.exp(-gamma * dt)))
        for c in range(n_chunks):
            sl = slice(c * size, (c + 1) * size)
            a_c, b_c = run({k: jnp.asarray(v[sl]) for k, v in rows.items()}, jnp.asarray(w[sl]), *consts)
            A += np.asarray(a_c)
            b += np.asarray(b_c)
    return A, b


def phi_and_generator(features, s, d):
    """(φ(s), Gφ(s; d)) (p,) each, Gφ = ∇φ·d + ½dᵀ∇²φ d: nested jvp along d (d a constant), as
    rl.losses._dtd_row."""
    inner = lambda x: jax.jvp(features.fn, (x,), (d,))  # noqa: E731
    (phi, first), (_, second) = jax.jvp(inner, (s,), (d,))
    return phi, first + 0.5 * second


@functools.lru_cache(maxsize=32)
def _chunk_fn(method: str, features):
    """The jitted ``(rows, weights, γ, Δt, γ_d) -> (A, b)`` of one chunk (cached per method and
    features; γ, Δt traced)."""
    phi_and_g = functools.partial(phi_and_generator, features)

    def row(r, gamma, dt, discount):
        """(pairs, b_r): A_r = Σ outer(u, v) over the (u, v) of ``pairs`` (one pair, two for ds-dtd)."""
        s = r["obs"]
        if method == "lstd":
            phi, phi_next = features.fn(s), features.fn(r["next_obs"])
            return ((phi, (phi - discount * phi_next) / dt),), phi * r["reward"] / dt
        phi, g1 = phi_and_g(s, r["next_obs"] - s)
        psi1 = gamma * phi - g1 / dt
        rho = r["reward"] / dt
        if method == "phibe1":
            return ((phi, psi1),), phi * rho
        if method == "phibe2":
            _, g2 = phi_and_g(s, r["next_obs_2step"] - s)
            return ((phi, gamma * phi - (2.0 * g1 - 0.5 * g2) / dt),), phi * rho
        if method == "iv-dtd":
            _, g_prev = phi_and_g(s, s - r["prev_obs"])
            psi_prev = gamma * phi - g_prev / dt
            return ((psi_prev, psi1),), psi_prev * rho
        _, g2 = phi_and_g(s, r["next_obs2"] - s)
        psi2 = gamma * phi - g2 / dt
        return (((0.5 * psi1, psi2), (0.5 * psi2, psi1)),
                0.5 * (psi1 * r["reward2"] + psi2 * r["reward"]) / dt)

    def chunk(rows, w, gamma, dt, discount):
        # Σ_r w_r·outer(u_r, v_r) = Uᵀ·diag(w)·V: one matrix product per pair (a GEMM, O(R·p) memory)
        # rather than R outer products of p² each (issue 32: 2 s → well under 1 s per d = 10 fit)
        pairs, b = jax.vmap(row, in_axes=(0, None, None, None))(rows, gamma, dt, discount)
        a = sum((w[:, None] * u).T @ v for u, v in pairs)
        return a, w @ b

    return jax.jit(chunk)


def solve_system(A: np.ndarray, b: np.ndarray, ridge: float = 0.0) -> np.ndarray:
    """θ = (A + ridge·I)⁻¹b (least squares where that is singular)."""
    r = float(ridge)
    if not (math.isfinite(r) and r >= 0):
        raise ValueError(f"ridge must be finite and >= 0, got {ridge!r}")
    M = np.asarray(A, np.float64) + r * np.eye(len(b))
    try:
        return np.linalg.solve(M, b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(M, b, rcond=None)[0]


# ---------------------------------------------------------------------------------------------
# The solver


def solve(method: str, transitions: Transitions, features, *, discount_rate: float, dt: float | None = None,
          ridge: float = 0.0, mask_reflected: bool = False) -> LeastSquaresFit:
    """θ̂ = (Â + ridge·I)⁻¹b̂ of ``method`` from sample transitions (module docstring).

    Args:
      method: one of :data:`METHODS`.
      transitions: ``hjb_toolkit.simulate.Transitions`` (leading shape (P, T); ``reward`` = ρΔt;
        ``next_obs2`` for ds-dtd).
      features: an ``rl.expected.FeatureMap`` (e.g. ``polynomial_features``).
      discount_rate: γ > 0 (the continuous rate; γ_d = e^{−γΔt}).
      dt: Δt; taken from ``transitions.dt`` when that is set (> 0), required otherwise (the
        kernels of ``make_kernel`` leave it 0). Both given and different is an error.
      ridge: λ ≥ 0 added to A's diagonal.
      mask_reflected: drop the rows with a reflected increment (not for lstd, see above).
    """
    check_method(method)
    if not isinstance(mask_reflected, bool):
        raise TypeError(f"mask_reflected must be True or False, got {mask_reflected!r}")
    t_dt = float(getattr(transitions, "dt", 0.0) or 0.0)
    if t_dt > 0:
        if dt is not None and not math.isclose(float(dt), t_dt, rel_tol=1e-6):
            raise ValueError(f"dt={dt!r} differs from transitions.dt={t_dt!r}")
        dt = t_dt
    elif dt is None:
        raise ValueError("dt is required: these transitions do not carry Δt (transitions.dt is 0)")
    dt = check_dt(dt)
    if getattr(features, "dim", None) != np.asarray(transitions.obs).shape[-1]:
        raise ValueError(f"features must be a FeatureMap of the states' dimension {np.asarray(transitions.obs).shape[-1]}")
    rows, clean = transition_rows(method, transitions, mask_reflected=mask_reflected)
    n_rows = int(clean.sum())
    if n_rows == 0:
        raise ValueError(f"no clean row left for {method!r} ({clean.size} rows, every one reflected)")
    A, b = weighted_system(method, rows, clean / n_rows, features, discount_rate=discount_rate, dt=dt)
    return LeastSquaresFit(method=method, theta=solve_system(A, b, ridge), A=A, b=b, n_rows=n_rows,
                           n_masked=int(clean.size - n_rows), features=features, dt=dt,
                           discount_rate=float(discount_rate), ridge=float(ridge))


__all__ = ["LeastSquaresFit", "METHODS", "ROW_KEYS", "check_method", "phibe2_starts", "solve", "solve_system", "transition_rows",
           "value_grad_trace_count", "weighted_system"]
