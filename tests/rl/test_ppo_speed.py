"""Issue 14: fused β-mixture critics equal the registry's, runtime hyperparameters share one
compiled chunk, and a chunk fed its hyperparameters at run time gives the baked-in numbers.

Everything here is cheap: tiny networks, the positional backend, two or three updates.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rl import losses as rl_losses
from rl import networks as nets
from rl import ppo
from rl.ppo import PPOConfig
from rl.train_loop import compile_count, get_trainer, run_training

TINY = dict(env="hopper", backend="positional", num_envs=8, num_steps=8, minibatch_size=32, num_epochs=2,
            hidden_sizes=(16, 16), episode_length=10, total_timesteps=8 * 8 * 4, updates_per_chunk=2)


def _batch(key, b=64, n=11, with_target=True):
    ks = jax.random.split(key, 4)
    obs = jax.random.normal(ks[0], (b, n))
    done = (jax.random.uniform(ks[1], (b,)) < 0.2).astype(jnp.float32)
    batch = {"obs": obs, "next_obs": obs + 0.05 * jax.random.normal(ks[2], (b, n)),
             "reward": jax.random.normal(ks[3], (b,)), "terminal": done * 0.5 > 0.3, "successor": 1.0 - done}
    batch["terminal"] = batch["terminal"].astype(jnp.float32)
    if with_target:
        batch["target"] = jax.random.normal(ks[1], (b,))
    return batch


def _value_fn():
    critic = nets.Critic((32, 32), "tanh")
    params = critic.init(jax.random.PRNGKey(0), jnp.zeros(11))
    norm = nets.normalizer_update(nets.normalizer_init(11), 3.0 + 2.0 * jax.random.normal(jax.random.PRNGKey(1), (50, 11)))
    return (lambda p, s: critic.apply(p, nets.normalize(norm, s))), params


@pytest.mark.parametrize("with_target", [True, False])
@pytest.mark.parametrize("name, opts", [
    ("beta-dtd", {}), ("beta-dtd", {"target_state": "current"}), ("beta-dtd", {"second_order": False}),
    ("beta-naive-dtd", {}), ("td", {})])
def test_fused_critic_equals_the_registry_loss_in_value_and_gradient(name, opts, with_target):
    value_fn, params = _value_fn()
    batch = _batch(jax.random.PRNGKey(2), with_target=with_target)
    beta = None if name == "td" else 0.37
    discount = 0.99
    ref = rl_losses.get(name, beta)
    fused = rl_losses.LOSSES[name].fused  # the registry entry's fused implementation, what rl.ppo uses
    mixing = {} if beta is None else {"beta": jnp.float32(beta)}
    ref_l, ref_g = jax.value_and_grad(lambda p: ref(value_fn, p, batch, discount=discount, **opts)[0])(params)
    # β and the discount traced, as inside the chunk
    f = jax.jit(lambda p, d, m: jax.value_and_grad(lambda q: fused(value_fn, q, batch, discount=d, **m, **opts)[0])(p))
    l, g = f(params, jnp.float32(discount), mixing)
    np.testing.assert_allclose(l, ref_l, rtol=2e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-7), g, ref_g)


def test_the_fused_critics_are_the_registry_entries_with_a_fused_field():
    assert rl_losses.fused_names() == ("td", "beta-dtd", "beta-naive-dtd")
    assert set(rl_losses.fused_names()) <= set(rl_losses.critic_names())
    cfg = PPOConfig(critic="beta-dtd", beta=0.5, **TINY)
    assert "beta" in ppo.runtime_fields(cfg) and "beta" not in ppo.runtime_fields(cfg.replace(critic="beta-iv-dtd"))


def test_fused_dtd_with_rollout_values_equals_the_live_target_at_the_same_parameters():
    value_fn, params = _value_fn()
    batch = _batch(jax.random.PRNGKey(4))
    next_v = jax.vmap(value_fn, in_axes=(None, 0))(params, batch["next_obs"])
    live = rl_losses.fused_beta_dtd(value_fn, params, batch, discount=0.99, beta=0.6)[0]
    frozen = rl_losses.fused_beta_dtd(value_fn, params, dict(batch, bootstrap_value=next_v), discount=0.99, beta=0.6)[0]
    np.testing.assert_allclose(frozen, live, rtol=1e-6)


def test_compile_key_drops_the_runtime_hyperparameters_only():
    a = PPOConfig(critic="beta-dtd", beta=0.2, **TINY)
    b = a.replace(beta=0.9, learning_rate=3e-4, clip_range=0.1, ent_coef=0.0, vf_coef=0.7, gae_lambda=0.95,
                  discount=0.97, max_grad_norm=1.0, normalize_advantage=True, seed=5, total_timesteps=8 * 8 * 40)
    assert ppo.compile_key(a) == ppo.compile_key(b)
    for shape_change in (dict(num_epochs=3), dict(minibatch_size=64), dict(hidden_sizes=(8, 8)),
                         dict(anneal_lr=False), dict(dtd_target_values="rollout"), dict(total_timesteps=64)):
        assert ppo.compile_key(a.replace(**shape_change)) != ppo.compile_key(a), shape_change
    with pytest.raises(ValueError, match="dtd_target_values"):
        PPOConfig(critic="td", dtd_target_values="frozen")


@pytest.mark.slow  # the same property through hjbtk tune: tests/studies/test_tune.py::test_ten_real_trials_compile_the_chunk_once
def test_runs_that_differ_in_runtime_hyperparameters_share_one_compile(tmp_path):
    base = PPOConfig(critic="beta-dtd", beta=0.5, num_seeds=1, **TINY)
    before = compile_count()
    results = []
    for i, (lr, beta, clip) in enumerate([(1e-3, 0.5, 0.2), (3e-4, 0.1, 0.4), (2e-3, 0.9, 0.0)]):
        cfg = base.replace(learning_rate=lr, beta=beta, clip_range=clip, seed=i)
        results.append(run_training(cfg, tmp_path / str(i), progress=False))
    assert compile_count() - before <= 1
    assert [r.compile_seconds > 0 for r in results[1:]] == [False, False]
    # and the numbers do depend on the hyperparameters fed in
    assert len({float(r.metrics["value_loss"]) for r in results}) == 3


def test_runtime_hyperparameters_give_the_numbers_of_a_trainer_built_for_them():
    """The shared program fed config B's hyperparameters = a program where B's values are constants."""
    a = PPOConfig(critic="beta-dtd", beta=0.5, **TINY)
    b = a.replace(beta=0.2, learning_rate=4e-4, gae_lambda=0.9, discount=0.98, ent_coef=0.01, clip_range=0.3,
                  normalize_advantage=True)
    shared = get_trainer(a)
    state = shared.init(shared.seed_keys())
    _, m_shared = shared.chunk(state, ppo.hyperparameters(b))
    own = ppo.make_trainer(b)
    _, m_own = jax.jit(jax.vmap(lambda s: jax.lax.scan(
        lambda ts, _: ppo.update(ts, env=own.env, actor=own.actor, critic=own.critic,
                                 critic_loss=ppo.critic_loss_fn(b), tx=ppo.optimizer(b), config=b),
        s, None, b.chunk_updates)))(state)
    for k in ("loss", "value_loss", "policy_loss", "entropy"):
        np.testing.assert_allclose(m_shared[k], m_own[k], rtol=1e-5, atol=1e-7, err_msg=k)
