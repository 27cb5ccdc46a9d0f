"""The Merton portfolio problem with CRRA utility, in closed form (issue 29, item 3).

Wealth X > 0 is split into a fraction π in a risky asset (drift μ, volatility σ) and the rest in a
bond (rate r):

    dX = X(r + π(μ − r))dt + πσX dB,     reward rate ρ(x) = U(x) = x^{1−η}/(1−η),

with risk aversion η > 0, η ≠ 1 (the letter γ of the finance literature is η here: γ is this
toolkit's discount rate, DESIGN.md §2), discount rate β > 0. This is the form of Optimal-PhiBE's
Merton example (Zhu, Zhang & Zhang, arXiv 2506.05208, utility of wealth, no consumption; their
variant with a higher borrowing rate for π > 1 is not modelled). The closed forms (p = 1 − η):

- a constant fraction π has the value V^π(x) = C(π)x^p with
  C(π) = 1/(p·(β − p(r + π(μ−r)) + ½pηπ²σ²)), finite iff that bracket is > 0 (HJB: βV = U + x(r + π(μ−r))V′ + ½π²σ²x²V″);
- the optimal fraction maximises the bracket's negative: π* = (μ − r)/(ησ²) (Merton's fraction),
  a constant, whatever the wealth; the optimal value V*(x) = C(π*)x^p (for η < 1, p > 0 and C > 0;
  for η > 1, p < 0 and C < 0: in both cases π* maximises V);
- log-wealth y = log x turns the SDE into one with constant coefficients,
  dy = (r + π(μ−r) − ½π²σ²)dt + πσ dB, so X is sampled exactly as a geometric Brownian motion.

Where it does not fit the toolkit's box problems (and the control study's ``sde:`` envs): wealth
lives on (0, ∞), unbounded, and V* is a power law, finite only with the whole half-line; a box
[x_lo, x_hi] with reflecting walls is another problem (the reflection at x_hi caps the growth of
wealth, at x_lo it rescues it), whose values differ from x^p·C most near the walls. The diffusion
πσx vanishes for π = 0, so the problem is not uniformly elliptic on a box that contains π = 0 in its
action range — the control study's envs use actions u = scale·[−1, 1] ∋ 0 and its regret baseline
is the zero action, an undiffused ODE there. The registered ``merton`` problem
(`hjb_toolkit.problems`) is the fixed policy π* on the box [0.01, 3] (Optimal-PhiBE's data box),
with the closed form as ``spec("merton")``'s reference only away from the walls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from hjb_toolkit.sde import ControlledSDE


def _positive(name: str, value) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


@dataclass(frozen=True)
class MertonProblem:
    """Merton's portfolio problem (module docstring).

    Fields:
      rate: r, the bond's rate; drift: μ, the risky asset's; volatility: σ > 0;
      risk_aversion: η > 0, η ≠ 1 (CRRA U(x) = x^{1−η}/(1−η)); discount_rate: β > 0.
    """

    rate: float = 0.02
    drift: float = 0.08
    volatility: float = 0.2
    risk_aversion: float = 0.5
    discount_rate: float = 0.2

    def __post_init__(self):
        for name in ("rate", "drift"):
            if not math.isfinite(float(getattr(self, name))):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        _positive("volatility", self.volatility)
        _positive("discount_rate", self.discount_rate)
        eta = _positive("risk_aversion", self.risk_aversion)
        if eta == 1.0:
            raise ValueError("risk_aversion must be > 0 and != 1 (η = 1 is log utility, not modelled here)")
        if not math.isfinite(self.bracket(self.optimal_fraction())):
            raise ValueError("the optimal value is infinite for these parameters")
        if self.bracket(self.optimal_fraction()) <= 0:
            raise ValueError(f"the optimal value is infinite: β = {self.discount_rate} must exceed "
                             f"p·(r + (μ−r)²/(2ησ²)) = {self.discount_rate - self.bracket(self.optimal_fraction()):.6g}")

    @property
    def power(self) -> float:
        """p = 1 − η, the exponent of U and V."""
        return 1.0 - float(self.risk_aversion)

    def optimal_fraction(self) -> float:
        """π* = (μ − r)/(ησ²)."""
        return (self.drift - self.rate) / (self.risk_aversion * self.volatility ** 2)

    def bracket(self, fraction: float) -> float:
        """β − p(r + π(μ−r)) + ½pηπ²σ²: V^π is finite iff it is > 0."""
        p, pi = self.power, float(fraction)
        return self.discount_rate - p * (self.rate + pi * (self.drift - self.rate)) \
            + 0.5 * p * self.risk_aversion * pi ** 2 * self.volatility ** 2

    def value_coefficient(self, fraction: float) -> float:
        """C(π) = 1/(p·bracket(π)), V^π(x) = C(π)x^p (ValueError where the value is infinite)."""
        b = self.bracket(fraction)
        if not b > 0:
            raise ValueError(f"the value of the fraction π = {fraction} is infinite (β − p(r + π(μ−r)) + "
                             f"½pηπ²σ² = {b:.6g} must be > 0)")
        return 1.0 / (self.power * b)

    def value(self, wealth, fraction: float | None = None) -> np.ndarray:
        """V^π(x) = C(π)x^p at wealth x > 0 (π: default π*, then this is V*)."""
        x = np.asarray(wealth, np.float64)
        if np.any(~(x > 0)):
            raise ValueError("wealth must be > 0")
        pi = self.optimal_fraction() if fraction is None else float(fraction)
        return self.value_coefficient(pi) * x ** self.power

    def controlled_sde(self) -> ControlledSDE:
        """μ(x, π) = x(r + π(μ−r)), σ(x, π) = πσx (1×1), ρ(x, π) = x^p/p, state (1,), action (1,)."""
        r, mu, sig, p = float(self.rate), float(self.drift), float(self.volatility), self.power
        return ControlledSDE(drift=lambda s, a: s * (r + a[0] * (mu - r)),
                             diffusion=lambda s, a: jnp.reshape(a[0] * sig * s[0], (1, 1)),
                             reward_rate=lambda s, a: s[0] ** p / p + 0.0 * a[0])

    def sample_exact(self, wealth, fraction: float, dt: float, n_steps: int, rng: np.random.Generator) -> np.ndarray:
        """Exact paths of the geometric Brownian motion under a constant π: (m, n_steps + 1) from x₀ (m,),
        X_{t+Δt} = X_t·exp((r + π(μ−r) − ½π²σ²)Δt + πσ√Δt ξ)."""
        x0 = np.asarray(wealth, np.float64).reshape(-1)
        pi = float(fraction)
        m = self.rate + pi * (self.drift - self.rate) - 0.5 * (pi * self.volatility) ** 2
        xi = rng.standard_normal((x0.size, int(n_steps)))
        logs = np.cumsum(m * dt + pi * self.volatility * math.sqrt(dt) * xi, axis=1)
        return x0[:, None] * np.exp(np.concatenate([np.zeros((x0.size, 1)), logs], axis=1))


__all__ = ["MertonProblem"]
