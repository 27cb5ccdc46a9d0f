"""Drive a PPO run in jitted chunks: progress, metrics, NaN guard, checkpoints, result files.

`run_training(config, out_dir)` alternates one jitted chunk (``updates_per_chunk`` PPO updates for
every seed, `rl.ppo.Trainer.chunk`) with host work: a progress line (steps/s, return), the NaN
guard, results and orbax checkpoints. Everything a chunk depends on (parameters, optimiser,
normaliser, environment states, RNG) is in the checkpointed state and the host-side history is
in the checkpoint's metadata, so on CPU a resumed run ends with the same numbers as an
uninterrupted one.

Outputs in ``out_dir``: ``returns.csv`` (x, mean, std, n_seeds: x = environment steps per seed;
mean/std across seeds of the mean return of the training episodes that ended in the chunk,
carried forward over chunks where a seed finished none), ``returns_seed<k>.csv`` (x, return and
the chunk's mean losses), ``train.json`` (config, final return, steps/s, compile and wall time,
versions), ``returns.png``, ``checkpoints/`` (orbax; the last two are kept). Files are written
atomically.
"""

from __future__ import annotations

import csv
import datetime
import io
import json
import math
import os
import platform
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np

from rl.ppo import PPOConfig, Trainer, make_trainer

_TRAINERS: dict[PPOConfig, Trainer] = {}
_COMPILED: dict[PPOConfig, tuple] = {}


@dataclass(frozen=True)
class TrainResult:
    """What a run produced.

    Attributes:
        final_return: mean over seeds of the last recorded episodic return.
        returns: (num_seeds, num_points) per-seed return curve (after carrying values forward).
        steps: (num_points,) environment steps per seed at each point.
        steps_per_second: environment steps (all seeds) per second of running, compile excluded.
        wall_seconds: wall time of this call (compile included).
        compile_seconds: time spent compiling the chunk in this call (0 if it was cached).
        out_dir: the output folder.
        completed: all chunks of the run are done.
        diverged: None, or the message naming what became non-finite.
    """

    final_return: float
    returns: np.ndarray
    steps: np.ndarray
    steps_per_second: float
    wall_seconds: float
    compile_seconds: float
    out_dir: Path
    completed: bool
    diverged: str | None = None
    metrics: dict = field(default_factory=dict)


def get_trainer(config: PPOConfig) -> Trainer:
    """`make_trainer(config)`, cached per process (the seed does not change the compiled code)."""
    key = config.replace(seed=0)
    if key not in _TRAINERS:
        _TRAINERS[key] = make_trainer(key)
    trainer = _TRAINERS[key]
    return trainer if config.seed == 0 else _with_config(trainer, config)


def _with_config(trainer: Trainer, config: PPOConfig) -> Trainer:
    import dataclasses

    return dataclasses.replace(trainer, config=config)


def _compiled_chunk(trainer: Trainer, state) -> tuple[object, float]:
    key = trainer.config.replace(seed=0)
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t0 = time.perf_counter()
    compiled = trainer.chunk.lower(state).compile()
    _COMPILED[key] = compiled
    return compiled, time.perf_counter() - t0


# ----------------------------------------------------------------------------- atomic files

def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    _atomic_write_bytes(path, buf.getvalue().encode())


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


def _write_json(path: Path, obj) -> None:
    _atomic_write_bytes(path, (json.dumps(_jsonable(obj), indent=2) + "\n").encode())


# ----------------------------------------------------------------------------- checkpoints

def _manager(ckpt_dir: Path, create: bool):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=2, create=create, enable_async_checkpointing=False)
    return ocp.CheckpointManager(ckpt_dir.absolute(), options=options, item_names=("state", "meta"))


def _leaves(state) -> dict:
    return {f"{i:05d}": leaf for i, leaf in enumerate(jax.tree.leaves(state))}


def _save_checkpoint(ckpt_dir: Path, step: int, state, meta: dict) -> None:
    import orbax.checkpoint as ocp

    with _manager(ckpt_dir, create=True) as mngr:
        mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_leaves(state)),
                                                meta=ocp.args.JsonSave(_jsonable(meta))))
        mngr.wait_until_finished()


def has_checkpoint(out_dir: str | Path) -> bool:
    ckpt_dir = Path(out_dir) / "checkpoints"
    if not ckpt_dir.is_dir():
        return False
    with _manager(ckpt_dir, create=False) as mngr:
        return mngr.latest_step() is not None


