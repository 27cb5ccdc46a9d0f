"""studies.control: the exact value of PPO's own policy, PPO against the LQR optimum, the study contract."""

import csv
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import GaussianPolicy, problems
from hjb_toolkit.lq import LinearQuadraticProblem
from rl import envs as rl_envs
from rl import sde_env, train_loop
from rl.presets import from_preset
from studies import control
from studies.cli.main import main
from studies.control import ControlConfig, EvaluationConfig, ExactEvaluation
from golden_tables import assert_same_table


def _frozen_policy(env: str):
    """A trainer for ``env`` and seed 0's initial parameters, the actor's output layer scaled ×50
    so that the frozen policy's mean is a visibly nonlinear O(1) feedback (at init it is ≈ 0)."""
    cfg = from_preset("paper", env=env, critic="td", total_timesteps=1024)
    trainer = train_loop.get_trainer(cfg)
    state = trainer.init(trainer.seed_keys())
    params = jax.tree.map(lambda x: x[0], state.params)
    last = sorted(k for k in params["actor"]["params"] if k.startswith("Dense_"))[-1]
    params["actor"]["params"][last]["kernel"] = params["actor"]["params"][last]["kernel"] * 50.0
    return trainer, params, jax.tree.map(lambda x: x[0], state.normalizer)


@pytest.mark.slow
def test_fem_value_of_a_frozen_policy_agrees_with_the_chain_value_at_small_dt():
    """J = E_{s0}[V^π(s0)] by FEM against the value of the env's chain (Monte Carlo with the
    control variate) of the same policy from the same 512 initial states. At Δt = 0.005 the chain's
    O(Δt) gap to the continuous value is ≈ 0.6 % (≈ 6 % at Δt = 0.05 measured, linear in Δt):
    agreement within 1.5 %, and a standard error that resolves it (< 0.5 % of |J|)."""
    env = "sde:lq2d@dt=0.005"
    trainer, params, normalizer = _frozen_policy(env)
    hook = ExactEvaluation(env, EvaluationConfig(cells=48, initial_states=512, mc_paths=512))
    row = hook.evaluate(trainer, params, normalizer)
    assert row["action_gap"] > 0.1  # a policy visibly away from the optimum
    assert abs(row["dt_gap"]) < 0.015, row
    assert row["J_env_se"] < 0.005 * abs(row["J"]) < row["J_plain_se"], row
    assert row["J_ratio"] > 1.0 and row["regret"] > 0.0  # no policy beats the box optimum


def test_the_box_optimum_scores_one_on_its_own_problem():
    """a* of the policy iteration on the env's box (reflection, |a| ≤ 1 clipping), run as a policy
    through the same exact evaluation as PPO's (FEM of the quadrature-averaged env SDE, 24 cells
    against the reference's 32): J/J* = 1 within the mesh error (measured 3e-5 at 24 cells, 1e-5
    regret); the LQR closed form agrees on the initial states to 0.2 % (measured 0.08 % at 48
    cells); the zero-action baseline is worse."""
    ref = control.reference("lq2d", (0, 128), 32)
    env = rl_envs.make_env("sde:lq2d")
    s0 = control.initial_states(env, 0, 128)
    j = control.policy_J(env, GaussianPolicy(mean_fn=ref.agent_action, std_fn=lambda s: jnp.zeros((1,)) + 0 * s[0]),
                         24, s0)
    assert abs(j / ref.J_star - 1.0) < 1e-3 and abs(ref.regret(j)) < 5e-3, (j, ref.J_star)
    assert abs(ref.J_star / ref.J_lqr - 1.0) < 2e-3
    assert ref.J_ref < ref.J_star and ref.regret(ref.J_ref) == pytest.approx(1.0)


def test_the_chain_value_at_the_env_dt_is_resolved_to_one_percent():
    """On lq2d with a linear-Gaussian policy and a scale (20) at which the clip never acts, the
    Euler chain's value at Δt = 0.05 has the closed form `euler_chain_value` (whole space: the ±4
    std box's reflection is rare from the inner half). Monte Carlo with the control variate, 1024
    paths, agrees within 1 % (measured 0.16 %) with a standard error below 0.25 % (measured 0.13 %;
    the plain estimate's is 1.6 %), and sees the 6 % gap to the continuous-time value."""
    base = problems.spec("lq2d").lq
    gain, std = base.optimal_gain(), 0.3
    lq = LinearQuadraticProblem(base.A, base.B, gain, base.sigma, [[std ** 2]], base.Q, base.R, base.discount_rate)
    env = sde_env.SDEEnv("lq2d", dt=0.05, action_scale=20.0)
    k = jnp.asarray(gain)
    policy = GaussianPolicy(mean_fn=lambda s: -(k @ s) / 20.0, std_fn=lambda s: jnp.full((1,), std / 20.0) + 0 * s[0])
    s0 = control.initial_states(env, 0, 256)
    p, c = lq.euler_chain_value(env.dt)
    exact = float(np.mean(np.einsum("ij,jk,ik->i", s0, p, s0) + c))
    nodes = np.random.default_rng(1).uniform(env.domain.lower, env.domain.upper, (2000, 2))
    v = control.SmoothValue.fit(nodes, np.asarray(lq.value(nodes)), 4)
    out = control.chain_value(env, policy, s0, v, jax.random.PRNGKey(0), 1024)
    assert abs(out["J_env"] / exact - 1.0) < 0.01, (out, exact)
    assert out["J_env_se"] < 0.0025 * abs(exact) < out["J_plain_se"], out
    assert abs(float(np.mean(lq.value(s0))) / exact - 1.0) > 0.03  # the Δt gap the check resolves


