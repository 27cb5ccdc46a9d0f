"""hjb_toolkit.errors: the one value-error measure (relative, centred, H¹), weighted or not."""

import numpy as np
import pytest

from hjb_toolkit import problems
from hjb_toolkit.errors import errors_on, finite_difference_gradient, value_errors


@pytest.fixture(scope="module")
def ou1d():
    spec = problems.spec("ou1d")
    points = spec.make().domain.shrink(0.5).grid(401)
    return spec.lq, points


@pytest.mark.parametrize("level", [0.0, -0.51, 3.0])
def test_centred_error_of_a_flat_value_is_one(ou1d, level):
    # A flat V has no shape at all: its centred error is exactly 1 whatever its level, on the
    # uniform grid and under any weights (here a Gaussian training-like density). The old study
    # metric divided the centred error by the UNcentred norm ‖V^π‖ and scored a flat V 0.57 here.
    lq, points = ou1d
    exact = lq.value(points)
    flat = np.full_like(exact, level)
    assert value_errors(flat, exact)["centred"] == pytest.approx(1.0, abs=1e-12)
    w = np.exp(-0.5 * points[:, 0] ** 2)
    assert value_errors(flat, exact, w)["centred"] == pytest.approx(1.0, abs=1e-12)
    old = np.sqrt(np.mean(((flat - flat.mean()) - (exact - exact.mean())) ** 2)) / np.sqrt(np.mean(exact**2))
    assert 0.5 < old < 0.65  # the metric this replaces (studies/value_error.py:_errors, before)


def test_shifted_value_has_zero_centred_error_and_known_relative_error(ou1d):
    lq, points = ou1d
    exact = lq.value(points)
    e = value_errors(exact + 0.2, exact)
    assert e["centred"] == pytest.approx(0.0, abs=1e-12)
    assert e["relative"] == pytest.approx(0.2 / np.sqrt(np.mean(exact**2)), rel=1e-12)
    assert np.isnan(e["h1"])


def test_h1_error_with_gradients_on_points(ou1d):
    # v = V^π scaled by 0.9 in its curvature only: ∇v = 0.9∇V, so the H¹ error is exactly 0.1.
    lq, points = ou1d
    P, c = float(lq.P[0, 0]), float(lq.c)
    e = errors_on(lambda x: 0.9 * P * x[:, 0] ** 2 + c, lq.value, points,
                  value_grad=lambda x: 1.8 * P * x, exact_grad=lambda x: 2 * P * x)
    assert e["h1"] == pytest.approx(0.1, rel=1e-12)


def test_finite_difference_gradient_is_accurate_and_stays_in_the_box():
    lower, upper = np.array([-1.0, 0.0]), np.array([1.0, 2.0])
    pts = np.array([[0.3, 0.5], [-1.0, 2.0], [1.0, 0.0]])  # one inside, two on corners (one-sided)

    def inside(x):
        assert np.all(x >= lower) and np.all(x <= upper)
        return np.sin(x[:, 0]) * x[:, 1] ** 2

    grad = finite_difference_gradient(inside, 1e-5, lower, upper)
    want = np.stack([np.cos(pts[:, 0]) * pts[:, 1] ** 2, 2 * np.sin(pts[:, 0]) * pts[:, 1]], -1)
    np.testing.assert_allclose(grad(pts), want, atol=1e-4)
    with pytest.raises(ValueError, match="step"):
        finite_difference_gradient(inside, 0.0)


@pytest.mark.parametrize("kwargs,match", [
    (dict(weights=np.ones(3)), "one entry per point"), (dict(weights=-np.ones(5)), "non-negative"),
    (dict(value_grad=np.ones((5, 1))), "both"),
])
def test_bad_inputs(kwargs, match):
    with pytest.raises(ValueError, match=match):
        value_errors(np.ones(5), np.arange(5.0), **kwargs)
