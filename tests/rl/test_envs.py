"""rl.envs: process noise enters the dynamics, observation noise does not, coef 0 is the plain env,
and the episode flags (terminated / truncated / auto-reset / final_obs) are right.

Hopper on the positional backend (fast to compile); every jitted function is built once per module.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax import envs as brax_envs

from rl import envs
from rl.envs import make_env

BACKEND = "positional"
EPISODE = 25  # short, so that truncations happen within the test rollouts
NOISE = 0.05


@pytest.fixture(scope="module")
def plain():
    return brax_envs.get_environment("hopper", backend=BACKEND)


@pytest.fixture(scope="module")
def rollout_fns(plain):
    """Jitted, vmapped rollouts of the noise-free wrapper and of the plain Brax env.

    Both take per-env reset keys (envs, 2) and actions (steps, envs, 3).
    """
    wrapped = make_env("hopper", noise=0.0, backend=BACKEND, episode_length=EPISODE)

    def roll(env, keys, actions):
        def step(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s

        state0 = jax.vmap(env.reset)(keys)
        return state0, jax.lax.scan(step, state0, actions)[1]

    return wrapped, jax.jit(lambda k, a: roll(wrapped, k, a)), jax.jit(lambda k, a: roll(plain, k, a))


def _actions(key, steps, envs, size=3):
    return jax.random.uniform(key, (steps, envs, size), minval=-1.0, maxval=1.0)


def test_zero_noise_is_exactly_the_plain_env(rollout_fns):
    wrapped, roll_w, roll_p = rollout_fns
    envs, steps = 8, 60
    keys = jax.random.split(jax.random.PRNGKey(0), envs)
    acts = _actions(jax.random.PRNGKey(1), steps, envs)
    _, traj_w = roll_w(keys, acts)
    # NoisyEnv.reset(rng) resets the inner env with the second key of split(rng, 3)
    _, traj_p = roll_p(jax.vmap(lambda k: jax.random.split(k, 3)[1])(keys), acts)
    done_w = np.asarray(traj_w.done)
    first_end = np.argmax(np.concatenate([done_w, np.ones((1, envs))]) > 0, axis=0)  # first episode end per env
    assert first_end.min() >= 5
    for e in range(envs):
        t = first_end[e]  # identical up to and including the first ending step (final_obs)
        np.testing.assert_array_equal(traj_w.info["final_obs"][: t + 1, e], traj_p.obs[: t + 1, e])
        np.testing.assert_array_equal(traj_w.reward[: t + 1, e], traj_p.reward[: t + 1, e])
        np.testing.assert_array_equal(traj_w.pipeline_state.q[:t, e], traj_p.pipeline_state.q[:t, e])
        np.testing.assert_array_equal(traj_w.pipeline_state.qd[:t, e], traj_p.pipeline_state.qd[:t, e])


def test_episode_flags_autoreset_and_truncation(rollout_fns):
    wrapped, roll_w, _ = rollout_fns
    envs, steps = 8, 60
    state0, traj = roll_w(jax.random.split(jax.random.PRNGKey(0), envs), _actions(jax.random.PRNGKey(1), steps, envs))
    info = traj.info
    term, trunc, done = (np.asarray(x) for x in (info["terminated"], info["truncated"], traj.done))
    np.testing.assert_array_equal(done, np.maximum(term, trunc))
    np.testing.assert_array_equal(np.asarray(info["autoreset"]), done)
    assert not np.any(term * trunc)
    assert term.sum() > 0 and trunc.sum() > 0  # both kinds of episode end occur in this rollout
    obs, final = np.asarray(traj.obs), np.asarray(info["final_obs"])
    first = np.asarray(state0.obs)
    for t in range(steps):
        for e in range(envs):
            if done[t, e]:  # reset: the returned obs is the episode's first, final_obs the true s′
                np.testing.assert_array_equal(obs[t, e], first[e])
                assert not np.array_equal(final[t, e], first[e])
            else:
                np.testing.assert_array_equal(obs[t, e], final[t, e])
    # truncation exactly when an episode reaches EPISODE steps without terminating
    steps_in_episode = np.zeros(envs)
    for t in range(steps):
        steps_in_episode += 1
        np.testing.assert_array_equal(trunc[t], (steps_in_episode >= EPISODE) & (term[t] == 0))
        steps_in_episode[done[t] > 0] = 0
    # the return of a finished episode is the sum of its rewards
    rew = np.asarray(traj.reward)
    e = int(np.argmax(done.any(axis=0)))
    t_end = int(np.argmax(done[:, e]))
    np.testing.assert_allclose(info["episode_return"][t_end, e], rew[: t_end + 1, e].sum(), rtol=1e-5)


@pytest.fixture(scope="module")
def noisy_steps(plain):
    state_env = make_env("hopper", noise=NOISE, noise_target="state", backend=BACKEND)
    obs_env = make_env("hopper", noise=NOISE, noise_target="obs", backend=BACKEND)
    return (state_env, jax.jit(state_env.reset), jax.jit(state_env.step),
            obs_env, jax.jit(obs_env.reset), jax.jit(obs_env.step), jax.jit(plain.step))


def test_state_noise_enters_the_dynamics(noisy_steps, plain):
    env, reset, step, *_, plain_step = noisy_steps
    state = reset(jax.random.PRNGKey(0))
    action = jnp.array([0.3, -0.2, 0.5])
    state = step(state, action)  # move off the symmetric initial pose
    nxt = step(state, action)
    clean = plain_step(state.replace(done=jnp.zeros(())), action)
    assert not np.allclose(nxt.pipeline_state.q, clean.pipeline_state.q)
    # the step is the plain env's step from the perturbed state: x + coef|x|ξ, recomputed
    key_state = jax.random.split(state.info["rng"], 3)[1]
    perturbed = env.perturb(state.pipeline_state, key_state)
    expected = plain_step(state.replace(pipeline_state=perturbed, done=jnp.zeros(())), action)
    np.testing.assert_allclose(nxt.pipeline_state.q, expected.pipeline_state.q, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(nxt.info["final_obs"], expected.obs, rtol=1e-5, atol=1e-6)
    # the observation is the environment's own function of the (noisy) physical state
    np.testing.assert_allclose(nxt.obs, plain._get_obs(nxt.pipeline_state), rtol=1e-6)
    # derived quantities were recomputed: world positions of the perturbed state are its FK
    fresh = plain.pipeline_init(perturbed.q, perturbed.qd)
    np.testing.assert_allclose(perturbed.x.pos, fresh.x.pos, rtol=1e-6)


def test_state_noise_has_the_stated_law(noisy_steps):
    """(x′ − x)/(coef·|x|) over many draws is standard normal, component by component."""
    env, reset, step, *_ = noisy_steps
    state = step(reset(jax.random.PRNGKey(0)), jnp.array([0.3, -0.2, 0.5]))
    ps = state.pipeline_state
    keys = jax.random.split(jax.random.PRNGKey(7), 4000)
    out = jax.jit(jax.vmap(lambda k: env.perturb(ps, k)))(keys)
    for new, old in ((out.q, ps.q), (out.qd, ps.qd)):
        xi = np.asarray((new - old) / (NOISE * jnp.abs(old)))
        ok = np.abs(np.asarray(old)) > 1e-6
        xi = xi[:, ok]
        # 4000 draws: the sample mean has sd 1/sqrt(4000) = 0.016, the sample sd ~0.011
        assert np.all(np.abs(xi.mean(axis=0)) < 0.07)
        assert np.all(np.abs(xi.std(axis=0) - 1.0) < 0.06)


def test_obs_noise_leaves_the_simulator_alone(noisy_steps):
    *_, obs_env, reset, step, plain_step = noisy_steps
    state = reset(jax.random.PRNGKey(0))
    action = jnp.array([0.3, -0.2, 0.5])
    nxt = step(state, action)
    clean = plain_step(state.replace(done=jnp.zeros(())), action)
    np.testing.assert_array_equal(nxt.pipeline_state.q, clean.pipeline_state.q)
    np.testing.assert_array_equal(nxt.pipeline_state.qd, clean.pipeline_state.qd)
    assert not np.allclose(nxt.obs, clean.obs)
    rel = np.abs(np.asarray(nxt.obs - clean.obs)) / (NOISE * np.abs(np.asarray(clean.obs)) + 1e-12)
    assert rel.max() < 6.0  # a N(0,1) draw beyond 6 sd has probability ~1e-9


def test_obs_noise_of_the_two_observations_of_a_reset_step_is_independent(plain):
    """At an auto-reset step the agent gets a noisy first observation and a noisy final_obs; their
    standardised noises ξ = (noisy − clean)/(coef·|clean|) must be independent draws, not one."""
    env = make_env("hopper", noise=NOISE, noise_target="obs", backend=BACKEND, episode_length=1)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    action = jnp.array([0.3, -0.2, 0.5])
    nxt = jax.jit(env.step)(state, action)
    assert float(nxt.done) == 1.0  # episode_length 1: every step ends the episode
    clean_final = np.asarray(jax.jit(plain.step)(state.replace(done=jnp.zeros(())), action).obs)
    clean_first = np.asarray(state.info["first_obs"])
    ok = (np.abs(clean_final) > 1e-6) & (np.abs(clean_first) > 1e-6)
    assert ok.sum() >= 5
    xi_final = (np.asarray(nxt.info["final_obs"]) - clean_final)[ok] / (NOISE * np.abs(clean_final[ok]))
    xi_first = (np.asarray(nxt.obs) - clean_first)[ok] / (NOISE * np.abs(clean_first[ok]))
    assert np.abs(xi_final).max() < 6.0 and np.abs(xi_first).max() < 6.0  # both are N(0, 1) draws
    assert not np.allclose(xi_final, xi_first, rtol=1e-3, atol=1e-3)


def test_registry_lists_and_checks_names():
    assert envs.names() == ("hopper", "halfcheetah", "ant", "humanoid")
    assert envs.spec("ant").family == "brax"
    with pytest.raises(ValueError, match="unknown env 'walker'; valid: hopper, halfcheetah, ant, humanoid"):
        envs.spec("walker")


@pytest.mark.parametrize("kw, match", [
    (dict(name="walker"), "unknown env"),
    (dict(name="hopper", backend="bullet"), "unknown backend"),
    (dict(name="hopper", noise_target="action"), "unknown noise_target"),
    (dict(name="hopper", noise=-0.1), "noise must be"),
    (dict(name="hopper", noise=float("nan")), "noise must be"),
    (dict(name="hopper", episode_length=0), "episode_length"),
])
def test_bad_arguments(kw, match):
    with pytest.raises(ValueError, match=match):
        make_env(**kw)


def test_dt_and_sizes():
    env = make_env("hopper", backend=BACKEND)
    assert env.dt == pytest.approx(0.008)
    assert env.observation_size == 11 and env.action_size == 3
