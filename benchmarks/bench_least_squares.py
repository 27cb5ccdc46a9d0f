"""The least-squares system Â, b̂ of LSTD/PhiBE (``rl.least_squares.weighted_system``): one matrix
product per chunk against the per-row outer products it replaced (issue 32).

    python benchmarks/bench_least_squares.py                # d ∈ {2, 10, 20}, 3 rounds (≈ 2 min)
    python benchmarks/bench_least_squares.py --rounds 5 --out benchmarks/results/least_squares.md

Both forms build Â = Σ_r w_r·u_r v_rᵀ and b̂ = Σ_r w_r·b_r from the same rows (the vmapped per-row
factors u_r, v_r, b_r of ``rl.least_squares``): **before** as the library did until issue 32,
R outer products of p² each, then a weighted sum (``einsum("r,rpq->pq")``); **after** as
``(w·U)ᵀ V``, one GEMM. Quadratic monomials in d dimensions (p = (d + 1)(d + 2)/2, the dimension
study's features), R rows of an Ornstein–Uhlenbeck-like random walk, float64. The two are timed
round-robin in one run (compiled first, then ``--rounds`` alternating calls each, median), and their
results compared (max |Â_before − Â_after| / max |Â_before|).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import functools
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import _report  # noqa: E402

jax.config.update("jax_enable_x64", True)

from rl.least_squares import _chunk_fn, phi_and_generator  # noqa: E402
from studies.dimension.fits import quadratic_feature_map  # noqa: E402


def _outer_form(method: str, features):
    """The pre-issue-32 chunk: per-row outer products, then the weighted sum (the reference)."""

    phi_and_g = functools.partial(phi_and_generator, features)

    def row(r, gamma, dt, discount):
        s = r["obs"]
        if method == "lstd":
            phi, phi_next = features.fn(s), features.fn(r["next_obs"])
            return jnp.outer(phi, phi - discount * phi_next) / dt, phi * r["reward"] / dt
        phi, g1 = phi_and_g(s, r["next_obs"] - s)
        return jnp.outer(phi, gamma * phi - g1 / dt), phi * r["reward"] / dt

    def chunk(rows, w, gamma, dt, discount):
        a, b = jax.vmap(row, in_axes=(0, None, None, None))(rows, gamma, dt, discount)
        return jnp.einsum("r,rpq->pq", w, a), jnp.einsum("r,rp->p", w, b)

    return jax.jit(chunk)


def _rows(d: int, n: int, dt: float, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, d))
    nxt = s - s * dt + np.sqrt(dt) * rng.normal(size=(n, d))
    return {"obs": jnp.asarray(s), "next_obs": jnp.asarray(nxt), "reward": jnp.asarray(-(s ** 2).sum(1) * dt)}


def _time(fn, args) -> float:
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 10, 20])
    ap.add_argument("--rows", type=int, default=1 << 13, help="rows per chunk (default 8192)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default="", help="write the markdown report here too")
    args = ap.parse_args(argv)
    dt, gamma = 0.01, 1.0
    consts = (jnp.asarray(gamma), jnp.asarray(dt), jnp.asarray(np.exp(-gamma * dt)))
    lines = ["# LSTD/PhiBE system: one GEMM per chunk against per-row outer products", "",
             f"Command: `{_report.command_line(__file__, argv)}`", "",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load "
             f"{os.getloadavg()[0]:.1f}; {_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M} UTC. "
             f"{args.rows} rows per chunk, float64, median of {args.rounds} round-robin calls each.", "",
             "| method | d | p | before (outer products) ms | after (GEMM) ms | before / after | max rel. diff of Â |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for method in ("lstd", "phibe1"):
        for d in args.dims:
            features = quadratic_feature_map(d)
            rows = _rows(d, args.rows, dt, seed=d)
            w = jnp.full(args.rows, 1.0 / args.rows)
            before, after = _outer_form(method, features), _chunk_fn(method, features)
            call = (rows, w, *consts)
            a0, _ = before(*call)
            a1, _ = after(*call)
            diff = float(jnp.max(jnp.abs(a0 - a1)) / jnp.max(jnp.abs(a0)))
            tb, ta = [], []
            for _ in range(args.rounds):
                tb.append(_time(before, call))
                ta.append(_time(after, call))
            mb, ma = statistics.median(tb), statistics.median(ta)
            lines.append(f"| {method} | {d} | {features.size} | {1e3 * mb:.1f} | {1e3 * ma:.1f} | {mb / ma:.1f} | {diff:.1e} |")
            print(lines[-1], flush=True)
    return _report.emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    sys.exit(main())
