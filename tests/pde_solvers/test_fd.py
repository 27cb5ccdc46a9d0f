"""Finite differences: measured orders, interpolation, the non-diagonal-D wall warning, bad input."""

import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import Box, FixedPolicyProblem, RealSpace
from manufactured import exact, fitted_order, l2_error, problem_1d, problem_2d, v1, v2
from pde_solvers import ValueSolution, solve_fd


def _nodes(sol):
    return np.stack([g.ravel() for g in np.meshgrid(*sol.mesh, indexing="ij")], axis=-1)


# FD is second order at the nodes (central differences, mirrored ghost points) and the cubic
# interpolant adds only O(h⁴), so the L² error off the grid is O(h²) too. Measured slopes are
# 1.99–2.01; the ±0.2 band catches a first-order boundary (e.g. one-sided ∂V/∂n = 0 gives ≈ 1).
@pytest.mark.parametrize("make, value, cells, points", [
    (problem_1d, v1, (16, 32, 64, 128), 2000),
    (problem_2d, v2, (8, 16, 32, 64), 160),
])
def test_second_order_at_nodes_and_off_grid(make, value, cells, points):
    problem = make()
    hs = [1.0 / c for c in cells]
    sols = [solve_fd(problem, c) for c in cells]
    nodal = [np.abs(s.values - exact(value, _nodes(s))).max() for s in sols]
    off_grid = [l2_error(s, value, problem.domain, points) for s in sols]
    assert 1.8 < fitted_order(hs, nodal) < 2.2, nodal
    assert 1.8 < fitted_order(hs, off_grid) < 2.2, off_grid


def test_solution_fields_and_interpolation():
    problem = problem_2d()
    sol = solve_fd(problem, (10, 6))
    assert isinstance(sol, ValueSolution) and sol.method == "fd" and sol.order == 2
    assert sol.cells == (10, 6) and sol.dofs == 11 * 7 and len(sol.mesh) == 2
    assert sol.info["wall_offdiagonal"] < 1e-12  # the off-diagonal part of D vanishes on the walls
    np.testing.assert_allclose(sol(_nodes(sol)), sol.values, atol=1e-12)  # interpolates the nodes
    with pytest.raises(ValueError, match="outside"):
        sol(np.array([[0.0, 2.0]]))


def test_cubic_interpolation_is_fourth_order_for_smooth_nodal_data():
    # The interpolant alone (exact nodal values of an even-reflecting function): error ∝ h⁴, so it
    # never masks the O(h²) of the scheme.
    from pde_solvers.fd import fd_evaluator, grid_axes

    box = Box([-1.0], [2.0])
    pts = np.linspace(-1.0, 2.0, 1001)[:, None]
    errors = []
    for cells in (8, 16, 32):
        axes = grid_axes(box, (cells,))
        f = fd_evaluator(axes, exact(v1, axes[0][:, None]))
        errors.append(np.abs(f(pts) - exact(v1, pts)).max())
    assert fitted_order([8, 16, 32], errors) < -3.5, errors


def test_warns_when_diffusion_is_not_diagonal_at_a_wall():
    problem = FixedPolicyProblem(Box([-1.0, -1.0], [1.0, 1.0]), lambda s: -s,
                                 lambda s: jnp.array([[0.5, 0.2], [0.2, 0.5]]), lambda s: -s @ s, 1.0)
    with pytest.warns(RuntimeWarning, match="conormal"):
        sol = solve_fd(problem, 8)
    assert sol.info["wall_offdiagonal"] == pytest.approx(0.4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        solve_fd(problem_2d(), 8)  # off-diagonal part zero on the walls: no warning


@pytest.mark.parametrize("cells, match", [(0, "cells"), ((4, 0), "cells"), (3.0, "cells"), ((4, 4, 4), "cells")])
def test_bad_cells(cells, match):
    with pytest.raises(ValueError, match=match):
        solve_fd(problem_2d(), cells)


def test_bad_solver_and_unbounded_domain():
    with pytest.raises(ValueError, match="solver"):
        solve_fd(problem_1d(), 8, solver="cg")
    problem = FixedPolicyProblem(RealSpace(2), lambda s: -s, lambda s: jnp.eye(2), lambda s: -s @ s, 1.0)
    with pytest.raises(ValueError, match="domain"):
        solve_fd(problem, 8)
