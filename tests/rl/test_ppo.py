"""PPO trainer: learning on hopper per critic, resume equivalence, GAE/masking, β = 0 ≡ TD, bad input.

Compilation dominates (tens of seconds per trainer on this CPU), so the trainers are built once
per critic in module-scoped fixtures and every test reuses them (rl.train_loop caches trainers
and compiled chunks per configuration). Learning is tested on hopper (positional backend, which
compiles and steps faster than the paper's generalized one: tests/tiny.py's TINY_HOPPER); the
mechanics (outputs on disk, resume, refused resumes) on tests/tiny.py's TINY_SDE, whose program
tests/studies/test_interrupts.py compiles too: they do not depend on the physics.
"""

from __future__ import annotations

import functools
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import struct

from rl import losses as rl_losses
from rl import networks as nets
from rl import ppo
from rl.ppo import PPOConfig, critic_loss_fn, gae
from rl.presets import from_preset, load_preset, paper_preset
from rl.train_loop import LRUCache, get_trainer, run_training

# Small but real: 16 envs x 16 steps per update, 12 chunks of 3 updates = 9216 steps per seed
# (tests/tiny.py's TINY_HOPPER; the tests below that only need a valid config use it too).
SMALL = dict(backend="positional", num_envs=16, num_steps=16, minibatch_size=128, num_epochs=4,
             hidden_sizes=(64, 64), total_timesteps=9216, updates_per_chunk=3, num_seeds=2,
             learning_rate=1e-3)


def small_config(critic: str, **kw) -> PPOConfig:
    return from_preset("paper", env="hopper", critic=critic, **{**SMALL, **kw})


def test_small_is_the_shared_tiny_hopper(tiny_hopper):
    """SMALL must stay tests/tiny.py's TINY_HOPPER, or this module compiles a program of its own."""
    for critic in ("td", "beta-dtd"):
        assert small_config(critic, beta=None if critic == "td" else 0.5) == tiny_hopper(critic)


