"""Euler–Maruyama simulation of a problem's SDE, returning transitions (s, a, r = ρΔt, s′).

Two kinds of model (DESIGN.md §2, §4):

* a :class:`~hjb_toolkit.problem.FixedPolicyProblem` — the policy-averaged dynamics
  s′ = s + μ̄(s)Δt + D(s)^{1/2}√Δt ξ, ξ ~ N(0, I_n), with D^{1/2} the lower Cholesky factor, and
  r = ρ̄(s)Δt; transitions carry an empty action (shape (…, 0));
* a :class:`~hjb_toolkit.sde.ControlledSDE` under a policy — an action a ~ π(·|s) is sampled at each
  step and held for Δt: s′ = s + μ(s, a)Δt + σ(s, a)√Δt ξ, ξ ~ N(0, I_m), r = ρ(s, a)Δt. Its
  increments have E[Δs] = μ̄Δt + O(Δt²), E[ΔsΔsᵀ] = DΔt + O(Δt²), so its values converge to those
  of the averaged problem as Δt → 0. With ``hold=k`` an action is drawn every k steps and held
  over them (sample-and-hold, ``Transitions.hold``).

Exact transitions (``scheme="exact"``, a :class:`~hjb_toolkit.lq.LinearQuadraticProblem` on RealSpace):
each held-action step is drawn from the closed-form Gaussian law N(Φs + Γa, W) of the linear SDE
(:func:`exact_lq_step`, Van Loan's matrix exponentials), so estimators can be tested without the
Euler error; a nonlinear model is refused in one line.

Walls: on a :class:`~hjb_toolkit.domain.Box` each step is followed by mirror reflection at the
walls, repeated until the point is inside (closed form: fold the coordinate with period twice
the width), which is weak order 1 for normal reflection; clipping (projection) would only be
order ½ (DESIGN.md §4). Normal reflection realises the Neumann condition ∂V/∂n = 0, which equals
the problem's n·(D∇V) = 0 when D is diagonal on the walls; for a D with off-diagonal entries at a
wall the exact condition needs oblique reflection along Dn, which this simulator does not do.
On :class:`~hjb_toolkit.domain.RealSpace` there are no walls.

The work is a ``jax.lax.scan`` over steps of a ``vmap`` over paths; :func:`make_simulator` returns
the pure function ``(key, initial_states) -> Transitions`` (jit- and vmap-able, e.g. over seeds);
:func:`simulate` validates its arguments, draws the initial states and runs it.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit.domain import Box, Domain, RealSpace
from hjb_toolkit.problem import FixedPolicyProblem
from hjb_toolkit.sde import ControlledSDE


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Transitions:
    """Simulated transitions, arrays with leading shape (n_paths, n_steps) (a pytree).

    Fields:
      obs: (P, T, n) states s_t.
      action: (P, T, k) actions held over [t, t + Δt) (k = 0 for a fixed-policy problem).
      reward: (P, T) per-step rewards r = ρ(s_t, a_t)Δt (or ρ̄(s_t)Δt).
      next_obs: (P, T, n) states s_{t+Δt} (after reflection); next_obs[:, t] = obs[:, t + 1].
      next_obs2, reward2: (P, T, n) and (P, T), a SECOND successor of obs[:, t] drawn with
        independent noise (and, for a ControlledSDE, an independently sampled action) and its
        reward; the path continues from next_obs. ``None`` unless simulated with ``branch=True``
        (double-sampled losses, rl.losses "two-successors").
      reflected, reflected2: (P, T) booleans, True where the step's Euler–Maruyama point left the box
        and was mirrored back (next_obs, resp. next_obs2): such an increment is not an SDE increment
        (DESIGN.md §4.2), so identification and the increment-based losses can leave it out.
        Always False on RealSpace; ``None`` only for hand-built Transitions.
      dt: Δt (static, not a leaf).
      hold: k, the number of recorded steps an action is held for (sample-and-hold, static): the
        action is drawn at t ≡ 0 (mod k) and applied unchanged over steps t … t + k − 1
        (:func:`make_kernel`); 1 (the default) resamples it every step. ``rl.least_squares`` reads
        it to use hold-aligned, non-overlapping two-step triples for ``phibe2``.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    next_obs2: jax.Array | None = None
    reward2: jax.Array | None = None
    reflected: jax.Array | None = None
    reflected2: jax.Array | None = None
    dt: float = field(default=0.0, metadata=dict(static=True))
    hold: int = field(default=1, metadata=dict(static=True))

    @property
    def n_paths(self) -> int:
        return int(self.obs.shape[-3])

    @property
    def n_steps(self) -> int:
        return int(self.obs.shape[-2])

    def as_batch(self) -> dict[str, jax.Array]:
        """The flat batch rl.losses expects, N = P·T rows in path-major order:

        - obs (N, n), next_obs, reward (N,), terminal = 0 and successor = 1 (every s′ is the true
          successor: no resets within a path);
        - prev_obs (N, n) = s_{t−1} of the same path and prev_successor (N,) = 1, except at a
          path's first step, where there is no previous state (prev_obs := obs, prev_successor = 0);
        - with a second successor (``branch=True``): next_obs2, reward2 and successor2 = 1;
        - reflected (N,) = 1.0 where the step was reflected at a wall (0.0 everywhere when the
          transitions carry no marks), and with a second successor reflected2; prev_reflected (N,)
          the mark of the step s_{t−1} → s_t (0 at a path's first step). Nothing is masked here:
          a loss or an estimator decides what to drop.
        """
        n = self.obs.shape[-1]
        reward = self.reward.reshape(-1)
        prev = jnp.concatenate([self.obs[..., :1, :], self.obs[..., :-1, :]], axis=-2)
        first = jnp.arange(self.obs.shape[-2]) == 0
        prev_successor = jnp.broadcast_to(jnp.where(first, 0.0, 1.0).astype(reward.dtype), self.reward.shape)
        batch = {"obs": self.obs.reshape(-1, n), "next_obs": self.next_obs.reshape(-1, n),
                 "action": self.action.reshape(reward.shape[0], -1), "reward": reward,
                 "terminal": jnp.zeros_like(reward), "successor": jnp.ones_like(reward),
                 "prev_obs": prev.reshape(-1, n), "prev_successor": prev_successor.reshape(-1)}
        refl = (jnp.zeros_like(self.reward) if self.reflected is None
                else self.reflected.astype(reward.dtype))
        prev_refl = jnp.concatenate([jnp.zeros_like(refl[..., :1]), refl[..., :-1]], axis=-1)
        batch.update(reflected=refl.reshape(-1), prev_reflected=prev_refl.reshape(-1))
        if self.next_obs2 is not None:
            batch.update(next_obs2=self.next_obs2.reshape(-1, n), reward2=self.reward2.reshape(-1),
                         successor2=jnp.ones_like(reward))
            refl2 = (jnp.zeros_like(self.reward) if self.reflected2 is None
                     else self.reflected2.astype(reward.dtype))
            batch.update(reflected2=refl2.reshape(-1))
        return batch


