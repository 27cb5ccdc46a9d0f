"""rl.networks: the one network module (value MLP, PPO actor/critic share one torso and normaliser)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rl import networks as nets


def test_layers_are_named_in_order_from_input_to_output():
    """Flax names layers in order of creation: the output layer must come last (Dense_2 here)."""
    net = nets.value_network([-1.0, -2.0, -3.0], [1.0, 2.0, 3.0], hidden=(16, 8))
    shapes = {k: v["kernel"].shape for k, v in net.init(jax.random.PRNGKey(0))["params"].items()}
    assert shapes == {"Dense_0": (3, 16), "Dense_1": (16, 8), "Dense_2": (8, 1)}
    critic = nets.Critic((16, 8), "tanh").init(jax.random.PRNGKey(0), jnp.zeros(3))["params"]
    assert {k: v["kernel"].shape for k, v in critic.items()} == shapes


def test_value_network_maps_the_box_to_the_unit_cube():
    net = nets.value_network([0.0, -2.0], [2.0, 2.0], hidden=(4,), out_scale=3.0)
    params = net.init(jax.random.PRNGKey(1))
    s = jnp.array([[2.0, -2.0], [1.0, 0.0]])
    z = jnp.array([[1.0, -1.0], [0.0, 0.0]])  # the corners and centre of [0, 2] × [−2, 2]
    np.testing.assert_allclose(net.apply(params, s), 3.0 * net.module.apply(params, z), rtol=1e-6)


def test_running_normaliser_is_the_same_affine_map():
    state = nets.NormalizerState(jnp.array([1.0, -1.0]), jnp.array([4.0, 0.25]), jnp.array(3.0))
    s = jnp.array([3.0, 0.0])
    np.testing.assert_allclose(nets.normalize(state, s), nets.affine(s, state.mean, jnp.sqrt(state.var + 1e-6)))
    assert nets.normalize(None, s) is s


@pytest.mark.parametrize("call, match", [
    (lambda: nets.value_network([0.0], [1.0], activation="sigmoid"), "unknown activation 'sigmoid'; valid: tanh"),
    (lambda: nets.value_network([0.0], [1.0], hidden=()), "hidden must be a non-empty sequence"),
    (lambda: nets.value_network([0.0], [1.0], hidden=(4, 0)), "hidden must be a non-empty sequence"),
])
def test_bad_input_names_the_parameter(call, match):
    with pytest.raises(ValueError, match=match):
        call()
