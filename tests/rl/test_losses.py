"""rl.losses: the Table 1 formulas against independent jax.hessian references, masks, mixing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rl import losses

B, N = 7, 3
DISCOUNT = float(np.exp(-0.5 * 0.1))  # γ = 0.5, Δt = 0.1


def quadratic_v(params, s):
    return s @ params["P"] @ s + params["q"] @ s + params["c"]


def mlp_v(params, s):
    h = jnp.tanh(params["W1"] @ s + params["b1"])
    return params["w2"] @ h + jnp.sin(s).sum() * params["c"]


def _params(kind, seed=0):
    r = np.random.default_rng(seed)
    if kind == "quadratic":
        A = r.normal(size=(N, N))
        return {"P": jnp.asarray(A + A.T), "q": jnp.asarray(r.normal(size=N)), "c": jnp.asarray(0.3)}
    return {"W1": jnp.asarray(r.normal(size=(5, N))), "b1": jnp.asarray(r.normal(size=5)),
            "w2": jnp.asarray(r.normal(size=5)), "c": jnp.asarray(0.7)}


def _batch(seed=1, **overrides):
    r = np.random.default_rng(seed)
    s = r.normal(size=(B, N))
    batch = {"obs": jnp.asarray(s), "next_obs": jnp.asarray(s + 0.3 * r.normal(size=(B, N))),
             "reward": jnp.asarray(r.normal(size=B)), "terminal": jnp.zeros(B), "successor": jnp.ones(B)}
    batch.update({k: jnp.asarray(v) for k, v in overrides.items()})
    return batch


def _reference_prediction(value_fn, params, s, ds, second_order=True):
    """∇V·Δs + ½ΔsᵀHΔs with the full Hessian from jax.hessian (independent of the HVP code)."""
    out = []
    for si, di in zip(np.asarray(s), np.asarray(ds)):
        g = jax.grad(value_fn, argnums=1)(params, jnp.asarray(si))
        h = jax.hessian(value_fn, argnums=1)(params, jnp.asarray(si))
        out.append(float(g @ di + (0.5 * di @ h @ di if second_order else 0.0)))
    return np.array(out)


def _public_code_prediction(value_fn, params, s, s_next):
    """The public code's bug (DESIGN.md §6): Δs recomputed from the differentiated state, giving
    ∇V·Δs + ½(ΔsᵀHΔs − ∇V·Δs)."""
    def row(si, sn):
        g = jax.grad(value_fn, argnums=1)(params, si)
        inner = lambda x: jax.grad(value_fn, argnums=1)(params, x) @ (sn - x)
        return g @ (sn - si) + 0.5 * jax.grad(inner)(si) @ (sn - si)
    return np.asarray(jax.vmap(row)(s, s_next))


@pytest.fixture(autouse=True)
def _x64():
    # float64 so that formula checks can use tight tolerances (1e-10 relative).
    with jax.enable_x64(True):
        yield


@pytest.mark.parametrize("mode", ["forward-over-forward", "forward-over-reverse"])
@pytest.mark.parametrize("kind,fn", [("quadratic", quadratic_v), ("mlp", mlp_v)])
@pytest.mark.parametrize("second_order", [True, False])
def test_dtd_prediction_matches_full_hessian(kind, fn, second_order, mode):
    params, batch = _params(kind), _batch()
    ds = batch["next_obs"] - batch["obs"]
    got = losses.dtd_prediction(fn, params, batch["obs"], ds, second_order=second_order, mode=mode)
    want = _reference_prediction(fn, params, batch["obs"], ds, second_order)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("kind,fn", [("quadratic", quadratic_v), ("mlp", mlp_v)])
def test_dtd_prediction_is_not_the_public_code_formula(kind, fn):
    # If Δs were differentiated the result would be the public code's ΔsᵀHΔs − ∇V·Δs term;
    # the two differ by ½∇V·Δs, which is O(1) for these random V and Δs.
    params, batch = _params(kind), _batch()
    ds = batch["next_obs"] - batch["obs"]
    got = np.asarray(losses.dtd_prediction(fn, params, batch["obs"], ds))
    bug = _public_code_prediction(fn, params, batch["obs"], batch["next_obs"])
    first = np.asarray(losses.dtd_prediction(fn, params, batch["obs"], ds, second_order=False))
    np.testing.assert_allclose(got - bug, 0.5 * first, rtol=1e-9, atol=1e-12)
    assert np.max(np.abs(got - bug)) > 1e-2


@pytest.mark.parametrize("mode", ["forward-over-forward", "forward-over-reverse"])
def test_dtd_prediction_treats_ds_as_a_constant(mode):
    # Differentiating the prediction with respect to Δs must give zero (stop_gradient): Δs is data.
    params, batch = _params("mlp"), _batch()
    ds = batch["next_obs"] - batch["obs"]
    g = jax.grad(lambda d: losses.dtd_prediction(mlp_v, params, batch["obs"], d, mode=mode).sum())(ds)
    np.testing.assert_array_equal(np.asarray(g), 0.0)


def test_dtd_prediction_rejects_unknown_mode():
    params, batch = _params("mlp"), _batch()
    with pytest.raises(ValueError, match="mode must be one of"):
        losses.dtd_prediction(mlp_v, params, batch["obs"], batch["obs"], mode="hessian")


@pytest.mark.parametrize("kind,fn", [("quadratic", quadratic_v), ("mlp", mlp_v)])
def test_dtd_loss_and_parameter_gradient(kind, fn):
    params, batch = _params(kind), _batch()
    s, sn, r = (np.asarray(batch[k]) for k in ("obs", "next_obs", "reward"))
    pred = _reference_prediction(fn, params, s, sn - s)
    vnext = np.array([float(fn(params, jnp.asarray(x))) for x in sn])
    target = -r - np.log(DISCOUNT) * vnext
    loss, metrics = losses.dtd(fn, params, batch, discount=DISCOUNT)
    np.testing.assert_allclose(float(loss), np.mean((pred - target) ** 2), rtol=1e-10)
    np.testing.assert_allclose(float(metrics["target_mean"]), target.mean(), rtol=1e-10)

    # Semi-gradient: d/dθ mean((pred_θ − target)²) with the target held fixed and the
    # prediction from an explicit full Hessian.
    def ref_loss(p):
        def row(si, di):
            g = jax.grad(fn, argnums=1)(p, si)
            h = jax.hessian(fn, argnums=1)(p, si)
            return g @ di + 0.5 * di @ h @ di
        pr = jax.vmap(row)(jnp.asarray(s), jnp.asarray(sn - s))
        return jnp.mean((pr - jnp.asarray(target)) ** 2)

    got = jax.grad(lambda p: losses.dtd(fn, p, batch, discount=DISCOUNT)[0])(params)
    want = jax.grad(ref_loss)(params)
    for k in params:
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-9, atol=1e-12)


def test_dtd_target_state_current_bootstraps_from_s():
    params, batch = _params("mlp"), _batch()
    s, r = np.asarray(batch["obs"]), np.asarray(batch["reward"])
    v = np.array([float(mlp_v(params, jnp.asarray(x))) for x in s])
    _, m = losses.dtd(mlp_v, params, batch, discount=DISCOUNT, target_state="current")
    np.testing.assert_allclose(float(m["target_mean"]), np.mean(-r - np.log(DISCOUNT) * v), rtol=1e-10)
    with pytest.raises(ValueError, match="target_state"):
        losses.dtd(mlp_v, params, batch, discount=DISCOUNT, target_state="previous")


def test_naive_dtd_formula_and_gradient_flows_through_v_only():
    params, batch = _params("mlp"), _batch()
    s, sn, r = (np.asarray(batch[k]) for k in ("obs", "next_obs", "reward"))
    v = np.array([float(mlp_v(params, jnp.asarray(x))) for x in s])
    target = r + _reference_prediction(mlp_v, params, s, sn - s)
    loss, _ = losses.naive_dtd(mlp_v, params, batch, discount=DISCOUNT)
    gamma_dt = -np.log(DISCOUNT)
    np.testing.assert_allclose(float(loss), np.mean((gamma_dt * v - target) ** 2), rtol=1e-10)

    tgt = jnp.asarray(target)
    want = jax.grad(lambda p: jnp.mean((gamma_dt * jax.vmap(lambda x: mlp_v(p, x))(jnp.asarray(s)) - tgt) ** 2))(params)
    got = jax.grad(lambda p: losses.naive_dtd(mlp_v, p, batch, discount=DISCOUNT)[0])(params)
    for k in params:
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-9, atol=1e-12)


def test_td_formula_terminal_and_precomputed_target():
    params = _params("mlp")
    terminal = np.array([0, 1, 0, 0, 1, 0, 0], float)
    batch = _batch(terminal=terminal, successor=1.0 - terminal)
    s, sn, r = (np.asarray(batch[k]) for k in ("obs", "next_obs", "reward"))
    v = np.array([float(mlp_v(params, jnp.asarray(x))) for x in s])
    vn = np.array([float(mlp_v(params, jnp.asarray(x))) for x in sn])
    want = np.mean((v - (r + DISCOUNT * (1 - terminal) * vn)) ** 2)  # terminal rows: target r, still counted
    np.testing.assert_allclose(float(losses.td(mlp_v, params, batch, discount=DISCOUNT)[0]), want, rtol=1e-10)

    target = np.arange(B, dtype=float)
    with_target = dict(batch, target=jnp.asarray(target), successor=jnp.zeros(B))
    np.testing.assert_allclose(float(losses.td(mlp_v, params, with_target, discount=DISCOUNT)[0]),
                               np.mean((v - target) ** 2), rtol=1e-10)


def test_masks_remove_non_successor_rows():
    # Rows 2 and 5 cross a reset: their next_obs is garbage (NaN). Masked losses must equal the
    # losses on the valid rows alone, with no NaN leaking in.
    params = _params("mlp")
    successor = np.ones(B)
    successor[[2, 5]] = 0.0
    batch = _batch()
    nxt = np.asarray(batch["next_obs"]).copy()
    nxt[[2, 5]] = np.nan
    masked = dict(batch, next_obs=jnp.asarray(nxt), successor=jnp.asarray(successor))
    keep = successor > 0
    valid = {k: v[keep] for k, v in batch.items()}
    for name in ("td", "naive-dtd", "dtd"):
        fn = losses.get(name)
        got, m = fn(mlp_v, params, masked, discount=DISCOUNT)
        want, _ = fn(mlp_v, params, valid, discount=DISCOUNT)
        np.testing.assert_allclose(float(got), float(want), rtol=1e-10, err_msg=name)
        np.testing.assert_allclose(float(m["valid_fraction"]), 5 / 7)
        g = jax.grad(lambda p: fn(mlp_v, p, masked, discount=DISCOUNT)[0])(params)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(g)), name
    empty = dict(batch, successor=jnp.zeros(B))
    assert float(losses.dtd(mlp_v, params, empty, discount=DISCOUNT)[0]) == 0.0


def test_beta_mixing():
    params, batch = _params("mlp"), _batch()
    l_td = float(losses.td(mlp_v, params, batch, discount=DISCOUNT)[0])
    l_dtd = float(losses.dtd(mlp_v, params, batch, discount=DISCOUNT)[0])
    l_naive = float(losses.naive_dtd(mlp_v, params, batch, discount=DISCOUNT)[0])
    for beta in (0.0, 0.3, 1.0):
        got, m = losses.get("beta-dtd", beta)(mlp_v, params, batch, discount=DISCOUNT)
        np.testing.assert_allclose(float(got), (1 - beta) * l_td + beta * l_dtd, rtol=1e-12)
        got, _ = losses.get("beta-naive-dtd", beta)(mlp_v, params, batch, discount=DISCOUNT)
        np.testing.assert_allclose(float(got), (1 - beta) * l_td + beta * l_naive, rtol=1e-12)
    assert {"loss", "beta", "td/loss", "dtd/loss"} <= set(m)
    # β = 0 is TD, gradient included; options go to the loss that takes them.
    g0 = jax.grad(lambda p: losses.get("beta-dtd", 0.0)(mlp_v, p, batch, discount=DISCOUNT, second_order=False)[0])(params)
    gt = jax.grad(lambda p: losses.td(mlp_v, p, batch, discount=DISCOUNT)[0])(params)
    for k in params:
        np.testing.assert_allclose(np.asarray(g0[k]), np.asarray(gt[k]), rtol=1e-12, atol=1e-15)
    with pytest.raises(TypeError, match="neither"):
        losses.get("beta-dtd", 0.5)(mlp_v, params, batch, discount=DISCOUNT, typo=1)


def test_scaled():
    params, batch = _params("mlp"), _batch()
    l, _ = losses.dtd(mlp_v, params, batch, discount=DISCOUNT)
    l2, m = losses.scaled(losses.dtd, 100.0)(mlp_v, params, batch, discount=DISCOUNT, second_order=True)
    np.testing.assert_allclose(float(l2), 100.0 * float(l), rtol=1e-12)
    assert float(m["loss"]) == float(l2)
    with pytest.raises(ValueError, match="factor"):
        losses.scaled(losses.td, 0.0)


@pytest.mark.parametrize("beta", [-0.1, 1.5, float("nan")])
def test_bad_beta(beta):
    with pytest.raises(ValueError, match="beta"):
        losses.get("beta-dtd", beta)
    with pytest.raises(ValueError, match="beta"):
        losses.mix(losses.td, losses.dtd, beta)


def test_bad_names_and_discount():
    with pytest.raises(ValueError, match="valid names: td, naive-dtd, dtd, beta-dtd, beta-naive-dtd"):
        losses.get("gae")
    with pytest.raises(ValueError, match="needs beta"):
        losses.get("beta-dtd")
    with pytest.raises(ValueError, match="beta applies only"):
        losses.get("td", 0.5)
    params, batch = _params("mlp"), _batch()
    for bad in (0.0, 1.0, 1.2):
        with pytest.raises(ValueError, match="discount"):
            losses.td(mlp_v, params, batch, discount=bad)
    with pytest.raises(ValueError, match="shape"):
        losses.dtd_prediction(mlp_v, params, batch["obs"], batch["obs"][:, :2])


def test_losses_jit_with_traced_discount():
    params, batch = _params("mlp"), _batch()
    f = jax.jit(lambda p, d: losses.dtd(mlp_v, p, batch, discount=d)[0])
    np.testing.assert_allclose(float(f(params, DISCOUNT)), float(losses.dtd(mlp_v, params, batch, discount=DISCOUNT)[0]), rtol=1e-12)


# ----------------------------------------------------------------------------- unbiased dTD variants

def _hand_residual(params, s, ds, r, discount):
    """δ = r + ∇V·Δs + ½ΔsᵀHΔs + log(γ_d)V(s) for the quadratic V = sᵀPs + q·s + c, by hand:
    ∇V = (P + Pᵀ)s + q, H = P + Pᵀ (jnp so that it can be differentiated as a reference)."""
    P, q, c = params["P"], params["q"], params["c"]
    sym = P + P.T
    v = jnp.einsum("bi,ij,bj->b", s, P, s) + s @ q + c
    grad_ds = jnp.einsum("bi,ij,bj->b", ds, sym, s) + ds @ q
    return r + grad_ds + 0.5 * jnp.einsum("bi,ij,bj->b", ds, sym, ds) + jnp.log(discount) * v


def _full_batch(seed=1, **overrides):
    r = np.random.default_rng(seed + 10)
    batch = _batch(seed)
    s = np.asarray(batch["obs"])
    extra = {"prev_obs": s - 0.3 * r.normal(size=(B, N)), "prev_successor": np.ones(B),
             "next_obs2": s + 0.3 * r.normal(size=(B, N)), "reward2": r.normal(size=B), "successor2": np.ones(B),
             "drift": 0.1 * r.normal(size=(B, N))}
    a = r.normal(size=(B, N, N))
    extra["diffusion"] = 0.1 * (np.einsum("bij,bkj->bik", a, a) + np.eye(N))
    batch.update({k: jnp.asarray(v) for k, v in extra.items()})
    batch.update({k: jnp.asarray(v) for k, v in overrides.items()})
    return batch


def _assert_loss_and_gradient(loss_fn, fn, params, batch, ref):
    """loss_fn's value and parameter gradient equal those of the reference ``ref(params)``."""
    np.testing.assert_allclose(float(loss_fn(fn, params, batch, discount=DISCOUNT)[0]), float(ref(params)), rtol=1e-10)
    got = jax.grad(lambda p: loss_fn(fn, p, batch, discount=DISCOUNT)[0])(params)
    want = jax.grad(ref)(params)
    for k in params:
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-9, atol=1e-12, err_msg=k)
    return got