def reflect(x: jax.Array, lower: jax.Array, upper: jax.Array) -> jax.Array:
    """Mirror reflection into [lower, upper], repeated until inside: fold with period 2·width.

    x (..., n) → (..., n). A point inside is unchanged; lower − d ↦ lower + d; upper + d ↦ upper − d;
    for a step longer than the width the mirror images repeat.
    """
    width = upper - lower
    y = jnp.mod(x - lower, 2.0 * width)
    return lower + jnp.where(y > width, 2.0 * width - y, y)


def _reflect_flagged(x: jax.Array, lower, upper) -> tuple[jax.Array, jax.Array]:
    """(x reflected into the box, whether each row (paths, n) left it); no walls (``lower`` None):
    (x, all False)."""
    if lower is None:
        return x, jnp.zeros(x.shape[0], bool)
    return reflect(x, lower, upper), jnp.any((x < lower) | (x > upper), axis=-1)


def _check_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer >= 1, got {value!r}")
    if value < 1:
        raise ValueError(f"{name} must be >= 1, got {value}")
    return int(value)


def check_dt(dt) -> float:
    """Δt must be a finite number > 0: returns it as a float or raises ``ValueError``."""
    try:
        d = float(dt)
    except (TypeError, ValueError):
        raise TypeError(f"dt must be a real number > 0, got {dt!r}") from None
    if not (math.isfinite(d) and d > 0.0):
        raise ValueError(f"dt must be finite and > 0 (the time step Δt), got {dt!r}")
    return d


SEED_MAX = 2 ** 32 - 1
"""Largest seed: JAX's ``PRNGKey`` takes 32 bits without x64 (2³² gives the key of seed 0, a silent
collision; 2⁶⁴ overflows)."""


