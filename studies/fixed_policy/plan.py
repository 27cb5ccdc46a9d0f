"""``hjbtk study fixed-policy --plan``: the grid's size, and the commands for the runs beyond the default.

The default run (docs/results/fixed-policy) is sized for a shared 2-core machine: 16 envs × 512
steps per fit, 64-64 critics, hopper only among the Brax envs. :func:`plan` prints the grid of the
given config (fits, transitions, SGD samples) and then the commands for the rest: a TD-PPO checkpoint
for halfcheetah and ant (``hjbtk train``), the study on them, and the Table-3 widths and budgets.
"""

from __future__ import annotations

from studies.fixed_policy.config import FixedPolicyConfig, lq_dim

TRAIN = ("hjbtk train --env {env} --critic td --total-timesteps {steps} --seed 0 --eval-every 5 "
         "--out docs/results/fixed-policy/{env}-policy")


def grid_rows(config: FixedPolicyConfig) -> list[dict]:
    """One row per (env, critic, settings): fits (noise levels × seeds) and transitions per fit."""
    from studies.fixed_policy.compute import plan, ppo_config

    rows = []
    for env, critic, settings in plan(config):
        cfg = ppo_config(config, env, critic, settings)
        fits = len(config.noises) * config.seeds
        per_fit = cfg.num_updates * cfg.batch_size
        rows.append(dict(env=env, critic=critic, settings=settings, fits=fits, transitions_per_fit=per_fit,
                         sgd_samples=fits * per_fit * cfg.num_epochs))
    return rows


def plan(config: FixedPolicyConfig) -> str:
    rows = grid_rows(config)
    lines = [f"{len(rows)} cells, {sum(r['fits'] for r in rows)} critic fits "
             f"({len(config.noises)} noise levels × {config.seeds} seeds each, vmapped):"]
    for r in rows:
        lines.append(f"  {r['env']:>12} {r['critic']:>15}/{r['settings']:<3}  {r['fits']} fits × "
                     f"{r['transitions_per_fit']} transitions, {r['sgd_samples']:.3g} SGD samples")
    brax = [e for e in config.envs if lq_dim(e) is None]
    if brax:
        lines.append(f"Brax references: {len(config.noises)} noise levels × {config.mc_states} states × "
                     f"{config.mc_rollouts} rollouts × {config.mc_horizon} steps per env ({', '.join(brax)})")
    lines += ["", "The rest (not in the committed default run):",
              "  # TD-PPO policies for halfcheetah and ant (about 10 minutes each on 2 cores at 300k steps):"]
    for env in ("halfcheetah", "ant"):
        lines.append("  " + TRAIN.format(env=env, steps=307200))
    lines += ["  # the study on them, beside the lq:d envs of the same dimension:",
              "  hjbtk study fixed-policy --envs lq:d=17 lq:d=27 halfcheetah ant "
              "--policies halfcheetah=docs/results/fixed-policy/halfcheetah-policy "
              "ant=docs/results/fixed-policy/ant-policy --out OUT2",
              "  # Table 3's 256-256 critics and a 64-env, 8x larger budget on every env:",
              "  hjbtk study fixed-policy --envs lq:d=11 lq:d=17 lq:d=27 hopper halfcheetah ant "
              "--policies hopper=docs/results/fixed-policy/hopper-policy "
              "halfcheetah=docs/results/fixed-policy/halfcheetah-policy ant=docs/results/fixed-policy/ant-policy "
              "--hidden-sizes 256 256 --num-envs 64 --steps-per-env 2048 --mc-states 64 --mc-rollouts 32 --out OUT3"]
    return "\n".join(lines)


__all__ = ["grid_rows", "plan"]