def test_iv_dtd_value_and_gradient_by_hand():
    params, batch = _params("quadratic"), _full_batch()
    s, sn, sp, r = (batch[k] for k in ("obs", "next_obs", "prev_obs", "reward"))
    delta = _hand_residual(params, s, sn - s, r, DISCOUNT)

    def ref(p):
        z = _hand_residual(p, s, s - sp, jnp.zeros(B), DISCOUNT)
        return jnp.mean(jax.lax.stop_gradient(delta) * z)

    got = _assert_loss_and_gradient(losses.iv_dtd, quadratic_v, params, batch, ref)
    _, m = losses.iv_dtd(quadratic_v, params, batch, discount=DISCOUNT)
    np.testing.assert_allclose(float(m["residual_sq"]), float(jnp.mean(delta**2)), rtol=1e-10)
    # the level is learned: ∂θz carries log(γ_d)·∂θV, so the constant gets the gradient log(γ_d)·mean(δ)
    np.testing.assert_allclose(float(got["c"]), np.log(DISCOUNT) * float(jnp.mean(delta)), rtol=1e-10)


def test_ds_dtd_value_and_gradient_through_both_factors():
    params, batch = _params("quadratic"), _full_batch()
    s, sn, s2 = batch["obs"], batch["next_obs"], batch["next_obs2"]

    def ref(p):
        return jnp.mean(_hand_residual(p, s, sn - s, batch["reward"], DISCOUNT)
                        * _hand_residual(p, s, s2 - s, batch["reward2"], DISCOUNT))

    _assert_loss_and_gradient(losses.ds_dtd, quadratic_v, params, batch, ref)


