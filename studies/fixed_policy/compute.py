"""Study: how close is each PPO critic to V^π when the policy does not move? (issue 28 item 1.)

For each environment, noise level η, critic variant (critic × Table-3 settings) and seed k:

1. **π fixed.** ``lq:d=D``: the LQ family's own linear-Gaussian policy (studies.fixed_policy.sde);
   a Brax env: the actor of a TD-PPO checkpoint (studies.fixed_policy.brax_policy), recorded by
   folder and fingerprint in config.json.
2. **Data.** num_envs × steps_per_env transitions of π at noise η, seed k (key
   fold_in(base, 1, env, η index, k)): the same transitions for every critic (paired seeds).
3. **Fit** (studies.fixed_policy.fit): a fresh critic (initialisation key fold_in(base, 2, k), the same
   for every critic) trained by rl.ppo.critic_update at the critic's preset (``own``: Table 3's
   column of the critic; ``td``: TD's column, β its own), U = steps_per_env/num_steps updates.
4. **Error** at held-out states of the rollout distribution (drawn once per env and η, apart from
   every data key): ``lq:d``: the exact V^π with noise (closed form, module sde), relative L²
   ‖V̂ − V^π‖/‖V^π‖ and the RMSE √mean(V̂ − V^π)² in reward units; Brax: against V_MC from R rollouts
   per state, the same two numbers, and the Monte-Carlo floor RMS(s.e.) beside them, with the RMSE
   beyond the floor √max(0, MSE − mean s.e.²) (E(V̂ − V_MC)² = (V̂ − V^π)² + s.e.², issue 28 item 2).

Cells (studies.runtime.outdir.Cells): ``[env, "reference"]`` (held-out states and their values, a
pickle: the Monte Carlo is the costly part on Brax) and ``[env, critic, settings]`` (the rows of every
noise level and seed), so a rerun resumes per cell. Cells go through the executor, one
environment's references first.
"""

from __future__ import annotations

import functools
import math
import time
import zlib
from dataclasses import asdict
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit import io
from rl import losses as rl_losses
from rl import presets
from studies.fixed_policy import fit as fitting
from studies.fixed_policy import sde
from studies.fixed_policy.config import STUDY, FixedPolicyConfig, lq_dim, policy_map, table3_env
from studies.runtime import outdir
from studies.runtime.contract import Progress, Render, StudyResult, resolve_progress

# Key tags: one stream per purpose, each folded with the env, the noise index and the seed, so no two
# purposes (or seeds) share a key for any base seed.
DATA, INIT, HELD_OUT, MONTE_CARLO = 1, 2, 3, 4


def env_tag(env: str) -> int:
    """A stable integer per env name (its CRC-32), folded into its keys."""
    return zlib.crc32(env.encode()) & 0x7FFFFFFF


def key_for(config: FixedPolicyConfig, purpose: int, *parts: int) -> jax.Array:
    key = jax.random.fold_in(jax.random.PRNGKey(config.seed), purpose)
    for p in parts:
        key = jax.random.fold_in(key, int(p))
    return key


def seed_keys(config: FixedPolicyConfig, purpose: int, *parts: int) -> jax.Array:
    return jnp.stack([key_for(config, purpose, *parts, k) for k in range(config.seeds)])


def ppo_config(config: FixedPolicyConfig, env: str, critic: str, settings: str):
    """The rl.ppo.PPOConfig of a fit (Table 3 of ``table3_env(env)``; ``lq:d``: γ_d = e^{−γΔt})."""
    fields = presets.paper_preset(table3_env(env), critic, settings)
    d = lq_dim(env)
    if d is not None:
        fields["discount"] = math.exp(-sde.base_lq(d).discount_rate * config.lq_dt)
    cfg = presets.PPOConfig(**fields)
    return fitting.fit_config(cfg, config.steps_per_env, config.num_envs, config.hidden_sizes)


# ----------------------------------------------------------------------------- references

