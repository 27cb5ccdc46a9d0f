"""PhiBE-2 on held and on resampled actions (issue 29, item 1).

- Held-action data (Transitions.hold = 2): phibe2 uses hold-aligned, non-overlapping triples, the
  authors' convention; a tiny data set is worked through by hand.
- The order of phibe2's bias in Δt, measured on the EXACT expected system: the rows are the nodes of
  a Gauss–Hermite rule in the Gaussian variables of two exact steps of a 1-D linear SDE (the
  integrands are polynomials of degree ≤ 4 in them, so 3 nodes per variable integrate them exactly),
  fed to the toolkit's own `rl.least_squares.weighted_system`; no Monte-Carlo noise.
"""

import math

import jax
import numpy as np
import pytest

from hjb_toolkit.domain import RealSpace
from hjb_toolkit.lq import LinearQuadraticProblem
from hjb_toolkit.simulate import Transitions, exact_lq_step
from rl import least_squares as ls
from rl.expected import polynomial_features

pytestmark = pytest.mark.usefixtures("float64")  # float64 for this module only (conftest.py: not module-level x64)

FEATURES = polynomial_features(RealSpace(1), 2)  # 1, s, s²


def test_held_triples_by_hand():
    """One path of T = 5 steps with hold 2: phibe2's rows are t = 0 and t = 2 only (t = 4 has no
    s_6), each (s_t, s_{t+1}, s_{t+2}) with the reward r_t; the system by hand:
    A = ½Σ_t φ(s_t)(γφ(s_t) − (2G(Δ₁) − ½G(Δ₂))/Δt)ᵀ, G(d) = φ′(s)d + ½φ″(s)d², b = ½Σ_t φ(s_t)r_t/Δt."""
    s = np.array([0.3, -0.1, 0.5, 0.2, -0.4, 0.7])
    r = np.array([-0.2, -0.1, 0.4, -0.3, 0.6])
    dt, gamma = 0.1, 1.0
    tr = Transitions(obs=s[None, :-1, None], action=np.zeros((1, 5, 1)), reward=r[None], next_obs=s[None, 1:, None],
                     reflected=np.zeros((1, 5), bool), dt=dt, hold=2)
    np.testing.assert_array_equal(ls.phibe2_starts(5, 2), [0, 2])
    np.testing.assert_array_equal(ls.phibe2_starts(5, 1), [0, 1, 2, 3])
    fit = ls.solve("phibe2", tr, FEATURES, discount_rate=gamma)
    A, b = np.zeros((3, 3)), np.zeros(3)
    for t in (0, 2):
        x, d1, d2 = s[t], s[t + 1] - s[t], s[t + 2] - s[t]
        phi, dphi, d2phi = np.array([1, x, x * x]), np.array([0, 1, 2 * x]), np.array([0, 0, 2.0])
        G = lambda d: dphi * d + 0.5 * d2phi * d * d  # noqa: E731
        A += 0.5 * np.outer(phi, gamma * phi - (2 * G(d1) - 0.5 * G(d2)) / dt)
        b += 0.5 * phi * r[t] / dt
    np.testing.assert_allclose(fit.A, A, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fit.b, b, rtol=1e-12)
    assert fit.n_rows == 2
    overlapping = ls.solve("phibe2", Transitions(obs=tr.obs, action=tr.action, reward=tr.reward, next_obs=tr.next_obs,
                                                 reflected=tr.reflected, dt=dt), FEATURES, discount_rate=gamma)
    assert overlapping.n_rows == 4


# -- the order of the bias --------------------------------------------------------------------

LQ = dict(A=-0.5, B=1.0, K=0.5, sigma=0.5, action_var=0.25, Q=1.0, R=1.0, gamma=1.0)


def _truth() -> np.ndarray:
    """θ* of V^π = c + P s² (policy-averaged closed form, hjb_toolkit.lq) in the basis 1, s, s²."""
    lq = LinearQuadraticProblem([[LQ["A"]]], [[LQ["B"]]], [[LQ["K"]]], [[LQ["sigma"]]], [[LQ["action_var"]]],
                                [[LQ["Q"]]], [[LQ["R"]]], LQ["gamma"])
    return np.array([lq.c, 0.0, lq.P[0, 0]])


