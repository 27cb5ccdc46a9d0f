"""Merton's portfolio problem (hjb_toolkit.merton): policy and value against their closed forms, float64."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from hjb_toolkit import problems
from hjb_toolkit.merton import MertonProblem

pytestmark = pytest.mark.usefixtures("float64")  # float64 for this module only (conftest.py: not module-level x64)

MARKET = MertonProblem()  # the authors' market: r = 0.02, μ = 0.08, σ = 0.2, η = 0.5, β = 0.2


def _hjb_residual(m: MertonProblem, fraction: float, x: np.ndarray) -> np.ndarray:
    """βV − (ρ + μ(x, π)V′ + ½σ(x, π)²V″) with V = C(π)x^p, derivatives by autodiff of the
    closed form and the coefficients from the ControlledSDE (not from the formula for C)."""
    sde, a = m.controlled_sde(), jnp.asarray([fraction])
    c, p = m.value_coefficient(fraction), m.power
    v = lambda s: c * s[0] ** p  # noqa: E731
    dv = jax.grad(v)
    d2v = lambda s: jax.hessian(v)(s)[0, 0]  # noqa: E731

    def one(s):
        sig = sde.diffusion(s, a)[0, 0]
        return m.discount_rate * v(s) - (sde.reward_rate(s, a) + sde.drift(s, a)[0] * dv(s)[0] + 0.5 * sig ** 2 * d2v(s))

    return np.asarray(jax.vmap(one)(jnp.asarray(x)[:, None]))


@pytest.mark.parametrize("m", [MARKET, MertonProblem(volatility=0.3, risk_aversion=1.5, discount_rate=0.1)])
def test_value_solves_the_hjb_of_every_constant_fraction(m):
    """V^π = C(π)x^p solves βV = U + x(r + π(μ−r))V′ + ½π²σ²x²V″ (float64 round-off: 1e-12 of V)."""
    x = np.linspace(0.05, 10.0, 50)
    for pi in (0.0 + 0.3, m.optimal_fraction(), 0.5 * m.optimal_fraction()):
        res = _hjb_residual(m, pi, x)
        np.testing.assert_allclose(res, 0.0, atol=1e-12 * np.abs(m.value(x, pi)).max())


@pytest.mark.parametrize("m", [MARKET, MertonProblem(volatility=0.3, risk_aversion=1.5, discount_rate=0.1)])
def test_merton_fraction_maximises_the_value(m):
    """π* = (μ − r)/(ησ²) is the maximiser of V^π(x) over constant π (an independent 1-D optimisation
    of C(π), whose sign is that of p: maximising V is maximising C for every x > 0; xatol 1e-10),
    and the HJB's supremum over π at V* is attained there: ∂_π[μ(x, π)V*′ + ½σ(x, π)²V*″] = 0."""
    assert m.optimal_fraction() == pytest.approx((m.drift - m.rate) / (m.risk_aversion * m.volatility ** 2), rel=1e-15)
    lo, hi = -5.0, 10.0
    best = minimize_scalar(lambda pi: -m.value_coefficient(pi) if m.bracket(pi) > 0 else np.inf,
                           bounds=(lo, hi), method="bounded", options={"xatol": 1e-10})
    assert best.x == pytest.approx(m.optimal_fraction(), abs=1e-6)
    x = np.linspace(0.1, 5.0, 7)
    vstar = m.value(x)
    for pi in (m.optimal_fraction() - 0.2, m.optimal_fraction() + 0.2):
        assert np.all(m.value(x, pi) < vstar)
    sde = m.controlled_sde()
    c, p = m.value_coefficient(m.optimal_fraction()), m.power

    def hamiltonian(pi, s):
        a = jnp.asarray([pi])
        dv, d2v = c * p * s[0] ** (p - 1), c * p * (p - 1) * s[0] ** (p - 2)
        return sde.drift(s, a)[0] * dv + 0.5 * sde.diffusion(s, a)[0, 0] ** 2 * d2v

    grads = jax.vmap(jax.grad(hamiltonian), in_axes=(None, 0))(m.optimal_fraction(), jnp.asarray(x)[:, None])
    np.testing.assert_allclose(np.asarray(grads), 0.0, atol=1e-12 * abs(c))


def test_value_against_monte_carlo_of_exact_gbm_paths():
    """V*(x₀) = E∫e^{−βt}U(X_t)dt by Monte Carlo over exact GBM paths (m.sample_exact) under π*:
    trapezoid in t at Δt = 0.05 up to T = 80 (e^{−βT}-tail weight e^{−16}; the trapezoid's relative
    error (kΔt)²/12 with k = bracket ≈ 0.145: 4e-6), within 4 Monte-Carlo standard errors."""
    m, x0 = MARKET, 1.3
    dt, steps, paths = 0.05, 1600, 4000
    rng = np.random.default_rng(0)
    x = m.sample_exact(np.full(paths, x0), m.optimal_fraction(), dt, steps, rng)
    t = dt * np.arange(steps + 1)
    w = np.exp(-m.discount_rate * t) * dt
    w[0] *= 0.5
    w[-1] *= 0.5
    totals = (x ** m.power / m.power) @ w
    est, se = totals.mean(), totals.std(ddof=1) / math.sqrt(paths)
    exact = float(m.value(np.array([x0]))[0])
    tail = math.exp(-m.discount_rate * t[-1]) * abs(exact) * 10
    assert abs(est - exact) < 4 * se + 1e-5 * abs(exact) + tail, (est, se, exact)
    assert se < 0.05 * abs(exact)  # the check has power: the standard error is a few % of V


def test_errors_are_one_line():
    with pytest.raises(ValueError, match="risk_aversion must be > 0 and != 1"):
        MertonProblem(risk_aversion=1.0)
    with pytest.raises(ValueError, match="optimal value is infinite"):
        MertonProblem(discount_rate=0.01)
    with pytest.raises(ValueError, match="volatility must be finite and > 0"):
        MertonProblem(volatility=0.0)
    with pytest.raises(ValueError, match="is infinite"):
        MertonProblem(volatility=0.3, risk_aversion=1.5, discount_rate=0.1).value_coefficient(50.0)
    with pytest.raises(ValueError, match="wealth must be > 0"):
        MARKET.value([0.0, 1.0])


def test_registered_merton_is_the_optimal_fraction_on_the_wealth_box():
    """``merton`` in the registry: its averaged coefficients are the SDE's at π* (β = 0.5)."""
    sp = problems.spec("merton")
    p = problems.get("merton")
    m = MertonProblem(discount_rate=p.discount_rate)
    assert p.discount_rate == 0.5 and sp.domain.lower[0] > 0 and sp.sde is not None
    sde, a = m.controlled_sde(), jnp.asarray([m.optimal_fraction()])
    for x in (0.3, 1.0, 3.7):
        s = jnp.asarray([x])
        np.testing.assert_allclose(p.drift(s), sde.drift(s, a), rtol=1e-14)
        np.testing.assert_allclose(p.diffusion(s), (m.optimal_fraction() * m.volatility * x) ** 2, rtol=1e-14)
        np.testing.assert_allclose(p.reward_rate(s), x ** m.power / m.power, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(sp.policy.mean(jnp.asarray([1.0]))), [m.optimal_fraction()], rtol=1e-15)