def test_euler_chain_value_tends_to_the_continuous_value():
    lq = problems.spec("lq2d").lq
    s = np.array([[0.5, -0.3]])
    gaps = []
    for dt in (0.04, 0.02, 0.01):
        p, c = lq.euler_chain_value(dt)
        gaps.append(abs(float(s[0] @ p @ s[0] + c) - float(lq.value(s)[0])))
    assert gaps[0] > gaps[1] > gaps[2] and gaps[1] / gaps[2] == pytest.approx(2.0, rel=0.15)  # O(Δt)


def test_ppo_reaches_a_stated_fraction_of_the_lqr_optimum_on_lq2d(tmp_path):
    """TD-PPO with the sde preset, 1 seed, 204 800 steps (200 updates): J(π)/J(π*) ≤ 1.30 (a cost
    within 30 % of the discounted-LQR optimum, exact FEM value of the final policy). Measured on
    this machine before the bound was set: 1.18 (seed 0); ≈ 25 s."""
    cfg = from_preset("paper", env="sde:lq2d", critic="td", total_timesteps=204_800, updates_per_chunk=100)
    hook = ExactEvaluation("sde:lq2d", EvaluationConfig())
    result = train_loop.run_training(cfg, tmp_path / "run", progress=False, on_chunk=hook)
    assert result.completed and hook.evaluations == 2
    rows = list(csv.DictReader(open(tmp_path / "run" / "returns_seed0.csv")))
    first, last = (float(r["J_ratio"]) for r in (rows[0], rows[-1]))
    assert last <= 1.30, rows[-1]
    assert last < first
    record = json.loads((tmp_path / "run" / "train.json").read_text())
    assert record["on_chunk_seconds"] > 0 and "critic_relative_onpolicy" in rows[-1]


TINY = ControlConfig(problems=("lq2d",), critics=("td", "beta-dtd"), dts=(None,), seeds=2, timesteps=4096,
                     eval_every=2, learner=None,
                     evaluation=EvaluationConfig(cells=12, initial_states=32, mc_paths=16, onpolicy_points=256,
                                                 reference_cells=24))


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    """One run of the TINY study (two tests read it: its outputs and resume, and render)."""
    out = tmp_path_factory.mktemp("tiny") / "control"
    return out, control.run(TINY, out)


def test_study_writes_its_outputs_resumes_and_refuses_a_foreign_folder(tiny_study, tmp_path):
    out, result = tiny_study
    assert result.summary.is_file() and result.study == "control"
    for name in ("curves.csv", "final.csv", "steps_to_threshold.csv", "run_info.csv", "references.csv",
                 "figure_lq2d.png", "figure_lq2d.pdf", "config.json"):
        assert (out / name).exists(), name
    for name, rows in result.tables.items():  # the tables are the CSVs' rows
        assert len(list(csv.DictReader(open(out / f"{name}.csv")))) == len(rows), name
    final = result.tables["final"]
    assert len(final) == 4 and {r["critic"] for r in final} == {"td", "beta-dtd"}
    curves = result.tables["curves"]
    assert {"J_ratio", "regret", "critic_relative_onpolicy", "action_gap"} <= {r["quantity"] for r in curves}
    assert all(r["low"] > 0 for r in curves if r["quantity"] == "action_gap")  # log-scale bands of a non-negative quantity
    hits = result.tables["steps_to_threshold"]
    assert {(r["critic"], r["quantity"]) for r in hits} == {(c, q) for c in ("td", "beta-dtd")
                                                            for q in ("regret", "regret_mean")}
    assert all(r["threshold"] == 0.05 and r["seeds"] == 2 for r in hits)
    assert [r["problem"] for r in result.tables["references"]] == ["lq2d"]
    assert set(result.headline) == {f"{q} {c}" for q in control.HEADLINE_QUANTITIES for c in ("td", "beta-dtd")}
    td = [r["J_ratio"] for r in final if r["critic"] == "td"]
    assert result.headline["J_ratio td"] == pytest.approx(sum(td) / len(td))
    stamp = (out / "runs" / "lq2d-td" / "run.json").stat().st_mtime_ns
    control.run(TINY, out)  # finished runs are not rerun
    assert (out / "runs" / "lq2d-td" / "run.json").stat().st_mtime_ns == stamp
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "config.json").write_text(json.dumps({"study": "locomotion"}))
    with pytest.raises(ValueError, match="holds results of study 'locomotion'"):
        control.run(TINY, tmp_path / "other")
    with pytest.raises(ValueError, match="holds a control run with seeds=2"):
        control.run(ControlConfig(**{**TINY.__dict__, "seeds": 3}), out)


