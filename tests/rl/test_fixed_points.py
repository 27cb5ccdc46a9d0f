"""What each critic loss converges to on SDE samples (DESIGN.md §4.1), from the normal equations.

ou1d with quadratic features φ(s) = (s², s, 1) and V = θ·φ (the exact V^π = Ps² + c lies in the
class). Every loss of rl.losses has, for a linear V, a semi-gradient that is affine in θ:
g(θ) = Mθ + q with M, q sample means over simulated transitions. Its fixed point solves the normal
equations Mθ = −q exactly (no SGD). The builders below write M and q out by hand for each loss;
``test_losses_are_their_normal_equations`` checks that the losses' autodiff gradients are exactly
Mθ + q, so the fixed points below are those of the code, and the sign of M's spectrum (positive
real parts) says gradient DEScent converges to them.

States: the paths start from the stationary law N(0, Σ∞) of the averaged dynamics (4 std inside
the walls, so the reflection is practically never used and the whole-space closed form is the
truth); the law is then (to O(Δt)) the same at every Δt, so the Δt dependence is that of the
loss, not of the sampled states. The curvature ratio a/P of a biased loss depends on that law:
with the fitting code's uniform starts (100 steps) dTD's a/P is ≈ 0.17 at Δt = 0.1 and ≈ 0.027 at
Δt = 0.01 (the issue quotes 0.20 and 0.025); here it is ≈ 0.063, 0.0059, 0.0005 (measured).

Measured (3 seeds of 2·10⁶ transitions each, mean ± seed std of a/P; c is the level, exact −0.5104):

| loss | Δt = 0.1 | Δt = 0.01 | Δt = 0.001 |
|---|---|---|---|
| dtd (level fixed) | 0.0626 ± 0.0007 | 0.0059 ± 0.0002 | 0.0005 ± 0.0001 |
| beta-dtd β = 0.5 | 0.809 ± 0.001, c −0.852 | 0.757 ± 0.002, c −0.837 | 0.759 ± 0.005, c −0.827 |
| naive-dtd | 1.0007 ± 0.0012, c −0.5106 | 1.0036 ± 0.0038 | 1.017 ± 0.010 |
| iv-dtd | 0.997 ± 0.004 | 0.970 ± 0.038 | 0.80 ± 0.25 |
| ds-dtd | 1.002 ± 0.006 | 1.012 ± 0.054 | 1.4 ± 1.0 |
| oracle-dtd (level fixed) | 1.0169 ± 0.0001 | 1.0016 ± 0.0000 | 1.0002 ± 0.0000 |

Pooled over 5 × 4·10⁶ = 2·10⁷ transitions at Δt = 0.01 (the slow test): a/P = 1.0008 (iv-dtd,
level −0.503), 0.9994 (ds-dtd, −0.506), 0.9957 (naive-dtd), 1.0015 (td), 0.0062 (dtd), 0.752
(beta-dtd, level −0.838); exact level −0.510.

iv-dtd and ds-dtd are unbiased, but their seed spread at a fixed sample count grows like 1/Δt
(the gradient's signal is O(Δt²) against an O(Δt) noise per sample, DESIGN.md §4.1).
"""

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import problems
from hjb_toolkit.simulate import make_kernel
from rl import losses

SPEC = problems.spec("ou1d")
PROBLEM = SPEC.make()
P, C = float(SPEC.lq.P[0, 0]), float(SPEC.lq.c)
GAMMA = PROBLEM.discount_rate
A_CL = float(SPEC.lq.closed_loop[0, 0])
D = float(SPEC.lq.diffusion_matrix[0, 0])
BETA = 0.5
LEVEL_BLIND = ("dtd", "oracle-dtd")  # no gradient for the constant: solved with the level fixed at c


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def _phi(s):
    return np.stack([s * s, s, np.ones_like(s)], -1)


def _psi(s, ds):
    """∇φ(s)·Δs + ½Δsᵀ∇²φ(s)Δs for φ = (s², s, 1)."""
    return np.stack([2 * s * ds + ds * ds, ds, np.zeros_like(s)], -1)


@functools.lru_cache(maxsize=None)
def _kernel(n_steps):
    return jax.jit(make_kernel(PROBLEM, n_steps, branch=True))  # Δt traced: one compilation per n_steps


def _transitions(dt, n_paths, n_steps, seed):
    sd = float(np.sqrt(SPEC.lq.stationary_cov()[0, 0]))
    s0 = np.clip(np.random.default_rng(1000 + seed).normal(0.0, sd, (n_paths, 1)), -3.9 * sd, 3.9 * sd)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Explicitly requested dtype float64")
        return _kernel(n_steps)(jax.random.PRNGKey(seed), jnp.asarray(s0), dt)