@pytest.mark.parametrize("kind,fn", [("quadratic", quadratic_v), ("mlp", mlp_v)])
def test_oracle_dtd_is_the_generator_with_a_full_hessian(kind, fn):
    params, batch = _params(kind), _full_batch()
    s, sn, r = batch["obs"], batch["next_obs"], batch["reward"]

    def ref(p):
        def row(si, mu, dd):
            return jax.grad(fn, argnums=1)(p, si) @ mu + 0.5 * jnp.sum(dd * jax.hessian(fn, argnums=1)(p, si))
        pred = jax.vmap(row)(s, batch["drift"], batch["diffusion"])
        target = -r - jnp.log(DISCOUNT) * jax.lax.stop_gradient(jax.vmap(lambda x: fn(p, x))(sn))
        return jnp.mean((pred - target) ** 2)

    _assert_loss_and_gradient(losses.oracle_dtd, fn, params, batch, ref)


@pytest.mark.parametrize("name,key", [("iv-dtd", "prev_obs"), ("ds-dtd", "next_obs2"), ("ds-dtd", "next_obs")])
@pytest.mark.parametrize("mode", ["forward-over-forward", "forward-over-reverse"])
def test_increments_are_constants(name, key, mode):
    # The states s_{t−1}, s′₁, s′₂ enter only through Δs, which is data (stop_gradient): the loss
    # has no derivative with respect to them, so the Hessian term is ΔsᵀHΔs (DESIGN.md §4, §6).
    params, batch = _params("mlp"), _full_batch()
    fn = losses.get(name)
    g = jax.grad(lambda x: fn(mlp_v, params, dict(batch, **{key: x}), discount=DISCOUNT, mode=mode)[0])(batch[key])
    np.testing.assert_array_equal(np.asarray(g), 0.0)


