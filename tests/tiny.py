"""The two tiny PPO configurations the test modules share (a pytest plugin: the root conftest loads it).

Every distinct PPO shape is a compilation of its own (tens of seconds on this CPU, a minute for
hopper), so the tests that need "some trained PPO run" use one of these two, and each compiles
once per test run (the trainer cache, the persistent compilation cache):

- :data:`TINY_HOPPER`: hopper (positional backend), the one configuration of the learning test
  (tests/rl/test_ppo.py) and of ``hjbtk train``'s end-to-end tests on hopper: 16 envs x 16 steps,
  12 chunks of 3 updates = 9216 steps per seed, 2 seeds: small, but PPO beats the random policy.
- :data:`TINY_SDE`: ``sde:lq2d`` for the mechanics of training (outputs on disk, resume bit for bit,
  refused folders and configurations, interrupts): the same code paths as hopper, without Brax's
  physics in the compile. 16 envs x 16 steps, 2 updates a chunk, 8 chunks = 4096 steps per seed.

The fields are the JSON preset's (``hjbtk train --preset``); the fixtures ``tiny_hopper`` and
``tiny_sde`` build the :class:`rl.ppo.PPOConfig` (``critic=`` and overrides as keywords), and
``tiny_preset`` writes a field set as a preset file.
"""

from __future__ import annotations

import json

import pytest

TINY_HOPPER = dict(backend="positional", num_envs=16, num_steps=16, minibatch_size=128, num_epochs=4,
                   hidden_sizes=[64, 64], updates_per_chunk=3, learning_rate=1e-3)
TINY_HOPPER_RUN = dict(num_seeds=2, total_timesteps=9216)
"""Seeds and steps of the hopper runs (``--seeds 2 --timesteps 9216``): 12 chunks."""

TINY_SDE = dict(num_envs=16, num_steps=16, minibatch_size=128, num_epochs=2, hidden_sizes=[32, 32],
                updates_per_chunk=2, learning_rate=1e-3)
TINY_SDE_RUN = dict(num_seeds=2, total_timesteps=4096)
"""Seeds and steps of the SDE runs: 8 chunks of 512 steps per seed."""


def _config(env: str, fields: dict, run: dict, critic: str, kw: dict):
    from rl.presets import from_preset

    beta = None if critic == "td" else 0.5
    return from_preset("paper", env=env, critic=critic, **{"beta": beta, **fields, **run, **kw})


@pytest.fixture(scope="session")
def tiny_hopper():
    """``tiny_hopper(critic="td", **overrides)``: the tiny hopper PPOConfig (β = 0.5 for a β-critic)."""
    return lambda critic="td", **kw: _config("hopper", TINY_HOPPER, TINY_HOPPER_RUN, critic, kw)


@pytest.fixture(scope="session")
def tiny_sde():
    """``tiny_sde(critic="td", **overrides)``: the tiny ``sde:lq2d`` PPOConfig (β = 0.5 for a β-critic)."""
    return lambda critic="td", **kw: _config("sde:lq2d", TINY_SDE, TINY_SDE_RUN, critic, kw)


@pytest.fixture(scope="session")
def tiny_preset(tmp_path_factory):
    """``tiny_preset("hopper" | "sde", **extra)``: a preset JSON file of that tiny field set (with ``extra``)."""
    folder = tmp_path_factory.mktemp("tiny-presets")

    def write(which: str, **extra) -> str:
        fields = {"hopper": TINY_HOPPER, "sde": TINY_SDE}[which]
        path = folder / f"{which}-{len(list(folder.iterdir()))}.json"
        path.write_text(json.dumps({**fields, **extra}))
        return str(path)

    return write
