"""Where one PPO update spends its time on CPU: rollout, values + GAE, SGD epochs.

    python benchmarks/bench_update.py [--repeats 5] [--out benchmarks/results/update.md]

For the hopper paper presets (Table 3: TD column, and the β-dTD column with the beta-dtd critic;
generalized backend, 64 envs, 256-256 tanh networks, 1 seed) the three phases of `rl.ppo.update`
are jitted separately from the same pure functions and timed in turn (round-robin over the
phases and presets, median of ``--repeats``), next to the whole fused update. β-dTD is timed
with the dTD target's V̄ live (the default) and frozen at the rollout's values
(``dtd_target_values="rollout"``). The phases' sum exceeds the fused update by what fusing saves
(launches, host round-trips, buffers).
"""

from __future__ import annotations

import argparse
import datetime
import functools
import os
import statistics
import sys
import time

import jax

from rl import losses as rl_losses
from rl import networks as nets
from rl import ppo
from rl.presets import from_preset
from rl.results import cpu_name

from _report import command_line, emit  # benchmarks/_report.py (this folder is sys.path[0])


def registry_loss(cfg: ppo.PPOConfig):
    """The unfused critic, ``rl.losses.get(critic, β)`` with β and the discount baked in (before issue 14)."""
    loss = rl_losses.get(cfg.critic, cfg.beta)

    def bound(value_fn, params, batch, hparams=None):
        return loss(value_fn, params, batch, discount=cfg.discount, second_order=cfg.dtd_second_order,
                    target_state=cfg.dtd_target_state)

    return bound