@pytest.fixture(scope="module")
def random_return() -> float:
    """Mean return of episodes of the uniformly random policy in the same environment."""
    env = get_trainer(small_config("td")).env
    num_envs, steps = 32, 300

    @jax.jit
    def rollout(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))

        def step(s, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            s = jax.vmap(env.step)(s, a)
            return s, (s.done, s.info["episode_return"])

        _, (done, ret) = jax.lax.scan(step, state, jax.random.split(k_act, steps))
        return jnp.sum(done * ret) / jnp.sum(done), jnp.sum(done)

    mean, count = rollout(jax.random.PRNGKey(123))
    assert count >= 32  # every env finished at least one episode on average
    return float(mean)


class _Trained(dict):
    """One short training run per critic (2 seeds each), trained when first asked for: each critic
    is its own compiled program, so a run of a subset of the tests trains only what it uses."""

    def __init__(self, tmp_path_factory):
        super().__init__()
        self._tmp = tmp_path_factory

    def __missing__(self, critic):
        cfg = small_config(critic, beta=None if critic == "td" else 0.5)
        self[critic] = (cfg, run_training(cfg, self._tmp.mktemp(critic), progress=False))
        return self[critic]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict:
    return _Trained(tmp_path_factory)


@pytest.fixture(scope="module")
def trained_sde(tmp_path_factory, tiny_sde):
    """One finished TD run of the tiny SDE configuration (2 seeds, 8 chunks): the mechanics' run."""
    cfg = tiny_sde("td")
    return cfg, run_training(cfg, tmp_path_factory.mktemp("sde-td"), progress=False)


# td and beta-dtd (the paper's pair) in the default run; the other two β-mixtures share every code
# path but the critic loss, whose gradients tests/rl/test_losses.py checks: slow (a compile each).
@pytest.mark.parametrize("critic", ["td", pytest.param("beta-naive-dtd", marks=pytest.mark.slow), "beta-dtd",
                                    pytest.param("beta-iv-dtd", marks=pytest.mark.slow)])
def test_each_critic_beats_random_policy(trained, random_return, critic):
    cfg, result = trained[critic]
    assert result.completed and result.diverged is None
    assert result.returns.shape == (cfg.num_seeds, cfg.num_chunks)
    # The random policy scores ~15-25 here; 3k steps of PPO roughly triple it. Requiring 1.5x the
    # random return on the mean of 2 seeds is far outside the seed-to-seed spread of the random
    # estimate (32 envs, ~200 episodes) while leaving room for a slow-learning critic.
    assert result.final_return > 1.5 * random_return, (result.final_return, random_return)


def test_outputs_on_disk(trained_sde):
    cfg, result = trained_sde
    assert result.completed and result.diverged is None
    assert np.isfinite(result.final_return)  # 256 steps per env: every env ends a 200-step episode
    d = result.out_dir
    for name in ("returns.csv", "returns_seed0.csv", "returns_seed1.csv", "train.json", "returns.png"):
        assert (d / name).is_file(), name
    lines = (d / "returns.csv").read_text().splitlines()
    assert lines[0] == "x,mean,std,n_seeds"
    assert len(lines) == 1 + cfg.num_chunks
    x, mean, std, n = lines[-1].split(",")
    assert int(x) == cfg.num_updates * cfg.batch_size and int(n) == 2
    assert np.isclose(float(mean), result.final_return)
    record = json.loads((d / "train.json").read_text())
    assert record["config"]["critic"] == "td" and record["completed"]
    assert PPOConfig.from_dict(record["config"]) == cfg
    assert record["versions"]["brax"] == "0.14.2"
    # γ = −log(discount)/Δt: the env's Δt (lq2d's, the SDE's own), and hopper's 0.008 s
    trainer = get_trainer(cfg)
    assert record["dt"] == pytest.approx(trainer.dt, rel=1e-12) and np.isclose(record["discount_rate"], -np.log(cfg.discount) / trainer.dt, rtol=1e-5)
    assert np.isclose(get_trainer(small_config("td")).discount_rate, -np.log(0.99) / 0.008, rtol=1e-5)


def test_resume_matches_uninterrupted_run(trained_sde, tmp_path):
    cfg, full = trained_sde
    part = run_training(cfg, tmp_path, progress=False, max_chunks=2)
    assert not part.completed and part.returns.shape[1] == 2
    resumed = run_training(cfg, tmp_path, resume=True, progress=False)
    assert resumed.completed
    np.testing.assert_array_equal(resumed.returns, full.returns)  # bitwise on CPU
    assert (tmp_path / "returns_seed1.csv").read_text() == (full.out_dir / "returns_seed1.csv").read_text()


def test_resume_errors_leave_disk_untouched(trained_sde, tmp_path):
    cfg, full = trained_sde
    with pytest.raises(ValueError, match="no checkpoint"):
        run_training(cfg, tmp_path / "empty", resume=True, progress=False)
    assert not (tmp_path / "empty").exists()

    # a fresh run into a folder holding checkpoints would overwrite them
    with pytest.raises(ValueError, match="already holds"):
        run_training(cfg, full.out_dir, progress=False)

    # another configuration cannot resume this checkpoint
    with pytest.raises(ValueError, match="another configuration"):
        run_training(cfg.replace(ent_coef=0.5), full.out_dir, resume=True, progress=False)

    # a corrupt checkpoint: damage every file of it, then resume
    run_dir = tmp_path / "corrupt"
    shutil.copytree(full.out_dir, run_dir)
    for p in sorted((run_dir / "checkpoints").rglob("*")):
        if p.is_file():
            p.write_bytes(b"garbage")
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match="unreadable"):
        run_training(cfg, run_dir, resume=True, progress=False)
    after = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    assert before == after


def _critic_batch(key, n=11, b=64):
    ks = jax.random.split(key, 4)
    obs = jax.random.normal(ks[0], (b, n))
    done = (jax.random.uniform(ks[1], (b,)) < 0.2).astype(jnp.float32)
    return {"obs": obs, "next_obs": obs + 0.05 * jax.random.normal(ks[2], (b, n)),
            "reward": jax.random.normal(ks[3], (b,)), "terminal": done, "successor": 1.0 - done,
            "target": jax.random.normal(ks[1], (b,)),
            # s_{t−1} for the critics that need it (beta-iv-dtd); the others ignore these keys
            "prev_obs": obs - 0.05 * jax.random.normal(ks[3], (b, n)), "prev_successor": 1.0 - done}


