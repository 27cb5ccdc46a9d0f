"""FEM: measured convergence orders, the sign of the div D term, LQ closed form, FEM vs FD, bad input."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse.linalg as spla
from skfem import BilinearForm

from hjb_toolkit import FixedPolicyProblem, RealSpace, problems
from manufactured import fitted_order, l2_error, manufactured, problem_1d, problem_2d, v1, v2
from pde_solvers import FEMSystem, ValueSolution, assemble_fem, solve_fd, solve_fem
from pde_solvers.fem import dot, fem_evaluator, grad, mul


# --- convergence orders on manufactured solutions (non-constant D, div D ≠ 0, drift ≠ 0) -------

# Bands: the asymptotic L² orders are 2 (P1) and 3 (P2); on these meshes the fitted slopes are
# 2.01–2.03 and 2.99–3.0, so ±0.2 (P1) and ±0.25 (P2) leave room for pre-asymptotic curvature
# while still failing for an order lost (e.g. a wrong quadrature or boundary term gives ≤ 1.5).
@pytest.mark.parametrize("order, cells, band", [
    (1, (8, 16, 32, 64), (1.8, 2.2)),
    (2, (4, 8, 16, 32), (2.75, 3.25)),
])
def test_l2_order_1d(order, cells, band):
    problem = problem_1d()
    hs = [1.0 / c for c in cells]
    errors = [l2_error(solve_fem(problem, c, order), v1, problem.domain, 2000) for c in cells]
    assert band[0] < fitted_order(hs, errors) < band[1], errors
    assert errors[-1] < (1e-3 if order == 1 else 1e-4)


@pytest.mark.parametrize("order, cells, band", [
    (1, (8, 16, 32, 64), (1.8, 2.2)),
    (2, (4, 8, 16, 32), (2.75, 3.25)),
])
def test_l2_order_2d_full_state_dependent_diffusion(order, cells, band):
    problem = problem_2d()  # D has a state-dependent off-diagonal part (mixed derivatives, div D)
    hs = [1.0 / c for c in cells]
    errors = [l2_error(solve_fem(problem, c, order), v2, problem.domain, 160) for c in cells]
    assert band[0] < fitted_order(hs, errors) < band[1], errors


def test_l2_order_3d_p1_and_p2():
    lo, hi = np.zeros(3), np.array([1.0, 1.2, 0.8])

    def value(s):
        z = jnp.pi * (s - lo) / (hi - lo)
        return jnp.cos(z[0]) * jnp.cos(z[1]) + jnp.cos(z[2])

    problem = manufactured(lo, hi, value, lambda s: -0.3 * s + 0.1,
                           lambda s: jnp.diag(0.3 + 0.1 * jnp.sin(s)), name="manufactured3d")
    for order, cells, expected in ((1, (4, 8), 2), (2, (2, 4), 3)):
        e = [l2_error(solve_fem(problem, c, order), value, problem.domain, 24) for c in cells]
        # One refinement: the error ratio should be ≈ 2^order; accept anything ≥ 2^(order − 0.4).
        assert e[0] / e[1] > 2 ** (expected - 0.4), (order, e)


# --- the sign of the div D term (DESIGN.md §3) ----------------------------------------------

@BilinearForm
def paper_form(u, v, w):
    """The paper's appendix A.3 form: −½∫((div D)·∇V)v (the wrong sign)."""
    return (w.discount_rate * u * v
            + 0.5 * dot(mul(w.diffusion, grad(u)), grad(v))
            - dot(w.drift, grad(u)) * v
            - 0.5 * dot(w.div_diffusion, grad(u)) * v)