def check_seed(seed, name: str = "seed") -> int:
    """A seed must be an integer in [0, 2³² − 1]: returns it as an int or raises ``ValueError`` naming ``name``."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) and not (
            isinstance(seed, float) and seed.is_integer()):
        raise ValueError(f"{name} must be an integer in [0, {SEED_MAX}], got {seed!r}")
    if not 0 <= int(seed) <= SEED_MAX:
        raise ValueError(f"{name} must be an integer in [0, {SEED_MAX}] (JAX's 32-bit seeds), got {seed!r}")
    return int(seed)


def step_fn(model, policy) -> Callable:
    """One-path step ``(key, s, dt, noise) -> (a, r, s′ before reflection)``; ``noise`` scales the
    diffusion factor (D → noise²·D). dt and noise may be traced."""
    if isinstance(model, FixedPolicyProblem):
        def step(key, s, dt, noise):
            chol = jnp.linalg.cholesky(model.diffusion(s))
            xi = jax.random.normal(key, s.shape, dtype=s.dtype)
            s_next = s + model.drift(s) * dt + (noise * jnp.sqrt(dt)) * (chol @ xi)
            return jnp.zeros((0,), s.dtype), model.reward_rate(s) * dt, s_next
        return step

    if not isinstance(model, ControlledSDE):
        raise TypeError(f"model must be a FixedPolicyProblem or a ControlledSDE, got {type(model).__name__}")
    if policy is None or not hasattr(policy, "sample"):
        raise ValueError("a ControlledSDE needs a policy with .sample(key, s) (e.g. LinearGaussianPolicy)")

    def step(key, s, dt, noise):
        ka, kb = jax.random.split(key)
        a = jnp.asarray(policy.sample(ka, s), dtype=s.dtype)
        sig = model.diffusion(s, a)
        xi = jax.random.normal(kb, (sig.shape[1],), dtype=s.dtype)
        s_next = s + model.drift(s, a) * dt + (noise * jnp.sqrt(dt)) * (sig @ xi)
        return a, model.reward_rate(s, a) * dt, s_next

    return step


def held_step_fn(model) -> Callable:
    """One Euler–Maruyama substep with the action given: ``(key, s, a, h, noise) -> s′ before
    reflection`` (a is empty for a FixedPolicyProblem). Used for the substeps of
    :func:`make_kernel`, where the action drawn at the start of a recorded step is held."""
    if isinstance(model, FixedPolicyProblem):
        def step(key, s, a, h, noise):
            chol = jnp.linalg.cholesky(model.diffusion(s))
            xi = jax.random.normal(key, s.shape, dtype=s.dtype)
            return s + model.drift(s) * h + (noise * jnp.sqrt(h)) * (chol @ xi)
        return step

    def step(key, s, a, h, noise):
        sig = model.diffusion(s, a)
        xi = jax.random.normal(key, (sig.shape[1],), dtype=s.dtype)
        return s + model.drift(s, a) * h + (noise * jnp.sqrt(h)) * (sig @ xi)

    return step


def _resolve_domain(model, domain):
    if domain is None:
        if not isinstance(model, FixedPolicyProblem):
            raise ValueError("domain is required for a ControlledSDE (a Box or RealSpace)")
        domain = model.domain
    if not isinstance(domain, (Box, RealSpace)):
        raise TypeError(f"domain must be a Box or RealSpace, got {type(domain).__name__}")
    return domain


SCHEMES = ("euler", "exact")
"""The simulator's schemes: ``"euler"`` (Euler–Maruyama, every model) and ``"exact"`` (the exact
transition law of a linear SDE under sample-and-hold, :func:`exact_lq_step`)."""


def exact_lq_step(A, B, sigma, dt):
    """The exact one-step law of dS = (AS + Bu)dt + σdB over [0, Δt] with u held constant.

    S_Δt | S_0 = s ~ N(Φs + Γu, W) with

        Φ = e^{AΔt},   Γ = ∫₀^Δt e^{Aτ}dτ · B,   W = ∫₀^Δt e^{Aτ}σσᵀe^{Aᵀτ}dτ,

    computed by Van Loan's block matrix exponentials (Van Loan 1978): for
    M₁ = [[A, B], [0, 0]]·Δt, e^{M₁} = [[Φ, Γ], [0, I]]; for M₂ = [[−A, σσᵀ], [0, Aᵀ]]·Δt,
    e^{M₂} = [[·, F₁₂], [0, F₂₂]] with F₂₂ = Φᵀ and W = F₂₂ᵀF₁₂. jnp (Δt may be traced).

    Returns (Φ (n, n), Γ (n, k), W (n, n)) in the dtype of A (W symmetrised).
    """
    A = jnp.asarray(A)
    B = jnp.asarray(B, A.dtype)
    sig = jnp.asarray(sigma, A.dtype)
    dt = jnp.asarray(dt, A.dtype)
    n, k = B.shape
    m1 = jnp.block([[A, B], [jnp.zeros((k, n), A.dtype), jnp.zeros((k, k), A.dtype)]]) * dt
    e1 = jax.scipy.linalg.expm(m1)
    phi, gam = e1[:n, :n], e1[:n, n:]
    m2 = jnp.block([[-A, sig @ sig.T], [jnp.zeros((n, n), A.dtype), A.T]]) * dt
    e2 = jax.scipy.linalg.expm(m2)
    w = e2[n:, n:].T @ e2[:n, n:]
    return phi, gam, 0.5 * (w + w.T)


def _psd_factor(w):
    """L with L Lᵀ = W for a symmetric positive semi-definite W (eigen-decomposition, so a
    singular W, e.g. noise on some coordinates only, is fine)."""
    lam, u = jnp.linalg.eigh(w)
    return u * jnp.sqrt(jnp.clip(lam, 0.0, None))


def _linear_parts(model):
    """(A, B, σ) of a model the exact scheme can sample, or a one-line ValueError."""
    from hjb_toolkit.lq import LinearQuadraticProblem  # lq imports casadi: only when asked for

    if isinstance(model, LinearQuadraticProblem):
        return np.asarray(model.A), np.asarray(model.B), np.asarray(model.sigma)
    raise ValueError(f"scheme='exact' needs a linear SDE (an hjb_toolkit.lq.LinearQuadraticProblem, whose "
                     f"transition law is Gaussian in closed form), got {type(model).__name__}; "
                     f"use scheme='euler' for nonlinear models")


def _held_kernel(model, n_steps, policy, domain, substeps, hold, exact):
    """The kernel of :func:`make_kernel` for a ControlledSDE (or a LinearQuadraticProblem) with an
    action hold k = ``hold`` and/or the exact linear scheme. Per recorded step t: a fresh action
    a ~ π(·|s_t) is drawn when t ≡ 0 (mod k), otherwise the previous one is kept; the reward is
    r = ρ(s_t, a_t)Δt; s_{t+1} is either ``substeps`` Euler–Maruyama substeps with a held (each
    reflected at the walls) or, exactly, Φs_t + Γa_t + W^{1/2}ξ (:func:`exact_lq_step`)."""
    if exact:
        a_mat, b_mat, sig = _linear_parts(model)
        sde = model.controlled_sde()
        if policy is None:
            policy = model.policy()
    else:
        sde = model
    if policy is None or not hasattr(policy, "sample"):
        raise ValueError("a ControlledSDE needs a policy with .sample(key, s) (e.g. LinearGaussianPolicy)")
    held = held_step_fn(sde)
    bounded = isinstance(domain, Box)
    lower = np.asarray(domain.lower) if bounded else None
    upper = np.asarray(domain.upper) if bounded else None

    def run(key, initial_states, dt, noise=1.0, static_dt: float = 0.0) -> Transitions:
        s0 = jnp.asarray(initial_states)
        dtype = s0.dtype
        dt = jnp.asarray(dt, dtype)
        noise = jnp.asarray(noise, dtype)
        n_paths = s0.shape[0]
        if exact:
            phi, gam, w = exact_lq_step(jnp.asarray(a_mat, dtype), b_mat, sig, dt)
            chol = _psd_factor(w)
        lo = jnp.asarray(lower, dtype) if bounded else None
        hi = jnp.asarray(upper, dtype) if bounded else None
        h = dt / substeps

        def walls(x):
            return _reflect_flagged(x, lo, hi)

        def advance(k, s, a):
            if exact:
                xi = jax.random.normal(k, s.shape, dtype)
                return s @ phi.T + a @ gam.T + noise * (xi @ chol.T), jnp.zeros(s.shape[0], bool)

            def sub(carry, kk):
                x, hit = carry
                x, now = walls(jax.vmap(held, in_axes=(0, 0, 0, None, None))(
                    jax.random.split(kk, n_paths), x, a, h, noise))
                return (x, hit | now), None

            (x, hit), _ = jax.lax.scan(sub, (s, jnp.zeros(n_paths, bool)), jax.random.split(k, substeps))
            return x, hit

        def body(carry, k):
            s, a_prev, t = carry
            ka, kb = jax.random.split(k)
            a_new = jax.vmap(lambda kk, x: jnp.asarray(policy.sample(kk, x), dtype))(jax.random.split(ka, n_paths), s)
            a = jnp.where(t % hold == 0, a_new, a_prev)
            r = (jax.vmap(sde.reward_rate)(s, a) * dt).astype(dtype)
            s_next, hit = advance(kb, s, a)
            return (s_next, a, t + 1), (s, a, r, s_next, hit)

        a0 = jax.vmap(lambda kk, x: jnp.asarray(policy.sample(kk, x), dtype))(
            jax.random.split(jax.random.fold_in(key, 7), n_paths), s0)
        init = (s0, jnp.zeros_like(a0), jnp.zeros((), jnp.int32))
        _, (obs, act, rew, nxt, hit) = jax.lax.scan(body, init, jax.random.split(key, n_steps))
        swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  (T, P, ...) -> (P, T, ...)
        return Transitions(obs=swap(obs), action=swap(act), reward=swap(rew), next_obs=swap(nxt),
                           reflected=swap(hit), dt=static_dt, hold=hold)

    return run


def make_kernel(model, n_steps: int, *, policy=None, domain: Domain | None = None, branch: bool = False,
                substeps: int = 1, hold: int = 1, scheme: str = "euler") -> Callable[..., Transitions]:
    """Like :func:`make_simulator`, with Δt and the noise level as (traceable) arguments:
    ``(key, initial_states (P, n), dt, noise=1.0) -> Transitions`` (``Transitions.dt`` is then 0:
    the caller knows Δt). One compilation serves every Δt, e.g. under ``vmap`` over Δt.

    With ``branch`` every step also draws a second successor of the same state with independent
    noise (``Transitions.next_obs2``/``reward2``); the first successor's stream is the same as
    without ``branch``.

    With ``substeps = k > 1`` each recorded step of size Δt is k Euler–Maruyama substeps of size Δt/k
    (each reflected at the walls), the action drawn at the start held over all of them: the recorded
    chain is then close to samples of the continuous process at spacing Δt (its one-step moments
    carry the O(Δt²) terms of the true transition law, which a single Euler step lacks: with k = 1
    E[Δs] = μ̄Δt exactly, so first-order estimators of μ̄ are exact on the simulator's own data while
    they are O(Δt)-biased on data from the SDE). The reward stays r = ρ(s_t, a_t)Δt (the
    convention of DESIGN.md §4); ``reflected`` marks a step if any of its substeps was reflected; a
    second successor (``branch``) is k independent substeps from the same state. k = 1 is the
    plain kernel, bit for bit.

    With ``hold = k > 1`` (sample-and-hold, as a digital controller and the data of PhiBE's authors
    do) an action is drawn every k recorded steps, at t ≡ 0 (mod k), and held over the k steps
    (each with its own reward ρ(s_t, a)Δt); ``Transitions.hold`` records k. ControlledSDE only,
    not with ``branch``.

    With ``scheme="exact"`` (model a :class:`hjb_toolkit.lq.LinearQuadraticProblem`, on RealSpace:
    the law is exact only without walls) every step is drawn from the exact Gaussian transition law
    of the linear SDE with the action held (:func:`exact_lq_step`), so estimators can be tested
    without Euler error; the policy defaults to the problem's. ``substeps`` must then be 1."""
    n_steps = _check_int("n_steps", n_steps)
    substeps = _check_int("substeps", substeps)
    hold = _check_int("hold", hold)
    if not isinstance(branch, bool):
        raise TypeError(f"branch must be True or False, got {branch!r}")
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {', '.join(SCHEMES)}, got {scheme!r}")
    if scheme == "exact" or hold > 1:
        if branch:
            raise ValueError("branch=True is not available with hold > 1 or scheme='exact' (use hold=1, scheme='euler')")
        if scheme == "exact":
            _linear_parts(model)
            if substeps != 1:
                raise ValueError(f"substeps must be 1 with scheme='exact' (each step is exact), got {substeps}")
            if domain is None:
                domain = RealSpace(int(np.asarray(model.A).shape[0]))
            if not isinstance(domain, RealSpace):
                raise ValueError("scheme='exact' samples the law of the SDE without walls: domain must be RealSpace, "
                                 f"got {type(domain).__name__}")
        elif not isinstance(model, ControlledSDE):
            raise ValueError(f"hold > 1 holds a sampled action: model must be a ControlledSDE, got {type(model).__name__}")
        else:
            domain = _resolve_domain(model, domain)
        return _held_kernel(model, n_steps, policy, domain, substeps, hold, scheme == "exact")
    domain = _resolve_domain(model, domain)
    step = step_fn(model, policy)
    held = held_step_fn(model)
    bounded = isinstance(domain, Box)
    lower = np.asarray(domain.lower) if bounded else None
    upper = np.asarray(domain.upper) if bounded else None

    def run(key: jax.Array, initial_states: jax.Array, dt, noise=1.0, static_dt: float = 0.0) -> Transitions:
        s0 = jnp.asarray(initial_states)
        dtype = s0.dtype
        dt = jnp.asarray(dt, dtype)
        noise = jnp.asarray(noise, dtype)
        lo = jnp.asarray(lower, dtype) if bounded else None
        hi = jnp.asarray(upper, dtype) if bounded else None

        h = dt / substeps

        def walls(x):
            return _reflect_flagged(x, lo, hi)

        def successor(k, s):
            a, r, s_next = jax.vmap(step, in_axes=(0, 0, None, None))(jax.random.split(k, s.shape[0]), s, h, noise)
            s_next, hit = walls(s_next)
            if substeps > 1:
                def sub(carry, kk):
                    x, hit = carry
                    x, now = walls(jax.vmap(held, in_axes=(0, 0, 0, None, None))(
                        jax.random.split(kk, s.shape[0]), x, a, h, noise))
                    return (x, hit | now), None

                (s_next, hit), _ = jax.lax.scan(sub, (s_next, hit), jax.random.split(jax.random.fold_in(k, 2), substeps - 1))
                r = r * substeps  # ρ(s_t, a_t)·Δt
            return a, r.astype(dtype), s_next, hit

        def body(s, k):
            a, r, s_next, hit = successor(k, s)
            if not branch:
                return s_next, (s, a, r, s_next, hit)
            _, r2, s_next2, hit2 = successor(jax.random.fold_in(k, 1), s)
            return s_next, (s, a, r, s_next, hit, s_next2, r2, hit2)

        _, out = jax.lax.scan(body, s0, jax.random.split(key, n_steps))
        swap = lambda x: jnp.swapaxes(x, 0, 1)  # (T, P, ...) -> (P, T, ...)
        obs, act, rew, nxt, hit = out[:5]
        second = dict(next_obs2=swap(out[5]), reward2=swap(out[6]), reflected2=swap(out[7])) if branch else {}
        return Transitions(obs=swap(obs), action=swap(act.astype(dtype)), reward=swap(rew), next_obs=swap(nxt),
                           reflected=swap(hit), dt=static_dt, **second)

    return run