@pytest.mark.parametrize("mode", ["forward-over-forward", "forward-over-reverse"])
def test_iv_and_ds_dtd_agree_with_a_full_hessian_on_an_mlp(mode):
    # The O(n) directional derivatives (one jvp-of-jvp or one HVP per row) against jax.hessian.
    params, batch = _params("mlp"), _full_batch()
    s = batch["obs"]
    k = np.log(DISCOUNT)
    v = np.array([float(mlp_v(params, x)) for x in s])

    def resid(ds, r):
        return r + _reference_prediction(mlp_v, params, s, ds) + k * v

    d1 = resid(batch["next_obs"] - s, batch["reward"])
    d2 = resid(batch["next_obs2"] - s, batch["reward2"])
    z = resid(s - batch["prev_obs"], np.zeros(B))
    np.testing.assert_allclose(float(losses.iv_dtd(mlp_v, params, batch, discount=DISCOUNT, mode=mode)[0]),
                               np.mean(d1 * z), rtol=1e-10)
    np.testing.assert_allclose(float(losses.ds_dtd(mlp_v, params, batch, discount=DISCOUNT, mode=mode)[0]),
                               np.mean(d1 * d2), rtol=1e-10)


@pytest.mark.parametrize("name,mask_key,poisoned", [
    ("iv-dtd", "prev_successor", "prev_obs"), ("iv-dtd", "successor", "next_obs"),
    ("ds-dtd", "successor2", "next_obs2"), ("ds-dtd", "successor", "next_obs"),
    ("oracle-dtd", "successor", "next_obs"), ("beta-iv-dtd", "prev_successor", "prev_obs"),
])
def test_new_losses_mask_rows(name, mask_key, poisoned):
    # Rows 2 and 5 have no valid pair: their partner state is NaN. The masked loss must equal the
    # loss on the other rows alone, with a finite gradient.
    params = _params("mlp")
    batch = _full_batch()
    mask = np.ones(B)
    mask[[2, 5]] = 0.0
    bad = np.asarray(batch[poisoned]).copy()
    bad[[2, 5]] = np.nan
    masked = dict(batch, **{mask_key: jnp.asarray(mask), poisoned: jnp.asarray(bad)})
    if mask_key == "successor":
        masked["terminal"] = jnp.zeros(B)
    valid = {k: v[mask > 0] for k, v in batch.items()}
    fn = losses.get(name, 0.4 if losses.spec(name).takes_beta else None)
    if name == "beta-iv-dtd":
        # TD still counts every row whose s′ is a successor; compare the iv part alone
        got = fn(mlp_v, params, masked, discount=DISCOUNT)[1]["iv_dtd/loss"]
        want = losses.iv_dtd(mlp_v, params, valid, discount=DISCOUNT)[0]
    else:
        got, want = fn(mlp_v, params, masked, discount=DISCOUNT)[0], fn(mlp_v, params, valid, discount=DISCOUNT)[0]
    np.testing.assert_allclose(float(got), float(want), rtol=1e-10, err_msg=name)
    g = jax.grad(lambda p: fn(mlp_v, p, masked, discount=DISCOUNT)[0])(params)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(g)), name
    empty = dict(batch, **{mask_key: jnp.zeros(B)})
    if name != "beta-iv-dtd":
        assert float(fn(mlp_v, params, empty, discount=DISCOUNT)[0]) == 0.0


