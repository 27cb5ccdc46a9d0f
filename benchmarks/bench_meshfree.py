"""Mesh-free HJB solvers (pde_solvers.meshfree): cost per state against d, and error + wall time at d = 50.

    python benchmarks/bench_meshfree.py            # everything (≈ 15–25 min on 2 shared cores)
    python benchmarks/bench_meshfree.py --quick    # cost table at d ≤ 20 and the feature solve only

Problem: a seeded random stable linear-quadratic problem in d dimensions on the whole space
(A = −I + skew + small noise, full σ, k = d/2 noisy actuators; the recipe of
tests/pde_solvers/test_meshfree.py), states from its stationary law, the exact V^π from the
Lyapunov equation (hjb_toolkit.LinearQuadraticProblem).

1. Cost per state of one Adam step of :func:`solve_network` ((64, 64) tanh MLP, batch 256): the
   exact trace (forward-over-reverse, d HVPs) against Hutchinson (2 × 4 Rademacher probes), float64,
   and float32 for the exact trace at the largest d. Measured as the wall time between the first
   and the last callback (compilation excluded) over the 30 steps in between.
2. d = 50: :func:`solve_features` with quadratic features (p = 1326, 1.5p states) and
   :func:`solve_network` at its defaults (4096 states; ``--net-steps`` Adam steps), relative L² error on 2000 held-out states
   and the wall time (compilation included).

Writes ``benchmarks/results/meshfree.md`` (and ``.json``) with the command, machine, date and load.
"""

from __future__ import annotations

import argparse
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

jax.config.update("jax_enable_x64", True)

from hjb_toolkit import LinearQuadraticProblem, RealSpace  # noqa: E402
from hjb_toolkit.errors import value_errors  # noqa: E402
from hjb_toolkit.io import write_json, write_text  # noqa: E402
from pde_solvers.meshfree import feature_count, solve_features, solve_network  # noqa: E402


