"""The between-chunk checks' keys (rl.critic_accuracy.check_keys) never equal a training key, for any
--seed: issue 28 found the Monte-Carlo key of seed j at chunk c (fixed base PRNGKey(1)) equal to
``--seed 1``'s training seed c's j-th init subkey."""

from types import SimpleNamespace

import jax
import numpy as np

from rl.critic_accuracy import EVALUATION_STREAM, MONTE_CARLO_STREAM, check_keys
from rl.ppo import Trainer

BASES, SEEDS, CHUNKS, UPDATES, ENVS = range(4), 4, 20, 40, 64


def seed_keys(base: int, n: int = SEEDS):
    """The trainer's own seed keys (rl.ppo.Trainer.seed_keys, called on a stand-in config)."""
    return Trainer.seed_keys(SimpleNamespace(config=SimpleNamespace(seed=base, num_seeds=n)))


def rows(keys) -> set[tuple[int, int]]:
    return set(map(tuple, np.asarray(keys).reshape(-1, 2).tolist()))


@jax.jit
def _training_key_data(keys):
    """(..., 2) key data of every key training derives from ``keys`` (seeds, 2) in UPDATES updates."""
    def one(key):
        sub = jax.random.split(key, 4)
        def update(rng, _):
            rng, k_roll, k_sgd = jax.random.split(rng, 3)
            return rng, jax.numpy.stack([rng, k_roll, k_sgd])
        _, chain = jax.lax.scan(update, sub[3], None, length=UPDATES)
        return jax.numpy.concatenate([key[None], sub, jax.random.split(sub[2], ENVS),
                                      jax.vmap(lambda k: jax.random.split(k, 8))(sub).reshape(-1, 2),
                                      chain.reshape(-1, 2)])
    return jax.vmap(one)(keys)


def training_keys(base: int) -> set:
    """Every key training derives from its seed keys in the first UPDATES updates (rl.ppo: init splits
    a seed key in 4 (actor, critic, env, rng), the env key in num_envs reset keys; every update splits
    rng in 3 (next rng, rollout, SGD)), and the next level of the init subkeys."""
    return rows(_training_key_data(seed_keys(base)))


def check_keys_of(base: int, offset: int) -> set:
    keys = []
    for stream in (MONTE_CARLO_STREAM, EVALUATION_STREAM):
        for c in range(CHUNKS):
            k = check_keys(seed_keys(base), stream, c, offset)
            keys += [k, jax.vmap(lambda x: jax.random.split(x, 2))(k).reshape(-1, 2)]  # and their first splits
    return rows(jax.numpy.concatenate(keys))


def test_check_keys_never_meet_training_keys_of_any_seed():
    train = set().union(*(training_keys(b) for b in BASES))
    for base in BASES:
        for offset in (1, 2):  # the configs' defaults (critic accuracy 1, evaluation 2)
            assert not (check_keys_of(base, offset) & train), (base, offset)


def test_the_old_fixed_base_collides_so_the_test_can_fail():
    """The scheme before issue 28: split(fold_in(PRNGKey(1), c), seeds)[j] for the Monte-Carlo check.
    With --seed 1 it equals training seed c's j-th init subkey (jax's split(k, n)[i] = fold_in(k, i))."""
    old = set()
    for c in range(CHUNKS):
        old |= rows(jax.random.split(jax.random.fold_in(jax.random.PRNGKey(1), c), SEEDS))
    assert old & training_keys(1)


def test_check_keys_differ_by_seed_stream_and_chunk():
    k = seed_keys(0)
    a = check_keys(k, MONTE_CARLO_STREAM, 5, 1)
    assert len(rows(a)) == SEEDS
    assert not rows(a) & rows(check_keys(k, EVALUATION_STREAM, 5, 1))
    assert not rows(a) & rows(check_keys(k, MONTE_CARLO_STREAM, 6, 1))
    assert not rows(a) & rows(check_keys(k, MONTE_CARLO_STREAM, 5, 2))
