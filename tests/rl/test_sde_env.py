"""The sde:<problem> environments: registry, the NoisyEnv interface, and the simulator's own step."""

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rl import envs, presets, sde_env, train_loop
from rl.envs import make_env
from rl.presets import from_preset
from studies.cli.main import main


def test_registry_lists_the_sde_family_and_resolves_dt_variants():
    assert envs.names("sde") == tuple(f"sde:{p}" for p in sde_env.problem_names())
    assert set(envs.names()) == {"hopper", "halfcheetah", "ant", "humanoid"}  # the Brax family stays the default
    env = make_env("sde:lq2d@dt=0.02")
    assert env.dt == pytest.approx(0.02)
    assert envs.spec("sde:lq2d@dt=0.02").family == "sde"
    assert sde_env.env_name("lq2d", 0.05) == "sde:lq2d" and sde_env.env_name("lq2d", 0.02) == "sde:lq2d@dt=0.02"


@pytest.mark.parametrize("name, match", [
    ("sde:nosuch", "unknown env 'sde:nosuch'; valid: .*sde:lq2d"),
    ("sde:nosuch@dt=0.1", "no SDE environment for problem 'nosuch'; valid: lq2d"),
    ("sde:lq2d@dt=-1", "dt must be finite and > 0"),
    ("sde:lq2d@dt=abc", "dt must be a number"),
    ("sde:lq2d@step=0.1", "the only parameter is dt"),
])
def test_bad_names_are_refused_with_the_valid_ones(name, match):
    with pytest.raises(ValueError, match=match):
        envs.spec(name)


def test_bad_parameters():
    with pytest.raises(ValueError, match="noise must be 0"):
        make_env("sde:lq2d", noise=0.1)
    with pytest.raises(ValueError, match="initial_fraction must be in"):
        make_env("sde:lq2d", initial_fraction=1.5)
    with pytest.raises(ValueError, match="action_scale must be finite"):
        make_env("sde:lq2d", action_scale=0.0)


def test_flags_truncation_and_reset_follow_noisy_env():
    env = make_env("sde:pendulum", episode_length=5)
    assert (env.observation_size, env.action_size) == (2, 1)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert np.all(env.initial_box.contains(np.asarray(state.obs)[None]))
    step = jax.jit(env.step)
    for t in range(1, 6):
        prev = state
        state = step(state, jnp.zeros(1))
        info = state.info
        assert float(info["terminated"]) == 0.0  # an SDE never terminates
        assert float(info["truncated"]) == float(state.done) == float(info["autoreset"]) == float(t == 5)
        assert np.all(env.domain.contains(np.asarray(info["final_obs"])[None]))
    # at the truncation step the observation is a fresh initial state, final_obs the true successor
    assert not np.allclose(np.asarray(state.obs), np.asarray(state.info["final_obs"]))
    assert float(state.info["steps"]) == 0.0
    assert float(state.info["episode_return"]) < 0 and np.isfinite(float(prev.info["episode_return"]))


def test_step_is_the_sde_with_its_own_noise():
    """Mean and covariance of Δs over many vmapped steps from one state, against μΔt and σσᵀΔt;
    the reward is exactly ρ(s, u)Δt with u = scale·clip(a). Tolerance: 5 standard errors of 20k draws
    (the O(Δt²) drift term in the covariance is ≈ 1e-7, far below)."""
    env = make_env("sde:lq2d")
    n = 20_000
    s = jnp.asarray([0.3, -0.2], jnp.float32)
    a = jnp.asarray([0.7], jnp.float32)
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), n))
    state = state.replace(obs=jnp.broadcast_to(s, (n, 2)))
    nxt = jax.jit(jax.vmap(env.step, in_axes=(0, None)))(state, a)
    ds = np.asarray(nxt.info["final_obs"], np.float64) - np.asarray(s, np.float64)
    lq = env.spec.lq
    u = env.action_scale * np.clip(np.asarray(a), -1, 1)
    mu = lq.A @ np.asarray(s, np.float64) + lq.B @ u
    d = lq.sigma @ lq.sigma.T
    se = np.sqrt(np.diag(d) * env.dt / n)
    np.testing.assert_array_less(np.abs(ds.mean(0) - mu * env.dt), 5 * se)
    cov_se = np.sqrt(np.outer(np.diag(d), np.diag(d)) / n) * env.dt  # standard error of each covariance entry
    np.testing.assert_array_less(np.abs(np.cov(ds.T) - d * env.dt), 5 * cov_se)
    rho = -(s @ lq.Q @ s + u @ lq.R @ u)
    np.testing.assert_allclose(np.asarray(nxt.reward), float(rho) * env.dt, rtol=1e-5)


def test_sde_presets_derive_the_discount_and_horizon():
    p = presets.paper_preset("sde:lq2d@dt=0.02", "beta-dtd")
    assert p["discount"] == pytest.approx(np.exp(-1.0 * 0.02))
    assert p["episode_length"] == 500 and p["beta"] == presets.SDE_BETA
    assert presets.paper_preset("sde:lq2d", "td")["beta"] is None


def test_on_chunk_hook_records_per_seed_scalars_and_survives_resume(tmp_path):
    """The hook's scalars become per-seed CSV columns; a run resumed from its checkpoint keeps the
    history (so the columns continue) and the hook's time is reported apart from training."""
    cfg = from_preset("paper", env="sde:ou1d", critic="beta-dtd", num_seeds=2, total_timesteps=4096,
                      updates_per_chunk=2)
    calls = []

    def hook(trainer, state, chunk):
        calls.append(chunk)
        return {"probe": [10.0 * chunk + k for k in range(trainer.config.num_seeds)]}

    train_loop.run_training(cfg, tmp_path, progress=False, max_chunks=1, on_chunk=hook)
    result = train_loop.run_training(cfg, tmp_path, resume=True, progress=False, on_chunk=hook)
    assert result.completed and calls == [1, 2]
    rows = list(csv.DictReader(open(tmp_path / "returns_seed1.csv")))
    assert [float(r["probe"]) for r in rows] == [11.0, 21.0]
    assert json.loads((tmp_path / "train.json").read_text())["on_chunk_seconds"] >= 0.0


@pytest.mark.parametrize("critic", ["td", "beta-dtd"])
def test_train_cli_trains_on_an_sde_env(critic, tmp_path, capsys):
    out = tmp_path / critic
    rc = main(["train", "--env", "sde:lq2d", "--critic", critic, "--timesteps", "4096", "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    record = json.loads((out / "train.json").read_text())
    assert record["dt"] == pytest.approx(0.05) and record["discount_rate"] == pytest.approx(1.0)
    assert np.isfinite(float(record["final_return"])) and (out / "returns.png").exists()
