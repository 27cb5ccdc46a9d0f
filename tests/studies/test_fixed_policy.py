"""The fixed-policy critic study (issue 28 item 1): the closed-form V^π of the lq chain with process
noise against Monte Carlo (float64), the chain's increments, the paired/Holm columns, user errors
(one line, exit 2), the key streams, and (slow) a tiny run end to end that resumes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from studies.cli.main import main
from studies.fixed_policy import FixedPolicyConfig, run, sde
from studies.fixed_policy.compute import DATA, INIT, HELD_OUT, MONTE_CARLO, key_for, plan
from studies.fixed_policy.tables import make_tables, paired_rows

pytestmark = pytest.mark.usefixtures("float64")  # float64 for this module only (conftest.py)


# ----------------------------------------------------------------------------- the closed form

def _mc_chain_values(lq, eta, dt, states, paths, horizon, seed):
    """Monte-Carlo discounted returns of the chain of studies.fixed_policy.sde (its module doc),
    written again here in NumPy float64: a = −Ks + ξ_a, r = ρ(s, a)Δt,
    s′ = s + (As + Ba)Δt + σ√Δt ξ + ηςξ′. Returns (mean (m,), s.e. (m,))."""
    rng = np.random.default_rng(seed)
    m, d = states.shape
    k = lq.action_dim
    kick = eta * sde.noise_scale(lq)
    chol_a = np.linalg.cholesky(lq.action_cov)
    s = np.repeat(states[:, None, :], paths, axis=1)  # (m, R, d)
    g = np.zeros((m, paths))
    gd = math.exp(-lq.discount_rate * dt)
    w = 1.0
    for _ in range(horizon):
        a = -s @ lq.K.T + rng.standard_normal((m, paths, k)) @ chol_a.T
        r = -(np.einsum("mpi,ij,mpj->mp", s, lq.Q, s) + np.einsum("mpi,ij,mpj->mp", a, lq.R, a)) * dt
        g += w * r
        w *= gd
        s = (s + (s @ lq.A.T + a @ lq.B.T) * dt + math.sqrt(dt) * rng.standard_normal(s.shape) @ lq.sigma.T
             + kick * rng.standard_normal(s.shape))
    return g.mean(axis=1), g.std(axis=1, ddof=1) / math.sqrt(paths)


def test_process_noise_shifts_v_by_the_closed_form_constant():
    """P does not change and c moves by tr(D_η P)/γ = (ης)² tr P/(γΔt) (exact algebra: 1e-9)."""
    lq = sde.base_lq(3)
    for eta in (0.01, 0.1):
        noisy = sde.noisy_lq(lq, eta, 0.01)
        shift = sde.value_shift(lq, sde.extra_diffusion(lq, eta, 0.01))
        assert np.allclose(noisy.P, lq.P, rtol=0, atol=1e-10)
        assert noisy.c - lq.c == pytest.approx(shift, rel=1e-9)
        assert shift == pytest.approx((eta * sde.noise_scale(lq)) ** 2 * np.trace(lq.P) / 0.01, rel=1e-9)
        assert shift < 0  # noise costs reward (P negative definite)


def test_closed_form_v_with_process_noise_matches_monte_carlo():
    """Monte Carlo of the noisy chain (float64, 4000 paths, horizon 1400 steps: γ_d^H = e^{-14}) at 6
    states of lq:d=3 with η = 0.1, Δt = 0.01, against (1) the chain's own exact value (discrete
    Lyapunov: equal in law, within 4 s.e. + the truncated tail e^{-14}·|V|), and (2) the continuous
    V^π = V_0 + tr(D_η P)/γ (within 4 s.e. + the O(Δt) gap between chain and continuum, measured by
    the closed forms themselves and required below 2 %). The noise shift is far outside these
    tolerances (checked), so the test could fail on a wrong shift."""
    lq, eta, dt = sde.base_lq(3), 0.1, 0.01
    noisy = sde.noisy_lq(lq, eta, dt)
    states = sde.stationary_states(noisy, 6, seed=3)
    mc, se = _mc_chain_values(lq, eta, dt, states, paths=4000, horizon=1400, seed=11)
    p_chain, c_chain = noisy.euler_chain_value(dt)
    chain = np.einsum("mi,ij,mj->m", states, p_chain, states) + c_chain
    exact = noisy.value(states)
    tail = math.exp(-14.0) * np.abs(exact)
    assert np.all(np.abs(mc - chain) <= 4 * se + tail), (mc, chain, se)
    gap = np.abs(chain - exact)
    assert np.max(gap / np.abs(exact)) < 0.02
    assert np.all(np.abs(mc - exact) <= 4 * se + gap + tail), (mc, exact, se)
    shift = abs(sde.value_shift(lq, sde.extra_diffusion(lq, eta, dt)))
    assert np.all(shift > 4 * se + gap + tail)


def test_the_study_chain_has_the_noise_covariance():
    """sde.rollout's increments: E[(s′ − s − A_cl s Δt)(…)ᵀ] = (σσᵀ + D_η)Δt + BΣ_aBᵀΔt² (64 envs ×
    2000 steps of lq:d=3, float32: the sample covariance's relative error is about √(2/128000) ≈ 0.4 %
    per entry; 3 % of the largest entry allows float32 round-off of the increments)."""
    import jax

    lq, eta, dt = sde.base_lq(3), 0.1, 0.01
    params = sde.ChainParams.make(lq, eta, dt)
    traj = jax.jit(lambda k: sde.rollout(params, k, 64, 2000))(jax.random.PRNGKey(0))
    s = np.asarray(traj["obs"], np.float64).reshape(-1, 3)
    s2 = np.asarray(traj["final_obs"], np.float64).reshape(-1, 3)
    noise = s2 - s - s @ lq.closed_loop.T * dt
    expected = (lq.diffusion_matrix + sde.extra_diffusion(lq, eta, dt)) * dt + lq.B @ lq.action_cov @ lq.B.T * dt ** 2
    cov = noise.T @ noise / noise.shape[0]
    assert np.max(np.abs(cov - expected)) < 0.03 * np.max(np.abs(expected)), (cov, expected)


# ----------------------------------------------------------------------------- tables

def _rows(ratios: dict, seeds: int = 10, noise=(0.0, 0.1)):
    """Synthetic per-seed rows: td's error e_k, each β critic's e_k·ratio·(1 + small seed noise)."""
    rng = np.random.default_rng(0)
    rows = []
    for eta in noise:
        base = 0.2 * np.exp(0.3 * rng.standard_normal(seeds))
        for critic, settings, ratio in [("td", "own", 1.0), *[(c, s, r) for (c, s), r in ratios.items()]]:
            wiggle = 1.0 if critic == "td" else np.exp(0.02 * rng.standard_normal(seeds))
            for k in range(seeds):
                e = float(base[k] * ratio * (wiggle if np.isscalar(wiggle) else wiggle[k]))
                rows.append(dict(env="lq:d=3", noise=eta, critic=critic, settings=settings, seed=k,
                                 relative_error=e, rmse=3 * e, relative_error_centred=2 * e))
    return rows


def test_paired_columns_and_holm_over_the_env_family():
    """A 20 % better β-dTD is found (paired: the seed spread of 30 % cancels), a null β-naive-dTD is
    not; the family is the env's comparisons (4 here), p_holm ≥ p, and the interval is at the
    Bonferroni level 1 − 0.05/4."""
    rows = _rows({("beta-dtd", "own"): 0.8, ("beta-naive-dtd", "own"): 1.0})
    paired = {(r["critic"], r["noise"]): r for r in paired_rows(rows)}
    assert len(paired) == 4
    for r in paired.values():
        for col in ("ratio", "ratio_low", "ratio_high", "p", "p_holm", "family", "family_size", "verdict",
                    "rmse_ratio", "centred_ratio", "interval_level"):
            assert col in r
        assert r["family_size"] == 4 and r["p_holm"] >= r["p"] - 1e-15
        assert r["interval_level"] == pytest.approx(1 - 0.05 / 4)
    better = paired[("beta-dtd", 0.1)]
    assert better["verdict"] == "β closer" and better["ratio_high"] < 1 and better["ratio"] == pytest.approx(0.8, rel=0.03)
    assert paired[("beta-naive-dtd", 0.0)]["verdict"] == "not distinguished"
    tables = make_tables(rows, [])
    assert tables["power"] and tables["power"][0]["seeds_needed"] >= 2


# ----------------------------------------------------------------------------- config, keys, CLI

def test_key_streams_do_not_collide_for_any_base_seed():
    """Data, initialisation, held-out and Monte-Carlo keys are distinct streams (purpose folded first),
    for base seeds 0, 1 and 2 and the first seeds/noise indices."""
    import jax

    seen = set()
    for base in (0, 1, 2):
        cfg = FixedPolicyConfig.quick(seed=base)
        for purpose in (DATA, INIT, HELD_OUT, MONTE_CARLO):
            for j in range(3):
                for k in range(4):
                    key = tuple(np.asarray(jax.random.key_data(key_for(cfg, purpose, 7, j, k))).tolist())
                    assert key not in seen
                    seen.add(key)


def test_the_plan_puts_the_headline_comparisons_first():
    cfg = FixedPolicyConfig.quick(envs=("lq:d=3", "lq:d=2"), critics=("td", "beta-dtd", "beta-naive-dtd"),
                                  settings=("own", "td"))
    grid = plan(cfg)
    assert grid[:4] == [("lq:d=2", "td", "own"), ("lq:d=2", "beta-dtd", "own"), ("lq:d=3", "td", "own"),
                        ("lq:d=3", "beta-dtd", "own")]
    assert len(grid) == 2 * (1 + 2 * 2)


@pytest.mark.parametrize("argv, word", [
    (["--seeds", "1"], "seeds"),
    (["--noises", "2"], "noises"),
    (["--envs", "lq:d=x"], "lq:d=D"),
    (["--envs", "walker"], "envs"),
    (["--envs", "ant"], "policies"),
    (["--critics", "beta-dtd"], "critics"),
    (["--settings", "mine"], "settings"),
    (["--lq-dt", "0"], "lq_dt"),
])
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, argv, word):
    assert main(["study", "fixed-policy", "--quick", *argv, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0], err
    assert not (tmp_path / "x").exists()


def test_plan_prints_the_commands_for_the_rest(capsys):
    assert main(["study", "fixed-policy", "--quick", "--plan"]) == 0
    text = capsys.readouterr().out
    assert "halfcheetah" in text and "ant" in text and "hjbtk train" in text


# ----------------------------------------------------------------------------- end to end

@pytest.mark.slow  # two critic programs compile (about a minute on a loaded 2-core machine)
def test_a_tiny_run_end_to_end_resumes(tmp_path):
    cfg = FixedPolicyConfig.quick(envs=("lq:d=3",), noises=(0.0, 0.1), seeds=2, num_envs=4, steps_per_env=64,
                                  hidden_sizes=(8, 8), held_out=50)
    result = run(cfg, tmp_path)
    assert {"results", "summary", "paired", "power", "reference"} <= set(result.tables)
    assert len(result.tables["results"]) == 2 * 2 * 2
    assert all(math.isfinite(r["relative_error"]) and r["relative_error"] > 0 for r in result.tables["results"])
    assert len(result.tables["paired"]) == 2 and result.summary.is_file()
    ref = {r["noise"]: r for r in result.tables["reference"]}
    assert ref[0.0]["noise_shift"] == 0 and ref[0.1]["noise_shift"] < 0
    cells = {p: p.stat().st_mtime_ns for p in tmp_path.glob("cells/*")}
    again = run(cfg, tmp_path)
    assert {p: p.stat().st_mtime_ns for p in tmp_path.glob("cells/*")} == cells
    assert again.tables["results"] == result.tables["results"]


def test_critic_objective_is_the_critic_term_of_ppo_loss():
    """rl.ppo.critic_objective's gradient w.r.t. the critic's parameters equals that of PPO's joint
    loss (the surrogate and the entropy do not touch the critic): the fits use PPO's own critic term.
    Float32 networks: 1e-5 relative covers the different summation order of the two programs."""
    import jax
    import jax.numpy as jnp

    from rl import networks as nets
    from rl import ppo

    cfg = ppo.PPOConfig(env="hopper", critic="beta-dtd", beta=0.5, num_envs=2, num_steps=4, minibatch_size=8,
                        hidden_sizes=(8, 8))
    actor, critic = nets.Actor(2, (8, 8), "tanh"), nets.Critic((8, 8), "tanh")
    k = jax.random.split(jax.random.PRNGKey(0), 8)
    n, b = 3, 8
    params = {"actor": actor.init(k[0], jnp.zeros((n,))), "critic": critic.init(k[1], jnp.zeros((n,)))}
    mb = {"obs": jax.random.normal(k[2], (b, n)), "final_obs": jax.random.normal(k[3], (b, n)),
          "action": jax.random.normal(k[4], (b, 2)), "logp": -jnp.ones((b,)), "advantage": jax.random.normal(k[5], (b,)),
          "return": jax.random.normal(k[6], (b,)), "reward": jax.random.normal(k[7], (b,)),
          "terminated": jnp.zeros((b,)), "done": jnp.zeros((b,)).at[3].set(1.0)}
    loss = ppo.critic_loss_fn(cfg)
    hp = ppo.hyperparameters(cfg)
    joint = jax.grad(lambda p: ppo.ppo_loss(p, None, mb, actor=actor, critic=critic, critic_loss=loss, config=cfg,
                                            hparams=hp)[0])(params)["critic"]
    alone = jax.grad(lambda c: ppo.critic_objective(c, None, mb, critic=critic, critic_loss=loss, hparams=hp)[0])(
        params["critic"])
    for a, j in zip(jax.tree.leaves(alone), jax.tree.leaves(joint)):
        assert np.allclose(np.asarray(a), np.asarray(j), rtol=1e-5, atol=1e-7)