def test_paper_sign_of_div_d_does_not_converge_ours_does():
    problem = problem_1d()
    ours, paper = [], []
    for cells in (8, 16, 32):
        system = assemble_fem(problem, cells, order=2)
        wrong = paper_form.assemble(system.basis, **system.fields)
        for K, errors in ((system.K, ours), (wrong, paper)):
            values = spla.spsolve(K.tocsc(), system.F)
            errors.append(l2_error(fem_evaluator(system.basis, system.axes, values), v1, problem.domain, 2000))
    assert fitted_order([8, 16, 32], ours) < -2.7  # against cells: error ∝ cells^-3
    # The wrong sign solves a different PDE: its error stalls at O(1) (≈ 0.24 here) on every mesh.
    assert min(paper) > 0.1 and paper[-1] > 0.8 * paper[0], paper
    assert paper[-1] > 1e3 * ours[-1]


# --- structure of the assembled system ------------------------------------------------------

def test_system_identities():
    problem = problem_2d()
    system = assemble_fem(problem, (6, 5), order=2)
    assert isinstance(system, FEMSystem) and system.cells == (6, 5) and system.order == 2
    assert system.dofs == 13 * 11 == system.K.shape[0] == system.F.shape[0]
    ones = np.ones(system.dofs)
    # ∇1 = 0, so B(1, v) = γ∫v: K·1 = γ M·1, and 1ᵀM1 = |S| (exact: the quadrature integrates
    # products of Q2 functions exactly on rectangles).
    np.testing.assert_allclose(system.K @ ones, problem.discount_rate * (system.M @ ones), atol=1e-13)
    assert ones @ system.M @ ones == pytest.approx(problem.domain.volume, rel=1e-13)
    assert system.K.nnz == system.M.nnz  # same sparsity: every coupling comes from a shared element


@pytest.mark.parametrize("order", [1, 2])
def test_blocked_probe_assembly_equals_scikit_fem_assembly(order, monkeypatch):
    import pde_solvers.fem as fem

    problem = problem_2d()
    monkeypatch.setattr(fem, "ASSEMBLY_POINTS", 40)  # many blocks of a few elements, on 2 threads
    system = assemble_fem(problem, (7, 5), order=order)
    K = fem.hjb_form.assemble(system.basis, **system.fields)  # scikit-fem's own pairwise assembly
    np.testing.assert_allclose(system.K.toarray(), K.toarray(), rtol=0, atol=1e-14 * abs(K).max())
    np.testing.assert_allclose(system.M.toarray(), fem.mass_form.assemble(system.basis).toarray(), atol=1e-15)
    np.testing.assert_allclose(system.F, fem.load_form.assemble(system.basis, **system.fields), atol=1e-15)


def test_solution_interpolates_nodal_values_and_rejects_outside_points():
    problem = problem_2d()
    sol = solve_fem(problem, 8, order=1)
    assert isinstance(sol, ValueSolution) and sol.method == "fem" and sol.dofs == 81
    assert {"mesh", "assemble", "solve", "total"} <= set(sol.seconds)
    np.testing.assert_allclose(sol(sol.mesh.p.T), sol.values, atol=1e-12)  # Q1 DOFs are nodal values
    corner = problem.domain.upper[None]
    assert np.isfinite(sol(corner)).all()  # the walls belong to the box
    with pytest.raises(ValueError, match="outside"):
        sol(problem.domain.upper[None] + 0.01)
    with pytest.raises(ValueError, match="shape"):
        sol(np.zeros((3, 3)))


def test_amg_agrees_with_direct():
    problem = problems.get("doublewell2d")
    direct = solve_fem(problem, 48, solver="direct")
    amg = solve_fem(problem, 48, solver="amg")
    assert amg.info["solver"] == "amg" and amg.info["residual"] < 1e-8
    # Both solve the same system; the AMG stops at a 1e-10 relative residual.
    np.testing.assert_allclose(amg.values, direct.values, rtol=0, atol=1e-7 * np.abs(direct.values).max())


# --- linear-quadratic: the whole-space closed form in the inner half of an 8-std box -----------

