"""pde_solvers.reference in any d: the families lq:d=… and sepwell:d=… (hjb_toolkit.highdim)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from hjb_toolkit import RealSpace, problems
from hjb_toolkit.simulate import monte_carlo_values
from pde_solvers.reference import (LQ_SPACE_METHOD, SEPARABLE_METHOD, family_reference, separable_reference,
                                   wall_effect)

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="module")
def sep10():
    return problems.spec("sepwell:d=10"), family_reference("sepwell:d=10")


def test_lq_family_reference_is_the_closed_form_everywhere():
    sp = problems.spec("lq:d=10")
    ref = family_reference("lq:d=10")
    x = sp.sample_states(50, 0)
    assert ref.method == LQ_SPACE_METHOD and isinstance(ref.region, RealSpace)
    np.testing.assert_array_equal(ref.exact(x), sp.lq.value(x))
    np.testing.assert_allclose(ref.exact_grad(x), x @ (sp.lq.P + sp.lq.P.T), rtol=1e-12)
    np.testing.assert_array_equal(ref.weights(x), np.ones(50))
    assert family_reference("lq:d=10", discount_rate=2.0).exact(x[:1]) != ref.exact(x[:1])


def test_sepwell_walls_are_negligible_where_the_policy_lives():
    """The 1-D factors are solved on [−4, 4]; solving on [−8, 8] at the same mesh changes V_f by
    less than 1e-9 relative on the central interval holding all but 1e-6 of the factor's
    stationary mass (measured: 1.6e-13 for the well, 1.5e-12 for statediff, i.e. round-off). Near
    the walls the difference is visible (measured 1.3e-3 and 0.24 at y = ±4), so the comparison
    would see a wall effect if it reached the policy's states."""
    sep = problems.spec("sepwell:d=2").separable
    effect = wall_effect(sep)
    for f, e in effect.items():
        assert e["rel"] < 1e-9, (f, e)
        assert e["max_abs_full"] > 1e-4, (f, e)
        assert -3.0 < e["region_lo"] < -1.0 and 1.0 < e["region_hi"] < 3.0  # the region is not the whole interval


def test_sepwell_reference_sums_the_rotated_factors(sep10):
    sp, ref = sep10
    assert ref.method == SEPARABLE_METHOD and set(ref.solution) == {"well", "statediff"}
    sep = sp.separable
    x = sp.sample_states(20, 4)
    y = sep.to_y(x)
    by_hand = sum(ref.solution[f](y[:, [i]]) for i, f in enumerate(sep.factors))
    np.testing.assert_allclose(ref.exact(x), by_hand, rtol=1e-12)
    # ∇V against central differences of V in s (step 1e-4: the FEM value is smooth inside elements;
    # the difference error is O(step²·V''') ≈ 1e-8, the P2 derivative error ≈ 1e-6)
    eps = 1e-4
    fd = np.stack([(ref.exact(x + eps * e) - ref.exact(x - eps * e)) / (2 * eps) for e in np.eye(10)], axis=1)
    np.testing.assert_allclose(ref.exact_grad(x), fd, atol=1e-5 * np.abs(fd).max())
    with pytest.raises(ValueError, match="outside the solved interval"):
        ref.exact(sep.to_s(np.full((1, 10), 5.0)))


def test_sepwell_value_agrees_with_monte_carlo_at_d10(sep10):
    """V^π(s) = Σ V_i((Qᵀs)_i) inside the 99 % Monte-Carlo interval at two stationary test states.

    Time step: coarse h = 0.04 and h/2 on the same noise, Richardson 2V_{h/2} − V_h. Its remaining
    bias is O(h²): measured from the coarse−fine differences at h = 0.04 and 0.02 (0.0677 and
    0.0338 at one state, ratio 2.00: weak order 1 with a negligible h² term, Richardson bias
    ≈ 4e-5 ± 4e-4), against an SE ≈ 0.03. Horizon 10: the tail weighs e^{−10} ≈ 4.5e-5 of
    |V| ≈ 5, 2e-4."""
    sp, ref = sep10
    x = sp.sample_states(2, 11)
    exact = ref.exact(x)
    mc = monte_carlo_values(sp.make(), x, n_rollouts=2000, horizon=10.0, dt=0.04, seed=3,
                            noise_apply=sp.noise_apply)
    assert np.all(np.abs(mc.richardson - exact) < 2.576 * mc.se_richardson), (mc.richardson - exact, mc.se_richardson)
    # the time step is resolved: the coarse and fine chains differ by many paired standard errors
    assert np.all(np.abs(mc.difference) > 5 * mc.se_difference)


def test_separable_reference_checks_its_arguments():
    with pytest.raises(TypeError):
        separable_reference(object())
    with pytest.raises(ValueError, match="mesh"):
        separable_reference(problems.spec("sepwell:d=2").separable, mesh=0.0)
    with pytest.raises(ValueError, match="not a family member"):
        family_reference("ou1d")


def test_sepwell_factor_solves_are_converged():
    """The 1-D P2 solves at the reference's mesh (0.01) against half of it, on [−2.5, 2.5] (where
    the stationary states live): below 1e-6 relative (measured 1e-8; P2's V error is O(h³))."""
    sep = problems.spec("sepwell:d=2").separable
    coarse = separable_reference(sep).solution
    fine = separable_reference(sep, mesh=0.005).solution
    y = np.linspace(-2.5, 2.5, 3001)[:, None]
    for f in sep.distinct_factors:
        assert np.abs(coarse[f](y) - fine[f](y)).max() < 1e-6 * np.abs(fine[f](y)).max(), f