def lq_reference(config: FixedPolicyConfig, env: str) -> dict:
    """Per noise index: held-out states (m, d) of N(0, Σ_η) and the exact V^π there (float64)."""
    d = lq_dim(env)
    lq = sde.base_lq(d)
    out = {}
    with jax.enable_x64(True):
        for j, eta in enumerate(config.noises):
            lq_eta = sde.noisy_lq(lq, eta, config.lq_dt)
            seed = int(jax.random.randint(key_for(config, HELD_OUT, env_tag(env), j), (), 0, 2**30))
            states = sde.stationary_states(lq_eta, config.held_out, seed)
            p_chain, c_chain = lq_eta.euler_chain_value(config.lq_dt)
            chain = np.einsum("mi,ij,mj->m", states, p_chain, states) + c_chain
            out[j] = {"obs": states.astype(np.float32), "exact": lq_eta.value(states), "se": None,
                      "chain": chain, "shift": sde.value_shift(lq, sde.extra_diffusion(lq, eta, config.lq_dt)),
                      "noise_scale": sde.noise_scale(lq)}
    return out


def brax_reference(config: FixedPolicyConfig, env: str) -> dict:
    from studies.fixed_policy.brax_policy import held_out, load_policy

    policy = load_policy(policy_map(config.policies)[env])
    out = {}
    for j, eta in enumerate(config.noises):
        ref = held_out(policy, eta, key_for(config, MONTE_CARLO, env_tag(env), j), states=config.mc_states,
                       warmup=config.mc_warmup, rollouts_per_state=config.mc_rollouts, horizon=config.mc_horizon)
        out[j] = {"obs": ref["obs"], "exact": ref["mc"], "se": ref["se"]}
    return out


def reference(config: FixedPolicyConfig, env: str, out: Path) -> dict:
    """The env's references, from its cell (computed and written if missing)."""
    cells = outdir.Cells(out)
    key = [env, "reference"]
    if key not in cells:
        ref = lq_reference(config, env) if lq_dim(env) is not None else brax_reference(config, env)
        cells.write_object(key, ref)
    return cells.read(key)


# ----------------------------------------------------------------------------- data

@functools.lru_cache(maxsize=8)
def _lq_rollout_fn(num_envs: int, num_steps: int):
    return jax.jit(jax.vmap(lambda p, k: sde.rollout(p, k, num_envs, num_steps), in_axes=(None, 0)))


def transitions(config: FixedPolicyConfig, env: str, j: int) -> dict:
    """π's transitions (seeds, steps_per_env, num_envs, ...) at noise index j (cached per process)."""
    return _transitions(config, env, j)


@functools.lru_cache(maxsize=8)
def _transitions(config: FixedPolicyConfig, env: str, j: int) -> dict:
    keys = seed_keys(config, DATA, env_tag(env), j)
    d = lq_dim(env)
    eta = float(config.noises[j])
    if d is not None:
        with jax.enable_x64(False):
            params = sde.ChainParams.make(sde.base_lq(d), eta, config.lq_dt)
            return _lq_rollout_fn(config.num_envs, config.steps_per_env)(params, keys)
    from studies.fixed_policy.brax_policy import load_policy, rollouts

    policy = load_policy(policy_map(config.policies)[env])
    return rollouts(policy, eta, keys, config.num_envs, config.steps_per_env)


# ----------------------------------------------------------------------------- one cell

def errors(values: np.ndarray, exact: np.ndarray, se: np.ndarray | None) -> dict:
    """relative L² and RMSE of V̂ (m,) against the reference (m,), and the centred relative error
    ‖(V̂ − V) − mean(V̂ − V)‖/‖V − mean V‖ (the shape of V, its level removed: on lq:d the level is
    most of ‖V‖); with Monte-Carlo s.e. (m,), the floor RMS(s.e.) and the RMSE beyond it."""
    v, ref = np.asarray(values, np.float64), np.asarray(exact, np.float64)
    mse = float(np.mean((v - ref) ** 2))
    diff = v - ref
    out = {"relative_error": float(np.linalg.norm(diff) / np.linalg.norm(ref)), "rmse": math.sqrt(mse),
           "relative_error_centred": float(np.linalg.norm(diff - diff.mean()) / np.linalg.norm(ref - ref.mean())),
           "value_rms": float(np.sqrt(np.mean(ref ** 2)))}
    if se is not None:
        floor2 = float(np.mean(np.asarray(se, np.float64) ** 2))
        out.update(mc_floor_rmse=math.sqrt(floor2), rmse_beyond_floor=math.sqrt(max(0.0, mse - floor2)))
    return out