def make_simulator(model, dt: float, n_steps: int, *, policy=None, domain: Domain | None = None,
                   branch: bool = False, hold: int = 1, scheme: str = "euler") -> Callable[[jax.Array, jax.Array], Transitions]:
    """A pure function ``(key, initial_states (P, n)) -> Transitions`` (jit/vmap-able).

    Args:
      model: a FixedPolicyProblem (domain taken from it) or a ControlledSDE (with ``policy`` and
        ``domain``).
      dt: Δt > 0.
      n_steps: steps per path, ≥ 1.
      policy: for a ControlledSDE, a policy with ``.sample(key, s)``.
      domain: for a ControlledSDE, the Box or RealSpace (default: the problem's domain).
      branch: also draw a second, independent successor of every state (:func:`make_kernel`).
      hold: hold each sampled action for this many steps (:func:`make_kernel`).
      scheme: ``"euler"`` or ``"exact"`` (linear SDEs, :func:`make_kernel`).
    """
    dt = check_dt(dt)
    kernel = make_kernel(model, n_steps, policy=policy, domain=domain, branch=branch, hold=hold, scheme=scheme)

    def run(key: jax.Array, initial_states: jax.Array) -> Transitions:
        return kernel(key, initial_states, dt, 1.0, static_dt=dt)

    return run