GOLDEN = Path(__file__).parent / "golden" / "control"


@pytest.mark.golden
def test_quick_preset_gives_the_golden_tables(tmp_path):
    """The quick preset's tables equal those of the code before the study contract (golden/control,
    written by the original code; PPO on CPU with fixed seeds is deterministic run to run)."""
    result = control.run(ControlConfig.quick(), tmp_path / "q")
    for name in ("curves", "final", "steps_to_threshold"):
        assert_same_table(tmp_path / "q" / f"{name}.csv", GOLDEN / f"{name}.csv")
    assert set(result.headline) == {f"{q} {c}" for q in control.HEADLINE_QUANTITIES for c in ("td", "beta-dtd")}


def test_render_reads_the_tables_back(tiny_study):
    """control_render draws the same summary from the CSVs read back as from the tables in memory."""
    from studies.control import render as control_render

    out, result = tiny_study
    text = result.summary.read_text()
    (out / "summary.md").unlink()  # render must write it again (the other figures and CSVs stay)
    control_render.render(control_render.read_tables(out), out, TINY)
    assert (out / "summary.md").read_text() == text


@pytest.mark.parametrize("kw, match", [
    (dict(problems=("nosuch",)), "unknown name 'nosuch' in problems; valid: lq2d"),
    (dict(critics=("naive-dtd",)), "unknown name 'naive-dtd' in critics; valid: td"),
    (dict(problems=()), "problems must not be empty"),
    (dict(dts=(0.0,)), "dts must be finite and > 0"),
    (dict(seeds=0), "seeds must be an integer >= 1"),
])
def test_bad_configs_name_the_parameter(kw, match):
    with pytest.raises(ValueError, match=match):
        ControlConfig(**kw)


def test_bad_evaluation_config():
    with pytest.raises(ValueError, match="cells must be an integer >= 2"):
        EvaluationConfig(cells=1)
    with pytest.raises(ValueError, match="needs an sde:<problem> env"):
        ExactEvaluation("hopper")


def test_steps_to_threshold_and_its_interval():
    x = np.array([10, 20, 30, 40])
    regret = np.array([[0.5, 0.04, 0.2, 0.01], [0.5, 0.3, 0.2, 0.1], [0.04, 0.01, 0.0, 0.0]])
    steps = control.steps_to_threshold(x, regret, 0.05)
    assert steps.tolist() == [40.0, math.inf, 10.0]  # seed 0 touches at 20, bounces to 0.2, stays from 40
    med, lo, hi = control.median_interval(steps)
    assert med == 40.0 and lo == 10.0 and hi == math.inf


def test_stays_below_threshold_on_a_bouncing_curve():
    # The td seed 2: it touched 0.046 at 20 480 steps and finished at 0.19. A curve that bounces
    # twice below the threshold, and one that touches and ends above (censored), and one at exactly
    # the threshold (≤ counts) from its second point; a NaN evaluation counts as above.
    from studies.control.tables import first_touch, steps_to_threshold
    x = 20_480 * np.arange(1, 9)
    regret = np.array([[0.3, 0.046, 0.12, 0.03, 0.07, 0.04, 0.02, 0.01],
                       [0.3, 0.046, 0.08, 0.06, 0.1, 0.15, 0.17, 0.19],
                       [0.2, 0.05, 0.05, 0.01, 0.0, 0.02, 0.05, 0.03],
                       [0.2, 0.01, np.nan, 0.01, 0.01, 0.01, 0.01, 0.01]])
    stays = steps_to_threshold(x, regret, 0.05)
    touch = first_touch(x, regret, 0.05)
    assert stays.tolist() == [x[5], math.inf, x[1], x[3]]
    assert touch.tolist() == [x[1], x[1], x[1], x[1]]
    assert np.all(touch <= stays)


