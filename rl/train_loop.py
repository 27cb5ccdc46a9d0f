"""Drive a PPO run in jitted chunks: progress, metrics, NaN guard, checkpoints, results, logging.

`run_training(config, out_dir)` alternates one jitted chunk (``updates_per_chunk`` PPO updates for
every seed, `rl.ppo.Trainer.chunk`) with host work: a progress line (steps/s, return), the NaN
guard, result files (`rl.results`), orbax checkpoints (`rl.checkpoints`) and, opt-in, TensorBoard
scalars (``log="tensorboard"``). Everything a chunk depends on (parameters, optimiser,
normaliser, environment states, RNG) is in the checkpointed state and the host-side history is
in the checkpoint's metadata, so on CPU a resumed run ends with the same numbers as an
uninterrupted one.

Trainers and their compiled chunks are kept in a bounded least-recently-used cache
(:data:`CACHE_SIZE` entries), so a long tuning run does not keep every compiled program alive. The
cache keys on `rl.ppo.compile_key`: the seed, the run length beyond one chunk and the runtime
hyperparameters (`rl.ppo.RUNTIME_FIELDS`: learning rate, clip range, entropy and value
coefficients, β, GAE λ, discount, ...) are left out, because the chunk takes them as traced
inputs (`rl.ppo.hyperparameters`); runs that share shapes share one compiled program.
:func:`compile_count` counts the chunk compilations of this process.

Outputs in ``out_dir``: see `rl.results`; ``checkpoints/`` (the last two are kept);
``tensorboard/`` with ``log="tensorboard"`` (scalars per chunk at x = environment steps per seed:
``return/mean``, ``return/seed<k>``, ``train/<name>`` for every chunk metric (the losses,
approx_kl, grad_norm, entropy, value_mean, value_std) and ``perf/steps_per_second``).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import re
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Hashable

import jax
import numpy as np
from tensorboardX import SummaryWriter
from tensorboardX.proto import event_pb2

from rl import checkpoints, loggers
from rl.checkpoints import has_checkpoint, load_config
from rl.ppo import PPOConfig, Trainer, compile_key, hyperparameters, make_trainer
from rl.results import curves, final_return, write_results

CACHE_SIZE = 4
"""Compile keys (`rl.ppo.compile_key`) whose trainer and compiled chunk stay cached in this process."""
LOGGERS = ("tensorboard", "wandb")
"""What ``log`` accepts besides None."""
CHECKPOINT_EVERY = "60s"
"""The default checkpoint interval of ``hjbtk train`` (:func:`parse_checkpoint_every`)."""


def parse_checkpoint_every(text: str) -> tuple[float | None, int | None]:
    """``"60s"``, ``"2.5min"`` → (seconds, None); ``"10chunks"`` (or ``"1chunk"``) → (None, chunks).

    Raises:
        ValueError: anything else, or a non-positive interval.
    """
    m = re.fullmatch(r"\s*(\d+(?:\.\d*)?)\s*(s|min|chunks?)\s*", str(text))
    if m is None or float(m.group(1)) <= 0 or (m.group(2).startswith("chunk") and not m.group(1).isdigit()):
        raise ValueError(f"--checkpoint-every must be a time (e.g. 60s, 5min) or a whole number of chunks "
                         f"(e.g. 10chunks), > 0; got {text!r}")
    value, unit = m.group(1), m.group(2)
    if unit.startswith("chunk"):
        return None, int(value)
    return float(value) * (60.0 if unit == "min" else 1.0), None


class LRUCache:
    """A dict of at most ``maxsize`` entries; the least recently used goes first."""

    def __init__(self, maxsize: int):
        if isinstance(maxsize, bool) or int(maxsize) != maxsize or maxsize < 1:
            raise ValueError(f"maxsize must be an integer >= 1, got {maxsize!r}")
        self.maxsize = int(maxsize)
        self._data: collections.OrderedDict = collections.OrderedDict()

    def get(self, key: Hashable, make: Callable[[], object]):
        """The entry of ``key``, built by ``make()`` (and the oldest entry dropped) if missing."""
        if key in self._data:
            self._data.move_to_end(key)
            return self._data[key]
        value = make()
        self._data[key] = value
        while len(self._data) > self.maxsize:
            self._data.popitem(last=False)
        return value

    def __contains__(self, key: Hashable) -> bool:
        return key in self._data

    def __len__(self) -> int:
        return len(self._data)

    def clear(self) -> None:
        self._data.clear()


@dataclass(eq=False)
class _Entry:
    trainer: Trainer
    compiled: object = None


_CACHE = LRUCache(CACHE_SIZE)
_COMPILES = [0]


def compile_count() -> int:
    """How many times this process has compiled a PPO chunk (`run_training`'s ahead-of-time compile)."""
    return _COMPILES[0]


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
        interrupted: None, or the signal (e.g. "SIGINT") after which the run stopped, with a
            checkpoint and the results of the chunks done.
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
    interrupted: str | None = None


def _entry(config: PPOConfig) -> _Entry:
    key = compile_key(config)  # neither the seed nor the runtime hyperparameters change the compiled code
    return _CACHE.get(key, lambda: _Entry(make_trainer(key)))


def get_trainer(config: PPOConfig) -> Trainer:
    """`make_trainer(config)`, cached (LRU, :data:`CACHE_SIZE` compile keys, `rl.ppo.compile_key`).

    The trainer's chunk takes ``rl.ppo.hyperparameters(config)`` as its second argument."""
    trainer = _entry(config).trainer
    return trainer if trainer.config == config else dataclasses.replace(trainer, config=config)


def _compiled_chunk(trainer: Trainer, state, hparams) -> tuple[object, float]:
    entry = _entry(trainer.config)
    if entry.compiled is not None:
        return entry.compiled, 0.0
    t0 = time.perf_counter()
    entry.compiled = trainer.chunk.lower(state, hparams).compile()
    _COMPILES[0] += 1
    return entry.compiled, time.perf_counter() - t0


# ----------------------------------------------------------------------------- logging

class _TensorBoard:
    """Scalars of every chunk through tensorboardX into ``out_dir/tensorboard``."""

    def __init__(self, out_dir: Path):
        self.writer = SummaryWriter(logdir=str(out_dir / "tensorboard"))

    def chunk(self, x: int, seed_returns: np.ndarray, curve: np.ndarray, means: dict, rate: float) -> None:
        finite = curve[np.isfinite(curve)]
        if finite.size:
            self.writer.add_scalar("return/mean", float(finite.mean()), x)
        for k, r in enumerate(seed_returns):
            if np.isfinite(r):
                self.writer.add_scalar(f"return/seed{k}", float(r), x)
        for name, values in sorted(means.items()):
            if np.isfinite(np.mean(values)):  # on_chunk columns are NaN between their evaluations
                self.writer.add_scalar(f"train/{name}", float(np.mean(values)), x)
        if math.isfinite(rate):
            self.writer.add_scalar("perf/steps_per_second", rate, x)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def read_tensorboard(logdir: str | Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar in the event files of ``logdir``: tag → [(step, value), …] in file order.

    Reads the TFRecord framing (length, CRC, Event protobuf, CRC) directly, so neither TensorFlow
    nor TensorBoard is needed.
    """
    scalars: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(Path(logdir).glob("events.out.tfevents.*")):
        data = path.read_bytes()
        pos = 0
        while pos + 12 <= len(data):
            (length,) = struct.unpack("<Q", data[pos:pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12:pos + 12 + length])
            pos += 12 + length + 4
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((int(event.step), float(value.simple_value)))
    return scalars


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

@dataclass
class _Loop:
    """The host-side state of one `run_training` call: what was done, timed and saved so far."""

    config: PPOConfig
    trainer: Trainer
    out_dir: Path
    state: object
    """The training state after the last good chunk (leading seed axis)."""
    history: list
    prior: dict
    """The totals of earlier calls (from the checkpoint), to which this call's are added."""
    t_call: float
    run_s: float = 0.0
    hook_s: float = 0.0
    steps_done: int = 0
    compile_s: float = 0.0
    saved_chunk: int = 0
    last_save: float = 0.0
    last_metrics: dict = field(default_factory=dict)
    stopped: str | None = None
    diverged: str | None = None

    @property
    def rate(self) -> float:
        """Environment steps (all seeds) per second of this call's running."""
        return self.steps_done / self.run_s if self.run_s > 0 else float("nan")

    def totals(self) -> dict:
        """The one place the run's totals are built: earlier calls' plus this call's."""
        return {"run_seconds": self.prior.get("run_seconds", 0.0) + self.run_s,
                "on_chunk_seconds": self.prior.get("on_chunk_seconds", 0.0) + self.hook_s,
                "env_steps_all_seeds": self.prior.get("env_steps_all_seeds", 0) + self.steps_done}

    def meta(self) -> dict:
        """The checkpoint's metadata."""
        return {"config": self.config.to_dict(), "history": self.history, "totals": self.totals()}

    def summary(self, chunks_done: int, diverged: str | None) -> dict:
        return _summary(self.config, chunks_done, self.rate, self.compile_s, self.t_call, self.totals(), diverged)


@dataclass(frozen=True)
class _Call:
    """What one `run_training` call was asked to do (its chunk range and options)."""

    start_chunk: int
    end_chunk: int
    progress: bool
    checkpoint_interval_s: float | None
    checkpoint_interval_chunks: int | None
    should_stop: Callable[[], str | None] | None
    on_chunk: Callable | None


def _check_arguments(config: PPOConfig, max_chunks: int | None, log: str | None) -> None:
    if not isinstance(config, PPOConfig):
        raise TypeError(f"config must be a PPOConfig, got {type(config).__name__}")
    if max_chunks is not None and (int(max_chunks) != max_chunks or max_chunks < 1):
        raise ValueError(f"max_chunks must be an integer >= 1 or None, got {max_chunks!r}")
    if log is not None and log not in LOGGERS:
        raise ValueError(f"unknown log {log!r}; valid: {', '.join(LOGGERS)} (or none)")
    if log == "wandb":
        loggers.check_available()


def _check_out_dir(config: PPOConfig, out_dir: Path, resume: bool) -> None:
    """A resume needs a checkpoint of ``config``; a fresh run needs a folder without checkpoints."""
    if resume:
        saved = load_config(out_dir)
        if saved != config:
            diff = sorted(k for k, v in config.to_dict().items() if saved.to_dict().get(k) != v)
            raise ValueError(f"the checkpoint in {str(out_dir)!r} is of another configuration "
                             f"(differs in {', '.join(diff)})")
    elif (out_dir / "checkpoints").exists() and has_checkpoint(out_dir):
        raise ValueError(f"{str(out_dir)!r} already holds a run's checkpoints; resume it or choose another --out")


def _initial_state(trainer: Trainer, out_dir: Path, resume: bool) -> tuple[object, list, dict]:
    """(state, history, prior totals): restored from the checkpoint, or fresh."""
    keys = trainer.seed_keys()
    if resume:
        state, meta = checkpoints.restore(out_dir, jax.eval_shape(trainer.init, keys))
        return state, list(meta["history"]), dict(meta.get("totals", {}))
    return trainer.init(keys), [], {}


def _open_logger(log: str | None, out_dir: Path, config: PPOConfig):
    if log == "tensorboard":
        return _TensorBoard(out_dir)
    if log == "wandb":
        return loggers.WandB(out_dir, config.to_dict(), name=f"{config.env}-{config.critic}-noise{config.noise:g}")
    return None


def _run_hook(on_chunk: Callable, loop: _Loop, chunks_done: int, metrics: dict) -> None:
    """Call ``on_chunk``, time it, and record its per-seed scalars with the chunk's metrics."""
    t_hook = time.perf_counter()
    extra = {k: np.asarray(v, np.float64).reshape(loop.config.num_seeds)
             for k, v in on_chunk(loop.trainer, loop.state, chunks_done).items()}
    loop.hook_s += time.perf_counter() - t_hook
    metrics.update({k: v[:, None] for k, v in extra.items()})


def _record_chunk(loop: _Loop, c: int, metrics: dict) -> tuple[np.ndarray, dict]:
    """Append chunk ``c``'s point to the history; returns (per-seed returns, per-seed metric means)."""
    episodes = metrics["episodes"].sum(axis=1)
    seed_returns = np.where(episodes > 0, metrics["return_sum"].sum(axis=1) / np.maximum(episodes, 1), np.nan)
    means = {k: v.mean(axis=1) for k, v in metrics.items() if k not in ("episodes", "return_sum", "params_finite")}
    loop.last_metrics = {k: float(v.mean()) for k, v in means.items()}
    loop.history.append({"x": (c + 1) * loop.config.steps_per_chunk,
                         "returns": [float(r) for r in seed_returns],
                         "episodes": [int(e) for e in episodes],
                         "metrics": {k: [float(x) for x in v] for k, v in means.items()}})
    return seed_returns, means


def run_training(config: PPOConfig, out_dir: str | Path, *, resume: bool = False, progress: bool = True,
                 max_chunks: int | None = None, checkpoint_interval_s: float | None = 60.0,
                 checkpoint_interval_chunks: int | None = None, should_stop: Callable[[], str | None] | None = None,
                 log: str | None = None, on_chunk: Callable | None = None) -> TrainResult:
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
            last one; None: by chunks only. A checkpoint is always saved after the first chunk of
            the call (so an early interrupt loses little) and after its last one.
        checkpoint_interval_chunks: also save one every this many chunks (None: by time only).
        should_stop: None, or a callable polled after every chunk; when it returns a reason (e.g.
            "SIGINT": `studies.interrupts` turns signals into one) the run stops there with a
            checkpoint and the results so far, and ``interrupted`` is that reason. Chunk
            boundaries are fixed by the config, so ``resume`` continues exactly as an
            uninterrupted run would (bit for bit on CPU).
        log: None, or "tensorboard": write scalars of every chunk to ``out_dir/tensorboard``; or
            "wandb": the same scalars to a W&B run, offline by default (`rl.loggers`).
        on_chunk: None, or ``on_chunk(trainer, state, chunks_done) -> {name: (num_seeds,) values}``,
            called after every good chunk with the state (leading seed axis); its scalars are
            recorded with the chunk's metrics (history, per-seed CSVs, TensorBoard) and its time is
            reported as ``on_chunk_seconds`` (outside ``run_seconds``). E.g. an exact evaluation of
            the current policy (`studies.control`).

    Returns:
        A `TrainResult`. If a chunk produced non-finite numbers the run stops before it,
        ``diverged`` names what diverged, and the last good checkpoint and results stay on disk.

    Raises:
        ValueError: ``resume`` without a (readable) checkpoint, a checkpoint of another config,
            or a fresh run into a folder that already holds checkpoints. Nothing is deleted.
    """
    t_call = time.perf_counter()
    _check_arguments(config, max_chunks, log)
    out_dir = Path(out_dir)
    _check_out_dir(config, out_dir, resume)
    trainer = get_trainer(config)
    state, history, prior = _initial_state(trainer, out_dir, resume)
    loop = _Loop(config, trainer, out_dir, state, history, prior, t_call)
    start_chunk = len(history)
    end_chunk = config.num_chunks if max_chunks is None else min(config.num_chunks, start_chunk + max_chunks)
    if start_chunk >= end_chunk:  # a finished run: nothing to do, leave its files as they are
        steps, returns = curves(history, config.num_seeds)
        return TrainResult(final_return=final_return(returns), returns=returns, steps=steps,
                           steps_per_second=float("nan"), wall_seconds=time.perf_counter() - t_call,
                           compile_seconds=0.0, out_dir=out_dir, completed=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    call = _Call(start_chunk, end_chunk, progress, checkpoint_interval_s, checkpoint_interval_chunks, should_stop,
                 on_chunk)
    hparams = hyperparameters(config)
    board = None
    try:
        compiled, loop.compile_s = _compiled_chunk(trainer, state, hparams)
        board = _open_logger(log, out_dir, config)
        loop.last_save, loop.saved_chunk = time.perf_counter(), start_chunk
        for c in range(start_chunk, end_chunk):
            if not _one_chunk(loop, call, compiled, hparams, c, board):
                break
    finally:
        if board is not None:
            board.close()
    return _finish(loop, call)


def _one_chunk(loop: _Loop, call: _Call, compiled, hparams: dict, c: int, board) -> bool:
    """Run chunk ``c`` and its host work; False when the run stops after it (diverged, or asked to)."""
    config = loop.config
    t0 = time.perf_counter()
    new_state, metrics = compiled(loop.state, hparams)
    metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
    dt = time.perf_counter() - t0
    bad = _non_finite(metrics)
    if bad:
        x0 = c * config.steps_per_chunk
        loop.diverged = (f"training diverged in chunk {c + 1} (after {x0} steps): non-finite {'; '.join(bad)}; "
                         f"kept the last good checkpoint (chunk {loop.saved_chunk}) and results")
        return False
    loop.state = new_state
    if call.on_chunk is not None:
        _run_hook(call.on_chunk, loop, c + 1, metrics)
    loop.run_s += dt
    loop.steps_done += config.steps_per_chunk * config.num_seeds
    seed_returns, means = _record_chunk(loop, c, metrics)
    loop.stopped = call.should_stop() if call.should_stop is not None else None
    _maybe_checkpoint(loop, call, c)
    _report_chunk(loop, call, c, seed_returns, means, board)
    return loop.stopped is None


def _maybe_checkpoint(loop: _Loop, call: _Call, c: int) -> None:
    """After chunk ``c``: checkpoint and write the results if it is the call's first or last chunk or one is due."""
    is_last = c + 1 == call.end_chunk or loop.stopped is not None
    due_time = (call.checkpoint_interval_s is not None
                and time.perf_counter() - loop.last_save >= call.checkpoint_interval_s)
    due_chunks = (call.checkpoint_interval_chunks is not None
                  and (c + 1 - loop.saved_chunk) >= call.checkpoint_interval_chunks)
    if is_last or c == call.start_chunk or due_time or due_chunks:
        checkpoints.save(loop.out_dir / "checkpoints", c + 1, loop.state, loop.meta())
        loop.last_save, loop.saved_chunk = time.perf_counter(), c + 1
        write_results(loop.out_dir, loop.config, loop.trainer, loop.history, loop.summary(c + 1, None))


def _report_chunk(loop: _Loop, call: _Call, c: int, seed_returns: np.ndarray, means: dict, board) -> None:
    """The logger's scalars and the progress line of chunk ``c``."""
    config = loop.config
    _, curve = curves(loop.history, config.num_seeds)
    if board is not None:
        board.chunk((c + 1) * config.steps_per_chunk, seed_returns, curve[:, -1], means, loop.rate)
    if call.progress:
        ret = final_return(curve)
        eta = (config.num_chunks - c - 1) * config.steps_per_chunk * config.num_seeds / loop.rate
        print(_progress_line(config, c + 1, (c + 1) * config.steps_per_chunk, loop.rate, ret, eta),
              file=sys.stderr, flush=True)


def _finish(loop: _Loop, call: _Call) -> TrainResult:
    """After the last chunk of the call: checkpoint a diverged run's last good state, write the results."""
    config, history = loop.config, loop.history
    if loop.diverged:
        if loop.saved_chunk < len(history):  # checkpoint the last good state
            checkpoints.save(loop.out_dir / "checkpoints", len(history), loop.state, loop.meta())
        loop.diverged = loop.diverged.replace(f"(chunk {loop.saved_chunk})", f"(chunk {len(history)})")
        if call.progress:
            print(f"[{config.env}/{config.critic}] {loop.diverged}", file=sys.stderr, flush=True)
    done_chunks = len(history)
    summary = loop.summary(done_chunks, loop.diverged)
    if history or loop.diverged:
        steps, returns, final = write_results(loop.out_dir, config, loop.trainer, history, summary)
    else:
        steps, returns, final = np.zeros(0, np.int64), np.zeros((config.num_seeds, 0)), float("nan")
    return TrainResult(final_return=final, returns=returns, steps=steps, steps_per_second=loop.rate,
                       wall_seconds=time.perf_counter() - loop.t_call, compile_seconds=loop.compile_s,
                       out_dir=loop.out_dir, completed=done_chunks == config.num_chunks, diverged=loop.diverged,
                       metrics=loop.last_metrics,
                       interrupted=loop.stopped if done_chunks < config.num_chunks else None)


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


__all__ = ["CACHE_SIZE", "CHECKPOINT_EVERY", "LOGGERS", "LRUCache", "TrainResult", "compile_count",
           "get_trainer", "has_checkpoint", "load_config", "parse_checkpoint_every", "read_tensorboard", "run_training"]