def test_beta_zero_critic_equals_td_critic():
    critic = nets.Critic((32, 32), "tanh")
    params = critic.init(jax.random.PRNGKey(0), jnp.zeros(11))
    norm = nets.normalizer_update(nets.normalizer_init(11), 3.0 + 2.0 * jax.random.normal(jax.random.PRNGKey(1), (50, 11)))
    value_fn = lambda p, s: critic.apply(p, nets.normalize(norm, s))  # noqa: E731
    batch = _critic_batch(jax.random.PRNGKey(2))
    td = critic_loss_fn(small_config("td"))
    ref_loss, ref_grad = jax.value_and_grad(lambda p: td(value_fn, p, batch)[0])(params)
    for name in ("beta-dtd", "beta-naive-dtd"):
        mixed = critic_loss_fn(small_config(name, beta=0.0))
        loss, grad = jax.value_and_grad(lambda p: mixed(value_fn, p, batch)[0])(params)
        np.testing.assert_allclose(loss, ref_loss, rtol=1e-6)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), grad, ref_grad)
    # and β > 0 does change it (the dTD part is live)
    half = critic_loss_fn(small_config("beta-dtd", beta=0.5))
    assert not np.isclose(half(value_fn, params, batch)[0], ref_loss)


def test_dtd_critic_ignores_next_obs_across_episode_ends():
    """Rows with done = 1 (successor = 0) must not influence the dTD part of the critic."""
    critic = nets.Critic((32, 32), "tanh")
    params = critic.init(jax.random.PRNGKey(0), jnp.zeros(11))
    value_fn = lambda p, s: critic.apply(p, s)  # noqa: E731
    batch = _critic_batch(jax.random.PRNGKey(3))
    loss = critic_loss_fn(small_config("beta-dtd", beta=1.0))
    moved = dict(batch, next_obs=jnp.where(batch["successor"][:, None] > 0, batch["next_obs"], 1e3))
    np.testing.assert_allclose(loss(value_fn, params, moved)[0], loss(value_fn, params, batch)[0], rtol=1e-6)


def _gae_reference(r, v, nv, term, done, g, lam):
    adv = np.zeros_like(r)
    carry = np.zeros(r.shape[1])
    for t in reversed(range(r.shape[0])):
        delta = r[t] + g * (1 - term[t]) * nv[t] - v[t]
        carry = delta + g * lam * (1 - done[t]) * carry
        adv[t] = carry
    return adv


def test_gae_bootstraps_truncation_and_not_termination():
    rng = np.random.default_rng(0)
    T, E = 7, 3
    r, v, nv = (rng.normal(size=(T, E)).astype(np.float32) for _ in range(3))
    term = np.zeros((T, E), np.float32)
    trunc = np.zeros((T, E), np.float32)
    term[2, 0] = 1.0
    trunc[4, 1] = 1.0
    done = np.maximum(term, trunc)
    adv, ret = gae(r, v, nv, term, done, 0.9, 0.8)
    np.testing.assert_allclose(adv, _gae_reference(r, v, nv, term, done, 0.9, 0.8), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ret, adv + v, rtol=1e-6)
    # at the truncated step the advantage is the one-step δ with the true successor's value
    np.testing.assert_allclose(adv[4, 1], r[4, 1] + 0.9 * nv[4, 1] - v[4, 1], rtol=1e-5)
    # at the terminated step there is no bootstrap at all
    np.testing.assert_allclose(adv[2, 0], r[2, 0] - v[2, 0], rtol=1e-5)


def test_normalizer_matches_numpy():
    x = np.random.default_rng(1).normal(2.0, 3.0, size=(5, 40, 4)).astype(np.float32)
    state = nets.normalizer_init(4)
    for batch in x:
        state = nets.normalizer_update(state, jnp.asarray(batch))
    flat = x.reshape(-1, 4)
    np.testing.assert_allclose(state.mean, flat.mean(0), rtol=1e-5)
    np.testing.assert_allclose(state.var, flat.var(0), rtol=1e-4)