def load_checkpoint_meta(out_dir: str | Path) -> dict:
    """The metadata (config, history) of the latest checkpoint in ``out_dir``.

    Raises:
        ValueError: no checkpoint, or an unreadable one.
    """
    import orbax.checkpoint as ocp

    out_dir = Path(out_dir)
    if not has_checkpoint(out_dir):
        raise ValueError(f"no checkpoint to resume from in {str(out_dir)!r}")
    try:
        with _manager(out_dir / "checkpoints", create=False) as mngr:
            step = mngr.latest_step()
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:  # orbax raises many types for damaged files
        raise ValueError(f"the checkpoint in {str(out_dir)!r} is unreadable ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(meta, dict) or "config" not in meta or "history" not in meta:
        raise ValueError(f"the checkpoint in {str(out_dir)!r} is unreadable (metadata incomplete)")
    return meta


def load_config(out_dir: str | Path) -> PPOConfig:
    """The PPOConfig of the run checkpointed in ``out_dir`` (ValueError if none)."""
    return PPOConfig.from_dict(load_checkpoint_meta(out_dir)["config"])


def _restore(out_dir: Path, abstract_state) -> tuple[object, dict]:
    import orbax.checkpoint as ocp

    meta = load_checkpoint_meta(out_dir)
    abstract = _leaves(abstract_state)
    try:
        with _manager(out_dir / "checkpoints", create=False) as mngr:
            step = mngr.latest_step()
            leaves = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))["state"]
    except Exception as e:
        raise ValueError(f"the checkpoint in {str(out_dir)!r} is unreadable ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from None
    if sorted(leaves) != sorted(abstract):
        raise ValueError(f"the checkpoint in {str(out_dir)!r} does not match this configuration's state")
    for k, ref in abstract.items():
        if tuple(leaves[k].shape) != tuple(ref.shape) or leaves[k].dtype != ref.dtype:
            raise ValueError(f"the checkpoint in {str(out_dir)!r} does not match this configuration's state "
                             f"(leaf {k}: {leaves[k].shape} {leaves[k].dtype} vs {ref.shape} {ref.dtype})")
    treedef = jax.tree.structure(abstract_state)
    state = jax.tree.unflatten(treedef, [jax.numpy.asarray(leaves[k]) for k in sorted(leaves)])
    return state, meta


# ----------------------------------------------------------------------------- results

def _curves(history: list[dict], num_seeds: int) -> tuple[np.ndarray, np.ndarray]:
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


def _versions() -> dict:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "brax", "flax", "optax", "orbax-checkpoint", "numpy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} ({os.cpu_count()} cores)"
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _plot(path: Path, steps: np.ndarray, returns: np.ndarray, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    if steps.size:
        mean = np.nanmean(returns, axis=0) if returns.size else np.array([])
        std = np.nanstd(returns, axis=0) if returns.size else np.array([])
        ax.plot(steps, mean, label="mean over seeds")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.25, label="± std")
        ax.legend(loc="best")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episodic return")
    ax.set_title(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    _atomic_write_bytes(path, buf.getvalue())


def _write_results(out_dir: Path, config: PPOConfig, trainer: Trainer, history: list[dict],
                   summary: dict) -> tuple[np.ndarray, np.ndarray, float]:
    steps, returns = _curves(history, config.num_seeds)
    rows = []
    for i, x in enumerate(steps):
        col = returns[:, i]
        finite = col[np.isfinite(col)]
        rows.append([int(x), float(finite.mean()) if finite.size else "",
                     float(finite.std()) if finite.size else "", int(finite.size)])
    _write_csv(out_dir / "returns.csv", ["x", "mean", "std", "n_seeds"], rows)
    metric_names = sorted(history[0]["metrics"]) if history else []
    for k in range(config.num_seeds):
        seed_rows = [[int(h["x"]), "" if not np.isfinite(returns[k, i]) else float(returns[k, i]),
                      int(h["episodes"][k])] + [h["metrics"][m][k] for m in metric_names]
                     for i, h in enumerate(history)]
        _write_csv(out_dir / f"returns_seed{k}.csv", ["x", "return", "episodes"] + metric_names, seed_rows)
    last = returns[:, -1] if returns.size else np.array([np.nan])
    final_return = float(np.nanmean(last)) if np.isfinite(last).any() else float("nan")
    record = {
        "config": config.to_dict(),
        "final_return": final_return,
        "final_return_per_seed": last,
        "env_steps_per_seed": int(steps[-1]) if steps.size else 0,
        "dt": trainer.dt,
        "discount_rate": trainer.discount_rate,
        "obs_size": trainer.obs_size,
        "action_size": trainer.action_size,
        "versions": _versions(),
        "cpu": _cpu_name(),
        "jax_devices": [str(d) for d in jax.devices()],
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        **summary,
    }
    _write_json(out_dir / "train.json", record)
    noise = f", noise {config.noise} ({config.noise_target})" if config.noise else ""
    beta = f", β={config.beta}" if config.beta is not None else ""
    _plot(out_dir / "returns.png", steps, returns, f"{config.env}: {config.critic}{beta}{noise}")
    return steps, returns, final_return


# ----------------------------------------------------------------------------- progress

def _progress_line(config: PPOConfig, chunk: int, steps: int, rate: float, ret: float, eta_s: float) -> str:
    total = config.num_chunks
    width = 24
    filled = int(round(width * chunk / total))
    bar = "#" * filled + "." * (width - filled)
    eta = f"{eta_s / 60:.1f} min" if math.isfinite(eta_s) else "?"
    ret_s = f"{ret:8.1f}" if math.isfinite(ret) else "       -"
    return (f"[{config.env}/{config.critic}] [{bar}] {steps:>9d}/{config.num_updates * config.batch_size} steps "
            f"{rate:8.0f} steps/s  return {ret_s}  eta {eta}")


def _non_finite(metrics: dict) -> list[str]:
    bad = []
    for name, values in metrics.items():
        if name == "params_finite":
            seeds = np.flatnonzero(np.asarray(values).min(axis=1) < 1)
            if seeds.size:
                bad.append(f"parameters (seed {', '.join(map(str, seeds))})")
            continue
        finite = np.isfinite(np.asarray(values)).all(axis=1)
        if not finite.all():
            bad.append(f"{name} (seed {', '.join(map(str, np.flatnonzero(~finite)))})")
    return bad


# ----------------------------------------------------------------------------- run

def run_training(config: PPOConfig, out_dir: str | Path, *, resume: bool = False, progress: bool = True,
                 max_chunks: int | None = None, checkpoint_interval_s: float = 60.0) -> TrainResult:
    """Train PPO per ``config``, writing results and checkpoints to ``out_dir``.

    Args:
        config: the run (`rl.ppo.PPOConfig`).
        out_dir: output folder (created).
        resume: continue from the latest checkpoint in ``out_dir`` (its config must equal
            ``config``).
        progress: print a progress line per chunk on stderr.
        max_chunks: run at most this many chunks in this call (the run stays resumable); None: to
            the end.
        checkpoint_interval_s: save a checkpoint after a chunk when this much time passed since the
            last one (and always after the last chunk of the call).

    Returns:
        A `TrainResult`. If a chunk produced non-finite numbers the run stops before it,
        ``diverged`` names what diverged, and the last good checkpoint and results stay on disk.

    Raises:
        ValueError: ``resume`` without a (readable) checkpoint, a checkpoint of another config,
            or a fresh run into a folder that already holds checkpoints. Nothing is deleted.
    """
    t_call = time.perf_counter()
    if not isinstance(config, PPOConfig):
        raise TypeError(f"config must be a PPOConfig, got {type(config).__name__}")
    if max_chunks is not None and (int(max_chunks) != max_chunks or max_chunks < 1):
        raise ValueError(f"max_chunks must be an integer >= 1 or None, got {max_chunks!r}")
    out_dir = Path(out_dir)
    ckpt_dir = out_dir / "checkpoints"
    if resume:
        saved = load_config(out_dir)
        if saved != config:
            diff = sorted(k for k, v in config.to_dict().items() if saved.to_dict().get(k) != v)
            raise ValueError(f"the checkpoint in {str(out_dir)!r} is of another configuration "
                             f"(differs in {', '.join(diff)})")
    elif ckpt_dir.exists() and has_checkpoint(out_dir):
        raise ValueError(f"{str(out_dir)!r} already holds a run's checkpoints; resume it or choose another --out")

    trainer = get_trainer(config)
    keys = trainer.seed_keys()
    if resume:
        state, meta = _restore(out_dir, jax.eval_shape(trainer.init, keys))
        history = list(meta["history"])
        prior = dict(meta.get("totals", {}))
    else:
        state = trainer.init(keys)
        history, prior = [], {}
    start_chunk = len(history)
    end_chunk = config.num_chunks if max_chunks is None else min(config.num_chunks, start_chunk + max_chunks)
    if start_chunk >= end_chunk:  # a finished run: nothing to do, leave its files as they are
        steps, returns = _curves(history, config.num_seeds)
        last = returns[:, -1]
        final = float(np.nanmean(last)) if np.isfinite(last).any() else float("nan")
        return TrainResult(final_return=final, returns=returns, steps=steps, steps_per_second=float("nan"),
                           wall_seconds=time.perf_counter() - t_call, compile_seconds=0.0, out_dir=out_dir,
                           completed=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    compiled, compile_s = _compiled_chunk(trainer, state)

    run_s, steps_done, diverged = 0.0, 0, None
    last_save, saved_chunk = time.perf_counter(), start_chunk
    last_metrics: dict = {}
    for c in range(start_chunk, end_chunk):
        t0 = time.perf_counter()
        new_state, metrics = compiled(state)
        metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
        dt = time.perf_counter() - t0
        bad = _non_finite(metrics)
        if bad:
            x0 = c * config.steps_per_chunk
            diverged = (f"training diverged in chunk {c + 1} (after {x0} steps): non-finite {'; '.join(bad)}; "
                        f"kept the last good checkpoint (chunk {saved_chunk}) and results")
            break
        state = new_state
        run_s += dt
        steps_done += config.steps_per_chunk * config.num_seeds
        episodes = metrics["episodes"].sum(axis=1)
        seed_returns = np.where(episodes > 0, metrics["return_sum"].sum(axis=1) / np.maximum(episodes, 1), np.nan)
        means = {k: v.mean(axis=1) for k, v in metrics.items()
                 if k not in ("episodes", "return_sum", "params_finite")}
        last_metrics = {k: float(v.mean()) for k, v in means.items()}
        history.append({"x": (c + 1) * config.steps_per_chunk,
                        "returns": [None if not np.isfinite(r) else float(r) for r in seed_returns],
                        "episodes": [int(e) for e in episodes],
                        "metrics": {k: [float(x) for x in v] for k, v in means.items()}})
        rate = steps_done / run_s if run_s > 0 else float("nan")
        totals = {"run_seconds": prior.get("run_seconds", 0.0) + run_s,
                  "env_steps_all_seeds": prior.get("env_steps_all_seeds", 0) + steps_done}
        is_last = c + 1 == end_chunk
        if is_last or time.perf_counter() - last_save >= checkpoint_interval_s:
            _save_checkpoint(ckpt_dir, c + 1, state,
                             {"config": config.to_dict(), "history": history, "totals": totals})
            last_save, saved_chunk = time.perf_counter(), c + 1
            summary = _summary(config, c + 1, rate, compile_s, t_call, totals, None)
            _write_results(out_dir, config, trainer, history, summary)
        if progress:
            _, curve = _curves(history, config.num_seeds)
            ret = float(np.nanmean(curve[:, -1])) if np.isfinite(curve[:, -1]).any() else float("nan")
            eta = (config.num_chunks - c - 1) * config.steps_per_chunk * config.num_seeds / rate
            print(_progress_line(config, c + 1, (c + 1) * config.steps_per_chunk, rate, ret, eta),
                  file=sys.stderr, flush=True)

    rate = steps_done / run_s if run_s > 0 else float("nan")
    totals = {"run_seconds": prior.get("run_seconds", 0.0) + run_s,
              "env_steps_all_seeds": prior.get("env_steps_all_seeds", 0) + steps_done}
    if diverged:
        if saved_chunk < len(history):  # checkpoint the last good state
            _save_checkpoint(ckpt_dir, len(history), state,
                             {"config": config.to_dict(), "history": history, "totals": totals})
        diverged = diverged.replace(f"(chunk {saved_chunk})", f"(chunk {len(history)})")
        if progress:
            print(f"[{config.env}/{config.critic}] {diverged}", file=sys.stderr, flush=True)
    done_chunks = len(history)
    summary = _summary(config, done_chunks, rate, compile_s, t_call, totals, diverged)
    if history or diverged:
        steps, returns, final_return = _write_results(out_dir, config, trainer, history, summary)
    else:
        steps, returns, final_return = np.zeros(0, np.int64), np.zeros((config.num_seeds, 0)), float("nan")
    return TrainResult(final_return=final_return, returns=returns, steps=steps, steps_per_second=rate,
                       wall_seconds=time.perf_counter() - t_call, compile_seconds=compile_s, out_dir=out_dir,
                       completed=done_chunks == config.num_chunks, diverged=diverged, metrics=last_metrics)


def _summary(config: PPOConfig, chunks_done: int, rate: float, compile_s: float, t_call: float, totals: dict,
             diverged: str | None) -> dict:
    overall = totals["env_steps_all_seeds"] / totals["run_seconds"] if totals["run_seconds"] > 0 else float("nan")
    return {
        "chunks_done": chunks_done,
        "num_chunks": config.num_chunks,
        "completed": chunks_done == config.num_chunks,
        "diverged": diverged,
        "steps_per_second": rate,
        "steps_per_second_overall": overall,
        "compile_seconds": compile_s,
        "wall_seconds": time.perf_counter() - t_call,
        **totals,
    }
