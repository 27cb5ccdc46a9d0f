"""Cost of one critic gradient step: dTD against TD for the same MLP, at the Brax observation sizes.

One "step" is ``jax.grad`` of the loss with respect to the parameters on a batch of transitions,
jitted, for a 2×256 tanh MLP value network (float32). Variants:

- ``td``: rl.losses.td.
- ``dtd``: rl.losses.dtd as used everywhere (forward-over-forward: nested jvp along Δs, ∇V·Δs and
  ΔsᵀHΔs as the first and second directional derivatives).
- ``dtd-fwdrev``: rl.losses.dtd(mode="forward-over-reverse"): one HVP per row (jvp of
  value_and_grad along Δs), for comparison.
- ``dtd-hessian``: the prediction from the full ``jax.hessian`` per row (O(n²) memory, O(n) HVPs).

All variants of one n are timed round-robin in the same run (so that a busy machine slows them
alike) and the ratios to TD are reported. Usage::

    python benchmarks/bench_losses.py [--dims 11 17 27 244] [--batch 1024] [--repeats 20]
        [--out benchmarks/results/losses.md]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from rl import losses
from rl.networks import value_network

DISCOUNT = float(np.exp(-1.0 * 0.01))


def _dtd_fwdrev(value_fn, params, batch, *, discount):
    return losses.dtd(value_fn, params, batch, discount=discount, mode="forward-over-reverse")


def _dtd_hessian(value_fn, params, batch, *, discount):
    s, sn = batch["obs"], batch["next_obs"]

    def row(x, d):
        g = jax.grad(value_fn, argnums=1)(params, x)
        h = jax.hessian(value_fn, argnums=1)(params, x)
        return g @ d + 0.5 * d @ h @ d

    pred = jax.vmap(row)(s, sn - s)
    target = -batch["reward"] - jnp.log(discount) * jax.lax.stop_gradient(jax.vmap(lambda y: value_fn(params, y))(sn))
    return jnp.mean((pred - target) ** 2), {}


VARIANTS = {"td": losses.td, "dtd": losses.dtd, "dtd-fwdrev": _dtd_fwdrev, "dtd-hessian": _dtd_hessian}


def _batch(n: int, size: int, seed: int = 0):
    r = np.random.default_rng(seed)
    s = r.normal(size=(size, n)).astype(np.float32)
    return {"obs": jnp.asarray(s), "next_obs": jnp.asarray(s + 0.05 * r.normal(size=(size, n)).astype(np.float32)),
            "reward": jnp.asarray(r.normal(size=size).astype(np.float32)), "terminal": jnp.zeros(size, jnp.float32),
            "successor": jnp.ones(size, jnp.float32)}


def bench_dim(n: int, batch_size: int, repeats: int, hessian_repeats: int) -> dict[str, float]:
    """Median seconds per gradient step for every variant at state dimension n."""
    net = value_network(-3 * np.ones(n), 3 * np.ones(n), hidden=(256, 256), activation="tanh")
    params = net.init(jax.random.PRNGKey(0))
    batch = _batch(n, batch_size)
    steps = {}
    for name, loss in VARIANTS.items():
        f = jax.jit(jax.grad(lambda p, b, loss=loss: loss(net.apply, p, b, discount=DISCOUNT)[0]))
        jax.block_until_ready(f(params, batch))  # compile
        steps[name] = f
    times: dict[str, list[float]] = {k: [] for k in VARIANTS}
    for i in range(repeats):
        for name, f in steps.items():
            if name == "dtd-hessian" and i >= hessian_repeats:
                continue
            t0 = time.perf_counter()
            jax.block_until_ready(f(params, batch))
            times[name].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dims", type=int, nargs="+", default=[11, 17, 27, 244])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--hessian-repeats", type=int, default=3)
    ap.add_argument("--out", default=None, help="write a markdown table here (atomically)")
    args = ap.parse_args(argv)

    rows = []
    for n in args.dims:
        t = bench_dim(n, args.batch, args.repeats, args.hessian_repeats)
        rows.append((n, t))
        print(f"n={n:4d}  td {1e3 * t['td']:8.2f} ms  dtd {t['dtd'] / t['td']:5.2f}x  "
              f"dtd-fwdrev {t['dtd-fwdrev'] / t['td']:5.2f}x  dtd-hessian {t['dtd-hessian'] / t['td']:7.1f}x", flush=True)

    cmd = "python benchmarks/bench_losses.py " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [
        "# Critic loss cost: one gradient step of dTD against TD",
        "",
        f"Command: `{cmd.strip()}`  ",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores, {platform.processor() or platform.platform()}; "
        f"jax {jax.__version__} ({jax.default_backend()}); date {_dt.date.today().isoformat()}; "
        f"load average at the end {os.getloadavg()[0]:.1f} (other jobs share the cores: absolute times and, "
        "less so, ratios are inflated).  ",
        f"MLP 2×256 tanh, float32, batch {args.batch}; median of {args.repeats} steps "
        f"({args.hessian_repeats} for the full Hessian), all variants of a row timed round-robin in one run.",
        "",
        "| n | TD (ms) | dTD (ms) | dTD / TD | dTD fwd-over-rev / TD | full Hessian / TD |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for n, t in rows:
        lines.append(f"| {n} | {1e3 * t['td']:.2f} | {1e3 * t['dtd']:.2f} | {t['dtd'] / t['td']:.2f} | "
                     f"{t['dtd-fwdrev'] / t['td']:.2f} | {t['dtd-hessian'] / t['td']:.1f} |")
    lines += ["", "dTD = rl.losses.dtd (default mode: forward-over-forward, nested jvp along Δs per row); "
              "fwd-over-rev = rl.losses.dtd(mode='forward-over-reverse'), one jvp of value_and_grad (an HVP) per row; "
              "full Hessian = jax.hessian per row.", ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        tmp = args.out + ".tmp"
        with open(tmp, "w") as fh:
            fh.write(text)
        os.replace(tmp, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
