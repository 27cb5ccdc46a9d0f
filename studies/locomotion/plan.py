"""``hjbtk study locomotion --plan``: what a grid costs before it runs (env steps, memory, time).

Per run of the grid (`studies.locomotion.LocomotionConfig.runs`; its seeds vmapped in one process on
one device) and in total:

- **environment steps**: seeds × steps per seed (whole chunks), plus those of the between-chunk
  checks (critic accuracy: checks × seeds × M·R·H; evaluation episodes: checks × seeds × episodes
  × episode_length), which are timed at TD's rate of the same env and noise (rollouts without SGD);
- **memory** (an estimate, not a measurement): the arrays one run keeps, from the sizes —
  parameters of the actor and the critic with Adam's two moments, the rollout batch
  (num_envs × num_steps transitions: s, s′, a and eight scalars, twice for the minibatch copy) and
  the environments' states (num_envs × the bytes of one state, :data:`STATE_BYTES`), all float32,
  times the seeds. XLA's workspace and the compiled program come on top (typically a few hundred MB
  to 2 GB of process memory on CPU); where a committed run recorded its peak RSS
  (``peak_rss_mb`` in its ``train.json``) the plan prints it beside the estimate;
- **time at this machine's rate**: env steps / steps per second, where the rate (all seeds) is the
  committed measurement of the same env, critic, PPO settings and noise (0 or > 0) under
  ``docs/results/**/runs/*/`` (``run.json``; the CPU that made it from its ``train.json``), else of
  the nearest measured run (noise 0.01 → 0.05; beta-naive-dtd → beta-dtd, the same two gradient
  passes; another env → the hopper rate scaled by the two envs' raw step rates, :data:`RAW_RATES`).
  Each row says which. The CPU of this machine is named from ``/proc/cpuinfo``: rates measured on
  another CPU are that CPU's (BENCHMARKS.md: the two kinds of 2-core machine differ by up to 1.6×);
- **time on a GPU**: from :data:`GPU_RATES` (``docs/results/gpu-rates.csv``), the committed GPU
  measurements of the same env (critic and noise matched as above; no scaling across envs);
  "not measured" while it is empty (it is today: no GPU has been lent to this project yet).

Nothing is trained, compiled or written.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

from rl.presets import from_preset
from rl.results import cpu_name

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"
"""Committed results: ``<study>/runs/<key>/{run,train}.json`` give the measured CPU rates."""
GPU_RATES = RESULTS / "gpu-rates.csv"
"""Committed GPU rates: device, env, critic, noise, ppo_settings, seeds, steps_per_second, date, command."""
GPU_COLUMNS = ("device", "env", "critic", "noise", "ppo_settings", "seeds", "steps_per_second", "date", "command")

#: Observation and action sizes (the registry's summaries, `rl.envs`).
SIZES = {"hopper": (11, 3), "halfcheetah": (17, 6), "ant": (27, 8), "humanoid": (244, 17)}
#: Bytes of one environment's state (float32 pytree, generalized backend, `jax.eval_shape` of the
#: wrapper's reset; measured 2026-12-18).
STATE_BYTES = {"hopper": 3_724, "halfcheetah": 9_272, "ant": 11_328, "humanoid": 23_032}
#: Raw step rates (64 vmapped envs, random actions, generalized backend, one 2-core CPU;
#: DESIGN.md §7), only used to scale a measured hopper rate to another env.
RAW_RATES = {"hopper": 6600.0, "halfcheetah": 2200.0, "ant": 5000.0, "humanoid": 1500.0}
#: Critics whose training cost is another's (same passes through the network per SGD step).
RATE_PROXIES = {"beta-naive-dtd": "beta-dtd"}


@dataclass(frozen=True)
class Rate:
    steps_per_second: float
    source: str
    device: str


def _rate_key(env: str, critic: str, noise: float, ppo_settings: str) -> tuple:
    return env, critic, noise > 0, ppo_settings


def measured_rates(root: Path = RESULTS) -> dict[tuple, Rate]:
    """(env, critic, noise > 0, ppo_settings) → the committed run's rate (all seeds); the fastest-
    recorded wins where several runs share a key (the least disturbed by other load)."""
    out: dict[tuple, Rate] = {}
    for path in sorted(root.glob("**/runs/*/run.json")):
        try:
            run = json.loads(path.read_text())
            train = json.loads((path.parent / "train.json").read_text())
            r = run["run"]
            key = _rate_key(r["env"], r["critic"], float(r["noise"]), r.get("ppo_settings", "own"))
            rate = float(run["steps_per_second"])
        except (OSError, KeyError, ValueError, TypeError):
            continue
        if math.isfinite(rate) and rate > 0 and (key not in out or rate > out[key].steps_per_second):
            out[key] = Rate(rate, str(path.parent.relative_to(root)), str(train.get("cpu", "unknown CPU")))
    return out


def peak_rss_mb(root: Path = RESULTS) -> dict[str, float]:
    """env → the largest ``peak_rss_mb`` a committed run's ``train.json`` recorded (process memory)."""
    out: dict[str, float] = {}
    for path in sorted(root.glob("**/runs/*/train.json")):
        try:
            train = json.loads(path.read_text())
            env, rss = train["config"]["env"], float(train["peak_rss_mb"])
        except (OSError, KeyError, ValueError, TypeError):
            continue
        out[env] = max(rss, out.get(env, 0.0))
    return out


