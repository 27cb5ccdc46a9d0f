"""Result files of a PPO run: return curves (CSV), the run record (JSON) and the return plot.

Outputs in ``out_dir``: ``returns.csv`` (x, mean, std, n_seeds: x = environment steps per seed;
mean/std across seeds of the mean return of the training episodes that ended in the chunk,
carried forward over chunks where a seed finished none), ``returns_seed<k>.csv`` (x, return,
episodes and the chunk's mean losses), ``train.json`` (config, final return, steps/s, compile and
wall time, versions, peak RSS, each metric's last finite value per seed) and ``returns.png``.
Everything goes through `hjb_toolkit.io` (atomic, normal file modes, NaN written as its tag {"$float": "nan"}).
"""

from __future__ import annotations

import datetime
import importlib.metadata
import os
import platform
import resource
from pathlib import Path

import jax
import numpy as np
from matplotlib.figure import Figure

from hjb_toolkit.io import save_figure, write_csv, write_json
from rl.ppo import PPOConfig, Trainer


def curves(history: list[dict], num_seeds: int) -> tuple[np.ndarray, np.ndarray]:
    """(steps (P,), per-seed returns (num_seeds, P)) with NaN carried forward per seed."""
    steps = np.array([h["x"] for h in history], dtype=np.int64)
    raw = np.array([[np.nan if r is None else r for r in h["returns"]] for h in history],
                   dtype=np.float64).reshape(len(history), num_seeds).T
    filled = raw.copy()
    for k in range(num_seeds):
        last = np.nan
        for i in range(filled.shape[1]):
            if np.isfinite(filled[k, i]):
                last = filled[k, i]
            else:
                filled[k, i] = last
    return steps, filled


def final_return(returns: np.ndarray) -> float:
    """Mean over seeds of the last point of the curves (NaN if no seed has one)."""
    last = returns[:, -1] if returns.size else np.array([np.nan])
    return float(np.nanmean(last)) if np.isfinite(last).any() else float("nan")


def versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "brax", "flax", "optax", "orbax-checkpoint", "numpy"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} ({os.cpu_count()} cores)"
    except OSError:
        pass
    return platform.processor() or platform.machine()


def plot_returns(path_stem: Path, steps: np.ndarray, returns: np.ndarray, title: str) -> None:
    """``path_stem.png``: mean ± std over seeds of the return curves."""
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    # Early chunks of long-episode envs (halfcheetah) have no finished episode yet: leave
    # them out rather than averaging an empty slice.
    seen = np.isfinite(returns).any(axis=0) if returns.size else np.zeros(0, bool)
    if seen.any():
        steps, returns = steps[seen], returns[:, seen]
        mean, std = np.nanmean(returns, axis=0), np.nanstd(returns, axis=0)
        ax.plot(steps, mean, label="mean over seeds")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.25, label="± std")
        ax.legend(loc="best")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episodic return")
    ax.set_title(title)
    fig.tight_layout()
    save_figure(fig, path_stem, formats=("png",), dpi=120)


def write_results(out_dir: Path, config: PPOConfig, trainer: Trainer, history: list[dict],
                  summary: dict) -> tuple[np.ndarray, np.ndarray, float]:
    """Write every result file of the run so far; returns (steps, per-seed returns, final return)."""
    steps, returns = curves(history, config.num_seeds)
    rows = []
    for i, x in enumerate(steps):
        finite = returns[:, i][np.isfinite(returns[:, i])]
        rows.append([int(x), float(finite.mean()) if finite.size else float("nan"),
                     float(finite.std()) if finite.size else float("nan"), int(finite.size)])
    write_csv(out_dir / "returns.csv", rows, header=["x", "mean", "std", "n_seeds"])
    metric_names = sorted(history[0]["metrics"]) if history else []
    for k in range(config.num_seeds):
        seed_rows = [[int(h["x"]), float(returns[k, i]), int(h["episodes"][k])]
                     + [h["metrics"][m][k] for m in metric_names] for i, h in enumerate(history)]
        write_csv(out_dir / f"returns_seed{k}.csv", seed_rows, header=["x", "return", "episodes"] + metric_names)
    final = final_return(returns)
    last_recorded = {m: [next((h["metrics"][m][k] for h in reversed(history) if np.isfinite(h["metrics"][m][k])),
                              float("nan")) for k in range(config.num_seeds)] for m in metric_names}
    record = {
        "config": config.to_dict(),
        "final_return": final,
        "final_return_per_seed": returns[:, -1] if returns.size else np.array([np.nan]),
        # per metric, each seed's last finite value: the between-chunk checks (eval_*, critic_mc_*)
        # are NaN in the chunks between their evaluations
        "last_recorded": last_recorded,
        "env_steps_per_seed": int(steps[-1]) if steps.size else 0,
        "dt": trainer.dt,
        "discount_rate": trainer.discount_rate,
        "obs_size": trainer.obs_size,
        "action_size": trainer.action_size,
        "versions": versions(),
        "cpu": cpu_name(),
        "jax_devices": [str(d) for d in jax.devices()],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,  # this process's, so far
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        **summary,
    }
    write_json(out_dir / "train.json", record)
    noise = f", noise {config.noise} ({config.noise_target})" if config.noise else ""
    beta = f", β={config.beta}" if config.beta is not None else ""
    plot_returns(out_dir / "returns", steps, returns, f"{config.env}: {config.critic}{beta}{noise}")
    return steps, returns, final


__all__ = ["cpu_name", "curves", "final_return", "plot_returns", "versions", "write_results"]