@pytest.mark.parametrize("name, cells", [("ou1d", 64), ("lq2d", 32)])
def test_fem_matches_lq_closed_form_in_inner_half(name, cells):
    spec = problems.spec(name)
    problem = spec.make()  # a box of ±4 stationary std per axis
    inner = problem.domain.shrink(0.5)
    pts = inner.grid(401 if problem.dim == 1 else 41)
    exact_v = spec.lq.value(pts)
    scale = np.abs(exact_v).max()
    err = np.abs(solve_fem(problem, cells, order=2)(pts) - exact_v).max() / scale
    # The reflecting walls change V by ≈ exp(−(L² − s²)/(2σ²)) relative, L = 4σ the wall and s = 2σ
    # the edge of the inner half: e^{−6} ≈ 2.5e-3 (measured 1.8e-5 for ou1d, 4.0e-3 for lq2d at the
    # inner corner, whose Mahalanobis distance is larger than 2 because of the correlations).
    # P2 discretisation error on these meshes is < 1e-5, so the wall effect is what is measured.
    assert err < 1e-2
    # Moving the walls out to ±5 std must shrink the difference by the predicted factor (bound
    # e^{−(25−4)/2} ≈ 2.8e-5; measured 6e-5 for lq2d): it is the wall, not the solver.
    far = solve_fem(spec.make(n_std=5.0), int(cells * 1.25), order=2)
    assert np.abs(far(pts) - exact_v).max() / scale < 5e-4


# --- FEM against FD on a nonlinear problem -----------------------------------------------------

@pytest.mark.parametrize("name, cells, points", [("doublewell1d", (32, 64, 128, 256), 401),
                                                 ("doublewell2d", (16, 32, 64), 61)])
def test_fem_and_fd_agree_to_second_order_on_double_well(name, cells, points):
    problem = problems.get(name)
    pts = problem.domain.grid(points)
    reference = solve_fem(problem, cells[-1], order=2)(pts)  # P2: error ≈ 1/100 of the P1/FD error
    p1 = [solve_fem(problem, c, order=1)(pts) for c in cells]
    fd = [solve_fd(problem, c)(pts) for c in cells]
    rms = lambda e: float(np.sqrt(np.mean(e ** 2)))  # noqa: E731
    diff = [rms(a - b) for a, b in zip(p1, fd)]
    # Both are second order, with different error constants: their difference is O(h²) too.
    assert 1.7 < -fitted_order(cells, diff) < 2.6, diff
    assert 1.7 < -fitted_order(cells[:-1], [rms(a - reference) for a in p1[:-1]]) < 2.6
    assert 1.7 < -fitted_order(cells[:-1], [rms(b - reference) for b in fd[:-1]]) < 2.6
    # At the finest mesh they agree to < 0.2% of the range of V (measured 0.004% in 1-D, 0.07% in 2-D).
    assert diff[-1] < 2e-3 * np.ptp(reference)


# --- bad input -----------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    ({"cells": 0}, "cells"),
    ({"cells": -3}, "cells"),
    ({"cells": 2.5}, "cells"),
    ({"cells": (4, 4)}, "cells"),
    ({"cells": 4, "order": 3}, "order"),
    ({"cells": 4, "order": 0}, "order"),
    ({"cells": 4, "solver": "lu"}, "solver"),
])
def test_bad_input_raises_value_error_naming_the_parameter(kwargs, match):
    with pytest.raises(ValueError, match=match):
        solve_fem(problem_1d(), **kwargs)


def test_unbounded_domain_is_rejected():
    problem = FixedPolicyProblem(RealSpace(1), lambda s: -s, lambda s: jnp.eye(1), lambda s: -s @ s, 1.0)
    with pytest.raises(ValueError, match="domain"):
        solve_fem(problem, 8)
    with pytest.raises(ValueError, match="domain"):
        assemble_fem(problem, 8)
    with pytest.raises(ValueError, match="order"):
        assemble_fem(problem_1d(), 8, order=5)