def normal_equations(tr, dt) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{loss: (M (3, 3), q (3,))}: the semi-gradient of each loss's masked mean is ∝ Mθ + q (the
    squared-error losses' is 2(Mθ + q))."""
    s, sn, s2 = (np.asarray(x)[..., 0] for x in (tr.obs, tr.next_obs, tr.next_obs2))
    r, r2 = np.asarray(tr.reward), np.asarray(tr.reward2)
    k, gd = -GAMMA * dt, np.exp(-GAMMA * dt)  # log γ_d, γ_d

    def E(a, b):
        return a.reshape(-1, 3).T @ b.reshape(-1, 3) / a[..., 0].size

    def Ev(a, x):
        return a.reshape(-1, 3).T @ x.reshape(-1) / a[..., 0].size

    f, fn = _phi(s), _phi(sn)
    u1, u2 = _psi(s, sn - s) + k * f, _psi(s, s2 - s) + k * f  # ∂θδ for the two successors
    out = {
        "td": (E(f, f - gd * fn), -Ev(f, r)),
        "naive-dtd": (E(-k * f, -k * f - _psi(s, sn - s)), -Ev(-k * f, r)),
        "dtd": (E(_psi(s, sn - s), _psi(s, sn - s) + k * fn), Ev(_psi(s, sn - s), r)),
        "ds-dtd": (E(u2, u1) + E(u1, u2), Ev(u2, r) + Ev(u1, r2)),
    }
    z = _psi(s[:, 1:], s[:, 1:] - s[:, :-1]) + k * f[:, 1:]  # ∂θz_t: rows with a previous step
    out["iv-dtd"] = (E(z, u1[:, 1:]), Ev(z, r[:, 1:]))
    ell = dt * np.stack([2 * s * A_CL * s + D, A_CL * s, 0 * s], -1)  # Δt·Lφ
    out["oracle-dtd"] = (E(ell, ell + k * fn), Ev(ell, r))
    (mt, qt), (md, qd) = out["td"], out["dtd"]
    out["beta-dtd"] = ((1 - BETA) * mt + BETA * md, (1 - BETA) * qt + BETA * qd)
    return out


def fixed_point(name, M, q) -> np.ndarray:
    if name in LEVEL_BLIND:
        ab = np.linalg.solve(M[:2, :2], -q[:2] - M[:2, 2] * C)
        return np.array([*ab, C])
    return np.linalg.solve(M, -q)


def pooled_fixed_points(dt, n_paths, n_steps, seeds) -> dict[str, np.ndarray]:
    """Fixed points from the normal equations averaged over chunks (one chunk per seed)."""
    acc = None
    for seed in seeds:
        eq = normal_equations(_transitions(dt, n_paths, n_steps, seed), dt)
        acc = eq if acc is None else {k: (acc[k][0] + v[0], acc[k][1] + v[1]) for k, v in eq.items()}
    return {k: fixed_point(k, M, q) for k, (M, q) in acc.items()}


def per_seed_fixed_points(dt, n_paths, n_steps, seeds) -> dict[str, np.ndarray]:
    rows = [normal_equations(_transitions(dt, n_paths, n_steps, s), dt) for s in seeds]
    return {k: np.array([fixed_point(k, *r[k]) for r in rows]) for k in rows[0]}


# ----------------------------------------------------------------------------- the code is the equations

def _linear_v(theta, s):
    return theta @ jnp.stack([s[0] ** 2, s[0], 1.0])


def test_losses_are_their_normal_equations():
    # For V = θ·φ each loss's parameter gradient must be exactly Mθ + q (the builders above), so
    # the fixed points in this file are the losses' own. Small batch, float64: round-off only.
    dt = 0.05
    tr = _transitions(dt, 64, 6, seed=7)
    eqs = normal_equations(tr, dt)
    batch = tr.as_batch()
    s = np.asarray(tr.obs)[..., 0]
    batch["drift"] = jnp.asarray(dt * A_CL * s.reshape(-1, 1))
    batch["diffusion"] = jnp.full((s.size, 1, 1), dt * D)
    discount = float(np.exp(-GAMMA * dt))
    theta = jnp.asarray([-0.7, 0.2, 0.4])
    for name, (M, q) in eqs.items():
        fn = losses.get(name, BETA if losses.spec(name).takes_beta else None)
        got = np.asarray(jax.grad(lambda th: fn(_linear_v, th, batch, discount=discount)[0])(theta))
        # A squared regression error differentiates to 2·(error)·∂prediction; the products are 1·.
        want = (1.0 if name in ("iv-dtd", "ds-dtd") else 2.0) * (M @ np.asarray(theta) + q)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12, err_msg=name)
        # Descent converges: every eigenvalue of M (on the trained parameters) has a positive real part.
        m = M[:2, :2] if name in LEVEL_BLIND else M
        assert np.all(np.linalg.eigvals(m).real > 0), (name, np.linalg.eigvals(m))


# ----------------------------------------------------------------------------- the facts of DESIGN.md §4.1

@pytest.fixture(scope="module")
def cheap():
    """Fixed points at Δt = 0.1, 0.01, 0.001: 3 seeds × 10⁶ transitions each."""
    with jax.enable_x64(True):
        return {dt: per_seed_fixed_points(dt, 100_000, 10, seeds=(0, 1, 2)) for dt in (0.1, 0.01, 0.001)}


