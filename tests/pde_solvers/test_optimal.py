"""Model-based optimal control: the discounted LQR optimum in closed form, and policy iteration on the HJB."""

import json

import jax
import numpy as np
import pytest

from hjb_toolkit import RealSpace, problems
from pde_solvers.optimal import feedback_evaluator, policy_iteration
from studies.cli.main import main



@pytest.fixture(autouse=True)
def _float64():
    """Ground truth in float64 for this module's tests only (a global switch would turn the rest of
    the session's float32 RL programs into float64 ones)."""
    with jax.enable_x64(True):
        yield


@pytest.mark.parametrize("name", ["ou1d", "lq2d", "lq3d"])
def test_lqr_optimum_closed_form_agrees_with_casadi_and_beats_the_policy(name):
    lq = problems.spec(name).lq
    opt = lq.optimal()
    # independent: casadi's Riccati ODE for the gain, casadi's Lyapunov ODE for its value
    cas = lq.with_gain(lq.casadi_optimal_gain())
    cas = type(lq)(cas.A, cas.B, cas.K, cas.sigma, np.zeros_like(cas.action_cov), cas.Q, cas.R, cas.discount_rate)
    P_cas, c_cas = cas.casadi_value_params()
    np.testing.assert_allclose(opt.P, P_cas, rtol=1e-8, atol=1e-10)
    assert abs(opt.c - c_cas) <= 1e-8 * max(1.0, abs(c_cas))
    # V* ≥ V^π of the problem's (noisy, suboptimal) policy, and of perturbed gains
    assert np.min(np.linalg.eigvalsh(opt.P - lq.P)) >= -1e-12 and opt.c >= lq.c
    rng = np.random.default_rng(0)
    for _ in range(5):
        K = opt.K + 0.2 * rng.normal(size=opt.K.shape)
        try:
            other = type(lq)(lq.A, lq.B, K, lq.sigma, np.zeros_like(lq.action_cov), lq.Q, lq.R, lq.discount_rate)
        except ValueError:  # not stabilising: infinite cost, nothing to compare
            continue
        assert np.min(np.linalg.eigvalsh(opt.P - other.P)) >= -1e-10


def test_policy_iteration_reproduces_the_lqr_optimum_on_lq2d():
    lq = problems.spec("lq2d").lq
    box = lq.box(6.0)  # walls 6 std out: their effect in the inner third is far below the mesh error
    result = policy_iteration(lq.controlled_sde(), lq.policy(), box, lq.discount_rate, 48, tol=1e-5)
    assert result.converged and result.iterations <= 8
    inner = lq.box(2.0)
    pts = inner.lower + (inner.upper - inner.lower) * np.random.default_rng(0).uniform(size=(400, 2))
    exact = lq.optimal().value(pts)
    err = np.max(np.abs(result.value(pts) - exact)) / np.max(np.abs(exact))
    # measured 1.6e-3 at h = 0.25 std (the same on a 16-std box with 64 cells: the mesh error)
    assert err < 5e-3, err
    a = np.asarray(jax.vmap(result.feedback())(pts))[:, 0]
    a_star = -(pts @ lq.optimal().K.T)[:, 0]
    assert np.max(np.abs(a - a_star)) < 0.05 * np.max(np.abs(a_star))


def test_policy_iteration_improves_the_pendulum_monotonically():
    spec = problems.spec("pendulum")
    result = policy_iteration(spec.sde, spec.policy, spec.domain, spec.discount_rate, 32, tol=1e-5)
    assert result.converged and result.iterations <= 10
    means = np.array([h["mean_value"] for h in result.history])
    scale = float(np.max(np.abs(means)))
    assert np.all(np.diff(means) >= -1e-6 * scale), means
    assert means[-1] - means[0] > 0.05 * scale  # the improvement is real, not round-off
    gains = [h["min_gain"] for h in result.history[1:]]
    assert min(gains) >= -1e-3 * scale, gains  # pointwise monotone up to the discretisation error
    # the optimal torque uses the saturation's range but stays bounded
    assert 0.5 < np.max(np.abs(result.actions)) < 10