def gpu_rates(path: Path = GPU_RATES) -> dict[tuple, Rate]:
    """The committed GPU rates (:data:`GPU_RATES`), keyed as :func:`measured_rates`."""
    if not path.exists():
        return {}
    out = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            key = _rate_key(row["env"], row["critic"], float(row["noise"]), row["ppo_settings"])
            out[key] = Rate(float(row["steps_per_second"]), f"{path.name}, {row['date']}", row["device"])
    return out


def lookup(rates: dict[tuple, Rate], env: str, critic: str, noise: float, ppo_settings: str,
           scale_envs: bool = True) -> Rate | None:
    """The rate of a run: measured, or derived from the nearest measured one (module doc); another
    env's hopper rate is scaled only with ``scale_envs`` (the raw rates are CPU rates)."""
    critics = [critic] + ([RATE_PROXIES[critic]] if critic in RATE_PROXIES else [])
    for c in critics:  # any noise > 0 costs the same (the perturbation runs every step): the key says > 0
        hit = rates.get(_rate_key(env, c, noise, ppo_settings))
        if hit is not None:
            return Rate(hit.steps_per_second, hit.source + (f" (as {c})" if c != critic else ""), hit.device)
    if scale_envs and env != "hopper" and env in RAW_RATES:
        base = lookup(rates, "hopper", critic, noise, ppo_settings)
        if base is not None:
            factor = RAW_RATES[env] / RAW_RATES["hopper"]
            return Rate(base.steps_per_second * factor, f"hopper × {factor:.2f} (raw step rates): {base.source}",
                        base.device)
    return None


def network_parameters(obs: int, act: int, hidden: tuple[int, ...]) -> int:
    """Parameters of the actor (mean head + log σ) and the critic MLPs."""
    def mlp(n_in, n_out):
        sizes = (n_in, *hidden, n_out)
        return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:]))

    return mlp(obs, act) + act + mlp(obs, 1)


def memory_bytes(env: str, config) -> int:
    """The estimated array memory of one run (module doc), all seeds."""
    obs, act = SIZES[env]
    params = network_parameters(obs, act, tuple(config.hidden_sizes))
    batch = config.num_envs * config.num_steps * (3 * obs + act + 8) * 2
    per_seed = 4 * (3 * params + batch) + config.num_envs * STATE_BYTES[env]
    return config.num_seeds * per_seed


