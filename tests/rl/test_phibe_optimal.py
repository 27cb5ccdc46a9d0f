"""Optimal-PhiBE (rl.optimal_phibe): its pieces, and the authors' 1-D LQR side by side.

The reference numbers of the authors' code (github.com/haz053ucsd/Optimal_PhiBE @ 7597add, run
unmodified, the settings of their notebook comparison_1D_stochastic.ipynb) are committed in
tests/data/optimal_phibe_lqr1d.json with the command that made them (tests/data/optimal_phibe_lqr1d.md).
"""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit.domain import RealSpace
from hjb_toolkit.lq import LinearQuadraticProblem
from hjb_toolkit.sde import GaussianPolicy
from hjb_toolkit.simulate import make_kernel
from rl import least_squares as ls
from rl import optimal_phibe as op
from rl.expected import polynomial_features

pytestmark = pytest.mark.usefixtures("float64")  # float64 for this module only (conftest.py: not module-level x64)

REF = json.loads((Path(__file__).parents[1] / "data" / "optimal_phibe_lqr1d.json").read_text())
DT, BETA = 2.0, 0.01
LQ1 = LinearQuadraticProblem([[1.0]], [[1.0]], [[2.0]], [[1.0]], [[0.0]], [[1.0]], [[1.0]], BETA)


def test_greedy_affine_maximises_a_known_concave_quadratic():
    """Q(s, a) = 1 + 2s − a + 0.5s² + 3sa − 2a² (n = k = 1, full basis [1, s, a, s², sa, a²]):
    ∂Q/∂a = −1 + 3s − 4a = 0 → a = 0.75s − 0.25; a convex one has no maximiser."""
    terms = op.monomials(2, homogeneous=False)
    assert terms == [(), (0,), (1,), (0, 0), (0, 1), (1, 1)]
    pi = op.greedy_affine(np.array([1.0, 2.0, -1.0, 0.5, 3.0, -2.0]), 1, 1, homogeneous=False)
    np.testing.assert_allclose(pi.G, [[0.75]], rtol=1e-14)
    np.testing.assert_allclose(pi.g, [-0.25], rtol=1e-14)
    assert op.greedy_affine(np.array([1.0, 2.0, -1.0, 0.5, 3.0, 2.0]), 1, 1, homogeneous=False) is None


@pytest.mark.parametrize("order", [1, 2])
def test_phibe_evaluation_with_diffusion_is_the_toolkits_phibe(order):
    """With the Σ̂ term, Optimal-PhiBE's evaluation is rl.least_squares' phibe1/phibe2 on the same
    rows (another basis of the same quadratic space): equal values V_θ at test points (float64
    round-off of two different linear solves: 1e-8 relative)."""
    lq = LinearQuadraticProblem([[0.0, 1.0], [-1.0, -0.2]], [[0.0], [1.0]], [[0.5, 1.0]], np.diag([0.3, 0.5]),
                                [[0.1]], np.eye(2), [[0.5]], 1.0)
    s0 = jax.random.normal(jax.random.PRNGKey(0), (400, 2))
    tr = make_kernel(lq, 6, scheme="exact", hold=order)(jax.random.PRNGKey(1), s0, 0.1, 1.0, static_dt=0.1)
    theta = op.evaluate_policy(op.phibe_data(tr, order), 1.0, homogeneous=False, diffusion=True)
    fit = ls.solve(f"phibe{order}", tr, polynomial_features(RealSpace(2), 2), discount_rate=1.0)
    pts = np.asarray(jax.random.normal(jax.random.PRNGKey(2), (50, 2)))
    mine = op.basis_values(pts, op.monomials(2, homogeneous=False)) @ theta
    np.testing.assert_allclose(mine, fit.value(pts), rtol=1e-8, atol=1e-8 * np.abs(mine).max())