def test_dtd_curvature_falls_in_proportion_to_dt(cheap):
    # a/P measured 0.063, 0.0060, 0.0006 (3 seeds × 10⁶; seed std ≈ 0.002, 0.0006, 0.0002): the
    # Dirichlet term flattens V like Δt. The log-log slope must be 1 within ±0.15 (its seed
    # spread, driven by the Δt = 0.001 point, is ≈ 0.04), and the curvature tiny everywhere.
    dts = np.array(sorted(cheap))
    ratio = np.array([cheap[dt]["dtd"][:, 0].mean() / P for dt in dts])
    slope = np.polyfit(np.log(dts), np.log(ratio), 1)[0]
    assert 0.85 < slope < 1.15, (slope, ratio)
    assert np.all(ratio < 0.1), ratio


def test_beta_dtd_bias_does_not_depend_on_dt(cheap):
    # β = 0.5, discrete units: a/P measured 0.81, 0.76, 0.76 at Δt = 0.1, 0.01, 0.001 and the level
    # ≈ −0.84 against −0.51. At Δt = 0.001 the seed std of a/P is ≈ 0.03 per 10⁶ transitions (TD's
    # own noise, SNR ∝ √Δt), so the Δt-independence between 0.01 and 0.001 is checked on the ratio
    # to TD's fixed point on the SAME transitions (TD is unbiased to O(Δt), and the shared noise
    # cancels): measured 0.751 ± 0.002 (0.01) and 0.747 ± 0.009 (0.001); tolerance 0.03.
    a = {dt: cheap[dt]["beta-dtd"][:, 0].mean() / P for dt in cheap}
    c = {dt: cheap[dt]["beta-dtd"][:, 2].mean() for dt in cheap}
    paired = {dt: np.mean(cheap[dt]["beta-dtd"][:, 0] / cheap[dt]["td"][:, 0]) for dt in cheap}
    assert abs(paired[0.01] - paired[0.001]) < 0.03, paired
    assert abs(a[0.1] - a[0.01]) < 0.1, a  # an O(Δt) difference only
    assert all(0.6 < v < 0.9 for v in a.values()), a  # biased: well away from 1
    assert all(v < C - 0.2 for v in c.values()), c  # and the level too


def test_naive_dtd_fixed_point_matches_the_closed_form(cheap):
    # a = P(1 − α²Δt/(2α − γ)), c = (σ²a − k)/γ (α = A_cl, σ² = D, k = RΣ_a). Seed std of a/P
    # ≈ 0.006 per 10⁶ transitions at Δt = 0.1 (where the O(Δt) term is largest): the mean of 3 seeds
    # within 0.015 (≈ 4 stds); level std ≈ 0.005, tolerance 0.012.
    dt = 0.1
    a_th = P * (1 - A_CL**2 * dt / (2 * A_CL - GAMMA))
    k = SPEC.lq.action_noise_cost
    c_th = (D * a_th - k) / GAMMA
    got = cheap[dt]["naive-dtd"].mean(axis=0)
    assert abs(got[0] / a_th - 1) < 0.015, (got, a_th)
    assert abs(got[2] - c_th) < 0.012, (got, c_th)


def test_oracle_dtd_has_no_noise_bias(cheap):
    # With the level fixed, the model-based prediction Δt·LV has no Dirichlet term: a/P → 1 like Δt
    # (measured 1.0169, 1.0016, 1.0002; seed std < 1e-4).
    for dt, want in ((0.1, 0.03), (0.01, 0.004), (0.001, 0.001)):
        assert abs(cheap[dt]["oracle-dtd"][:, 0].mean() / P - 1) < want, (dt, cheap[dt]["oracle-dtd"])


def test_iv_and_ds_dtd_are_unbiased_at_dt_0_1(cheap):
    # Cheap version of the Δt = 0.01 check below (the seed spread is 10× smaller at Δt = 0.1):
    # measured a/P 1.003 ± 0.011 (iv), 0.999 ± 0.001 (ds) per 10⁶ transitions, level ± 0.01.
    for name in ("iv-dtd", "ds-dtd"):
        fp = cheap[0.1][name]
        assert abs(fp[:, 0].mean() / P - 1) < 0.04, (name, fp)
        assert abs(fp[:, 2].mean() - C) < 0.05, (name, fp)


@pytest.mark.slow
def test_unbiased_losses_at_dt_0_01():
    # a/P within a few per cent of 1 at Δt = 0.01. Seed std of a/P per 2·10⁶ transitions: iv 0.038,
    # ds 0.054, naive 0.004 (measured), so the pooled 5 × 4·10⁶ = 2·10⁷ transitions give std
    # ≈ 0.012 (iv), 0.017 (ds): a tolerance of 0.05 is 3–4 stds.
    fp = pooled_fixed_points(0.01, 400_000, 10, seeds=range(5))
    for name in ("naive-dtd", "iv-dtd", "ds-dtd"):
        assert abs(fp[name][0] / P - 1) < 0.05, (name, fp[name])
