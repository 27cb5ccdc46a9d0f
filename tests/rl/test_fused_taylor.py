"""The fused second-order pass (rl.networks.taylor_mlp, MLPValueFn.taylor; issue 32) against the
nested jvp along Δs, its reference: values V, ∇V·Δs, ΔsᵀHΔs and parameter gradients, for every
activation of rl.networks, random Δs, in float32 (the networks' dtype) and float64."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rl import losses as L
from rl import networks as nets
from rl import ppo

ACTS = tuple(nets.ACTIVATIONS)


def _rel(a, b) -> float:
    """max |a − b| / max |b| (normwise: entries of b near 0 are not blown up)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _tree_rel(a, b) -> float:
    return max(_rel(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _data(n: int, rows: int, seed: int, dtype):
    r = np.random.default_rng(seed)
    s = r.normal(size=(rows, n)) * 1.5
    ds = r.normal(size=(rows, n)) * r.uniform(0.01, 0.5, size=(rows, 1))  # random directions and lengths
    return jnp.asarray(s, dtype), jnp.asarray(ds, dtype)


def _nested(f, s, ds):
    """(V, ∇V·Δs, ΔsᵀHΔs) per row by nested jax.jvp along Δs: the reference."""
    def row(x, d):
        inner = lambda y: jax.jvp(f, (y,), (d,))  # noqa: E731
        (v, d1), (_, d2) = jax.jvp(inner, (x,), (d,))
        return v, d1, d2
    return jax.vmap(row)(s, ds)


# ----------------------------------------------------------------------------- the activations

@pytest.mark.parametrize("act", ACTS)
def test_closed_form_derivatives_are_autodiffs(act):
    """σ, σ′, σ″ of ACTIVATION_DERIVATIVES against jax.grad of the activation itself, float64 on
    [−8, 8] (relu away from its kink): the closed forms are exact, so ~1e-15 up to the
    cancellations in σ″ (tolerance 1e-12 relative to max |σ″|)."""
    with jax.enable_x64(True):
        z = jnp.linspace(-8.0, 8.0, 2001, dtype=jnp.float64)
        if act == "relu":
            z = z[jnp.abs(z) > 1e-3]
        f = nets.ACTIVATIONS[act]
        s0, s1, s2 = nets.ACTIVATION_DERIVATIVES[act](z)
        d1 = jax.vmap(jax.grad(f))(z)
        d2 = jax.vmap(jax.grad(jax.grad(f)))(z)
        assert s0.dtype == jnp.float64
        assert _rel(s0, f(z)) < 1e-14
        assert _rel(s1, d1) < 1e-12
        assert _rel(s2, d2) < 1e-12 if act != "relu" else np.all(np.asarray(s2) == 0.0)


def test_every_activation_has_closed_form_derivatives():
    assert set(nets.ACTIVATION_DERIVATIVES) == set(nets.ACTIVATIONS)


# ----------------------------------------------------------------------------- float32, the networks

def _ppo_value_fn(act: str, n: int, normalized: bool, seed: int = 0):
    critic = nets.Critic((32, 24), act)
    params = critic.init(jax.random.PRNGKey(seed), jnp.zeros(n))
    norm = None
    if normalized:
        r = np.random.default_rng(seed + 7)
        norm = nets.NormalizerState(jnp.asarray(r.normal(size=n), jnp.float32),
                                    jnp.asarray(r.uniform(0.2, 4.0, size=n), jnp.float32), jnp.float32(10.0))
    return ppo.value_function(critic, norm), params


@pytest.mark.parametrize("act", ACTS)
@pytest.mark.parametrize("normalized", [False, True])
def test_fused_pass_equals_nested_jvp_float32(act, normalized):
    """PPO's critic (through the running normaliser when ``normalized``): the fused pass gives the
    nested jvp's V, ∇V·Δs and ΔsᵀHΔs, and the same parameter gradient of a dTD-like loss, to
    float32 round-off. Tolerance 2e-5 (normwise): each value is a sum over 2 hidden layers of ≤ 32
    products whose rounding (ε = 6e-8 per operation) differs between the two evaluation orders;
    measured ≤ 6e-7, and an error in σ″ or in a stream (a missing σ′z″, the bias on a derivative)
    moves them by O(1)."""
    n = 5
    vf, params = _ppo_value_fn(act, n, normalized)
    s, ds = _data(n, 64, 1, jnp.float32)
    v, d1, d2 = vf.taylor(params, s, ds)
    rv, r1, r2 = _nested(lambda x: vf(params, x), s, ds)
    assert v.dtype == jnp.float32
    assert _rel(v, rv) < 2e-5 and _rel(d1, r1) < 2e-5
    if act == "relu":
        assert np.all(np.asarray(d2) == 0.0) and np.all(np.asarray(r2) == 0.0)
    else:
        assert _rel(d2, r2) < 2e-5
    target = jnp.asarray(np.random.default_rng(2).normal(size=64), jnp.float32)

    def loss(mode):
        def f(p):
            vv, pred = L._dtd_terms(vf, p, s, ds, True, mode)
            return jnp.mean((pred - target) ** 2) + jnp.mean((vv - target) ** 2)
        return f

    g_fused = jax.grad(loss("fused"))(params)
    g_ref = jax.grad(loss("forward-over-forward"))(params)
    assert _tree_rel(g_fused, g_ref) < 2e-5


@pytest.mark.parametrize("act", ["tanh", "gelu"])
def test_value_network_fused_pass_is_its_nested_jvp(act):
    """fit_value's value function (ValueNetwork.value_fn(scale): box map and output scale) — the
    same check as above, its scale traced as in fit_value (tolerance as above)."""
    net = nets.value_network([-2.0, -1.0, 0.0], [2.0, 3.0, 1.0], hidden=(16, 16), activation=act, out_scale=2.5)
    params = net.init(jax.random.PRNGKey(3))
    s, ds = _data(3, 50, 4, jnp.float32)

    @jax.jit
    def both(p, scale):
        vf = net.value_fn(scale)
        return vf.taylor(p, s, ds), _nested(lambda x: vf(p, x), s, ds)

    (v, d1, d2), (rv, r1, r2) = both(params, jnp.float32(0.7))
    for a, b in ((v, rv), (d1, r1), (d2, r2)):
        assert _rel(a, b) < 2e-5
    np.testing.assert_allclose(v, 0.7 * net.apply(params, s), rtol=2e-5)


def test_stacked_streams_give_the_same_pass():
    """taylor_mlp(stacked=True), one matmul of 3× the rows, equals the per-stream form to round-off."""
    vf, params = _ppo_value_fn("tanh", 4, False)
    s, ds = _data(4, 40, 5, jnp.float32)
    a = nets.taylor_mlp(params, "tanh", s, ds)
    b = nets.taylor_mlp(params, "tanh", s, ds, stacked=True)
    for x, y in zip(a, b):
        assert _rel(x, y) < 2e-5
    c = nets.taylor_mlp(params, "tanh", s, ds, second_order=False, stacked=True)
    assert c[2] is None and _rel(c[1], a[1]) < 2e-5


# ----------------------------------------------------------------------------- float64

def _mlp64(layers, act, x):
    """The same MLP as a plain float64 function (flax's Dense computes in float32)."""
    h = x
    for i, layer in enumerate(layers):
        h = h @ layer["kernel"] + layer["bias"]
        if i < len(layers) - 1:
            h = nets.ACTIVATIONS[act](h)
    return h[..., 0]


@pytest.mark.parametrize("act", ACTS)
def test_fused_pass_equals_nested_jvp_float64(act):
    """In float64 the two agree to ~1e-14 in values and in the parameter gradient (tolerance 1e-11:
    the same sums as in float32, ε = 1.1e-16, with the cancellations of σ″ and of the loss's
    residuals; an error of form would show at O(1))."""
    with jax.enable_x64(True):
        n = 4
        critic = nets.Critic((24, 16), act)
        p32 = critic.init(jax.random.PRNGKey(11), jnp.zeros(n))
        params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), p32)
        s, ds = _data(n, 48, 12, jnp.float64)
        v, d1, d2 = nets.taylor_mlp(params, act, s, ds)
        layers = nets.dense_layers(params)
        rv, r1, r2 = _nested(lambda x: _mlp64(layers, act, x), s, ds)
        assert v.dtype == jnp.float64
        assert _rel(v, rv) < 1e-11 and _rel(d1, r1) < 1e-11
        assert (np.all(np.asarray(d2) == 0.0) if act == "relu" else _rel(d2, r2) < 1e-11)
        target = jnp.asarray(np.random.default_rng(13).normal(size=48))

        def fused(p):
            a, b, c = nets.taylor_mlp(p, act, s, ds)
            return jnp.mean((b + 0.5 * c - target) ** 2) + jnp.mean((a - target) ** 2)

        def nested(p):
            ls = nets.dense_layers(p)
            a, b, c = _nested(lambda x: _mlp64(ls, act, x), s, ds)
            return jnp.mean((b + 0.5 * c - target) ** 2) + jnp.mean((a - target) ** 2)

        assert _tree_rel(jax.grad(fused)(params), jax.grad(nested)(params)) < 1e-11


