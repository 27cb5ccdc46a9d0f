"""Policy iteration on fitted models: one compilation per model structure against one per fit (issue 32).

    python benchmarks/bench_learner_compiles.py                 # pendulum, 3 budgets (≈ 3 min on 2 cores)
    python benchmarks/bench_learner_compiles.py --out benchmarks/results/learner_compiles.md

The control study's model-based learner fits μ̂, σ̂ from N env steps and runs policy iteration
(`pde_solvers.optimal.policy_iteration`) on the fit. **Closure form** (before issue 32): the fitted SDE is a
plain ControlledSDE whose coefficients are constants of its closures, so every fit traces and compiles
its own programs. **Parametric form** (`studies.control.learned.learner_sde`, a `ParametricSDE`): the
coefficients are arguments, and every fit of one structure reuses the programs of the first. Both run the
same fits (nested budgets of one PD-plus-noise stream, the study's `LearnerConfig` but for the budgets),
alternating fit by fit in one process; each row is one fit: wall seconds and the programs lowered
(`jax.monitoring`'s lowering event, as tests/studies/test_compile_counts.py counts them).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from jax import monitoring  # noqa: E402

import _report  # noqa: E402

from rl import envs as rl_envs  # noqa: E402
from rl import sde_env  # noqa: E402
from studies.control import learned  # noqa: E402
from studies.control.config import LearnerConfig  # noqa: E402

LOWERING = "/jax/core/compile/jaxpr_to_mlir_module_duration"


@contextlib.contextmanager
def _compiles():
    count = [0]

    def listener(event, _seconds, **_kw):
        if event == LOWERING:
            count[0] += 1

    monitoring.register_event_duration_secs_listener(listener)
    try:
        yield count
    finally:
        monitoring.unregister_event_duration_listener(listener)


def _closure_feedback(env, model, config):
    """learned.learned_feedback with the fitted SDE in closure form (the code before issue 32)."""
    plain = sde_env.action_sde(model.controlled_sde(env.sde.reward_rate), env.action_scale)
    return learned.learned_feedback(env, model, config, fitted=plain)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="sde:pendulum")
    ap.add_argument("--budgets", type=int, nargs="+", default=[1000, 4000, 16000])
    ap.add_argument("--out", default="", help="write the markdown report here too")
    args = ap.parse_args(argv)
    env = rl_envs.make_env(args.env)
    config = LearnerConfig(budgets=tuple(args.budgets))
    stream = learned.collect(env, learned.behaviour_policy(env, config.behaviour_std), max(args.budgets),
                             jax.random.PRNGKey(0))
    lines = ["# Policy iteration on fitted models: programs per structure against per fit", "",
             f"Command: `{_report.command_line(__file__, argv)}`", "",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load "
             f"{os.getloadavg()[0]:.1f}; {_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M} UTC. Env {args.env}, "
             f"{config.cells} cells, at most {config.max_iterations} evaluations, the two forms alternating fit by fit.", "",
             "| N | closure: s | closure: programs | parametric: s | parametric: programs | closure / parametric | max abs Δ action |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    for n in args.budgets:
        model = learned.fit(env, learned.budget_prefix(stream, n), config.degree)
        t = time.perf_counter()
        with _compiles() as c_closure:
            a = _closure_feedback(env, model, config)
        s_closure = time.perf_counter() - t
        t = time.perf_counter()
        with _compiles() as c_param:
            b = learned.learned_feedback(env, model, config)
        s_param = time.perf_counter() - t
        gap = float(np.max(np.abs(np.asarray(a.actions) - np.asarray(b.actions))))
        lines.append(f"| {n} | {s_closure:.1f} | {c_closure[0]} | {s_param:.1f} | {c_param[0]} | "
                     f"{s_closure / s_param:.1f} | {gap:.1e} |")
        print(lines[-1], flush=True)
    return _report.emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    sys.exit(main())
