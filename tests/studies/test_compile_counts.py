"""No re-tracing on the model side (issue 32, item 3): compile counts, as tests/studies/test_tune.py
counts the PPO chunk's.

A compile is counted as one lowering of a jitted program to an XLA module (JAX's monitoring event
``/jax/core/compile/jaxpr_to_mlir_module_duration``): it happens for every program that is compiled,
whether XLA then builds it or finds it in the persistent compilation cache, and never for a call
that reuses a program compiled in this process. Tracing alone (``jax.eval_shape`` in
FixedPolicyProblem's shape checks) is not a compile.

- model-based fits (studies.sample_efficiency.model_based): the first fit compiles its coefficient
  programs (validation points and FEM quadrature points); a second fit of the same shapes (other
  transitions, so other coefficients; or another mesh) compiles nothing, a model of another
  structure compiles its own programs once. Before issue 32 it compiled two programs
  per fit: FixedPolicyProblem jitted closures with the fitted coefficients baked in.
- rl.least_squares.LeastSquaresFit.value_grad: one compile for two fits of one feature map at one
  points shape, and one more for a new points shape.
"""

from __future__ import annotations

import contextlib

import jax
import numpy as np
import pytest
from jax import monitoring

from hjb_toolkit import problems
from hjb_toolkit.simulate import Transitions

pytestmark = pytest.mark.usefixtures("float64")  # float64 for this module only (conftest.py: not module-level x64)

LOWERING = "/jax/core/compile/jaxpr_to_mlir_module_duration"


@contextlib.contextmanager
def compiles():
    """Counts the programs lowered (compiled) inside the block: ``with compiles() as n: ...; n[0]``."""
    count = [0]

    def listener(event: str, _seconds: float, **_kwargs) -> None:
        if event == LOWERING:
            count[0] += 1

    monitoring.register_event_duration_secs_listener(listener)
    try:
        yield count
    finally:
        monitoring.unregister_event_duration_listener(listener)


def test_the_counter_sees_a_compile_and_no_compile_for_a_cached_call():
    # the counter itself: a fresh jit compiles once, its second call with the same shapes not at all
    f = jax.jit(lambda x: x * 2.0 + 1.0)
    with compiles() as first:
        f(np.ones(3))
    with compiles() as second:
        f(np.zeros(3))
    assert (first[0], second[0]) == (1, 0)


def _paths(problem, start: int, stop: int, data) -> Transitions:
    return Transitions(obs=data.obs[start:stop], action=data.action[start:stop], reward=data.reward[start:stop],
                       next_obs=data.next_obs[start:stop], reflected=data.reflected[start:stop], dt=data.dt)


@pytest.mark.parametrize("model_class,degree", [("polynomial", 2), ("linear-gaussian", 1)])
def test_two_model_based_fits_of_the_same_shapes_compile_once(model_class, degree):
    from studies.sample_efficiency.model_based import model_based_value, simulate_transitions

    problem = problems.get("ou1d")
    data = simulate_transitions(problem, 0.01, 200, 50, seed=0)
    fit = lambda start: model_based_value(problem, _paths(problem, start, start + 100, data),  # noqa: E731
                                          model_class=model_class, degree=degree, cells=60)
    with compiles() as first:
        solution_a, model_a = fit(0)
    with compiles() as second:
        solution_b, model_b = fit(100)
    # the second fit is of other transitions: other coefficients, same program
    assert not np.array_equal(model_a.drift_coef, model_b.drift_coef)
    assert first[0] >= 1 and second[0] == 0, (first[0], second[0])
    # and the shared program evaluates the second fit's coefficients, not the first's: the FEM
    # values equal those of the fitted problem built the ordinary way (float64; the same
    # arithmetic, the coefficients passed as arguments instead of constants: round-off only)
    from pde_solvers import solve_fem

    direct = solve_fem(model_b.fixed_policy_problem(problem.reward_rate, problem.discount_rate, problem.domain),
                       60, order=2)
    np.testing.assert_allclose(solution_b.values, direct.values, rtol=1e-9, atol=1e-12)
    assert not np.allclose(solution_a.values, solution_b.values)


def test_another_model_structure_compiles_its_own_program_once():
    # the FEM evaluates coefficients in blocks of one size whatever the mesh (pde_solvers.solution.
    # evaluate_coefficients), so the mesh does not add a program; a model of another structure
    # (cubic instead of quadratic polynomials: other monomials) does, once
    from studies.sample_efficiency.model_based import model_based_value, simulate_transitions

    problem = problems.get("ou1d")
    data = simulate_transitions(problem, 0.01, 100, 50, seed=1)
    model_based_value(problem, data, model_class="polynomial", degree=2, cells=60)
    with compiles() as other_mesh:
        model_based_value(problem, data, model_class="polynomial", degree=2, cells=70)
    with compiles() as cubic:
        model_based_value(problem, data, model_class="polynomial", degree=3, cells=70)
    with compiles() as cubic_again:
        model_based_value(problem, data, model_class="polynomial", degree=3, cells=60)
    assert other_mesh[0] == 0 and cubic[0] >= 1 and cubic_again[0] == 0, (other_mesh[0], cubic[0], cubic_again[0])