def cell_rows(config: FixedPolicyConfig, env: str, critic: str, settings: str, ref: dict,
              log: Progress | None = None) -> list[dict]:
    """The rows of one (env, critic, settings) cell: every noise level and seed."""
    cfg = ppo_config(config, env, critic, settings)
    obs_size = ref[0]["obs"].shape[-1]
    module, fit = fitting.make_fit(cfg, obs_size)
    hp = presets_hparams(cfg)
    keys = seed_keys(config, INIT, obs_size)
    rows = []
    for j, eta in enumerate(config.noises):
        t0 = time.perf_counter()
        traj = transitions(config, env, j)
        with jax.enable_x64(False):
            params, last_loss = fit(keys, traj, hp)
            v = np.asarray(fitting.values(module, params, jnp.asarray(ref[j]["obs"])), np.float64)
        seconds = time.perf_counter() - t0
        for k in range(config.seeds):
            e = errors(v[k], ref[j]["exact"], ref[j]["se"])
            if not np.all(np.isfinite(v[k])):
                e.update(relative_error=math.nan, rmse=math.nan)
            rows.append(dict(env=env, obs_size=int(obs_size), noise=float(eta), critic=critic, settings=settings,
                             seed=k, beta=math.nan if cfg.beta is None else float(cfg.beta),
                             num_updates=int(cfg.num_updates), num_steps=int(cfg.num_steps),
                             num_epochs=int(cfg.num_epochs), minibatch_size=int(cfg.minibatch_size),
                             learning_rate=float(cfg.learning_rate), gae_lambda=float(cfg.gae_lambda),
                             vf_coef=float(cfg.vf_coef), transitions=int(cfg.num_updates * cfg.batch_size),
                             final_value_loss=float(np.asarray(last_loss)[k]), seconds_per_cell=seconds,
                             reference="exact" if ref[j]["se"] is None else "monte-carlo", **e))
        if log is not None:
            gm = math.exp(np.nanmean(np.log([r["relative_error"] for r in rows[-config.seeds:]])))
            log(f"  {env} η={eta:g} {critic}/{settings}: relative error (geo mean) {gm:.3g}, {seconds:.0f} s")
    return rows


def presets_hparams(cfg):
    from rl.ppo import hyperparameters

    return hyperparameters(cfg)


def _run_cell(item: dict) -> int:
    """One cell (an executor task): fit, score, write. Returns the number of rows."""
    config = FixedPolicyConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in item["config"].items()})
    out = Path(item["out"])
    env, critic, settings = item["cell"]
    cells = outdir.Cells(out)
    if [env, critic, settings] in cells:  # finished meanwhile (another process on the same grid)
        return len(cells.read([env, critic, settings]))
    ref = reference(config, env, out)
    rows = cell_rows(config, env, critic, settings, ref, log=print if item.get("verbose") else None)
    outdir.Cells(out).write([env, critic, settings], rows)
    return len(rows)


# ----------------------------------------------------------------------------- the grid

def plan(config: FixedPolicyConfig) -> list[tuple[str, str, str]]:
    """(env, critic, settings) of every cell: the lq:d envs first, then the Brax envs (the costly
    simulation); within each group the headline's first: td and β-dTD at its own settings on every
    env, then β-dTD at TD's settings (the loss without its tuning), then the other β critics at their
    own settings, then at TD's, so that a run stopped early has whole comparisons."""
    variants = config.variants()

    def tier(v):
        critic, settings = v
        if critic in ("td", "beta-dtd"):
            return 0 if critic == "td" or settings == "own" else 1
        return 2 if settings == "own" else 3

    lq = sorted((e for e in config.envs if lq_dim(e) is not None), key=lq_dim)
    brax = sorted(e for e in config.envs if lq_dim(e) is None)
    return [(env, c, s) for group in (lq, brax) for t in (0, 1, 2, 3) for env in group for c, s in variants
            if tier((c, s)) == t]


def settings_record(config: FixedPolicyConfig) -> dict:
    """config.json's settings: the config, and π of every Brax env (folder, steps, actor fingerprint)."""
    record = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()}
    brax = [e for e in config.envs if lq_dim(e) is None]
    if brax:
        from studies.fixed_policy.brax_policy import load_policy

        pol = policy_map(config.policies)
        record["policy_fingerprints"] = {e: load_policy(pol[e]).record() for e in brax}
    return record


