"""studies.control: the exact value of PPO's own policy, PPO against the LQR optimum, the study contract."""

import csv
import json

import jax
import pytest

from rl import train_loop
from rl.presets import from_preset
from studies import control
from studies.control import ControlConfig, EvaluationConfig, ExactEvaluation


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


def test_fem_value_of_a_frozen_policy_agrees_with_monte_carlo():
    """J = E_{s0}[V^π(s0)] by FEM against the discounted Monte-Carlo return of the same policy from the
    same 2048 initial states, through the environment's simulator step. At Δt = 0.005 the Euler–
    Maruyama bias (measured ≈ 0.013 at Δt = 0.05, O(Δt)) is ≈ 0.0013, below the Monte-Carlo
    standard error (≈ 0.007); the 48-cell P1 error is ~1e-3. Agreement: within the 99 % interval."""
    env = "sde:lq2d@dt=0.005"
    trainer, params, normalizer = _frozen_policy(env)
    hook = ExactEvaluation(env, EvaluationConfig(cells=48, initial_states=2048, mc_paths=2048))
    row = hook.evaluate(trainer, params, normalizer)
    assert row["action_gap"] > 0.1  # a policy visibly away from the optimum
    assert abs(row["J"] - row["J_mc"]) <= 2.58 * row["J_mc_se"], row
    assert row["J_ratio"] > 1.0  # no policy beats the LQR optimum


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


TINY = ControlConfig(problems=("lq2d",), critics=("td", "beta-dtd"), seeds=2, timesteps=4096, eval_every=2,
                     evaluation=EvaluationConfig(cells=12, initial_states=32, mc_paths=16, onpolicy_points=256))


def test_study_writes_its_outputs_resumes_and_refuses_a_foreign_folder(tmp_path):
    out = tmp_path / "control"
    summary = control.run_study(TINY, out, progress=False)
    text = summary.read_text()
    assert "| lq2d | sde:lq2d | beta-dtd |" in text and "Welch" in text
    for name in ("curves.csv", "final.csv", "figure_lq2d.png", "figure_lq2d.pdf", "config.json"):
        assert (out / name).exists(), name
    final = list(csv.DictReader(open(out / "final.csv")))
    assert len(final) == 4 and {r["critic"] for r in final} == {"td", "beta-dtd"}
    quantities = {r["quantity"] for r in csv.DictReader(open(out / "curves.csv"))}
    assert {"J_ratio", "critic_relative_onpolicy", "action_gap"} <= quantities
    stamp = (out / "runs" / "lq2d-td" / "run.json").stat().st_mtime_ns
    control.run_study(TINY, out, progress=False)  # finished runs are not rerun
    assert (out / "runs" / "lq2d-td" / "run.json").stat().st_mtime_ns == stamp
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "config.json").write_text(json.dumps({"study": "locomotion"}))
    with pytest.raises(ValueError, match="holds results of study 'locomotion'"):
        control.run_study(TINY, tmp_path / "other", progress=False)
    with pytest.raises(ValueError, match="holds a control run with seeds=2"):
        control.run_study(ControlConfig(**{**TINY.__dict__, "seeds": 3}), out, progress=False)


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