def simulate(model, dt: float, n_paths: int, n_steps: int, seed: int = 0, *, policy=None,
             domain: Domain | None = None, initial_states=None, dtype=jnp.float32, branch: bool = False,
             hold: int = 1, scheme: str = "euler") -> Transitions:
    """Simulate ``n_paths`` Euler–Maruyama paths of ``n_steps`` steps of size ``dt``.

    Args:
      model: a FixedPolicyProblem, or a ControlledSDE with ``policy`` and ``domain``.
      dt: Δt > 0 and finite.
      n_paths, n_steps: ≥ 1.
      seed: integer seed of the noise (and of the default initial states).
      policy: for a ControlledSDE: the policy (actions sampled each step, held for Δt).
      domain: for a ControlledSDE: Box (reflecting walls) or RealSpace.
      initial_states: (n_paths, n) or (n,) (broadcast); default uniform in the box (required on Rⁿ).
      dtype: ``jnp.float32`` (RL) or ``jnp.float64`` (run under ``jax.enable_x64``).
      branch: also draw a second, independent successor of every state (``next_obs2``, ``reward2``).
      hold: hold each sampled action for this many steps (sample-and-hold, :func:`make_kernel`).
      scheme: ``"euler"`` (Euler–Maruyama) or ``"exact"`` (a LinearQuadraticProblem on RealSpace:
        the exact Gaussian law of each held-action step, :func:`exact_lq_step`).

    Returns:
      :class:`Transitions` with leading shape (n_paths, n_steps).
    """
    dt = check_dt(dt)
    n_paths = _check_int("n_paths", n_paths)
    n_steps = _check_int("n_steps", n_steps)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an integer, got {seed!r}")
    if domain is None and isinstance(model, FixedPolicyProblem):
        domain = model.domain
    if domain is None and scheme == "exact":
        domain = RealSpace(int(_linear_parts(model)[0].shape[0]))
    if domain is None:
        raise ValueError("domain is required for a ControlledSDE (a Box or RealSpace)")
    if isinstance(model, FixedPolicyProblem) and domain.dim != model.dim:
        raise ValueError(f"domain has dimension {domain.dim} but the problem's state has dimension {model.dim}")
    n = domain.dim
    if initial_states is None:
        if not isinstance(domain, Box):
            raise ValueError("initial_states is required on RealSpace (there is no box to sample uniformly from)")
        s0 = domain.sample(np.random.default_rng(seed), n_paths)
    else:
        s0 = np.asarray(initial_states, dtype=np.float64)
        if s0.ndim == 1:
            s0 = np.broadcast_to(s0, (n_paths, s0.shape[0]))
        if s0.shape != (n_paths, n):
            raise ValueError(f"initial_states must have shape ({n_paths}, {n}) or ({n},), got {np.shape(initial_states)}")
        if not np.all(np.isfinite(s0)):
            raise ValueError("initial_states must be finite")
        if isinstance(domain, Box) and not np.all(domain.contains(s0)):
            raise ValueError("initial_states must lie inside the box")
    x64 = jnp.dtype(dtype) == jnp.float64
    with jax.enable_x64(x64), warnings.catch_warnings():
        # Problem coefficients hold float64 NumPy constants; in a float32 run JAX truncates them,
        # which is what is wanted here, and warns once per constant.
        warnings.filterwarnings("ignore", message="Explicitly requested dtype float64")
        run = jax.jit(make_simulator(model, dt, n_steps, policy=policy, domain=domain, branch=branch, hold=hold,
                                     scheme=scheme))
        return run(jax.random.PRNGKey(seed), jnp.asarray(s0, dtype=dtype))


