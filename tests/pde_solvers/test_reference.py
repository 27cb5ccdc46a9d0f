"""pde_solvers.reference: the exact V^π and ∇V^π against closed forms."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import problems
from manufactured import HI1, LO1, exact, fitted_order, problem_1d, v1
from pde_solvers import ExactReference, exact_reference
from pde_solvers.reference import FEM_METHOD, LQ_METHOD, central_difference_gradient


def _dv1(points) -> np.ndarray:
    """∂V/∂s of the manufactured 1-D solution, by autodiff in float64."""
    with jax.enable_x64(True):
        g = jax.vmap(jax.grad(v1))(jnp.asarray(points, jnp.float64))
    return np.asarray(g)


def _interior(points_per_axis: int) -> np.ndarray:
    """Cell centres of a uniform grid of the manufactured box (no mesh node for the cells below)."""
    return (LO1 + (np.arange(points_per_axis) + 0.5) * (HI1 - LO1) / points_per_axis)[:, None]


def test_fem_reference_gradient_converges_at_the_p2_order():
    # P2 on a smooth solution: ‖∇(V_h − V)‖ = O(h²) (and V itself O(h³)). Measured slopes on
    # these meshes lie inside the bands; a lost order (P1-like gradient, a wrong step) gives ≤ 1.2.
    cells = (8, 16, 32)
    pts = _interior(997)
    grad_err, value_err = [], []
    for c in cells:
        ref = exact_reference(problem_1d(), c, grid_points=11)
        assert isinstance(ref, ExactReference) and ref.method == FEM_METHOD and ref.solution is not None
        grad_err.append(float(np.sqrt(np.mean((ref.exact_grad(pts) - _dv1(pts)) ** 2))))
        value_err.append(float(np.sqrt(np.mean((ref.exact(pts) - exact(v1, pts)) ** 2))))
    hs = [(HI1 - LO1) / c for c in cells]
    assert 1.7 < fitted_order(hs, grad_err) < 2.6, grad_err
    assert 2.6 < fitted_order(hs, value_err) < 3.6, value_err
    assert grad_err[-1] < 1e-2


def test_fem_reference_record():
    ref = exact_reference(problem_1d(), 16, grid_points=21)
    assert ref.region.lower[0] == LO1 and ref.region.upper[0] == HI1  # the whole box
    np.testing.assert_array_equal(ref.points, np.linspace(LO1, HI1, 21)[:, None])
    np.testing.assert_array_equal(ref.exact(ref.points), ref.solution(ref.points))
    assert np.all(np.isfinite(ref.exact_grad(ref.points)))  # walls: one-sided differences
    np.testing.assert_array_equal(ref.weights(ref.points), np.ones(21))
    assert exact_reference(problem_1d(), 4).points is None


def test_lq_reference_is_the_closed_form_on_the_inner_half():
    spec = problems.spec("ou1d")
    problem, lq = spec.make(), spec.lq
    ref = exact_reference(problem, grid_points=41, lq=lq)
    assert ref.method == LQ_METHOD and ref.solution is None
    box, inner = problem.domain, ref.region
    np.testing.assert_allclose(inner.widths, 0.5 * np.asarray(box.widths), rtol=1e-12)
    assert ref.points.min() == inner.lower[0] and ref.points.max() == inner.upper[0]
    s = np.linspace(inner.lower[0], inner.upper[0], 7)[:, None]
    p = float(np.asarray(lq.P)[0, 0])
    # V = P s² + c: its gradient 2Ps, and V's central second difference 2P (a quadratic)
    np.testing.assert_allclose(ref.exact_grad(s)[:, 0], 2.0 * p * s[:, 0], rtol=1e-12)
    h = 1e-2
    second = (ref.exact(s + h) - 2.0 * ref.exact(s) + ref.exact(s - h)) / h**2
    np.testing.assert_allclose(second, 2.0 * p, rtol=1e-6)
    # training states outside the inner half get weight 0
    outside = np.array([[box.lower[0]], [0.0], [box.upper[0]]])
    np.testing.assert_array_equal(ref.weights(outside), [0.0, 1.0, 0.0])


def test_fem_reference_of_ou1d_approaches_the_closed_form_inside():
    # The box's reflecting walls sit 4 stationary std out; on the inner half the FEM V^π and the
    # whole-space closed form differ by the walls' effect and the discretisation, both small here
    # (measured ≈ 1e-3 relative at 200 cells); 1e-2 fails for a wrong sign or scale of D or ρ̄.
    spec = problems.spec("ou1d")
    problem = spec.make()
    lq = exact_reference(problem, grid_points=101, lq=spec.lq)
    fem = exact_reference(problem, 200)
    v, g = lq.exact(lq.points), lq.exact_grad(lq.points)
    assert np.sqrt(np.mean((fem.exact(lq.points) - v) ** 2) / np.mean(v**2)) < 1e-2
    assert np.sqrt(np.mean((fem.exact_grad(lq.points) - g) ** 2) / np.mean(g**2)) < 1e-2


def test_central_difference_gradient_of_a_quadratic_is_exact_and_one_sided_at_walls():
    fn = lambda x: 3.0 * x[:, 0] ** 2 - x[:, 1] + 2.0 * x[:, 0] * x[:, 1]  # noqa: E731
    grad = central_difference_gradient(fn, [1e-3, 2e-3], [0.0, -1.0], [1.0, 1.0])
    pts = np.array([[0.3, 0.2], [0.0, 0.5], [1.0, -1.0]])
    want = np.stack([6.0 * pts[:, 0] + 2.0 * pts[:, 1], -1.0 + 2.0 * pts[:, 0]], axis=1)
    np.testing.assert_allclose(grad(pts)[0], want[0], rtol=1e-9)
    # at a wall the one-sided difference of a quadratic is off by (curvature × step)/2
    np.testing.assert_allclose(grad(pts)[1:], want[1:], atol=6.0 * 1e-3)
    with pytest.raises(ValueError, match="steps"):
        central_difference_gradient(fn, 0.0, [0.0], [1.0])


def test_bad_cells_raise():
    with pytest.raises(ValueError, match="cells"):
        exact_reference(problem_1d(), 0)
    with pytest.raises(ValueError, match="cells"):
        exact_reference(problem_1d())


def test_nodal_gradient_is_exact_for_quadratics_walls_included():
    """Second-order differences (one-sided second order at the walls) differentiate a quadratic exactly."""
    from hjb_toolkit import Box
    from pde_solvers.reference import nodal_gradient, node_grid

    box = Box([-1.0, 0.0], [2.0, 1.5])
    axes, nodes = node_grid(box, 7)
    assert nodes.shape == (64, 2) and np.allclose(nodes[0], box.lower) and np.allclose(nodes[-1], box.upper)
    x, y = nodes[:, 0], nodes[:, 1]
    values = (1.5 * x ** 2 - x * y + 0.25 * y ** 2 + 3.0 * x).reshape(8, 8)
    want = np.stack([3.0 * x - y + 3.0, -x + 0.5 * y], axis=-1)
    np.testing.assert_allclose(nodal_gradient(values, axes), want, rtol=1e-12, atol=1e-12)