def test_policy_iteration_with_bounded_actions_from_a_table_and_its_feedback_evaluated_again():
    """doublewell1d with |a| ≤ 1 (an active bound: the unbounded optimum pushes harder): started from
    a table (``initial_actions``) it reaches the same optimum as from the registry's policy; the
    bound holds; and `feedback_evaluator` of the returned table reproduces V* at the nodes (the
    same problem solved again: round-off), and a worse table scores lower."""
    spec = problems.spec("doublewell1d")
    kw = dict(action_bounds=(-1.0, 1.0), tol=1e-6)
    a = policy_iteration(spec.sde, spec.policy, spec.domain, spec.discount_rate, 40, **kw)
    b = policy_iteration(spec.sde, spec.policy, spec.domain, spec.discount_rate, 40,
                         initial_actions=np.zeros((41, 1)), **kw)
    nodes = a.axes[0][:, None]
    assert np.max(np.abs(a.value(nodes) - b.value(nodes))) < 1e-6 * np.max(np.abs(a.value(nodes)))
    assert np.all(np.abs(a.actions) <= 1.0) and np.max(np.abs(a.actions)) == pytest.approx(1.0)
    evaluate = feedback_evaluator(spec.sde, spec.domain, spec.discount_rate, a.axes)
    again = evaluate(a.actions, 40)
    assert np.max(np.abs(again(nodes) - a.value(nodes))) < 1e-3 * np.max(np.abs(a.value(nodes)))
    assert np.mean(evaluate(0.5 * a.actions, 40)(nodes)) < np.mean(a.value(nodes))
    with pytest.raises(ValueError, match="initial_actions must have shape"):
        policy_iteration(spec.sde, spec.policy, spec.domain, spec.discount_rate, 40, initial_actions=np.zeros(3))


def test_gaussian_policy_wraps_the_feedback():
    spec = problems.spec("doublewell1d")
    result = policy_iteration(spec.sde, spec.policy, spec.domain, spec.discount_rate, 64, tol=1e-6)
    pol = result.gaussian_policy(0.3)
    s = jax.numpy.asarray([0.2])
    np.testing.assert_allclose(np.asarray(pol.mean(s)), np.asarray(result.feedback()(s)))
    np.testing.assert_allclose(np.asarray(pol.std(s)), [0.3])
    with pytest.raises(ValueError, match="std"):
        result.gaussian_policy(-1.0)


def test_policy_iteration_rejects_bad_input():
    spec = problems.spec("doublewell1d")
    args = (spec.sde, spec.policy)
    with pytest.raises(TypeError, match="domain"):
        policy_iteration(*args, RealSpace(1), 1.0, 16)
    with pytest.raises(ValueError, match="discount_rate"):
        policy_iteration(*args, spec.domain, 0.0, 16)
    with pytest.raises(ValueError, match="tol"):
        policy_iteration(*args, spec.domain, 1.0, 16, tol=0.0)
    with pytest.raises(ValueError, match="action_bounds"):
        policy_iteration(*args, spec.domain, 1.0, 16, action_bounds=(1.0, -1.0))
    with pytest.raises(ValueError, match="max_iterations"):
        policy_iteration(*args, spec.domain, 1.0, 16, max_iterations=0)


def test_solve_optimal_command(tmp_path, capsys):
    out = tmp_path / "opt"
    assert main(["solve", "doublewell1d", "--method", "optimal", "--cells", "64", "--out", str(out)]) == 0
    record = json.loads((out / "solution.json").read_text())
    assert record["method"] == "optimal" and record["policy_iteration"]["converged"]
    assert len(record["policy"]["actions"]) == len(record["value"]["values"])
    assert (out / "policy.png").exists() and (out / "value.png").exists()
    assert main(["solve", "doublewell2d", "--method", "optimal", "--out", str(tmp_path / "x")]) == 2
    assert "policy-averaged form only" in capsys.readouterr().err