def test_value_gradient_is_taken_through_the_normaliser():
    critic = nets.Critic((16,), "tanh")
    params = critic.init(jax.random.PRNGKey(0), jnp.zeros(3))
    norm = nets.NormalizerState(jnp.array([1.0, -2.0, 0.5]), jnp.array([4.0, 0.25, 9.0]), jnp.array(10.0))
    s = jnp.array([0.3, 0.1, -0.7])
    g_raw = jax.grad(lambda x: critic.apply(params, nets.normalize(norm, x)))(s)
    g_z = jax.grad(lambda z: critic.apply(params, z))(nets.normalize(norm, s))
    np.testing.assert_allclose(g_raw, g_z / jnp.sqrt(norm.var + 1e-6), rtol=1e-5)


@pytest.mark.parametrize("kw, match", [
    (dict(env="walker"), "unknown env"),
    (dict(critic="dqn"), "unknown critic"),
    (dict(backend="bullet"), "unknown backend"),
    (dict(critic="beta-dtd", beta=1.5), "beta must be in"),
    (dict(critic="beta-dtd", beta=-0.1), "beta must be in"),
    (dict(critic="beta-dtd", beta=None), "needs beta"),
    (dict(critic="td", beta=0.3), "beta applies only"),
    (dict(noise=-0.01), "noise must be"),
    (dict(noise_target="action"), "unknown noise_target"),
    (dict(total_timesteps=0), "total_timesteps"),
    (dict(num_seeds=0), "num_seeds"),
    (dict(minibatch_size=100), "must divide"),
    (dict(discount=1.0), "discount"),
])
def test_bad_config_raises(kw, match):
    base = dict(env="hopper", critic="td")
    with pytest.raises(ValueError, match=match):
        PPOConfig(**{**base, **kw})


def test_presets_table3_and_json(tmp_path):
    td = paper_preset("hopper", "td")
    assert (td["num_steps"], td["num_epochs"], td["minibatch_size"], td["learning_rate"]) == (32, 7, 512, 1.18e-3)
    bd = paper_preset("humanoid", "beta-dtd")
    assert (bd["gae_lambda"], bd["clip_range"], bd["beta"]) == (0.888, 0.713, 0.332)
    assert paper_preset("ant", "beta-naive-dtd")["beta"] == 0.241
    # The PPO-settings ablation: TD's column for everything but β.
    at_td = paper_preset("hopper", "beta-dtd", "td")
    assert {k: v for k, v in at_td.items() if k not in ("critic", "beta")} == \
        {k: v for k, v in td.items() if k not in ("critic", "beta")}
    assert (at_td["critic"], at_td["beta"]) == ("beta-dtd", 0.572)
    assert paper_preset("hopper", "td", "td") == td
    with pytest.raises(ValueError, match="ppo_settings must be one of own, td"):
        paper_preset("hopper", "td", "tuned")
    cfg = from_preset("paper", env="halfcheetah", critic="td")
    assert cfg.num_envs == 64 and cfg.vf_coef == 0.513 and cfg.beta is None
    f = tmp_path / "p.json"
    f.write_text('{"num_envs": 8, "minibatch_size": 64}')
    assert load_preset(f) == {"num_envs": 8, "minibatch_size": 64}
    assert from_preset(str(f), env="hopper", critic="td").num_envs == 8
    f.write_text('{"num_env": 8}')
    with pytest.raises(ValueError, match="unknown field"):
        load_preset(f)
    with pytest.raises(ValueError, match="does not exist"):
        load_preset(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="unknown env"):
        paper_preset("walker", "td")


# ----------------------------------------------------------------------------- the parts, by hand

def test_clipped_surrogate_inside_and_outside_the_clip():
    # ε = 0.2: ratios 0.5 and 1.5 lie outside [0.8, 1.2], 1.0 and 1.1 inside.
    ratio = jnp.array([0.5, 1.0, 1.1, 1.5, 0.5, 1.5])
    adv = jnp.array([1.0, 1.0, -2.0, 1.0, -1.0, -1.0])
    # min(ρA, clip(ρ)A) row by row: 0.5, 1, −2.2, 1.2 (clipped), −0.8 (clipped), −1.5
    expected = -(0.5 + 1.0 - 2.2 + 1.2 - 0.8 - 1.5) / 6
    loss = ppo.clipped_surrogate_loss(ratio, adv, 0.2)
    np.testing.assert_allclose(loss, expected, rtol=1e-6)
    # where the clipped term is the minimum, the ratio gets no gradient
    grad = jax.grad(ppo.clipped_surrogate_loss)(ratio, adv, 0.2)
    np.testing.assert_allclose(grad, -np.array([1.0, 1.0, -2.0, 0.0, 0.0, -1.0]) / 6, rtol=1e-6)


