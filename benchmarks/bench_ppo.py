"""PPO throughput on hopper at steady state: ours (TD, β-dTD; this tree and, optionally, a baseline
tree) against Brax's own ``brax.training.agents.ppo.train`` at matched settings, and seeds vmapped.

    python benchmarks/bench_ppo.py [--baseline-tree DIR] [--chunks 4] [--updates-per-chunk 3]
        [--brax-reports 5] [--brax-updates-per-report 20] [--seeds 1 2 4 8] [--out benchmarks/results/ppo.md]

Method. Every measurement runs in its own subprocess (its PYTHONPATH is the tree measured), one after the other in this one run of
this script (the machine is shared: only ratios within one run mean anything; the load average
before and after is recorded).

- **Ours**: the trainer's chunk (``updates_per_chunk`` PPO updates for every seed) is compiled
  ahead of time, then ``--chunks`` chunks run back to back, each timed with its host work
  (fetching the metrics, as `rl.train_loop.run_training` does); steps/s = the median of the last
  three chunks. ``--baseline-tree`` runs the same worker against another checkout (e.g. the code
  before issue 14), interleaved with this tree's runs.
- **Brax**: ``ppo.train`` with ``num_evals = reports + 1``; its ``training/sps`` of every report
  after the first is recorded, and steps/s = the median of the last three reports (its first
  reports include compilation and warm-up).
- Matched: hopper, generalized backend, 64 envs, unroll 32, the paper's Table 3 TD hopper values
  (7 epochs × 4 minibatches of 512, learning rate, entropy cost, λ, clip, value weight, γ_d = 0.99,
  gradient clip 0.5), 256-256 tanh actor and critic for both (Brax's default activation is
  swish, so ``activation=tanh`` is passed), no observation normalisation.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from brax import envs
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as brax_ppo

from rl import ppo
from rl.presets import from_preset
from rl.results import cpu_name
from rl.train_loop import get_trainer

from _report import command_line, emit  # benchmarks/_report.py (this folder is sys.path[0])

ROOT = Path(__file__).resolve().parent.parent
NUM_ENVS, UNROLL, MINIBATCH, EPOCHS = 64, 32, 512, 7
BETA_EQUAL = 0.572


# ----------------------------------------------------------------------------- workers (subprocesses)

def ours_worker(spec: dict) -> dict:
    critic, column = spec["critic"], spec["preset"]
    cfg = from_preset("paper", env="hopper", critic=column, backend="generalized")
    if critic != column:  # TD's column with another critic: only the loss differs
        cfg = cfg.replace(critic=critic, beta=BETA_EQUAL)
    extra = spec.get("extra", {})
    cfg = cfg.replace(total_timesteps=spec["chunks"] * spec["updates_per_chunk"] * cfg.batch_size,
                      updates_per_chunk=spec["updates_per_chunk"], num_seeds=spec["num_seeds"], **extra)
    trainer = get_trainer(cfg)
    state = trainer.init(trainer.seed_keys())
    args = (ppo.hyperparameters(cfg),) if hasattr(ppo, "hyperparameters") else ()
    t0 = time.perf_counter()
    compiled = trainer.chunk.lower(state, *args).compile()
    compile_s = time.perf_counter() - t0
    rates = []
    for _ in range(spec["chunks"]):
        t0 = time.perf_counter()
        state, metrics = compiled(state, *args)
        metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
        rates.append(cfg.steps_per_chunk * cfg.num_seeds / (time.perf_counter() - t0))
    return {"rates": rates, "sps": statistics.median(rates[-3:]), "compile_s": compile_s,
            "settings": f"{cfg.num_steps} steps × {cfg.num_epochs} epochs × {cfg.num_minibatches} minibatches of "
                        f"{cfg.minibatch_size}"}


def brax_worker(spec: dict) -> dict:
    cfg = from_preset("paper", env="hopper", critic="td")
    env = envs.get_environment("hopper", backend="generalized")
    steps_per_update = NUM_ENVS * UNROLL
    sps = []

    def progress(step, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))

    t0 = time.perf_counter()
    reports = spec["reports"]
    brax_ppo.train(
        environment=env, num_timesteps=reports * spec["updates_per_report"] * steps_per_update,
        num_evals=reports + 1, num_eval_envs=1, episode_length=1000, num_envs=NUM_ENVS, unroll_length=UNROLL,
        batch_size=MINIBATCH // UNROLL, num_minibatches=steps_per_update // MINIBATCH,
        num_updates_per_batch=EPOCHS, learning_rate=cfg.learning_rate, entropy_cost=cfg.ent_coef,
        discounting=cfg.discount, gae_lambda=cfg.gae_lambda, clipping_epsilon=cfg.clip_range,
        normalize_advantage=False, vf_loss_coefficient=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm,
        normalize_observations=False, seed=0, progress_fn=progress,
        network_factory=functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(256, 256),
                                          value_hidden_layer_sizes=(256, 256), activation=jnp.tanh),
    )
    return {"rates": sps, "sps": statistics.median(sps[-3:]), "wall_s": time.perf_counter() - t0}


# ----------------------------------------------------------------------------- driver

def run(spec: dict, tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    p = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)], cwd=tree,
                       env=env, capture_output=True, text=True)
    if p.returncode:
        raise RuntimeError(f"worker {spec} in {tree} failed:\n{p.stderr[-3000:]}")
    result = json.loads(p.stdout.strip().splitlines()[-1])
    print(tree.name, spec, {k: v for k, v in result.items() if k != "rates"},
          [round(r) for r in result["rates"]], flush=True)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--baseline-tree", type=Path, help="another checkout to measure the same way (e.g. before issue 14)")
    ap.add_argument("--chunks", type=int, default=4, help="chunks per run of ours (>= 3; median of the last three)")
    ap.add_argument("--updates-per-chunk", type=int, default=3)
    ap.add_argument("--brax-reports", type=int, default=5)
    ap.add_argument("--brax-updates-per-report", type=int, default=20)
    ap.add_argument("--seeds", type=int, nargs="*", default=[1, 2, 4, 8])
    ap.add_argument("--skip-brax", action="store_true")
    ap.add_argument("--skip-frozen-td", action="store_true", help="leave out β-dTD at TD settings with V̄ frozen")
    ap.add_argument("--out", default="benchmarks/results/ppo.md")
    args = ap.parse_args(argv)
    if args.worker:
        spec = json.loads(args.worker)
        result = brax_worker(spec) if spec["kind"] == "brax" else ours_worker(spec)
        print(json.dumps(result))
        return 0
    cmd = command_line(__file__, argv)
    load0 = os.getloadavg()
    base = {"kind": "ours", "chunks": args.chunks, "updates_per_chunk": args.updates_per_chunk, "num_seeds": 1}
    variants = {"td": dict(base, critic="td", preset="td"),
                "beta-dtd, TD settings": dict(base, critic="beta-dtd", preset="td"),
                "beta-dtd, TD settings, V̄ frozen": dict(base, critic="beta-dtd", preset="td",
                                                       extra={"dtd_target_values": "rollout"}),
                "beta-dtd, paper β-dTD preset": dict(base, critic="beta-dtd", preset="beta-dtd"),
                "beta-dtd, paper β-dTD preset, V̄ frozen": dict(base, critic="beta-dtd", preset="beta-dtd",
                                                              extra={"dtd_target_values": "rollout"}),
                "beta-iv-dtd, TD settings": dict(base, critic="beta-iv-dtd", preset="td", new=True),
                "beta-iv-dtd, paper β-dTD preset": dict(base, critic="beta-iv-dtd", preset="beta-iv-dtd", new=True)}
    trees = {"now": ROOT} | ({"before": args.baseline_tree.resolve()} if args.baseline_tree else {})
    res: dict = {}
    if args.skip_frozen_td:
        del variants["beta-dtd, TD settings, V̄ frozen"]
    for name, spec in variants.items():
        for label, tree in trees.items():
            if label == "before" and ("extra" in spec or spec.get("new")):
                continue  # the option (or the critic) did not exist
            res[(name, label)] = run(spec, tree)
    brax = None if args.skip_brax else run({"kind": "brax", "reports": args.brax_reports,
                                           "updates_per_report": args.brax_updates_per_report}, ROOT)
    seeds = {s: res[("td", "now")] if s == 1 else run(dict(base, critic="td", preset="td", num_seeds=s), ROOT)
             for s in args.seeds}
    load1 = os.getloadavg()
    td_now = res[("td", "now")]["sps"]
    lines = [
        "# PPO throughput (hopper), steady state",
        "",
        f"Command: `{cmd}`  ",
        f"Machine: {cpu_name()}, CPU only (no GPU in this task), jax {jax.__version__}; date "
        f"{datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='minutes')}; load average (1/5/15 min) "
        f"before {load0[0]:.1f}/{load0[1]:.1f}/{load0[2]:.1f}, after {load1[0]:.1f}/{load1[1]:.1f}/{load1[2]:.1f} "
        "(the machine is shared by other jobs: only ratios within this table mean anything).  ",
        f"Method: each row a subprocess, run one after the other; ours = median steps/s of the last 3 of "
        f"{args.chunks} chunks of {args.updates_per_chunk} updates (compile excluded, host work per chunk included); "
        f"Brax `ppo.train` = median `training/sps` of its last 3 of {args.brax_reports} reports of "
        f"{args.brax_updates_per_report} updates. \"before\" = the tree given as --baseline-tree (the code before "
        "issue 14), \"now\" = this tree. β = 0.572 where the TD settings are used.",
        "",
        "| trainer | PPO settings | steps/s now | steps/s before | now/before | ratio to TD (now) | ratio to TD (before) |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    td_before = res.get(("td", "before"), {}).get("sps")
    for name in variants:
        now = res[(name, "now")]
        before = res.get((name, "before"))
        b = f"{before['sps']:.0f}" if before else "–"
        nb = f"{now['sps'] / before['sps']:.2f}" if before else "–"
        rb = f"{before['sps'] / td_before:.2f}" if before and td_before else "–"
        lines.append(f"| ours, {name} | {now['settings']} | {now['sps']:.0f} | {b} | {nb} | "
                     f"{now['sps'] / td_now:.2f} | {rb} |")
    if brax:
        lines += ["", f"Brax `ppo.train`, matched settings (TD preset, 256-256 tanh): {brax['sps']:.0f} steps/s "
                  f"(reports: {', '.join(f'{r:.0f}' for r in brax['rates'])}); **ours TD / Brax = "
                  f"{td_now / brax['sps']:.2f}**" + (f" (before: {td_before / brax['sps']:.2f})" if td_before else "")
                  + "."]
    lines += ["", "Seeds vmapped (ours, td, paper TD preset): env steps/s per seed", "",
              "| seeds | steps/s, all seeds | steps/s per seed | per seed / 1 seed |", "|---:|---:|---:|---:|"]
    one = seeds[min(seeds)]["sps"] / min(seeds) if seeds else None
    for s, r in seeds.items():
        lines.append(f"| {s} | {r['sps']:.0f} | {r['sps'] / s:.0f} | {r['sps'] / s / one:.2f} |")
    lines.append("")
    text = "\n".join(lines)
    return emit(text, ROOT / args.out)


if __name__ == "__main__":
    sys.exit(main())