def phases(cfg: ppo.PPOConfig, fused_update: bool, unfused: bool = False):
    """Jitted (rollout, advantages, sgd, whole update) of one seed, and a starting state."""
    tr = ppo.make_trainer(cfg)
    hp = ppo.hyperparameters(cfg)
    ts = jax.tree.map(lambda x: x[0], tr.init(tr.seed_keys()))
    loss = registry_loss(cfg) if unfused else ppo.critic_loss_fn(cfg)
    needs_prev = rl_losses.LOSSES[cfg.critic].needs == "previous"

    @jax.jit
    def roll(ts):
        return ppo.rollout(tr.env, tr.actor, ts.params["actor"], None, ts.env_state, ts.rng, cfg.num_steps)

    @jax.jit
    def advantages(ts, traj):
        values = tr.critic.apply(ts.params["critic"], traj["obs"])
        next_values = tr.critic.apply(ts.params["critic"], traj["final_obs"])
        mean, log_std = tr.actor.apply(ts.params["actor"], traj["obs"])
        traj = dict(traj, logp=nets.gaussian_log_prob(mean, log_std, traj["action"]))
        traj["advantage"], traj["return"] = ppo.gae(traj["reward"], values, next_values, traj["terminated"],
                                                    traj["done"], hp["discount"], None,
                                                    discount_lambda=hp["discount_lambda"])
        if cfg.dtd_target_values == "rollout":
            traj["bootstrap_value"] = next_values
        if needs_prev:
            traj["prev_obs"], traj["prev_successor"] = ppo.previous_states(traj["obs"], traj["done"])
        return {k: v.reshape((cfg.batch_size,) + v.shape[2:]) for k, v in traj.items() if k != "episode_return"}

    @jax.jit
    def sgd(ts, flat):
        tx = ppo.optimizer(cfg, hp)
        loss_fn = functools.partial(ppo.ppo_loss, actor=tr.actor, critic=tr.critic, critic_loss=loss, config=cfg,
                                    hparams=hp)
        epoch = functools.partial(ppo.sgd_epoch, batch=flat, loss_fn=loss_fn, tx=tx, normalizer=None, config=cfg)
        return jax.lax.scan(epoch, (ts.params, ts.opt_state), jax.random.split(ts.rng, cfg.num_epochs))[0]

    @jax.jit
    def whole(ts):
        return ppo.update(ts, env=tr.env, actor=tr.actor, critic=tr.critic, critic_loss=loss, tx=None, config=cfg,
                          hparams=hp)[0]

    _, traj = jax.block_until_ready(roll(ts))
    flat = jax.block_until_ready(advantages(ts, traj))
    jax.block_until_ready(sgd(ts, flat))
    fns = {"rollout": lambda: roll(ts), "advantages": lambda: advantages(ts, traj), "sgd": lambda: sgd(ts, flat)}
    if fused_update:
        jax.block_until_ready(whole(ts))
        fns["update"] = lambda: whole(ts)
    return fns


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--fused-update", action="store_true", help="also time the whole update as one program")
    ap.add_argument("--frozen", action="store_true", help="also the β-dTD preset with V̄ frozen")
    ap.add_argument("--unfused", action="store_true", help="also the β-dTD preset with the registry's unfused mixture")
    ap.add_argument("--out", default="benchmarks/results/update.md")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    presets = {
        "td (paper TD preset)": from_preset("paper", env="hopper", critic="td"),
        "beta-dtd (paper β-dTD preset)": from_preset("paper", env="hopper", critic="beta-dtd"),
        "beta-dtd (paper β-dTD preset), V̄ frozen": from_preset("paper", env="hopper", critic="beta-dtd",
                                                              dtd_target_values="rollout"),
    }
    if not args.frozen:
        del presets["beta-dtd (paper β-dTD preset), V̄ frozen"]
    fns = {}
    for name, cfg in presets.items():
        fns[name] = phases(cfg, args.fused_update)
    if args.unfused:
        presets["beta-dtd (paper β-dTD preset), unfused registry mixture"] = presets["beta-dtd (paper β-dTD preset)"]
        fns["beta-dtd (paper β-dTD preset), unfused registry mixture"] = phases(
            presets["beta-dtd (paper β-dTD preset)"], args.fused_update, unfused=True)
        print("compiled", name, flush=True)
    times = {name: {k: [] for k in f} for name, f in fns.items()}
    for _ in range(args.repeats):
        for name, f in fns.items():
            for k, g in f.items():
                t0 = time.perf_counter()
                jax.block_until_ready(g())
                times[name][k].append(time.perf_counter() - t0)
    load1 = os.getloadavg()
    cmd = command_line(__file__, argv)
    lines = [
        "# One PPO update on CPU: rollout, advantages, SGD",
        "",
        f"Command: `{cmd}`  ",
        f"Machine: {cpu_name()}, CPU only (no GPU in this task), jax {jax.__version__}; "
        f"date {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='minutes')}; load average "
        f"(1/5/15 min) before {load0[0]:.1f}/{load0[1]:.1f}/{load0[2]:.1f}, after "
        f"{load1[0]:.1f}/{load1[1]:.1f}/{load1[2]:.1f} (shared machine: the split, not the seconds, is the result).  ",
        f"Hopper, generalized backend, 64 envs, 256-256 tanh, 1 seed; median of {args.repeats} calls per phase, "
        "phases and presets timed round-robin.",
        "",
        "| preset | steps × epochs × minibatches (size) | rollout (ms) | values + GAE (ms) | SGD (ms) | "
        "sum (ms) | fused update (ms) | rollout % | SGD % |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, cfg in presets.items():
        m = {k: 1e3 * statistics.median(v) for k, v in times[name].items()}
        total = m["rollout"] + m["advantages"] + m["sgd"]
        fused = f"{m['update']:.0f}" if "update" in m else "–"
        lines.append(f"| {name} | {cfg.num_steps} × {cfg.num_epochs} × {cfg.num_minibatches} ({cfg.minibatch_size}) "
                     f"| {m['rollout']:.0f} | {m['advantages']:.0f} | {m['sgd']:.0f} | {total:.0f} | {fused} | "
                     f"{100 * m['rollout'] / total:.0f} | {100 * m['sgd'] / total:.0f} |")
    lines.append("")
    text = "\n".join(lines)
    return emit(text, args.out)


if __name__ == "__main__":
    sys.exit(main())