# ----------------------------------------------------------------------------- the losses use it

@pytest.mark.parametrize("name", ["beta-dtd", "beta-naive-dtd", "beta-iv-dtd"])
def test_ppo_critics_default_to_the_fused_pass_and_match_the_reference(name):
    """The registry's PPO critics: the default mode (auto → fused for PPO's value function) gives
    the nested-jvp mode's loss and gradient (float32, tolerance as above), and a value function
    without a fused pass still works (auto falls back to the nested jvp)."""
    vf, params = _ppo_value_fn("tanh", 3, True)
    r = np.random.default_rng(21)
    s, ds = _data(3, 32, 22, jnp.float32)
    batch = {"obs": s, "next_obs": s + ds, "prev_obs": s - ds[::-1], "reward": jnp.asarray(r.normal(size=32), jnp.float32),
             "terminal": jnp.zeros(32), "successor": jnp.asarray(r.uniform(size=32) > 0.2, jnp.float32),
             "prev_successor": jnp.ones(32), "target": jnp.asarray(r.normal(size=32), jnp.float32)}
    loss = L.get(name, 0.6)

    def f(mode, value_fn=vf):
        return jax.value_and_grad(lambda p: loss(value_fn, p, batch, discount=0.99, mode=mode)[0])(params)

    (lf, gf), (lr, gr) = f("auto"), f("forward-over-forward")
    assert _rel(lf, lr) < 2e-5 and _tree_rel(gf, gr) < 2e-5
    plain = lambda p, x: vf(p, x)  # noqa: E731  (no taylor attribute)
    (lp, gp) = f("auto", plain)
    assert _rel(lp, lr) < 2e-5 and _tree_rel(gp, gr) < 2e-5
    fused = L.LOSSES["beta-dtd"].fused
    lfu = fused(vf, params, batch, discount=0.99, beta=0.6)[0]
    lfr = fused(vf, params, batch, discount=0.99, beta=0.6, mode="forward-over-forward")[0]
    assert _rel(lfu, lfr) < 2e-5


def test_ds_is_a_constant_of_the_fused_pass():
    """Δs = s′ − s carries no gradient (DESIGN.md §6): the prediction's derivative with respect to
    s′ through Δs is zero in the fused mode, as in the nested one."""
    vf, params = _ppo_value_fn("tanh", 3, False)
    s, ds = _data(3, 8, 31, jnp.float32)
    for mode in ("fused", "forward-over-forward"):
        g = jax.grad(lambda sn: jnp.sum(L.dtd_prediction(vf, params, s, sn - s, mode=mode)))(s + ds)
        assert np.all(np.asarray(g) == 0.0)


def test_fused_mode_needs_a_fused_value_function():
    s, ds = _data(2, 4, 0, jnp.float32)
    with pytest.raises(ValueError, match="mode='fused' needs a value function with a fused Taylor pass"):
        L.dtd_prediction(lambda p, x: jnp.sum(x**2), None, s, ds, mode="fused")
    with pytest.raises(ValueError, match="mode must be one of"):
        L.dtd_prediction(lambda p, x: jnp.sum(x**2), None, s, ds, mode="jet")
