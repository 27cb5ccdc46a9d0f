"""PPO throughput on hopper, side by side in one process: ours (TD, β-dTD) vs Brax's own
``brax.training.agents.ppo.train`` with the same backend, number of environments, unroll length,
minibatch and epochs, and vs the raw vmapped environment step rate.

    python benchmarks/bench_ppo.py [--backend generalized] [--updates 30] [--out benchmarks/results/ppo.md]

Steps/s exclude compilation (ours: the chunk is compiled ahead of time and timed separately;
Brax: the second of two training epochs, the first one including its compile). Targets (issue 5):
ours/Brax ≥ 1.2, β-dTD/TD ≥ 0.8, ours/raw env ≥ 0.5.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import os
import sys
import tempfile
import time
from pathlib import Path

import jax
from brax import envs
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo

from hjb_toolkit.io import write_text
from rl.envs import make_env
from rl.presets import from_preset
from rl.results import cpu_name
from rl.train_loop import run_training

NUM_ENVS, UNROLL, MINIBATCH, EPOCHS = 64, 32, 512, 7


def ours(backend: str, critic: str, updates: int) -> dict:
    beta = 0.572 if critic != "td" else None
    # TD's Table 3 hopper column for both critics: only the critic loss differs.
    cfg = from_preset("paper", env="hopper", critic="td", backend=backend).replace(
        critic=critic, beta=beta, total_timesteps=updates * NUM_ENVS * UNROLL, updates_per_chunk=updates // 3)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        r = run_training(cfg, d, progress=False)
    return {"sps": r.steps_per_second, "compile_s": r.compile_seconds, "wall_s": time.perf_counter() - t0,
            "steps": int(r.steps[-1])}


def brax_ppo(backend: str, updates: int) -> dict:
    cfg = from_preset("paper", env="hopper", critic="td")
    env = envs.get_environment("hopper", backend=backend)
    steps_per_update = NUM_ENVS * UNROLL
    sps, times = [], []

    def progress(step, metrics):
        times.append(time.perf_counter())
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))

    t0 = time.perf_counter()
    ppo.train(
        environment=env, num_timesteps=2 * updates * steps_per_update, num_evals=3, num_eval_envs=1,
        episode_length=1000, num_envs=NUM_ENVS, unroll_length=UNROLL,
        batch_size=MINIBATCH // UNROLL, num_minibatches=steps_per_update // MINIBATCH,
        num_updates_per_batch=EPOCHS, learning_rate=cfg.learning_rate, entropy_cost=cfg.ent_coef,
        discounting=cfg.discount, gae_lambda=cfg.gae_lambda, clipping_epsilon=cfg.clip_range,
        normalize_advantage=False, vf_loss_coefficient=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm,
        normalize_observations=False, seed=0, progress_fn=progress,
        network_factory=functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(256, 256),
                                          value_hidden_layer_sizes=(256, 256)),
    )
    return {"sps": sps[-1], "wall_s": time.perf_counter() - t0, "steps": 2 * updates * steps_per_update}


def raw_env(backend: str, calls: int = 10) -> dict:
    env = make_env("hopper", backend=backend)

    @jax.jit
    def roll(state, key):
        def step(s, k):
            a = jax.random.uniform(k, (NUM_ENVS, env.action_size), minval=-1.0, maxval=1.0)
            return jax.vmap(env.step)(s, a), ()

        return jax.lax.scan(step, state, jax.random.split(key, UNROLL))[0]

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), NUM_ENVS))
    t0 = time.perf_counter()
    state = jax.block_until_ready(roll(state, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - t0
    state = jax.block_until_ready(roll(state, jax.random.PRNGKey(99)))  # warm: must not recompile
    t0 = time.perf_counter()
    for i in range(calls):
        state = roll(state, jax.random.PRNGKey(2 + i))
    jax.block_until_ready(state)
    return {"sps": calls * UNROLL * NUM_ENVS / (time.perf_counter() - t0), "compile_s": compile_s}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", default="generalized")
    ap.add_argument("--updates", type=int, default=30, help="PPO updates timed per trainer (multiple of 3)")
    ap.add_argument("--out", default="benchmarks/results/ppo.md")
    args = ap.parse_args(argv)
    cmd = "python benchmarks/bench_ppo.py " + " ".join(argv if argv is not None else sys.argv[1:])
    raw = raw_env(args.backend)
    print("raw env", raw, flush=True)
    td = ours(args.backend, "td", args.updates)
    print("ours td", td, flush=True)
    bd = ours(args.backend, "beta-dtd", args.updates)
    print("ours beta-dtd", bd, flush=True)
    bx = brax_ppo(args.backend, args.updates)
    print("brax ppo", bx, flush=True)
    load = os.getloadavg()
    lines = [
        "# PPO throughput (hopper)",
        "",
        f"Command: `{cmd}`  ",
        f"Machine: {cpu_name()}, CPU only, jax {jax.__version__}; load average during the run "
        f"{load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f} (the machine is shared; numbers are only comparable within "
        "this table).  ",
        f"Date: {datetime.datetime.now().isoformat(timespec='minutes')}  ",
        f"Settings: backend {args.backend}, {NUM_ENVS} envs, unroll {UNROLL}, minibatch {MINIBATCH}, "
        f"{EPOCHS} epochs, 256-256 actor and critic, Table 3 TD hopper values for both critics (β = 0.572).",
        "",
        "| trainer | env steps/s (compile excluded) | compile s | ratio | target |",
        "|---|---|---|---|---|",
        f"| raw vmapped env (random actions, our wrapper) | {raw['sps']:.0f} | {raw['compile_s']:.1f} | | |",
        f"| Brax `ppo.train` (same settings) | {bx['sps']:.0f} | (in {bx['wall_s']:.0f} s wall) | | |",
        f"| ours, TD | {td['sps']:.0f} | {td['compile_s']:.1f} | ours/Brax {td['sps'] / bx['sps']:.2f} | ≥ 1.2 |",
        f"| ours, β-dTD | {bd['sps']:.0f} | {bd['compile_s']:.1f} | β-dTD/TD {bd['sps'] / td['sps']:.2f} | ≥ 0.8 |",
        f"| ours TD / raw env | | | {td['sps'] / raw['sps']:.2f} | ≥ 0.5 |",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    write_text(Path(args.out), text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