def discounted_return(transitions: Transitions, discount_rate: float) -> jax.Array:
    """Σ_t e^{−γ t Δt} r_t along each path: (n_paths,), a Monte-Carlo estimate of V(s_0) (left
    Riemann sum of ∫e^{−γt}ρ dt, truncated at n_steps·Δt). Used by ``studies.control`` for the
    Monte-Carlo return of PPO's current policy."""
    t = jnp.arange(transitions.n_steps, dtype=transitions.reward.dtype)
    w = jnp.exp(-discount_rate * transitions.dt * t)
    return transitions.reward @ w


def monte_carlo_value(model, initial_state, dt: float, n_paths: int, horizon: float, seed: int = 0, *,
                      policy=None, domain: Domain | None = None, dtype=jnp.float64) -> tuple[float, float]:
    """Monte-Carlo estimate of the discrete-time value Σ_k e^{−γkΔt} r_k from one state.

    Same dynamics as :func:`simulate`, but the discounted reward is accumulated inside the scan
    (nothing is stored), so millions of path-steps are cheap. The horizon should make
    e^{−γ·horizon} negligible. Returns (mean, standard error of the mean).

    The discrete value differs from V^π by O(Δt) (weak order 1 of Euler–Maruyama with mirror
    reflection, plus the left Riemann sum of the discounted integral).
    """
    dt = check_dt(dt)
    n_paths = _check_int("n_paths", n_paths)
    if domain is None:
        domain = getattr(model, "domain", None)
    if domain is None:
        raise ValueError("domain is required for a ControlledSDE (a Box or RealSpace)")
    gamma = float(getattr(model, "discount_rate", 0.0) or 0.0)
    if gamma <= 0:
        raise ValueError("monte_carlo_value needs a FixedPolicyProblem (it carries the discount rate)")
    n_steps = _check_int("horizon/dt", max(1, int(round(float(horizon) / dt))))
    step = step_fn(model, policy)
    s_init = np.broadcast_to(np.asarray(initial_state, np.float64), (n_paths, domain.dim))
    bounded = isinstance(domain, Box)
    x64 = jnp.dtype(dtype) == jnp.float64

    def run(key, s0):
        lo = jnp.asarray(domain.lower, s0.dtype) if bounded else None
        hi = jnp.asarray(domain.upper, s0.dtype) if bounded else None
        decay = jnp.exp(jnp.asarray(-gamma * dt, s0.dtype))

        def body(carry, k):
            s, total, weight = carry
            _, r, s_next = jax.vmap(step, in_axes=(0, 0, None, None))(jax.random.split(k, s.shape[0]), s, dt, 1.0)
            if bounded:
                s_next = reflect(s_next, lo, hi)
            return (s_next, total + weight * r, weight * decay), None

        init = (s0, jnp.zeros(s0.shape[0], s0.dtype), jnp.ones((), s0.dtype))
        (_, total, _), _ = jax.lax.scan(body, init, jax.random.split(key, n_steps))
        return total

    with jax.enable_x64(x64), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Explicitly requested dtype float64")
        total = np.asarray(jax.jit(run)(jax.random.PRNGKey(seed), jnp.asarray(s_init, dtype)), np.float64)
    return float(total.mean()), float(total.std(ddof=1) / np.sqrt(n_paths))


