"""rl.eval_episodes: episodes end at their first done; the hook's columns through `hjbtk train`."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rl import networks as nets
from rl import train_loop
from rl.eval_episodes import EvalConfig, EvalEpisodes, combine, episode_returns
from rl.sde_env import SDEState
from studies.cli.main import main

SMALL = ["--num-envs", "8", "--num-steps", "16", "--minibatch-size", "64", "--num-epochs", "1",
         "--updates-per-chunk", "2", "--timesteps", "512", "--seeds", "2"]


class CountingEnv:
    """Reward 1 per step; an episode terminates after ``length`` steps of its own (then auto-resets)."""

    episode_length = 10

    def __init__(self, length: int):
        self.length = length

    def reset(self, rng):
        zero = jnp.zeros((), jnp.float32)
        return SDEState(obs=jnp.zeros((1,), jnp.float32), reward=zero, done=zero,
                        info={"rng": rng, "steps": zero, "terminated": zero})

    def step(self, state, action):
        steps = state.info["steps"] + 1.0
        done = (steps >= self.length).astype(jnp.float32)
        info = dict(state.info, steps=jnp.where(done > 0, 0.0, steps), terminated=done)
        return SDEState(obs=state.obs + action[:1], reward=jnp.ones((), jnp.float32), done=done, info=info)


def test_an_episode_counts_its_rewards_up_to_its_first_end_only():
    actor = nets.Actor(1, (8,), "tanh")
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1,)))
    for stochastic in (False, True):
        ret, length = episode_returns(CountingEnv(3), actor, params, None, jax.random.PRNGKey(1), episodes=4,
                                      max_steps=10, stochastic=stochastic)
        np.testing.assert_array_equal(np.asarray(ret), 3.0)  # not 10: the auto-reset episode is not counted
        np.testing.assert_array_equal(np.asarray(length), 3.0)


def test_config_and_combine_reject_bad_input():
    with pytest.raises(ValueError, match="episodes must be an integer >= 1"):
        EvalConfig(episodes=0)
    with pytest.raises(ValueError, match="every must be >= 1"):
        EvalEpisodes(EvalConfig(every=0))

    def hook(trainer, state, chunk):
        return {"x": np.zeros(1)}

    assert combine(None, None) is None and combine(hook, None) is hook
    with pytest.raises(ValueError, match="same column"):
        combine(hook, hook)(None, None, 1)


def test_train_logs_evaluation_episodes_beside_the_training_return(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["train", "--env", "sde:lq2d", "--critic", "td", *SMALL, "--eval-every", "2", "--eval-episodes", "3",
               "--eval-stochastic", "--log", "tensorboard", "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    header, *rows = (out / "returns_seed0.csv").read_text().splitlines()
    cols = header.split(",")
    table = {name: [float(r.split(",")[cols.index(name)]) for r in rows]
             for name in ("x", "eval_return", "eval_return_stochastic", "eval_length")}
    assert math.isnan(table["eval_return"][0]) and math.isfinite(table["eval_return"][1])
    assert table["eval_length"][1] == 200.0  # sde:lq2d never terminates: every episode runs to its limit
    # The deterministic policy spends no action noise: on these cost problems it does better.
    assert table["eval_return"][1] > table["eval_return_stochastic"][1]
    record = json.loads((out / "train.json").read_text())
    assert record["last_recorded"]["eval_return"][0] == pytest.approx(table["eval_return"][-1])
    scalars = train_loop.read_tensorboard(out / "tensorboard")
    assert [x for x, _ in scalars["train/eval_return"]] == [int(table["x"][1])]  # NaN chunks are not logged


def test_evaluation_uses_its_own_keys_and_leaves_the_state_alone():
    from rl.presets import from_preset

    cfg = from_preset("paper", env="sde:lq2d", critic="td", num_seeds=2, num_envs=8, num_steps=16,
                      minibatch_size=64, num_epochs=1, updates_per_chunk=2, total_timesteps=512)
    trainer = train_loop.get_trainer(cfg)
    state = trainer.init(trainer.seed_keys())
    hook = EvalEpisodes(EvalConfig(every=1, episodes=3))
    a, b, c = hook(trainer, state, 1), hook(trainer, state, 1), hook(trainer, state, 2)
    np.testing.assert_array_equal(a["eval_return"], b["eval_return"])  # the chunk fixes the keys
    assert not np.allclose(a["eval_return"], c["eval_return"])  # another chunk, other episodes
    assert a["eval_return"][0] != a["eval_return"][1]  # the seeds' policies differ


@pytest.mark.parametrize("flags, match", [
    (["--eval-every", "-1"], "--eval-every must be an integer >= 0, got -1"),
    (["--eval-every", "1", "--eval-episodes", "0"], "--eval-episodes must be an integer >= 1, got 0"),
    (["--critic-accuracy-every", "1", "--critic-accuracy-rollouts", "1"], "--critic-accuracy-rollouts must be"),
    (["--critic-accuracy-every", "1", "--critic-accuracy-states", "9"], "--critic-accuracy-states must be <= num_envs (8)"),
])
def test_bad_check_flags_exit_2_with_one_line_before_training(tmp_path, capsys, flags, match):
    out = tmp_path / "run"
    rc = main(["train", "--env", "sde:lq2d", "--critic", "td", *SMALL, *flags, "--quiet", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and match in err[0], err
    assert not out.exists()