def _authors_problem(seed: int, order: int, iterations: int = 10):
    """The authors' 1-D LQR protocol on the toolkit's exact sampler: paths of 6 states (5 steps) from
    s₀ ~ U[−3, 3], 1666 paths for every evaluation and for the Q data, the action held for ``order``
    steps (hold-aligned triples at order 2), b₀ = −1.2, deterministic PhiBE, the homogeneous bases
    {1, s²} and {1, a², sa, s²}. Exploration: the authors draw one gain b ~ U[−3, 3] per path; here
    a = b·s with b ~ N(0, 3) per action draw (the same variance; the toolkit's policies are per state)."""
    key = jax.random.PRNGKey(seed)

    def sample(policy, k):
        k0, k1 = jax.random.split(k)
        s0 = jax.random.uniform(k0, (1666, 1), jnp.float64, -3.0, 3.0)
        return make_kernel(LQ1, 5, policy=policy, scheme="exact", hold=order)(k1, s0, DT, 1.0, static_dt=DT)

    explore = GaussianPolicy(mean_fn=lambda s: 0.0 * s, std_fn=lambda s: jnp.sqrt(3.0) * jnp.abs(s))
    q_data = op.phibe_data(sample(explore, jax.random.fold_in(key, 1000)), order)
    feedback = jax.jit(lambda G, k: sample(GaussianPolicy(mean_fn=lambda s: G @ s, std_fn=lambda s: 0.0 * s), k))
    result = op.optimal_phibe(q_data, lambda pi, it: op.phibe_data(feedback(jnp.asarray(pi.G), jax.random.fold_in(key, it)),
                                                                     order, dt=DT),
                              op.AffinePolicy(np.array([[-1.2]]), np.zeros(1)), discount_rate=BETA,
                              iterations=iterations)
    return float(result.policy.G[0, 0])


@pytest.mark.slow
@pytest.mark.parametrize("order", [1, 2])
def test_the_authors_1d_lqr_gain_side_by_side(order):
    """The 1-D LQR A = B = σ = Q = R = 1, β = 0.01, Δt = 2 (the authors' published example).

    - The toolkit's Optimal-PhiBE on the toolkit's exact sampler ends where the authors' code ends:
      the mean final gain over 3 seeds is within 4 standard errors of the difference of the two means
      (the per-seed spread taken from the authors' 10 seeds: 2.4e-5 at order 1, 5.8e-4 at order 2).
    - Both are PhiBE's fixed point at Δt = 2 (closed form, rl.optimal_phibe.lqr1d_phibe_gains:
      −2.411542 at order 1, −2.415431 at order 2), within the same 4 standard errors.
    - The published −2.4057 is the CONTINUOUS optimum: the fixed point is 0.0059 (order 1) and
      0.0097 (order 2) away from it, 0.24 % and 0.41 %, far more than the seed spread; this pins it below
      0.5 % (the closed-form distance, 0.41 %, plus the spread).
    """
    ref = REF["runs"][str(order)]
    theirs = np.asarray(ref["final_gain"])
    sd = float(theirs.std(ddof=1))
    ours = np.asarray([_authors_problem(seed, order) for seed in range(3)])
    se = 4.0 * sd * np.sqrt(1 / 3 + 1 / theirs.size)
    assert abs(ours.mean() - theirs.mean()) < se, (ours, theirs.mean(), se)
    fixed = op.lqr1d_phibe_gains(1.0, 1.0, 1.0, 1.0, BETA, DT, order)[0]
    assert abs(ours.mean() - fixed) < 4.0 * sd / np.sqrt(3) + 1e-12, (ours, fixed)
    true = op.lqr1d_phibe_gains(1.0, 1.0, 1.0, 1.0, BETA)[0]
    np.testing.assert_allclose(true, REF["true_gain"], rtol=1e-12)
    assert abs(true - (-2.4057)) < 5e-5
    assert abs(ours.mean() - true) / abs(true) < 0.005
    assert abs(ours.mean() - true) > 10 * sd, "the Δt = 2 bias of PhiBE's fixed point is larger than the seed spread"