@dataclass(frozen=True)
class MonteCarloValues:
    """Monte-Carlo values of a fixed-policy problem at m states, at two time steps on the same noise.

    Each rollout simulates the Euler–Maruyama chain at the fine step h/2 and, from the SAME Brownian
    increments (ξ_coarse = (ξ₁ + ξ₂)/√2), the chain at the coarse step h, accumulating the
    left Riemann sums Σ_j e^{−γ t_j} ρ̄(s_j)·step up to the horizon T. Both have weak order 1 in the
    step, so V_h − V_{h/2} ≈ (its bias)/2 and the Richardson value 2V_{h/2} − V_h has a bias O(h²).

    Fields (arrays (m,), float64):
      coarse, fine: the means at h and h/2; se_coarse, se_fine: their standard errors (1/√R);
      difference, se_difference: fine − coarse and its paired standard error (the time-step part);
      richardson, se_richardson: 2·fine − coarse and its standard error.
      richardson_samples: (m, R) the per-rollout Richardson sums (for paired comparisons).
      dt (h), n_rollouts (R), horizon (T), truncation: the bound e^{−γT}/γ·max|ρ̄| is not known in
      general; ``truncation`` is e^{−γT}, the relative weight of the neglected tail.
    """

    coarse: np.ndarray
    fine: np.ndarray
    se_coarse: np.ndarray
    se_fine: np.ndarray
    difference: np.ndarray
    se_difference: np.ndarray
    richardson: np.ndarray
    se_richardson: np.ndarray
    richardson_samples: np.ndarray
    dt: float
    n_rollouts: int
    horizon: float
    truncation: float


#: Largest number of rollouts (states × R) simulated at once by :func:`monte_carlo_values`.
MC_BATCH_BYTES = 2 ** 27