def test_entropy_of_a_diagonal_gaussian():
    sigma = np.array([0.5, 1.0, 2.0])
    expected = np.sum(0.5 * np.log(2 * np.pi * np.e * sigma**2))  # Σ ½ log(2πeσ²)
    np.testing.assert_allclose(nets.gaussian_entropy(jnp.log(jnp.asarray(sigma))), expected, rtol=1e-6)


def test_approx_kl_by_hand():
    # ρ = 2 and ρ = 1/2: ((2 − 1 − log 2) + (1/2 − 1 + log 2)) / 2 = 1/4
    np.testing.assert_allclose(ppo.approx_kl(jnp.log(jnp.array([2.0, 0.5]))), 0.25, rtol=1e-6)
    assert float(ppo.approx_kl(jnp.zeros(4))) == 0.0


def _tiny_loss_setup(**config_kw):
    cfg = small_config("td", hidden_sizes=(8,), **config_kw)
    actor, critic = nets.Actor(2, (8,), "tanh"), nets.Critic((8,), "tanh")
    k = jax.random.split(jax.random.PRNGKey(0), 8)
    params = {"actor": actor.init(k[0], jnp.zeros(3)), "critic": critic.init(k[1], jnp.zeros(3))}
    b = 16
    mb = {"obs": jax.random.normal(k[2], (b, 3)), "final_obs": jax.random.normal(k[3], (b, 3)),
          "action": jax.random.normal(k[4], (b, 2)), "logp": -2.0 + 0.1 * jax.random.normal(k[5], (b,)),
          "advantage": jax.random.normal(k[6], (b,)), "return": jax.random.normal(k[7], (b,)),
          "reward": jnp.ones(b), "terminated": jnp.zeros(b), "done": jnp.zeros(b)}
    return cfg, actor, critic, params, mb


def test_ppo_loss_weights_the_value_loss_by_vf_coef():
    cfg, actor, critic, params, mb = _tiny_loss_setup(vf_coef=0.3, ent_coef=0.05, clip_range=0.2)
    critic_loss = critic_loss_fn(cfg)
    total, m = ppo.ppo_loss(params, None, mb, actor=actor, critic=critic, critic_loss=critic_loss, config=cfg)
    # by hand: the TD critic regresses V(s) on the GAE return
    value_loss = np.mean((np.asarray(critic.apply(params["critic"], mb["obs"])) - np.asarray(mb["return"])) ** 2)
    mean, log_std = actor.apply(params["actor"], mb["obs"])
    ratio = np.exp(np.asarray(nets.gaussian_log_prob(mean, log_std, mb["action"]) - mb["logp"]))
    adv = np.asarray(mb["advantage"])
    policy = -np.mean(np.minimum(ratio * adv, np.clip(ratio, 0.8, 1.2) * adv))
    entropy = float(nets.gaussian_entropy(log_std))
    np.testing.assert_allclose(m["value_loss"], value_loss, rtol=1e-5)
    np.testing.assert_allclose(m["policy_loss"], policy, rtol=1e-5)
    np.testing.assert_allclose(total, policy + 0.3 * value_loss - 0.05 * entropy, rtol=1e-5)
    # the critic's gradient is vf_coef times the critic loss's gradient; vf_coef = 0 leaves it alone
    grad = jax.grad(lambda p: ppo.ppo_loss(p, None, mb, actor=actor, critic=critic, critic_loss=critic_loss,
                                           config=cfg)[0])(params)["critic"]
    ref = jax.grad(lambda c: critic_loss(ppo.value_function(critic, None), c, ppo.critic_batch(mb))[0])(
        params["critic"])
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, 0.3 * b, rtol=1e-5, atol=1e-8), grad, ref)
    zero = cfg.replace(vf_coef=0.0)
    grad0 = jax.grad(lambda p: ppo.ppo_loss(p, None, mb, actor=actor, critic=critic, critic_loss=critic_loss,
                                            config=zero)[0])(params)["critic"]
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grad0))