def test_beta_iv_dtd_mixes_td_and_iv_dtd():
    params, batch = _params("mlp"), _full_batch()
    l_td = float(losses.td(mlp_v, params, batch, discount=DISCOUNT)[0])
    l_iv = float(losses.iv_dtd(mlp_v, params, batch, discount=DISCOUNT)[0])
    got, m = losses.get("beta-iv-dtd", 0.3)(mlp_v, params, batch, discount=DISCOUNT, second_order=True)
    np.testing.assert_allclose(float(got), 0.7 * l_td + 0.3 * l_iv, rtol=1e-12)
    assert {"td/loss", "iv_dtd/loss", "iv_dtd/residual_sq"} <= set(m)


def test_registry_lists_the_new_losses():
    want = {"iv-dtd": ("previous", False, False), "ds-dtd": ("two-successors", False, False),
            "oracle-dtd": ("model", False, False), "beta-iv-dtd": ("previous", True, True)}
    for name, (needs, takes_beta, ppo) in want.items():
        s = losses.spec(name)
        assert (s.needs, s.takes_beta, s.ppo_critic) == (needs, takes_beta, ppo), name
    assert "beta-iv-dtd" in losses.critic_names() and "iv-dtd" not in losses.critic_names()
    assert losses.TARGET_STATES == ("next", "current")


@pytest.mark.parametrize("name,drop,match", [
    ("iv-dtd", "prev_obs", "s_{t−1}"), ("ds-dtd", "next_obs2", "simulator that can branch"),
    ("oracle-dtd", "diffusion", "μ̄Δt and DΔt"),
])
def test_missing_keys_are_named(name, drop, match):
    params, batch = _params("mlp"), _full_batch()
    batch.pop(drop)
    with pytest.raises(ValueError, match=drop):
        losses.get(name)(mlp_v, params, batch, discount=DISCOUNT)
    with pytest.raises(ValueError, match=match):
        losses.get(name)(mlp_v, params, batch, discount=DISCOUNT)
