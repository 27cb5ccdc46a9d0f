"""β-dTD at the cost of one second-order pass (issue 32): the critic gradient and PPO steps/s, one run.

    python benchmarks/bench_critic.py [--repeats 30] [--rounds 4] [--updates-per-chunk 2] [--skip-ppo]
        [--out benchmarks/results/critic.md]

Everything is timed in this one process, round-robin (each round times every variant once, so a
shared machine's load slows them alike; medians over the rounds):

1. **Critic gradients at hopper sizes** (obs 11, minibatch 512, PPO's 256-256 tanh critic and
   actor, no normalisation, β = 0.572, the batch carrying the GAE return as TD's target, as PPO's
   critic sees it): ``jax.grad`` with respect to the critic parameters of
   - TD (``rl.losses.fused_td``),
   - β-dTD by nested jvp along Δs (``rl.losses.fused_beta_dtd(mode="forward-over-forward")``, the
     reference and the default before issue 32),
   - β-dTD by the fused pass (the default now, ``mode="auto"`` → ``rl.networks.taylor_mlp``), and
     the same with the streams stacked into one matmul per layer (``stacked=True``),
   - β-dTD first order only (``second_order=False``), nested and fused,
   - β-dTD fused with V̄(s′) frozen (PPO's ``dtd_target_values="rollout"``: no forward pass on s′),
   - and the actor's part of the PPO loss (log-probability and entropy terms), for scale.
2. **PPO steps/s at TD's settings** (hopper, generalized backend, the paper's Table 3 TD column:
   64 envs × 32 steps, 7 epochs × 4 minibatches of 512; 1 seed) for the critics td, beta-dtd,
   beta-iv-dtd and beta-naive-dtd (β = 0.572; the fused pass), beta-dtd with the nested jvp (the
   reference), and **the physical limit**: the same rollouts (the env stepped by the same
   policy network, ``rl.ppo.rollout``) with no learning. Each chunk's program is compiled ahead
   of time; a round runs one chunk of each.

From the same run: the predicted β-dTD/TD steps/s ratio, T_td / (T_roll + (T_td − T_roll)·r), with
T = seconds per step of TD and of the rollout alone and r = (actor + β-dTD critic gradient) /
(actor + TD critic gradient), the SGD step's cost ratio (all of TD's non-rollout time counted as
SGD: an upper bound on what the critic can cost).
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from rl import losses as rl_losses
from rl import networks as nets
from rl import ppo
from rl.presets import from_preset
from rl.results import cpu_name

from _report import command_line, emit  # benchmarks/_report.py (this folder is sys.path[0])

OBS, MINIBATCH, HIDDEN, BETA = 11, 512, (256, 256), 0.572
DISCOUNT = 0.99


class _Stacked(nets.MLPValueFn):
    """PPO's value function with the fused pass's streams stacked (one matmul per layer)."""

    def taylor(self, params, s, ds, second_order=True, *, stacked=True):
        return super().taylor(params, s, ds, second_order, stacked=True)


def _batch(rng: np.random.Generator) -> dict:
    s = rng.normal(size=(MINIBATCH, OBS)).astype(np.float32)
    return {"obs": jnp.asarray(s), "next_obs": jnp.asarray(s + 0.05 * rng.normal(size=s.shape).astype(np.float32)),
            "reward": jnp.asarray(rng.normal(size=MINIBATCH).astype(np.float32)),
            "terminal": jnp.zeros(MINIBATCH, jnp.float32), "successor": jnp.ones(MINIBATCH, jnp.float32),
            "target": jnp.asarray(rng.normal(size=MINIBATCH).astype(np.float32)),
            "action": jnp.asarray(rng.normal(size=(MINIBATCH, 3)).astype(np.float32)),
            "logp": jnp.asarray(rng.normal(size=MINIBATCH).astype(np.float32)),
            "advantage": jnp.asarray(rng.normal(size=MINIBATCH).astype(np.float32))}


def gradient_steps() -> tuple[dict, dict]:
    """{name: jitted zero-argument gradient call} for part 1, and the parameters."""
    critic, actor = nets.Critic(HIDDEN, "tanh"), nets.Actor(3, HIDDEN, "tanh")
    kc, ka = jax.random.split(jax.random.PRNGKey(0))
    pc, pa = critic.init(kc, jnp.zeros(OBS)), actor.init(ka, jnp.zeros(OBS))
    batch = _batch(np.random.default_rng(0))
    vf, stacked = ppo.value_function(critic, None), _Stacked(critic)
    frozen = dict(batch, bootstrap_value=batch["reward"])  # any (B,) array: its values are data
    mix = {"discount": DISCOUNT, "beta": BETA}
    critics = {
        "td": lambda p: rl_losses.fused_td(vf, p, batch, discount=DISCOUNT)[0],
        "beta-dtd, nested jvp": lambda p: rl_losses.fused_beta_dtd(vf, p, batch, mode="forward-over-forward", **mix)[0],
        "beta-dtd, fused": lambda p: rl_losses.fused_beta_dtd(vf, p, batch, **mix)[0],
        "beta-dtd, fused, stacked streams": lambda p: rl_losses.fused_beta_dtd(stacked, p, batch, **mix)[0],
        "beta-dtd, first order, nested jvp": lambda p: rl_losses.fused_beta_dtd(
            vf, p, batch, second_order=False, mode="forward-over-forward", **mix)[0],
        "beta-dtd, first order, fused": lambda p: rl_losses.fused_beta_dtd(vf, p, batch, second_order=False, **mix)[0],
        "beta-dtd, fused, V̄ frozen": lambda p: rl_losses.fused_beta_dtd(vf, p, frozen, **mix)[0],
    }

    def actor_part(p):
        mean, log_std = actor.apply(p, batch["obs"])
        ratio = jnp.exp(nets.gaussian_log_prob(mean, log_std, batch["action"]) - batch["logp"])
        return (ppo.clipped_surrogate_loss(ratio, batch["advantage"], 0.439)
                - 0.121 * jnp.mean(nets.gaussian_entropy(log_std)))

    fns = {name: (jax.jit(jax.grad(f)), pc) for name, f in critics.items()}
    fns["actor part"] = (jax.jit(jax.grad(actor_part)), pa)
    return {name: (lambda f=f, p=p: f(p)) for name, (f, p) in fns.items()}, {}


def _nested_critic_loss(cfg):
    """rl.ppo.critic_loss_fn(cfg) with the dTD terms by nested jvp (the reference mode)."""
    bound = _ORIGINAL_CRITIC_LOSS_FN(cfg)
    fused = rl_losses.LOSSES[cfg.critic].fused

    def nested(value_fn, params, batch, hparams=None):
        hp = ppo.hyperparameters(cfg) if hparams is None else hparams
        return fused(value_fn, params, batch, discount=hp["discount"], beta=hp["beta"],
                     one_minus_beta=hp["one_minus_beta"], mode="forward-over-forward",
                     second_order=cfg.dtd_second_order, target_state=cfg.dtd_target_state)

    return nested if fused is not None and cfg.critic != "td" else bound


_ORIGINAL_CRITIC_LOSS_FN = ppo.critic_loss_fn


def ppo_chunks(updates_per_chunk: int) -> tuple[dict, dict]:
    """{name: zero-argument call running one chunk} for part 2 (compiled here), and {name: steps per call}."""
    base = from_preset("paper", env="hopper", critic="td", backend="generalized")
    base = base.replace(updates_per_chunk=updates_per_chunk, total_timesteps=updates_per_chunk * base.batch_size)
    runs = {"td": (base, False), "beta-dtd": (base.replace(critic="beta-dtd", beta=BETA), False),
            "beta-iv-dtd": (base.replace(critic="beta-iv-dtd", beta=BETA), False),
            "beta-naive-dtd": (base.replace(critic="beta-naive-dtd", beta=BETA), False),
            "beta-dtd, nested jvp": (base.replace(critic="beta-dtd", beta=BETA), True)}
    calls, steps, compile_s = {}, {}, {}
    for name, (cfg, nested) in runs.items():
        ppo.critic_loss_fn = _nested_critic_loss if nested else _ORIGINAL_CRITIC_LOSS_FN
        try:
            trainer = ppo.make_trainer(cfg)
        finally:
            ppo.critic_loss_fn = _ORIGINAL_CRITIC_LOSS_FN
        state = trainer.init(trainer.seed_keys())
        hp = ppo.hyperparameters(cfg)
        t0 = time.perf_counter()
        compiled = trainer.chunk.lower(state, hp).compile()
        compile_s[name] = time.perf_counter() - t0
        print(f"compiled {name} in {compile_s[name]:.0f} s", flush=True)
        box = {"state": state}

        def call(compiled=compiled, hp=hp, box=box):
            box["state"], metrics = compiled(box["state"], hp)
            return jax.device_get(metrics)  # the host work of a chunk, as rl.train_loop does

        calls[name], steps[name] = call, cfg.steps_per_chunk
        if name == "td":
            calls["physical limit (rollout only)"] = _rollout_only(trainer, cfg, state)
            steps["physical limit (rollout only)"] = cfg.steps_per_chunk
    return calls, {"steps": steps, "compile_s": compile_s}


def _rollout_only(trainer, cfg, state):
    """One chunk's rollouts (``updates_per_chunk`` × ``num_steps`` steps of the vmapped envs under
    the policy network), no learning: jitted, seed-vmapped like the chunk."""

    def one(ts):
        def step(carry, _):
            env_state, key = carry
            key, k = jax.random.split(key)
            env_state, traj = ppo.rollout(trainer.env, trainer.actor, ts.params["actor"], None, env_state, k,
                                          cfg.num_steps)
            return (env_state, key), jnp.sum(traj["reward"])
        (env_state, key), rewards = jax.lax.scan(step, (ts.env_state, ts.rng), None, cfg.chunk_updates)
        return ts.replace(env_state=env_state, rng=key), rewards

    compiled = jax.jit(jax.vmap(one)).lower(state).compile()
    box = {"state": state}

    def call():
        box["state"], rewards = compiled(box["state"])
        return jax.device_get(rewards)

    return call


def round_robin(calls: dict, rounds: int) -> dict[str, list[float]]:
    for f in calls.values():
        jax.block_until_ready(f())  # warm
    times = {k: [] for k in calls}
    for _ in range(rounds):
        for name, f in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            times[name].append(time.perf_counter() - t0)
    return times


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30, help="rounds of the gradient table")
    ap.add_argument("--rounds", type=int, default=4, help="rounds of PPO chunks")
    ap.add_argument("--updates-per-chunk", type=int, default=2)
    ap.add_argument("--skip-ppo", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    cmd = command_line(__file__, argv)
    load0 = os.getloadavg()
    lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    model = next((ln.split(":", 1)[1].strip() for ln in lscpu.splitlines() if ln.startswith("Model name")), cpu_name())

    grads, _ = gradient_steps()
    gt = {k: statistics.median(v) for k, v in round_robin(grads, args.repeats).items()}
    for k, v in gt.items():
        print(f"{k:40s} {1e3 * v:8.2f} ms  {v / gt['td']:5.2f}x", flush=True)
    ppo_t, info = {}, {}
    if not args.skip_ppo:
        calls, info = ppo_chunks(args.updates_per_chunk)
        times = round_robin(calls, args.rounds)
        ppo_t = {k: info["steps"][k] / statistics.median(v) for k, v in times.items()}
        for k, v in ppo_t.items():
            print(f"{k:40s} {v:8.0f} steps/s  {v / ppo_t['td']:5.2f} of td  samples "
                  f"{[round(info['steps'][k] / t) for t in times[k]]}", flush=True)
    load1 = os.getloadavg()

    td, actor = gt["td"], gt["actor part"]
    lines = [
        "# β-dTD's critic gradient and PPO steps/s: nested jvp against the fused second-order pass (issue 32)",
        "",
        f"Command: `{cmd}`  ",
        f"Machine: {model} ({os.cpu_count()} cores, `lscpu`), CPU only, jax {jax.__version__}; date "
        f"{datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='minutes')}; load average (1/5/15 min) "
        f"before {load0[0]:.1f}/{load0[1]:.1f}/{load0[2]:.1f}, after {load1[0]:.1f}/{load1[1]:.1f}/{load1[2]:.1f}: "
        "the machine was shared with other engineers' jobs, so absolute times are inflated; the ratios, "
        "timed round-robin in this one process, are the result.  ",
        f"Gradients: obs {OBS}, minibatch {MINIBATCH}, 256-256 tanh, β = {BETA}, the GAE return as TD's target; "
        f"median of {args.repeats} rounds.",
        "",
        "| gradient (critic parameters unless stated) | ms | × TD critic |",
        "|---|---:|---:|",
    ]
    for k, v in gt.items():
        lines.append(f"| {k} | {1e3 * v:.1f} | {v / td:.2f} |")
    if ppo_t:
        t_td = 1.0 / ppo_t["td"]
        t_roll = 1.0 / ppo_t["physical limit (rollout only)"]
        r = (actor + gt["beta-dtd, fused"]) / (actor + td)
        predicted = t_td / (t_roll + (t_td - t_roll) * r)
        ceiling = t_td / t_roll
        lines += ["", f"PPO, hopper, generalized, TD's settings (Table 3 TD column: 64 envs × 32 steps, 7 epochs × 4 "
                  f"minibatches of 512), 1 seed, β = {BETA}; {args.updates_per_chunk} updates per chunk, median of "
                  f"{args.rounds} rounds (compile excluded: "
                  + ", ".join(f"{k} {v:.0f} s" for k, v in info["compile_s"].items()) + ").", "",
                  "| run | steps/s | ÷ td |", "|---|---:|---:|"]
        for k, v in ppo_t.items():
            lines.append(f"| {k} | {v:.0f} | {v / ppo_t['td']:.2f} |")
        lines += ["", f"From this run: the rollout alone takes {100 * t_roll / t_td:.0f} % of TD's update time "
                  f"(TD runs at {1 / ceiling:.2f} of the physical limit); the SGD step's cost ratio β-dTD/TD is "
                  f"r = (actor {1e3 * actor:.1f} + β-dTD critic {1e3 * gt['beta-dtd, fused']:.1f}) / (actor "
                  f"{1e3 * actor:.1f} + TD critic {1e3 * td:.1f}) = {r:.2f}, so β-dTD/TD at equal settings is "
                  f"predicted at T_td / (T_roll + (T_td − T_roll)·r) = {predicted:.2f}; measured "
                  f"{ppo_t['beta-dtd'] / ppo_t['td']:.2f}."]
    lines.append("")
    return emit("\n".join(lines), args.out)


if __name__ == "__main__":
    sys.exit(main())