def test_one_epoch_with_one_minibatch_is_one_adam_step_on_the_batch():
    cfg, actor, critic, params, mb = _tiny_loss_setup()
    cfg = cfg.replace(num_envs=4, num_steps=4, minibatch_size=16)
    loss_fn = functools.partial(ppo.ppo_loss, actor=actor, critic=critic, critic_loss=critic_loss_fn(cfg), config=cfg)
    tx = ppo.optimizer(cfg)
    (new_params, _), metrics = ppo.sgd_epoch((params, tx.init(params)), jax.random.PRNGKey(5), batch=mb,
                                             loss_fn=loss_fn, tx=tx, normalizer=None, config=cfg)
    grads = jax.grad(lambda p: loss_fn(p, None, mb)[0])(params)  # a permutation does not change a mean
    updates, _ = tx.update(grads, tx.init(params), params)
    expected = optax.apply_updates(params, updates)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), new_params, expected)
    np.testing.assert_allclose(metrics["grad_norm"][0], optax.global_norm(grads), rtol=1e-5)


def test_previous_states_mask_episode_and_rollout_starts():
    obs = jnp.arange(8.0).reshape(4, 2, 1)  # (T, E, n): s_t of env e is 2t + e
    done = jnp.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])  # env 0 ends at t = 1
    prev_obs, prev_successor = ppo.previous_states(obs, done)
    np.testing.assert_array_equal(prev_successor, [[0, 0], [1, 1], [0, 1], [1, 1]])
    np.testing.assert_array_equal(prev_obs[1:, :, 0], obs[:-1, :, 0])  # s_{t−1} where t ≥ 1
    np.testing.assert_array_equal(prev_obs[0], obs[0])  # a placeholder, masked


def test_critic_options_go_to_the_critics_that_take_them():
    # beta-naive-dtd takes second_order but no target_state; td takes neither: no TypeError
    for critic, beta in (("td", None), ("beta-naive-dtd", 0.5), ("beta-dtd", 0.5), ("beta-iv-dtd", 0.5)):
        loss = critic_loss_fn(small_config(critic, beta=beta, dtd_target_state="current", dtd_second_order=False))
        critic_net = nets.Critic((8,), "tanh")
        p = critic_net.init(jax.random.PRNGKey(0), jnp.zeros(11))
        assert np.isfinite(float(loss(lambda q, s: critic_net.apply(q, s), p, _critic_batch(jax.random.PRNGKey(1)))[0]))
    # and for beta-dtd the target state is live
    value_fn = lambda q, s: nets.Critic((8,), "tanh").apply(q, s)  # noqa: E731
    p = nets.Critic((8,), "tanh").init(jax.random.PRNGKey(0), jnp.zeros(11))
    batch = _critic_batch(jax.random.PRNGKey(1))
    nxt = critic_loss_fn(small_config("beta-dtd", beta=1.0))(value_fn, p, batch)[0]
    cur = critic_loss_fn(small_config("beta-dtd", beta=1.0, dtd_target_state="current"))(value_fn, p, batch)[0]
    assert not np.isclose(nxt, cur)


def test_hidden_sizes_are_coerced_once_and_hashable():
    cfg = PPOConfig(hidden_sizes=[64, 32])
    assert cfg.hidden_sizes == (64, 32) and hash(cfg) == hash(PPOConfig(hidden_sizes=(64, 32)))
    assert PPOConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="hidden_sizes must be a non-empty sequence of positive integers"):
        PPOConfig(hidden_sizes=(64, 0))


def test_lru_cache_keeps_the_most_recent_entries():
    cache = LRUCache(2)
    made = []
    for key in ("a", "b", "a", "c", "b"):
        cache.get(key, lambda key=key: made.append(key) or key.upper())
    assert made == ["a", "b", "c", "b"]  # "a" was reused; "b" was evicted by "c", then rebuilt
    assert len(cache) == 2 and "a" not in cache and "c" in cache and "b" in cache
    with pytest.raises(ValueError, match="maxsize"):
        LRUCache(0)


@struct.dataclass
class _WalkState:
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    info: dict


