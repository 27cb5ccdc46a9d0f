"""Cost of one critic gradient step: dTD against TD for the same MLP, at the Brax observation sizes.

One "step" is ``jax.grad`` of the loss with respect to the parameters on a batch of transitions,
jitted, for a 2×256 tanh MLP value network (float32). Variants:

- ``td``: rl.losses.td.
- ``dtd``: rl.losses.dtd as used everywhere (forward-over-forward: nested jvp along Δs, ∇V·Δs and
  ΔsᵀHΔs as the first and second directional derivatives).
- ``dtd-fwdrev``: rl.losses.dtd(mode="forward-over-reverse"): one HVP per row (jvp of
  value_and_grad along Δs), for comparison.
- ``dtd-hessian``: the prediction from the full ``jax.hessian`` per row (O(n²) memory, O(n) HVPs).
- ``dtd-jet``: ``jax.experimental.jet`` for (V, ∇V·Δs, ΔsᵀHΔs) in one second-order Taylor
  propagation per row, instead of the nested jvp (issue 14).

and the β-mixture as PPO uses it (the batch carries the GAE return as TD's ``target``, β = 0.5):

- ``td-ppo``: rl.losses.td with a target (one forward pass, the PPO TD critic);
- ``beta-dtd``: the registry's mix(td, dtd, β);
- ``beta-dtd-fused``: rl.losses.fused_beta_dtd (one forward pass for both halves, rl.ppo's);
- ``beta-dtd-frozen``: the same with the dTD target's V̄(s′) given (PPO's ``dtd_target_values="rollout"``).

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
from jax.experimental import jet

from rl import losses
from rl.networks import value_network

from _report import command_line, emit  # benchmarks/_report.py (this folder is sys.path[0])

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


def _dtd_jet(value_fn, params, batch, *, discount):
    s, sn = batch["obs"], batch["next_obs"]

    def row(x, d):
        d = jax.lax.stop_gradient(d)
        _, (dv, dhd) = jet.jet(lambda y: value_fn(params, y), (x,), ((d, jnp.zeros_like(d)),))
        return dv + 0.5 * dhd

    pred = jax.vmap(row)(s, sn - s)
    target = -batch["reward"] - jnp.log(discount) * jax.lax.stop_gradient(jax.vmap(lambda y: value_fn(params, y))(sn))
    return jnp.mean((pred - target) ** 2), {}


def _with_target(batch):
    return dict(batch, target=batch["reward"])


def _td_ppo(value_fn, params, batch, *, discount):
    return losses.td(value_fn, params, _with_target(batch), discount=discount)


def _beta_dtd(value_fn, params, batch, *, discount):
    return losses.get("beta-dtd", 0.5)(value_fn, params, _with_target(batch), discount=discount)


def _beta_dtd_fused(value_fn, params, batch, *, discount):
    return losses.fused_beta_dtd(value_fn, params, _with_target(batch), discount=discount, beta=0.5)


def _beta_dtd_frozen(value_fn, params, batch, *, discount):
    frozen = dict(_with_target(batch), bootstrap_value=batch["reward"])  # any (B,) array: its values are data
    return losses.fused_beta_dtd(value_fn, params, frozen, discount=discount, beta=0.5)


VARIANTS = {"td": losses.td, "dtd": losses.dtd, "dtd-fwdrev": _dtd_fwdrev, "dtd-hessian": _dtd_hessian,
            "dtd-jet": _dtd_jet, "td-ppo": _td_ppo, "beta-dtd": _beta_dtd, "beta-dtd-fused": _beta_dtd_fused,
            "beta-dtd-frozen": _beta_dtd_frozen}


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

    load_before = os.getloadavg()
    rows = []
    for n in args.dims:
        t = bench_dim(n, args.batch, args.repeats, args.hessian_repeats)
        rows.append((n, t))
        print(f"n={n:4d}  td {1e3 * t['td']:8.2f} ms  dtd {t['dtd'] / t['td']:5.2f}x  "
              f"dtd-fwdrev {t['dtd-fwdrev'] / t['td']:5.2f}x  dtd-hessian {t['dtd-hessian'] / t['td']:7.1f}x  "
              f"dtd-jet {t['dtd-jet'] / t['td']:5.2f}x  beta-dtd {t['beta-dtd'] / t['td-ppo']:5.2f}x  "
              f"fused {t['beta-dtd-fused'] / t['td-ppo']:5.2f}x  frozen {t['beta-dtd-frozen'] / t['td-ppo']:5.2f}x",
              flush=True)

    cmd = command_line(__file__, argv)
    lines = [
        "# Critic loss cost: one gradient step of dTD against TD",
        "",
        f"Command: `{cmd}`  ",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores, {platform.processor() or platform.platform()}; "
        f"jax {jax.__version__} ({jax.default_backend()}); date {_dt.date.today().isoformat()}; "
        f"load average (1/5/15 min) before {load_before[0]:.1f}/{load_before[1]:.1f}/{load_before[2]:.1f}, "
        f"after {os.getloadavg()[0]:.1f}/{os.getloadavg()[1]:.1f}/{os.getloadavg()[2]:.1f} (other jobs share the "
        "cores: absolute times and, less so, ratios are inflated).  ",
        f"MLP 2×256 tanh, float32, batch {args.batch}; median of {args.repeats} steps "
        f"({args.hessian_repeats} for the full Hessian), all variants of a row timed round-robin in one run.",
        "",
        "| n | TD (ms) | dTD (ms) | dTD / TD | dTD fwd-over-rev / TD | full Hessian / TD | dTD jet / TD "
        "| jet / nested jvp |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n, t in rows:
        lines.append(f"| {n} | {1e3 * t['td']:.2f} | {1e3 * t['dtd']:.2f} | {t['dtd'] / t['td']:.2f} | "
                     f"{t['dtd-fwdrev'] / t['td']:.2f} | {t['dtd-hessian'] / t['td']:.1f} | "
                     f"{t['dtd-jet'] / t['td']:.2f} | {t['dtd-jet'] / t['dtd']:.2f} |")
    lines += ["", "The β-mixture as PPO's critic uses it (β = 0.5, the GAE return as TD's target):", "",
              "| n | TD with target (ms) | β-dTD registry / TD | β-dTD fused / TD | β-dTD fused, frozen V̄(s′) / TD "
              "| fused / registry | frozen / registry |",
              "|---:|---:|---:|---:|---:|---:|---:|"]
    for n, t in rows:
        base = t["td-ppo"]
        lines.append(f"| {n} | {1e3 * base:.2f} | {t['beta-dtd'] / base:.2f} | {t['beta-dtd-fused'] / base:.2f} | "
                     f"{t['beta-dtd-frozen'] / base:.2f} | {t['beta-dtd-fused'] / t['beta-dtd']:.2f} | "
                     f"{t['beta-dtd-frozen'] / t['beta-dtd']:.2f} |")
    lines += ["", "dTD = rl.losses.dtd (default mode: forward-over-forward, nested jvp along Δs per row); "
              "fwd-over-rev = rl.losses.dtd(mode='forward-over-reverse'), one jvp of value_and_grad (an HVP) per row; "
              "full Hessian = jax.hessian per row; jet = jax.experimental.jet, one second-order Taylor propagation "
              "along Δs per row. fused = rl.losses.fused_beta_dtd (the TD half reuses the jvp's primal V(s)); "
              "frozen = the same with V̄(s′) of the dTD target given, as PPO's dtd_target_values='rollout' does.", ""]
    text = "\n".join(lines)
    return emit(text, args.out)


if __name__ == "__main__":
    sys.exit(main())