def test_ratio_interval_respects_the_bound():
    # Student intervals of J/J* itself went below 1 on seeds like these (mean 1.02, sd 0.03): the
    # log-scale interval of J/J* − 1 stays above 1 and contains the geometric-mean centre.
    from studies.control.tables import ratio_interval
    from studies.runtime.stats import mean_interval
    values = [1.001, 1.004, 1.06, 1.002, 1.03]
    c, lo, hi = ratio_interval(values)
    assert 1.0 < lo < c < hi
    assert mean_interval(values).low < 1.0 < lo  # the old interval crossed the bound on these values


def test_learner_budgets_are_nested_prefixes_of_one_stream(monkeypatch):
    # Every budget's fit sees the first N steps of ONE stream per seed: the smaller budget's rows are
    # a prefix of the larger's (the budgets were independent collections before issue 29).
    from studies.control import learned
    seen = []
    real_fit = learned.fit

    def recording_fit(env, tr, degree):
        seen.append(jax.tree.map(np.asarray, (tr.obs, tr.action, tr.next_obs)))
        return real_fit(env, tr, degree)

    monkeypatch.setattr(learned, "fit", recording_fit)
    ref = control.reference("lq2d", (0, 32), 16)
    env = rl_envs.make_env("sde:lq2d")
    s0 = control.initial_states(env, 0, 32)
    rows = learned.learning_curve("sde:lq2d", ref, s0, 16, learned.LearnerConfig(budgets=(1500, 300), cells=8),
                                  seed=0)
    assert [r["x"] for r in rows] == [300, 1500] and len(seen) == 2
    for small, large in zip(seen[0], seen[1]):
        assert small.shape[0] == 300 and large.shape[0] == 1500
        np.testing.assert_array_equal(small, large[:300])
    # within an episode, consecutive rows of the stream are consecutive steps of a path
    T = env.episode_length
    assert T < 1500
    np.testing.assert_array_equal(seen[1][0][1:T, 0], seen[1][2][:T - 1, 0])
    c, lo, hi = control.log_interval([0.1, 0.2, 0.4, -1e-9])  # ≤ 0 floored, the band stays positive
    assert 0 < lo < c < hi


def test_train_on_an_sde_env_records_the_optimality_gap_and_the_critic_error(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["train", "--env", "sde:lq2d", "--critic", "td", "--timesteps", "4096", "--updates-per-chunk", "2",
               "--exact-every", "2", "--out", str(out)])
    assert rc == 0
    rows = list(csv.DictReader(open(out / "returns_seed0.csv")))
    assert len(rows) == 2 and math.isnan(float(rows[0]["J_ratio"]))  # every 2nd chunk (and the last)
    for name in ("J_ratio", "regret", "critic_relative_onpolicy", "critic_centred_onpolicy", "critic_h1_onpolicy",
                 "action_gap"):
        assert math.isfinite(float(rows[1][name])), name
    assert float(rows[1]["J_ratio"]) > 1.0
    record = json.loads((out / "exact.json").read_text())
    assert [c["chunk"] for c in record["chunks"]] == [2] and record["baseline"] == control.BASELINE
    err = capsys.readouterr()
    assert "exact @ chunk 2: J/J*" in err.err and "% of training" in err.out
    assert main(["train", "--env", "sde:lq2d", "--critic", "td", "--timesteps", "2048", "--exact-every", "0",
                 "--quiet", "--out", str(tmp_path / "off")]) == 0
    assert "J_ratio" not in open(tmp_path / "off" / "returns_seed0.csv").readline()
    assert main(["train", "--env", "hopper", "--critic", "td", "--exact-every", "1", "--out", str(tmp_path / "h")]) == 2
    assert "--exact-every needs an sde:<problem> env" in capsys.readouterr().err


@pytest.mark.slow
def test_the_model_based_learner_improves_with_data_on_lq2d():
    """Fit (linear-Gaussian), policy iteration on the fit, exact evaluation on the true problem:
    the regret of π̂_N falls from N = 200 env steps (one episode) to 4000 and is then below 5 %
    (measured, 12-cell solve: seed 0 0.044 → 0.009; seed 1 0.28 → 0.017 at N = 2000)."""
    pytest.importorskip("hjb_toolkit.identify")
    from studies.control.learned import LearnerConfig, learning_curve

    ref = control.reference("lq2d", (0, 128), 32)
    env = rl_envs.make_env("sde:lq2d")
    s0 = control.initial_states(env, 0, 128)
    rows = learning_curve("sde:lq2d", ref, s0, 32, LearnerConfig(budgets=(200, 4000), cells=12), seed=1)
    assert rows[1]["regret"] < rows[0]["regret"] and rows[1]["regret"] < 0.05, rows