def monte_carlo_values(problem: FixedPolicyProblem, states, *, n_rollouts: int, horizon: float, dt: float,
                       seed: int = 0, noise_apply: Callable | None = None) -> MonteCarloValues:
    """Monte-Carlo V^π of ``problem`` (a FixedPolicyProblem on RealSpace, e.g. a fitted model: the
    "learned simulator") at ``states`` (m, d), with ``n_rollouts`` rollouts each, horizon T and
    coarse step h = ``dt`` (and h/2 on the same noise, :class:`MonteCarloValues`).

    Args:
      problem: a :class:`FixedPolicyProblem` on :class:`RealSpace` (no walls).
      states: (m, d) start states.
      n_rollouts: R ≥ 2 per state.
      horizon: T > 0 (the tail beyond T weighs e^{−γT}).
      dt: the coarse step h > 0 (an integer number of coarse steps covers T: ⌈T/h⌉).
      seed: the noise seed; the same seed gives the same Brownian increments for every problem
        of the same dimension (common random numbers: differences between two problems, e.g. a
        fitted and the true model, are then paired).
      noise_apply: (s, ξ) ↦ σ(s)ξ with σσᵀ = D(s), for one state (e.g. ``spec(name).noise_apply``,
        which forms no (d, d) matrix per path); default the Cholesky factor of D(s) times ξ.

    Work: m·R·⌈T/h⌉ coarse steps, each 3 drift, 3 reward and 3 noise evaluations; memory
    m·R·d floats, in batches of at most :data:`MC_BATCH_BYTES`.
    """
    if not isinstance(problem, FixedPolicyProblem):
        raise TypeError(f"problem must be a FixedPolicyProblem, got {type(problem).__name__}")
    if not isinstance(problem.domain, RealSpace):
        raise ValueError("monte_carlo_values simulates without walls: the problem must be on RealSpace "
                         "(use monte_carlo_value for a box)")
    h = check_dt(dt)
    r = _check_int("n_rollouts", n_rollouts)
    if r < 2:
        raise ValueError(f"n_rollouts must be >= 2 (for a standard error), got {r}")
    t_final = float(horizon)
    if not (math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"horizon must be finite and > 0, got {horizon!r}")
    n_coarse = max(1, int(math.ceil(t_final / h - 1e-9)))
    x0 = np.asarray(states, np.float64)
    if x0.ndim != 2 or x0.shape[1] != problem.dim or x0.shape[0] == 0:
        raise ValueError(f"states must have shape (m, {problem.dim}) with m >= 1, got {x0.shape}")
    m, d = x0.shape
    per_state = 8 * r * (4 * d + 8)
    states_per_batch = max(1, MC_BATCH_BYTES // per_state)
    gamma = problem.discount_rate
    noise = noise_apply if noise_apply is not None else (lambda s, xi: jnp.linalg.cholesky(problem.diffusion(s)) @ xi)

    def em(s, xi, step):
        return s + problem.drift(s) * step + jnp.sqrt(step) * noise(s, xi)

    def rollout_batch(key, s0):  # s0 (b, d) -> per-state sums (b, R) at h and h/2
        paths = jnp.repeat(s0, r, axis=0)  # (b·R, d)
        half = 0.5 * h

        def body(carry, k):
            fine, coarse, tot_f, tot_c, w_c = carry
            k1, k2 = jax.random.split(k)
            xi1 = jax.random.normal(k1, fine.shape, fine.dtype)
            xi2 = jax.random.normal(k2, fine.shape, fine.dtype)
            w_f1, w_f2 = w_c, w_c * jnp.exp(-gamma * half)
            rf1 = jax.vmap(problem.reward_rate)(fine)
            fine = jax.vmap(em, in_axes=(0, 0, None))(fine, xi1, half)
            rf2 = jax.vmap(problem.reward_rate)(fine)
            fine = jax.vmap(em, in_axes=(0, 0, None))(fine, xi2, half)
            rc = jax.vmap(problem.reward_rate)(coarse)
            coarse = jax.vmap(em, in_axes=(0, 0, None))(coarse, (xi1 + xi2) / jnp.sqrt(2.0), h)
            tot_f = tot_f + half * (w_f1 * rf1 + w_f2 * rf2)
            tot_c = tot_c + h * w_c * rc
            return (fine, coarse, tot_f, tot_c, w_c * jnp.exp(-gamma * h)), None

        zeros = jnp.zeros(paths.shape[0], paths.dtype)
        init = (paths, paths, zeros, zeros, jnp.ones((), paths.dtype))
        (_, _, tot_f, tot_c, _), _ = jax.lax.scan(body, init, jax.random.split(key, n_coarse))
        return tot_f.reshape(s0.shape[0], r), tot_c.reshape(s0.shape[0], r)

    fine_sums, coarse_sums = [], []
    b = min(states_per_batch, m)
    with jax.enable_x64(True):
        run = jax.jit(rollout_batch)
        key = jax.random.PRNGKey(check_seed(seed))
        for i, start in enumerate(range(0, m, b)):
            chunk = x0[start:start + b]
            pad = b - chunk.shape[0]
            padded = np.vstack([chunk, np.repeat(chunk[-1:], pad, axis=0)]) if pad else chunk
            f, c = run(jax.random.fold_in(key, i), jnp.asarray(padded, jnp.float64))
            fine_sums.append(np.asarray(f, np.float64)[: chunk.shape[0]])
            coarse_sums.append(np.asarray(c, np.float64)[: chunk.shape[0]])
    fine_all, coarse_all = np.vstack(fine_sums), np.vstack(coarse_sums)

    def mean_se(x):
        return x.mean(axis=1), x.std(axis=1, ddof=1) / math.sqrt(r)

    f_mean, f_se = mean_se(fine_all)
    c_mean, c_se = mean_se(coarse_all)
    d_mean, d_se = mean_se(fine_all - coarse_all)
    rich_mean, rich_se = mean_se(2.0 * fine_all - coarse_all)
    return MonteCarloValues(coarse=c_mean, fine=f_mean, se_coarse=c_se, se_fine=f_se, difference=d_mean,
                            se_difference=d_se, richardson=rich_mean, se_richardson=rich_se,
                            richardson_samples=2.0 * fine_all - coarse_all, dt=h, n_rollouts=r,
                            horizon=n_coarse * h, truncation=math.exp(-gamma * n_coarse * h))


def learned_simulator_value(fitted: FixedPolicyProblem, states, *, n_rollouts: int, horizon: float, dt: float,
                            seed: int = 0, truth: FixedPolicyProblem | None = None, exact=None,
                            noise_apply: Callable | None = None,
                            truth_noise_apply: Callable | None = None) -> dict:
    """Model-based evaluation by a learned simulator: Monte-Carlo V^π of the FITTED SDE from the
    test states, with its error split into the parts DESIGN.md §4.3 names.

    The estimate is the Richardson value 2V_{h/2} − V_h of :func:`monte_carlo_values`. Its parts,
    each a relative L² size over the states, ‖·‖/‖V‖ with V = ``exact`` values if given, else the
    estimate itself:

    * ``mc``: the Monte-Carlo standard error (1/√R), √(mean se²)/‖V‖;
    * ``time_step``: ‖V_h − V_{h/2}‖/‖V‖ on the same noise (≈ half the bias of the coarse chain; the
      Richardson estimate's own time-step bias is O(h²), smaller);
    * ``model``: with ``truth`` (the true problem), ‖V̂ − V_true‖/‖V‖ of the two Richardson values on
      common random numbers (the same seed), so the Monte-Carlo noise largely cancels in the
      difference; ``model_se`` its paired standard error;
    * ``total``: with ``exact``, the relative L² error of the estimate against it.

    Returns {"value": (m,), "se": (m,), "mc", "time_step", "model", "model_se", "total"} (NaN
    where not computable).
    """
    est = monte_carlo_values(fitted, states, n_rollouts=n_rollouts, horizon=horizon, dt=dt, seed=seed,
                             noise_apply=noise_apply)
    scale_values = est.richardson if exact is None else np.asarray(exact, np.float64).reshape(-1)
    scale = float(np.sqrt(np.mean(scale_values ** 2))) or 1.0

    def rel(x):
        return float(np.sqrt(np.mean(np.asarray(x) ** 2)) / scale)

    out = {"value": est.richardson, "se": est.se_richardson, "mc": rel(est.se_richardson),
           "time_step": rel(est.difference), "model": math.nan, "model_se": math.nan, "total": math.nan}
    if truth is not None:
        ref = monte_carlo_values(truth, states, n_rollouts=n_rollouts, horizon=horizon, dt=dt, seed=seed,
                                 noise_apply=truth_noise_apply)
        paired = est.richardson_samples - ref.richardson_samples
        out["model"] = rel(est.richardson - ref.richardson)
        out["model_se"] = rel(paired.std(axis=1, ddof=1) / math.sqrt(est.n_rollouts))
    if exact is not None:
        out["total"] = rel(est.richardson - scale_values)
    return out


__all__ = ["MC_BATCH_BYTES", "SCHEMES", "exact_lq_step", "MonteCarloValues", "learned_simulator_value", "monte_carlo_values", "SEED_MAX", "check_seed", "discounted_return", "held_step_fn", "step_fn", "Transitions", "check_dt", "make_kernel", "make_simulator", "monte_carlo_value", "reflect",
           "simulate"]