def test_least_squares_value_grad_compiles_once_per_feature_map_and_shape():
    import jax.numpy as jnp

    from hjb_toolkit.simulate import make_kernel
    from rl import expected as E
    from rl import least_squares as LS

    problem = problems.get("ou1d")
    features = E.polynomial_features(problem.domain, 3)  # degree 3: no other test's program
    tr = make_kernel(problem, 3)(jax.random.PRNGKey(1), jnp.zeros((4, 1)), 0.1)
    a = LS.solve("phibe1", tr, features, discount_rate=1.0, dt=0.1, ridge=1e-3)
    b = LS.solve("lstd", tr, features, discount_rate=1.0, dt=0.1, ridge=1e-3)
    pts = np.linspace(-1.0, 1.0, 9)[:, None]
    traces = LS.value_grad_trace_count()
    with compiles() as two_fits:
        ga, gb = a.value_grad(pts), b.value_grad(pts + 0.1)
    with compiles() as new_shape:
        a.value_grad(np.zeros((11, 1)))
    assert (two_fits[0], new_shape[0]) == (1, 1)
    assert LS.value_grad_trace_count() - traces == 2  # one trace per compile, none per fit
    assert not np.allclose(ga, gb)  # two fits' θ went through the one program


def test_control_learner_policy_iteration_compiles_once_per_structure():
    """studies.control.learned: the fitted SDE is a ParametricSDE, so policy iteration on a second fit
    of the same structure (other data, other coefficients) compiles nothing; before issue 32 each fit
    compiled 18 programs (its coefficients baked into the closures). The result equals policy
    iteration on the plain closure SDE of the same fit. The coefficients of a feedback agree to 1e-12
    (float64, the same maths: XLA fuses the traced and the constant forms differently, round-off δ).
    The policy iteration's actions and values agree to 1e-5 relative: a maximiser of H computed with
    round-off δ is fixed only to √(δ/|∂²H/∂a²|) (≈ 1e-8·scale), and the next evaluation, of a feedback
    that is not optimal for its own value, moves with it to first order (measured: 1.6e-7 and
    2.8e-7 relative at most)."""
    import dataclasses as dc

    from rl import envs as rl_envs
    from rl import sde_env
    from studies.control import learned
    from studies.control.config import LearnerConfig

    env = rl_envs.make_env("sde:pendulum")
    config = LearnerConfig(cells=6, max_iterations=2, tol=1e-12)
    stream = learned.collect(env, learned.behaviour_policy(env, config.behaviour_std), 3000, jax.random.PRNGKey(0))
    fits = [learned.fit(env, learned.budget_prefix(stream, n), config.degree) for n in (1000, 3000)]
    reward = learned.fit_reward(learned.budget_prefix(stream, 1000), 2)
    with compiles() as first:
        learned.learned_feedback(env, fits[0], config)
    with compiles() as second:
        result = learned.learned_feedback(env, fits[1], config)
    with compiles() as fitted_first:
        learned.learned_feedback(env, fits[0], config, reward)
    with compiles() as fitted_second:
        learned.learned_feedback(env, fits[1], config, dc.replace(reward, coef=reward.coef * 1.01))
    assert first[0] >= 2 and second[0] == 0, (first[0], second[0])
    assert fitted_first[0] >= 2 and fitted_second[0] == 0, (fitted_first[0], fitted_second[0])

    # the same policy iteration on the closure form of the second fit (no ParametricSDE)
    plain = sde_env.action_sde(fits[1].controlled_sde(env.sde.reward_rate), env.action_scale)
    reference = learned.learned_feedback(env, fits[1], config, fitted=plain)
    axes = [np.linspace(lo, hi, config.cells + 1) for lo, hi in zip(env.domain.lower, env.domain.upper)]
    nodes = np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], axis=-1)
    np.testing.assert_allclose(result.actions, reference.actions, rtol=0, atol=1e-5)
    v, v_ref = result.value(nodes), reference.value(nodes)
    np.testing.assert_allclose(v, v_ref, rtol=1e-5, atol=1e-5 * np.max(np.abs(v_ref)))
    # the coefficient programs themselves, on the same table and points: round-off
    from pde_solvers.optimal import _make_feedback_coefficients

    moved = np.moveaxis(np.asarray(result.actions), -1, 0)
    for a, b in zip(_make_feedback_coefficients(learned.learner_sde(env, fits[1]), axes)(moved, nodes),
                    _make_feedback_coefficients(plain, axes)(moved, nodes)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12 * float(np.max(np.abs(b))))
