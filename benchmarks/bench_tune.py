"""Per-trial overhead of tuning: trials that differ only in their continuous hyperparameters,
with the compiled chunk reused (now) against recompiled per trial (as before issue 14).

    python benchmarks/bench_tune.py [--trials 6] [--updates 20] [--out benchmarks/results/tune.md]

Each trial is one `rl.train_loop.run_training` call of the hopper paper TD preset's shapes
(generalized backend, 64 envs × 32 steps, 7 epochs × 4 minibatches, 256-256 networks, 1 seed) with
a fresh learning rate, clip range, entropy and value weights and GAE λ, as DEHB would propose.
"recompile" clears the trainer cache before each trial, which is exactly what every trial paid
before the hyperparameters became runtime inputs (each had its own cache key); "reuse" keeps it.
The two modes alternate trial by trial in one process (the machine is shared: only the ratio is
meaningful), the first trial of the run, which compiles in both modes, is left out, and the
medians of the trial wall times are reported.
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from rl import train_loop
from rl.presets import from_preset
from rl.results import cpu_name

from _report import command_line, emit  # benchmarks/_report.py (this folder is sys.path[0])


def trial_config(i: int, updates: int):
    r = np.random.default_rng(i)
    return from_preset("paper", env="hopper", critic="td").replace(
        total_timesteps=updates * 64 * 32, updates_per_chunk=updates,
        learning_rate=float(10 ** r.uniform(-5, -2.5)), clip_range=float(r.uniform(0.05, 0.9)),
        ent_coef=float(r.uniform(0, 0.3)), vf_coef=float(r.uniform(0.01, 1)), gae_lambda=float(r.uniform(0.8, 0.999)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=6, help="trials per mode (after the first, compiling one)")
    ap.add_argument("--updates", type=int, default=20, help="PPO updates per trial (one chunk)")
    ap.add_argument("--out", default="benchmarks/results/tune.md")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    times = {"recompile": [], "reuse": []}
    compiles = {"recompile": [], "reuse": []}
    with tempfile.TemporaryDirectory() as d:
        train_loop.run_training(trial_config(0, args.updates), Path(d) / "warm", progress=False)
        for i in range(1, 2 * args.trials + 1):
            mode = "recompile" if i % 2 else "reuse"
            if mode == "recompile":
                train_loop._CACHE.clear()
            t0 = time.perf_counter()
            r = train_loop.run_training(trial_config(i, args.updates), Path(d) / str(i), progress=False)
            times[mode].append(time.perf_counter() - t0)
            compiles[mode].append(r.compile_seconds)
            print(mode, f"{times[mode][-1]:.1f} s (compile {r.compile_seconds:.1f} s)", flush=True)
    load1 = os.getloadavg()
    med = {k: statistics.median(v) for k, v in times.items()}
    cmd = command_line(__file__, argv)
    lines = [
        "# Tuning: per-trial overhead, compiled chunk reused against recompiled",
        "",
        f"Command: `{cmd}`  ",
        f"Machine: {cpu_name()}, CPU only (no GPU in this task), jax {jax.__version__}; "
        f"date {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='minutes')}; load average "
        f"(1/5/15 min) before {load0[0]:.1f}/{load0[1]:.1f}/{load0[2]:.1f}, after "
        f"{load1[0]:.1f}/{load1[1]:.1f}/{load1[2]:.1f} (shared machine: compare within this table only).  ",
        f"Trials: hopper, paper TD preset shapes (generalized, 64 envs × 32 steps, 7 × 4 minibatches of 512, "
        f"256-256), {args.updates} updates ({args.updates * 2048} steps) each, 1 seed, a new learning rate, clip "
        f"range, entropy/value weights and λ per trial; {args.trials} trials per mode, alternating, medians.",
        "",
        "| mode | median trial wall (s) | median compile (s) | trials |",
        "|---|---:|---:|---:|",
        f"| recompile (before: every trial its own program) | {med['recompile']:.1f} | "
        f"{statistics.median(compiles['recompile']):.1f} | {len(times['recompile'])} |",
        f"| reuse (now: hyperparameters are runtime inputs) | {med['reuse']:.1f} | "
        f"{statistics.median(compiles['reuse']):.1f} | {len(times['reuse'])} |",
        "",
        f"Per-trial overhead removed: {med['recompile'] - med['reuse']:.1f} s per trial; "
        f"reuse/recompile wall ratio {med['reuse'] / med['recompile']:.2f}.",
        "",
    ]
    text = "\n".join(lines)
    return emit(text, args.out)


if __name__ == "__main__":
    sys.exit(main())