class _Walk:
    """s′ = s + a (a clipped by the rollout), r = Σa; a stand-in for a Brax env, one environment."""

    def step(self, state, action):
        obs = state.obs + action
        zero = jnp.zeros(())
        return _WalkState(obs, jnp.sum(action), zero,
                          {"terminated": zero, "final_obs": obs, "episode_return": state.info["episode_return"]})


def test_rollout_samples_the_gaussian_policy_and_steps_with_clipped_actions():
    actor = nets.Actor(2, (8,), "tanh")
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros(2))
    params["params"]["log_std"] = jnp.log(jnp.array([3.0, 0.1]))  # wide in a₀ (clipped often), narrow in a₁
    e, t = 5, 6
    state = _WalkState(jnp.zeros((e, 2)), jnp.zeros(e), jnp.zeros(e), {"terminated": jnp.zeros(e),
                       "final_obs": jnp.zeros((e, 2)), "episode_return": jnp.zeros(e)})
    key = jax.random.PRNGKey(3)
    _, traj = ppo.rollout(_Walk(), actor, params, None, state, key, t)
    obs = np.zeros((e, 2), np.float32)
    for i, k in enumerate(jax.random.split(key, t)):  # the same draws, by hand
        mean, log_std = actor.apply(params, obs)
        action = np.asarray(mean + jnp.exp(log_std) * jax.random.normal(k, (e, 2)))
        np.testing.assert_allclose(traj["obs"][i], obs, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(traj["action"][i], action, rtol=1e-5, atol=1e-6)  # stored unclipped
        obs = obs + np.clip(action, -1.0, 1.0)
        np.testing.assert_allclose(traj["final_obs"][i], obs, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(traj["reward"][i], np.clip(action, -1.0, 1.0).sum(-1), rtol=1e-5, atol=1e-6)
    assert np.abs(np.asarray(traj["action"])[..., 0]).max() > 1.0  # clipping was exercised


def test_only_critics_that_need_the_previous_state_get_it(monkeypatch):
    """A critic whose registry spec says needs == "previous" gets prev_obs / prev_successor in its
    batch; any other critic's batch (and program) stays as it was."""
    seen = {}

    def spy(name):
        def loss(value_fn, params, batch, *, discount):
            seen[name] = set(batch)
            return jnp.zeros(()), {}

        return loss

    for name, needs in (("spy-previous", "previous"), ("spy-transition", "transition")):
        monkeypatch.setitem(rl_losses.LOSSES, name, rl_losses.LossSpec(name, lambda beta, n=name: spy(n), False,
                                                                        needs, True, "test spy"))
        cfg = PPOConfig(critic=name, num_envs=2, num_steps=4, minibatch_size=8, num_epochs=1, hidden_sizes=(4,),
                        total_timesteps=8)
        actor, critic = nets.Actor(2, (4,), "tanh"), nets.Critic((4,), "tanh")
        params = {"actor": actor.init(jax.random.PRNGKey(0), jnp.zeros(2)),
                  "critic": critic.init(jax.random.PRNGKey(1), jnp.zeros(2))}
        tx = ppo.optimizer(cfg)
        e = cfg.num_envs
        env_state = _WalkState(jnp.zeros((e, 2)), jnp.zeros(e), jnp.zeros(e), {
            "terminated": jnp.zeros(e), "final_obs": jnp.zeros((e, 2)), "episode_return": jnp.zeros(e)})
        ts = ppo.TrainState(params=params, opt_state=tx.init(params), normalizer=nets.normalizer_init(2),
                            env_state=env_state, rng=jax.random.PRNGKey(2), update=jnp.zeros((), jnp.int32))
        jax.eval_shape(lambda s: ppo.update(s, env=_Walk(), actor=actor, critic=critic,
                                            critic_loss=critic_loss_fn(cfg), tx=tx, config=cfg), ts)
    assert {"prev_obs", "prev_successor"} <= seen["spy-previous"]
    assert not {"prev_obs", "prev_successor"} & seen["spy-transition"]
    assert seen["spy-transition"] == {"obs", "next_obs", "reward", "terminal", "successor", "target"}


def test_unknown_logger_is_refused_before_anything_runs(tmp_path):
    with pytest.raises(ValueError, match="unknown log 'mlflow'; valid: tensorboard, wandb"):
        run_training(small_config("td"), tmp_path / "run", log="mlflow", progress=False)
    assert not (tmp_path / "run").exists()