def check_steps(config, cfg) -> int:
    """Env steps of the between-chunk checks of one run, all seeds: critic accuracy (checks × M·R·H)
    and evaluation episodes (checks × episodes × episode_length)."""
    evaluation, accuracy = config.checks()
    total = 0
    if accuracy.every:
        total += (cfg.num_chunks // accuracy.every) * accuracy.env_steps(cfg.discount, cfg.num_seeds)
    if evaluation.every:
        total += (cfg.num_chunks // evaluation.every) * cfg.num_seeds * evaluation.episodes * cfg.episode_length
    return total


def plan_rows(config, rates: dict[tuple, Rate] | None = None, gpu: dict[tuple, Rate] | None = None) -> list[dict]:
    """One row per run of the grid ``config`` (a `studies.locomotion.LocomotionConfig`)."""
    rates = measured_rates() if rates is None else rates
    gpu = gpu_rates() if gpu is None else gpu
    rows = []
    for run in config.runs():
        cfg = from_preset(config.preset, env=run.env, critic=run.critic, noise=run.noise,
                          noise_target=run.noise_target, dtd_target_state=run.dtd_target,
                          ppo_settings=run.ppo_settings, num_seeds=config.seeds, total_timesteps=config.steps,
                          **dict(config.overrides))
        steps = cfg.num_updates * cfg.batch_size * cfg.num_seeds
        extra = check_steps(config, cfg)
        cpu = lookup(rates, run.env, run.critic, run.noise, run.ppo_settings)
        cpu_checks = lookup(rates, run.env, "td", run.noise, "own")  # rollouts without SGD: at TD's rate
        g = lookup(gpu, run.env, run.critic, run.noise, run.ppo_settings, scale_envs=False)
        rows.append({"run": run.key, "env_steps": steps, "memory_mb": memory_bytes(run.env, cfg) / 2**20,
                     "cpu_rate": cpu.steps_per_second if cpu else math.nan, "cpu_source": cpu.source if cpu else "",
                     "cpu_device": cpu.device if cpu else "",
                     "check_steps": extra,
                     "cpu_hours": (steps / cpu.steps_per_second
                                   + (extra / cpu_checks.steps_per_second if extra and cpu_checks else 0.0)) / 3600
                     if cpu and (cpu_checks or not extra) else math.nan,
                     "gpu_rate": g.steps_per_second if g else math.nan, "gpu_device": g.device if g else "",
                     "gpu_hours": steps / g.steps_per_second / 3600 if g else math.nan})
    return rows


def format_plan(config, rows: list[dict], this_cpu: str | None = None) -> str:
    """The text that ``--plan`` prints."""
    this_cpu = cpu_name() if this_cpu is None else this_cpu
    total_steps = sum(r["env_steps"] for r in rows)
    total_checks = sum(r["check_steps"] for r in rows)
    measured = sorted({r["cpu_device"] for r in rows if r["cpu_device"]})
    lines = [f"locomotion grid: {len(config.envs)} envs × {len(config.noise_levels)} noise levels × "
             f"{len(config.critics)} critics → {len(rows)} runs, {config.seeds} seeds (vmapped) × {config.steps} "
             f"steps each",
             f"this machine: {this_cpu}; CPU rates measured on: {', '.join(measured) or 'none'}", "",
             f"{'run':<48} {'env steps':>11} {'memory MB':>9} {'CPU steps/s':>11} {'CPU h':>7} {'GPU h':>7}  "
             f"CPU rate from"]
    for r in rows:
        cpu_h = f"{r['cpu_hours']:7.1f}" if math.isfinite(r["cpu_hours"]) else f"{'?':>7}"
        gpu_h = f"{r['gpu_hours']:7.2f}" if math.isfinite(r["gpu_hours"]) else f"{'-':>7}"
        rate = f"{r['cpu_rate']:11.0f}" if math.isfinite(r["cpu_rate"]) else f"{'?':>11}"
        lines.append(f"{r['run']:<48} {r['env_steps']:>11d} {r['memory_mb']:9.1f} {rate} {cpu_h} {gpu_h}  "
                     f"{r['cpu_source'] or 'no measured rate'}")
    cpu_total = sum(r["cpu_hours"] for r in rows)
    gpu_known = [r for r in rows if math.isfinite(r["gpu_hours"])]
    lines += ["", f"total: {total_steps:,} env steps of training"
              + (f" + {total_checks:,} of critic-accuracy rollouts and evaluation episodes (at TD's rate)"
                 if total_checks else "") + "; largest run's arrays ≈ "
                  f"{max((r['memory_mb'] for r in rows), default=0):.0f} MB (estimate, XLA workspace not included)",
              "measured peak RSS of committed runs (train.json): "
              + (", ".join(f"{env} {mb:.0f} MB" for env, mb in sorted(peak_rss_mb().items())) or "none recorded yet"),
              f"time at the measured CPU rate, runs one after another: "
              + (f"{cpu_total:.1f} h" if math.isfinite(cpu_total) else "unknown (a run has no measured rate)"),
              "time on a GPU: " + (f"{sum(r['gpu_hours'] for r in gpu_known):.2f} h for the {len(gpu_known)} of "
                                   f"{len(rows)} runs with a measured rate ({GPU_RATES.name})" if gpu_known
                                   else f"not measured (no GPU rate committed in docs/results/{GPU_RATES.name})")]
    return "\n".join(lines)


def plan(config) -> str:
    """:func:`format_plan` of :func:`plan_rows` of ``config``."""
    return format_plan(config, plan_rows(config))


__all__ = ["GPU_COLUMNS", "GPU_RATES", "RAW_RATES", "RESULTS", "SIZES", "STATE_BYTES", "Rate", "format_plan",
           "check_steps", "gpu_rates", "lookup", "measured_rates", "peak_rss_mb", "memory_bytes", "network_parameters", "plan", "plan_rows"]