def run(config: FixedPolicyConfig, out: str | Path, *, progress: Progress | bool | None = None, executor=None,
        render: Render | None = None, compute: bool = True) -> StudyResult:
    """Run the study into ``out`` (resuming per cell) and return its tables and headline (module doc).

    ``executor`` (studies.runtime.executor; default local) runs the cells; ``render`` draws the
    figure and summary.md (studies.fixed_policy.render). ``compute=False``: the tables of the cells
    finished so far."""
    from studies.fixed_policy.tables import headline, make_tables
    from studies.runtime.executor import resolve_executor

    log = resolve_progress(progress)
    ex = resolve_executor(executor)
    t_start = time.perf_counter()
    settings = settings_record(config)
    with outdir.claim(out, STUDY, settings) as out:
        cells = outdir.Cells(out)
        grid = plan(config)
        todo = [c for c in grid if list(c) not in cells] if compute else []
        skipped = sum(1 for c in grid if list(c) in cells)
        log(f"{len(grid)} cells, {len(todo)} to compute, {skipped} finished earlier")
        items = [dict(config=settings_record_plain(config), out=str(out), cell=c,
                      verbose=progress not in (None, False)) for c in todo]
        done = [0]

        def on_result(i, count):
            done[0] += 1
            log(f"[{done[0]}/{len(items)}] {'/'.join(items[i]['cell'])}: {count} rows "
                f"({time.perf_counter() - t_start:.0f} s)")

        ex.map(_run_cell, items, on_result=on_result, names=["/".join(i["cell"]) for i in items])
        rows = collect(out, grid)
        refs = {env: cells.read([env, "reference"]) for env in config.envs if [env, "reference"] in cells}
        tables = make_tables(rows, reference_rows(config, refs), config)
        missing = [c for c in grid if list(c) not in cells]
        tables["coverage"] = [dict(planned=len(grid), finished=len(grid) - len(missing),
                                   missing="; ".join("/".join(c) for c in missing))]
        for name, tab in tables.items():
            io.write_csv(out / f"{name}.csv", tab)
        seconds = time.perf_counter() - t_start
        figures = render(tables, out, config, seconds=seconds, computed=len(todo), skipped=skipped) if render else []
        log(f"{len(todo)} cells computed, {skipped} finished earlier; {seconds:.0f} s; wrote {out}")
        return StudyResult(study=STUDY, out=out, tables=tables, figures=figures, headline=headline(tables),
                           summary=out / "summary.md" if render else None)


def settings_record_plain(config: FixedPolicyConfig) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()}


def reference_rows(config: FixedPolicyConfig, refs: dict) -> list[dict]:
    """One row per (env, noise): the held-out states' count, RMS of V^π, the Monte-Carlo floor (Brax:
    R, H, RMS s.e.), the closed-form shift tr(D_η P)/γ and the chain-vs-continuum gap (lq)."""
    rows = []
    for env, ref in refs.items():
        for j, eta in enumerate(config.noises):
            r = ref[j]
            v = np.asarray(r["exact"], np.float64)
            row = dict(env=env, noise=float(eta), states=int(v.size), value_rms=float(np.sqrt(np.mean(v ** 2))))
            if r["se"] is not None:
                se = np.asarray(r["se"], np.float64)
                row.update(reference="monte-carlo", rollouts=int(config.mc_rollouts), horizon=int(config.mc_horizon),
                           mc_floor_rmse=float(np.sqrt(np.mean(se ** 2))),
                           mc_floor_relative=float(np.linalg.norm(se) / np.linalg.norm(v)))
            else:
                chain = np.asarray(r["chain"], np.float64)
                row.update(reference="exact", noise_shift=float(r["shift"]), noise_scale=float(r["noise_scale"]),
                           chain_relative_gap=float(np.linalg.norm(chain - v) / np.linalg.norm(v)))
            rows.append(row)
    return rows


def collect(out, grid) -> list[dict]:
    """The rows of every finished cell of the grid, in the grid's order."""
    cells = outdir.Cells(out)
    rows = []
    for c in grid:
        if list(c) in cells:
            rows.extend(cells.read(list(c)))
    return rows


def needs(critic: str) -> str:
    return rl_losses.LOSSES[critic].needs


__all__ = ["cell_rows", "collect", "errors", "key_for", "lq_reference", "plan", "ppo_config", "reference", "run",
           "transitions"]