def random_lq(d: int, seed: int) -> LinearQuadraticProblem:
    rng = np.random.default_rng(seed)
    k = max(1, d // 2)
    skew = rng.normal(size=(d, d))
    skew = 0.5 * (skew - skew.T) / np.sqrt(d)
    a = -np.eye(d) + skew + 0.1 * rng.normal(size=(d, d)) / np.sqrt(d)
    b = rng.normal(size=(d, k)) / np.sqrt(d)
    gain = 0.3 * rng.normal(size=(k, d)) / np.sqrt(d)
    sigma = 0.3 * np.eye(d) + 0.3 * np.tril(rng.normal(size=(d, d))) / np.sqrt(d)
    return LinearQuadraticProblem(a, b, gain, sigma, 0.05 * np.eye(k), np.eye(d), np.eye(k), 1.0)


def stationary_states(lq, m: int, seed: int) -> np.ndarray:
    chol = np.linalg.cholesky(lq.stationary_cov())
    return np.random.default_rng(seed).normal(size=(m, lq.dim)) @ chol.T


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def _load() -> str:
    try:
        return " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def step_cost(d: int, trace: str, dtype: str = "float64", steps: int = 40, chunk: int = 10) -> float:
    """Microseconds per state of one Adam step (batch 256), compilation excluded."""
    lq = random_lq(d, 0)
    prob = lq.to_fixed_policy(RealSpace(d))
    times = []
    solve_network(prob, stationary_states(lq, 1024, 1), key=jax.random.PRNGKey(0), steps=steps, chunk=chunk,
                  lbfgs_steps=0, trace=trace, dtype=dtype, callback=lambda i: times.append(i["seconds"]))
    return (times[-1] - times[0]) / (steps - chunk) / 256 * 1e6


def d50(quick: bool, net_steps: int) -> list[dict]:
    d = 50
    lq = random_lq(d, 0)
    prob = lq.to_fixed_policy(RealSpace(d))
    held = stationary_states(lq, 2000, 2)
    rows = []
    p = feature_count(d, 2)
    t0 = time.perf_counter()
    sol = solve_features(prob, stationary_states(lq, 3 * p // 2, 1), 2)
    wall = time.perf_counter() - t0
    rows.append(dict(method=f"features, degree 2 (p = {p}, {3 * p // 2} states)", wall=wall,
                     error=value_errors(sol(held), lq.value(held))["relative"],
                     detail=f"rows {sol.seconds['rows']:.1f} s, QR solve {sol.seconds['solve']:.1f} s"))
    if not quick:
        t0 = time.perf_counter()
        net = solve_network(prob, stationary_states(lq, 4096, 1), key=jax.random.PRNGKey(0), steps=net_steps)
        wall = time.perf_counter() - t0
        rows.append(dict(method=f"network (64, 64) tanh + quadratic head, {net_steps} Adam steps (batch 256), "
                                f"exact trace", wall=wall,
                         error=value_errors(net(held), lq.value(held))["relative"],
                         detail=f"Adam {net.seconds['adam']:.0f} s, L-BFGS {net.seconds['lbfgs']:.0f} s"))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--dims", type=int, nargs="+", default=[1, 2, 5, 10, 20, 50, 100], help="d of the cost table")
    ap.add_argument("--net-steps", type=int, default=2000, help="Adam steps of the d = 50 network (default 2000)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "meshfree.md")
    args = ap.parse_args(argv)
    command = "python " + " ".join(["benchmarks/bench_meshfree.py"] + (argv if argv is not None else sys.argv[1:]))
    started = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    load_before = _load()
    dims = tuple(d for d in args.dims if d <= 20) if args.quick else tuple(args.dims)
    cost = []
    for d in dims:
        row = dict(d=d, exact=step_cost(d, "exact"), hutchinson=step_cost(d, "hutchinson"))
        print(row, flush=True)
        cost.append(row)
    f32 = dict(d=dims[-1], float32=step_cost(dims[-1], "exact", "float32"), float64=cost[-1]["exact"])
    print(f32, flush=True)
    rows = d50(args.quick, args.net_steps)
    print(rows, flush=True)
    load_after = _load()
    lines = ["# Mesh-free HJB solvers: cost per state against d, error and wall time at d = 50", "",
             f"Command: `{command}`  ", f"CPU: {os.cpu_count()} cores, `lscpu | grep 'Model name'`: {_cpu()}  ",
             f"Machine: {platform.system()} {platform.release()}, Python {platform.python_version()}, "
             f"jax {jax.__version__}; **shared with other engineers' jobs during the run**  ",
             f"Date: {started}  ", f"Load average (1/5/15 min) before: {load_before}; after: {load_after}  ", "",
             "One Adam step of `solve_network` ((64, 64) tanh MLP, batch 256, float64, random stable LQ problem "
             "in d dimensions): microseconds per state, compilation excluded. Exact trace: forward-over-reverse, "
             "d Hessian-vector products per state; Hutchinson: 2 × 4 Rademacher probes (8 HVPs, whatever d).", "",
             "| d | exact trace (µs/state) | Hutchinson 2×4 (µs/state) | exact / Hutchinson |", "|---|---|---|---|"]
    for r in cost:
        lines.append(f"| {r['d']} | {r['exact']:.1f} | {r['hutchinson']:.1f} | {r['exact'] / r['hutchinson']:.2f} |")
    lines += ["", f"float32 against float64 (exact trace, d = {f32['d']}): {f32['float32']:.1f} against "
              f"{f32['float64']:.1f} µs/state ({f32['float64'] / f32['float32']:.2f}× faster in float32).", "",
              "d = 50, the same LQ family, relative L² error against the closed form on 2000 held-out states from the "
              "stationary law; wall time includes compilation.", "",
              "| method | relative L² error | wall (s) | parts |", "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['error']:.2e} | {r['wall']:.1f} | {r['detail']} |")
    text = "\n".join(lines) + "\n"
    write_text(args.out, text)
    write_json(args.out.with_suffix(".json"), {"command": command, "cpu": _cpu(), "date": started,
                                               "load_before": load_before, "load_after": load_after,
                                               "cost": cost, "float32": f32, "d50": rows})
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
