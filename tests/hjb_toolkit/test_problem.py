"""Every bad input of issue 2 that concerns Box, FixedPolicyProblem and LinearQuadraticProblem
raises ValueError/TypeError naming the parameter and what was expected."""

import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import Box, FixedPolicyProblem, LinearQuadraticProblem, RealSpace, check_discount_rate

BOX1 = Box([-1.0], [1.0])


def _good(**kw):
    args = dict(domain=BOX1, drift=lambda s: -s, diffusion=lambda s: jnp.eye(1) * (1.0 + 0.0 * s[0]),
                reward_rate=lambda s: -s[0] ** 2, discount_rate=1.0)
    args.update(kw)
    return FixedPolicyProblem(**args)


# --- Box -------------------------------------------------------------------------------------

@pytest.mark.parametrize("lower, upper, match", [
    ([0.0, 1.0], [1.0, 1.0], r"lower < upper.*component 1"),
    ([2.0], [1.0], r"lower < upper.*component 0"),
    ([0.0, 0.0], [1.0], "same length"),
    ([0.0, -np.inf], [1.0, 1.0], "finite"),
    ([np.nan], [1.0], "finite"),
    ([], [], "at least one"),
])
def test_box_bad_bounds(lower, upper, match):
    with pytest.raises(ValueError, match=match):
        Box(lower, upper)


def test_box_basics():
    b = Box([0.0, -1.0], [2.0, 1.0])
    assert b.dim == 2 and b.volume == 4.0
    np.testing.assert_array_equal(b.center, [1.0, 0.0])
    assert b.grid(3).shape == (9, 2) and b.contains(b.grid(3)).all()
    assert b.shrink(0.5) == Box([0.5, -0.5], [1.5, 0.5])


def test_realspace_bad_dim():
    with pytest.raises(ValueError, match="dim"):
        RealSpace(0)


# --- FixedPolicyProblem ----------------------------------------------------------------------

def test_good_problem_constructs():
    p = _good()
    assert p.dim == 1 and p.discount_rate == 1.0


@pytest.mark.parametrize("kw, match", [
    (dict(drift=lambda s: jnp.zeros(2) + s[0]), r"drift\(s\) must return shape \(1,\)"),
    (dict(diffusion=lambda s: jnp.eye(2) + s[0]), r"diffusion\(s\) must return shape \(1, 1\)"),
    (dict(reward_rate=lambda s: s), r"reward_rate\(s\) must return shape \(\)"),
    (dict(domain=Box([0.0, 0.0], [1.0, 1.0])), r"drift|diffusion"),  # box of another dimension
])
def test_inconsistent_dimensions(kw, match):
    with pytest.raises(ValueError, match=match):
        _good(**kw)


def test_diffusion_not_positive_definite_names_the_point():
    # D = s²: zero at s = 0, a grid point of the validation grid (33 points on [−1, 1])
    with pytest.raises(ValueError, match=r"positive definite.*s=\[0\.0\]"):
        _good(diffusion=lambda s: jnp.reshape(s[0] ** 2, (1, 1)))


def test_diffusion_not_symmetric():
    box = Box([-1.0, -1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="symmetric"):
        _good(domain=box, drift=lambda s: -s, diffusion=lambda s: jnp.array([[1.0, 0.5], [0.0, 1.0]]) + 0.0 * s[0])


@pytest.mark.parametrize("g", [0.0, -1.0, np.inf, np.nan])
def test_bad_discount_rate(g):
    with pytest.raises(ValueError, match="discount_rate"):
        _good(discount_rate=g)
    with pytest.raises(ValueError, match="discount_rate"):
        check_discount_rate(g)


def test_discount_rate_not_a_number():
    with pytest.raises(TypeError, match="discount_rate"):
        _good(discount_rate="fast")


@pytest.mark.parametrize("which", ["drift", "diffusion", "reward_rate"])
def test_function_returning_nan(which):
    # log of a negative number is NaN on the left half of the box
    bad = dict(drift=lambda s: jnp.log(s), diffusion=lambda s: jnp.reshape(1.0 + 0.0 * jnp.log(s[0]), (1, 1)),
               reward_rate=lambda s: jnp.log(s[0]))[which]
    with pytest.raises(ValueError, match=rf"{which}.*not finite.*s=\["):
        _good(**{which: bad})


def test_not_callable():
    with pytest.raises(TypeError, match="drift"):
        _good(drift=3.0)
    with pytest.raises(TypeError, match="domain"):
        _good(domain=[-1, 1])


# --- LinearQuadraticProblem ------------------------------------------------------------------

LQ = dict(A=[[0.0, 1.0], [-1.0, -0.3]], B=[[0.0], [1.0]], K=[[0.5, 0.8]], sigma=0.3 * np.eye(2),
          action_cov=[[0.05]], Q=np.eye(2), R=[[0.5]], discount_rate=1.0)


@pytest.mark.parametrize("kw, match", [
    (dict(A=np.ones((2, 3))), "A must be square"),
    (dict(A=np.ones(3)), "A must be a 2-D matrix"),
    (dict(B=np.ones((3, 1))), r"B must have shape \(2, 'any'\)"),
    (dict(K=np.ones((1, 3))), r"K must have shape \(1, 2\)"),
    (dict(K=np.ones((2, 2))), r"K must have shape \(1, 2\)"),
    (dict(sigma=np.ones((3, 3))), r"sigma must have shape \(2, 'any'\)"),
    (dict(Q=np.eye(3)), r"Q must have shape \(2, 2\)"),
    (dict(Q=[[1.0, 0.5], [0.0, 1.0]]), "Q must be symmetric"),
    (dict(Q=-np.eye(2)), "Q must be symmetric positive semi-definite"),
    (dict(R=[[0.0]]), "R must be symmetric positive definite"),
    (dict(R=[[-1.0]]), "R must be symmetric positive definite"),
    (dict(R=np.eye(2)), r"R must have shape \(1, 1\)"),
    (dict(action_cov=[[-0.1]]), "action_cov must be symmetric positive semi-definite"),
    (dict(action_cov=np.eye(2)), r"action_cov must have shape \(1, 1\)"),
    (dict(A=[[np.nan, 1.0], [0.0, 1.0]]), "A must be finite"),
    (dict(discount_rate=0.0), "discount_rate"),
    (dict(K=[[0.0, 0.0]], A=[[1.0, 0.0], [0.0, -1.0]]), r"infinite.*Hurwitz"),
])
def test_lq_bad_inputs(kw, match):
    with pytest.raises(ValueError, match=match):
        LinearQuadraticProblem(**{**LQ, **kw})


def test_lq_hurwitz_boundary_uses_shifted_matrix():
    # A_cl = 0.4 is unstable but A_cl − γ/2 = −0.1 is Hurwitz: finite value, accepted
    lq = LinearQuadraticProblem([[0.4]], [[1.0]], [[0.0]], [[1.0]], [[0.0]], [[1.0]], [[1.0]], 1.0)
    assert lq.P[0, 0] == pytest.approx(1.0 / (2 * (0.4 - 0.5)))
    with pytest.raises(ValueError, match="Hurwitz"):
        LinearQuadraticProblem([[0.6]], [[1.0]], [[0.0]], [[1.0]], [[0.0]], [[1.0]], [[1.0]], 1.0)