def _expected_rows(dt: float, held: bool):
    """Gauss–Hermite rows (s, s₁, s₂, r = ρ(s, a₀)Δt) and weights of two exact steps from
    s ~ N(0, v) (v the closed loop's stationary variance): a₀ = −Ks + ε₀; s₁ = Φs + Γa₀ + w₁;
    a₁ = a₀ (held) or −Ks₁ + ε₁ (resampled); s₂ = Φs₁ + Γa₁ + w₂ (ε ~ N(0, Σ_a), w ~ N(0, W))."""
    a, bb, k, sig = LQ["A"], LQ["B"], LQ["K"], LQ["sigma"]
    phi, gam, w = (float(np.asarray(m)[0, 0]) for m in exact_lq_step(np.array([[a]]), np.array([[bb]]),
                                                                       np.array([[sig]]), dt))
    acl = a - bb * k
    v = sig ** 2 / (-2 * acl)
    x, wx = np.polynomial.hermite_e.hermegauss(3)
    wx = wx / wx.sum()
    grid = np.stack(np.meshgrid(*[x] * 5, indexing="ij"), -1).reshape(-1, 5)
    weight = np.prod(np.stack(np.meshgrid(*[wx] * 5, indexing="ij"), -1).reshape(-1, 5), axis=1)
    s = math.sqrt(v) * grid[:, 0]
    e0, e1 = math.sqrt(LQ["action_var"]) * grid[:, 1], math.sqrt(LQ["action_var"]) * grid[:, 2]
    w1, w2 = math.sqrt(w) * grid[:, 3], math.sqrt(w) * grid[:, 4]
    a0 = -k * s + e0
    s1 = phi * s + gam * a0 + w1
    a1 = a0 if held else -k * s1 + e1
    s2 = phi * s1 + gam * a1 + w2
    rows = {"obs": s[:, None], "next_obs": s1[:, None], "next_obs_2step": s2[:, None],
            "reward": -(LQ["Q"] * s ** 2 + LQ["R"] * a0 ** 2) * dt}
    return rows, weight


def _bias(method: str, dt: float, held: bool) -> float:
    rows, weight = _expected_rows(dt, held)
    A, b = ls.weighted_system(method, rows, weight, FEATURES, discount_rate=LQ["gamma"], dt=dt)
    theta = ls.solve_system(A, b)
    return float(np.linalg.norm(theta - _truth()) / np.linalg.norm(_truth()))


DTS = (0.2, 0.1, 0.05, 0.025)


def _slope(errors) -> float:
    return float(np.polyfit(np.log(DTS), np.log(errors), 1)[0])


def test_phibe2_is_second_order_on_held_and_first_order_on_resampled_actions():
    """The relative error of θ against the policy-averaged V^π (exact sampling, exact expectation):
    the fitted slope of log error against log Δt over Δt = 0.2 … 0.025 is ≈ 2 for phibe2 on
    hold-2 triples and ≈ 1 on per-step resampled actions (the action noise of the second step is
    independent of the first's, so 2Δ₁Δ₁ᵀ − ½Δ₂Δ₂ᵀ keeps BΣ_aBᵀΔt² of it: an O(Δt) bias of Σ̂);
    phibe1 is first order on both. Slopes within 0.15 of the integer (measured: module's numbers
    in the docstring of rl.least_squares)."""
    held = [_bias("phibe2", dt, True) for dt in DTS]
    resampled = [_bias("phibe2", dt, False) for dt in DTS]
    first = [_bias("phibe1", dt, False) for dt in DTS]
    assert abs(_slope(held) - 2.0) < 0.15, held
    assert abs(_slope(resampled) - 1.0) < 0.15, resampled
    assert abs(_slope(first) - 1.0) < 0.15, first
    assert resampled[-1] > 5 * held[-1]


# -- side by side with the authors' code --------------------------------------------------------


@pytest.mark.parametrize("order", [1, 2])
def test_phibe_systems_equal_the_authors_on_their_own_held_data(order):
    """A tiny held-action data set (3 paths of 6 states, action a = −2s held two steps) drawn by the
    authors' generator, and their PhiBE matrices on it (tests/data/phibe_authors_tiny.json, made by
    tests/data/phibe_authors_tiny_ref.py with their code at commit 7597add; their 'stochastic'
    PhiBE on the bases {1, s²}). The toolkit's phibe1/phibe2 on the same arrays (Transitions with
    hold = 2, reward = ρΔt) give their matrices divided by the number of rows (theirs are sums):
    15 rows at order 1, 6 hold-aligned rows at order 2. float64 round-off: 1e-12 relative."""
    import json
    from pathlib import Path

    import jax.numpy as jnp
    from rl.expected import FeatureMap

    ref = json.loads((Path(__file__).parents[1] / "data" / "phibe_authors_tiny.json").read_text())
    traj, act, rate, dt = (np.asarray(ref[k]) for k in ("traj", "act", "reward_rate", "dt"))
    tr = Transitions(obs=traj[:, :-1, None], action=act[:, :-1, None], reward=rate[:, :-1] * dt,
                     next_obs=traj[:, 1:, None], reflected=np.zeros(rate[:, :-1].shape, bool), dt=float(dt), hold=2)
    feats = FeatureMap(fn=lambda s: jnp.stack([jnp.ones_like(s[0]), s[0] ** 2]), size=2, dim=1, label="1, s²")
    fit = ls.solve(f"phibe{order}", tr, feats, discount_rate=ref["beta"])
    key = "2nd" if order == 2 else "1st"
    rows = {1: 15, 2: 6}[order]
    assert fit.n_rows == rows
    np.testing.assert_allclose(fit.A * rows, np.asarray(ref[f"mat_{key}"]), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fit.b * rows, np.asarray(ref[f"b_{key}"]), rtol=1e-12)
