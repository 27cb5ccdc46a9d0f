"""The ``lq:d=D`` environments of the fixed-policy study: the closed-loop chain of the LQ family's own
policy, with process noise in the physical state, and its exact value in closed form.

**The chain.** For ``lq:d=D`` (hjb_toolkit.highdim.random_lq, seed 0: dS = (AS + Ba)dt + σdB, the
policy a = −Ks + ξ_a, ξ_a ~ N(0, Σ_a), reward rate ρ = −(sᵀQs + aᵀRa), γ = 1) one step of Δt with
noise coefficient η is

    a = −K s + ξ_a,   r = ρ(s, a)Δt,   s′ = s + (A s + B a)Δt + σ√Δt ξ + η ς ξ′,

ξ, ξ′ ~ N(0, I_d) independent. The last term is the process noise "in the physical state": each
coordinate of the state is perturbed at every step, as rl.envs perturbs Brax's q and qd
(x ← x + η|x|ξ); here the size |x| is replaced by the constant ς = √(tr Σ₀/d), the RMS coordinate of
the noise-free stationary law N(0, Σ₀) (A_cl Σ₀ + Σ₀A_clᵀ + σσᵀ = 0), so that the perturbation is
additive and isotropic and the value stays in closed form. There is no termination; an episode is
truncated after ``episode_length`` steps and restarts from a draw of the stationary law N(0, Σ_η).

**The exact value with noise** (:func:`noisy_lq`, :func:`value_shift`). Per unit time the
perturbation adds the isotropic diffusion D_η = (ης)²/Δt · I, so the chain is the Euler–Maruyama
chain of the LQ problem with σσᵀ replaced by σσᵀ + D_η. For LQ the value of the linear-Gaussian
policy is V(s) = sᵀPs + c with

    (A_cl − γ/2 I)ᵀP + P(A_cl − γ/2 I) = Q + KᵀRK,   c = (tr(σσᵀP) − tr(RΣ_a))/γ

(DESIGN.md §2): P does not involve the diffusion, so extra diffusion changes V only by a constant,

    V_η(s) = V_0(s) + tr(D_η P)/γ = V_0(s) + (ης)² tr(P)/(γΔt),

negative since P is negative definite (noise costs reward: Q ≻ 0). This is the V^π of the
continuous-time problem (the limit Δt → 0); the chain at Δt differs by O(Δt)
(``LinearQuadraticProblem.euler_chain_value`` gives the chain's own value; both are recorded).
The stationary law of the noisy chain is N(0, Σ_η), A_cl Σ_η + Σ_η A_clᵀ + σσᵀ + D_η = 0: the
held-out states are drawn from it (the rollouts start in it, so it is their distribution).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from hjb_toolkit import highdim
from hjb_toolkit.lq import LinearQuadraticProblem

EPISODE_LENGTH = 1000
"""Steps per episode of an lq:d env (the Brax envs' 1000)."""


@functools.lru_cache(maxsize=16)
def base_lq(d: int) -> LinearQuadraticProblem:
    """``lq:d=d`` at seed 0 (hjb_toolkit.highdim.random_lq)."""
    return highdim.random_lq(int(d), 0)


def noise_scale(lq: LinearQuadraticProblem) -> float:
    """ς = √(tr Σ₀/d), the RMS coordinate of the noise-free stationary law (module doc)."""
    return float(math.sqrt(np.trace(lq.stationary_cov()) / lq.dim))


def extra_diffusion(lq: LinearQuadraticProblem, eta: float, dt: float) -> np.ndarray:
    """D_η = (ης)²/Δt · I (d, d): the diffusion per unit time of the perturbation η ς ξ′ per step."""
    return (float(eta) * noise_scale(lq)) ** 2 / float(dt) * np.eye(lq.dim)


def value_shift(lq: LinearQuadraticProblem, extra: np.ndarray) -> float:
    """tr(D_η P)/γ: V with the diffusion σσᵀ + D_η minus V with σσᵀ (module doc; P is unchanged)."""
    return float(np.trace(np.asarray(extra) @ lq.P)) / lq.discount_rate


def noisy_lq(lq: LinearQuadraticProblem, eta: float, dt: float) -> LinearQuadraticProblem:
    """The LQ problem whose diffusion is σσᵀ + D_η (σ replaced by its Cholesky factor); its value is
    V_η = V_0 + :func:`value_shift` (checked in tests/studies/test_fixed_policy.py)."""
    if eta == 0:
        return lq
    cov = lq.diffusion_matrix + extra_diffusion(lq, eta, dt)
    return LinearQuadraticProblem(A=lq.A, B=lq.B, K=lq.K, sigma=np.linalg.cholesky(0.5 * (cov + cov.T)),
                                  action_cov=lq.action_cov, Q=lq.Q, R=lq.R, discount_rate=lq.discount_rate)


def stationary_states(lq_eta: LinearQuadraticProblem, m: int, seed: int) -> np.ndarray:
    """m draws (m, d) of N(0, Σ_η), float64, seeded."""
    return highdim.gaussian_states(lq_eta.stationary_cov(), m, seed)


@struct.dataclass
class ChainParams:
    """The float32 arrays one chain step needs (a pytree, so that one compiled rollout serves every
    noise level): A, B, K, σ, chol Σ_a, Q, R, chol Σ_η, the kick ης, and Δt (static)."""

    A: jax.Array
    B: jax.Array
    K: jax.Array
    sigma: jax.Array
    chol_a: jax.Array
    Q: jax.Array
    R: jax.Array
    chol_stat: jax.Array
    kick: jax.Array
    dt: float = struct.field(pytree_node=False)

    @classmethod
    def make(cls, lq: LinearQuadraticProblem, eta: float, dt: float) -> "ChainParams":
        lq_eta = noisy_lq(lq, eta, dt)
        f32 = lambda x: jnp.asarray(np.asarray(x, np.float64), jnp.float32)  # noqa: E731
        return cls(A=f32(lq.A), B=f32(lq.B), K=f32(lq.K), sigma=f32(lq.sigma), chol_a=f32(np.linalg.cholesky(lq.action_cov)),
                   Q=f32(lq.Q), R=f32(lq.R), chol_stat=f32(np.linalg.cholesky(lq_eta.stationary_cov())),
                   kick=f32(float(eta) * noise_scale(lq)), dt=float(dt))


def rollout(p: ChainParams, key: jax.Array, num_envs: int, num_steps: int,
            episode_length: int = EPISODE_LENGTH) -> dict:
    """``num_steps`` steps of ``num_envs`` chains started in N(0, Σ_η) (module doc), time-major, in
    rl.ppo.rollout's format: obs, final_obs (= s′, no auto-reset in between), reward, terminated
    (always 0), done (1 at a truncation: the next obs is a fresh stationary draw)."""
    k0, kscan = jax.random.split(key)
    dim, action_dim = p.A.shape[0], p.B.shape[1]
    s0 = jax.random.normal(k0, (num_envs, dim)) @ p.chol_stat.T
    sqdt = math.sqrt(p.dt)

    def step(carry, k):
        s, t = carry
        ka, kw, kn, kr = jax.random.split(k, 4)
        a = -s @ p.K.T + jax.random.normal(ka, (num_envs, action_dim)) @ p.chol_a.T
        r = -(jnp.einsum("ei,ij,ej->e", s, p.Q, s) + jnp.einsum("ei,ij,ej->e", a, p.R, a)) * p.dt
        s_next = (s + (s @ p.A.T + a @ p.B.T) * p.dt + sqdt * jax.random.normal(kw, s.shape) @ p.sigma.T
                  + p.kick * jax.random.normal(kn, s.shape))
        t = t + 1
        done = (t >= episode_length).astype(jnp.float32)
        fresh = jax.random.normal(kr, s.shape) @ p.chol_stat.T
        nxt = jnp.where(done[:, None] > 0, fresh, s_next)
        out = {"obs": s, "final_obs": s_next, "reward": r, "terminated": jnp.zeros_like(r), "done": done}
        return (nxt, jnp.where(done > 0, 0, t)), out

    # stagger the episodes' clocks so that truncations do not all fall on one step
    t0 = jax.random.randint(jax.random.fold_in(k0, 1), (num_envs,), 0, episode_length)
    _, traj = jax.lax.scan(step, (s0, t0), jax.random.split(kscan, num_steps))
    return traj


__all__ = ["ChainParams", "EPISODE_LENGTH", "base_lq", "extra_diffusion", "noise_scale", "noisy_lq", "rollout",
           "stationary_states", "value_shift"]
