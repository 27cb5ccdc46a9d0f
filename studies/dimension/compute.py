"""Study: where does dimension decide between learning V directly and learning the SDE, then solving
its HJB? (issue 27, DESIGN.md §4.3.)

For each family (``lq:d=D``, ``sepwell:d=D`` of hjb_toolkit.highdim, seed 0), dimension d, time step
Δt, number of transitions N and data seed k:

1. **Data.** N/steps_per_path paths of steps_per_path Euler–Maruyama steps (hjb_toolkit.simulate's
   kernel, float32, no walls), started from the policy's stationary law (``spec.sample_states`` with
   seed k). lq is simulated with sampled, held actions (its ControlledSDE and Gaussian policy);
   sepwell as its policy-averaged problem. Seed k is the same transitions for every method (paired);
   where ds-dTD runs, the kernel also branches (a second successor), which leaves the first stream
   unchanged (``make_kernel``), so the data stay the same.
2. **Methods** (:data:`studies.dimension.config.METHODS`), each a V̂:
   - ``lstd``, ``phibe1``, ``phibe2``: ``rl.least_squares.solve`` with the quadratic monomials
     (p = (d+1)(d+2)/2 features: exact for lq, a projection for sepwell). A cell whose N·p² exceeds
     ``feature_work_budget`` is refused with its reason (the work, not the memory, stops first: A is
     only p × p, but at d = 50, p = 1326 and N = 10⁶ it is 1.8·10¹² multiply-adds per method);
   - ``model-lg``: ``hjb_toolkit.identify.fit_linear_gaussian`` on the states (the closed loop) and
     ``linear_gaussian_lq``: the fitted LQ's closed form (lq only: it needs the quadratic reward);
   - ``td``, ``naive-dtd``, ``ds-dtd``: critics (:func:`studies.dimension.fits.fit_critic`);
   - ``model-meshfree``: ``identify.fit_neural_drift`` (MLP drift, constant D̂) and
     ``pde_solvers.meshfree.solve_network`` on the fitted problem (the known reward and γ), over the
     training states (the policy's distribution);
   - ``model-sim``: the same neural fit, then ``simulate.learned_simulator_value`` (Monte Carlo on the
     fitted SDE from the held-out states, Richardson on h and h/2), with its Monte-Carlo and
     time-step parts.
3. **Metric.** The relative L² error ‖V̂ − V^π‖/‖V^π‖ on the SAME held-out states (``held_out`` of
   them, drawn once per (family, d) from the policy's stationary law, seed :data:`HELD_OUT_SEED`,
   apart from every data seed), V^π exact (``pde_solvers.reference.family_reference``: the Lyapunov
   closed form for lq, the 1-D FEM sums for sepwell). Beside it, per method: ``seconds`` (wall time
   of the method on the cell's data, compilation included) and ``peak_mb`` (peak resident memory
   above the start of the method, sampled every 5 ms: :class:`studies.dimension.fits.PeakMemory`).
   A method that fails, is refused or diverges is a row with its ``failure`` (NaN error).

Cells: one per (family, d, Δt, N, method, seed) in ``out/cells`` (studies.runtime.outdir.Cells), so
a rerun resumes per cell; a unit (family, d, Δt, N, seed) simulates only when one of its cells is
missing. Units go through the executor (local: one after another in this process).
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import asdict, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit import RealSpace, io, problems
from hjb_toolkit.errors import value_errors
from hjb_toolkit.simulate import Transitions, make_kernel
from studies.dimension.config import (CLOSED_FORM, METHODS, NETWORK_KIND, STUDY, DimensionConfig, feature_work,
                                      quadratic_features)
from studies.dimension.fits import PeakMemory, fit_critic, quadratic_feature_map
from studies.runtime import outdir
from studies.runtime.contract import Progress, Render, StudyResult, resolve_progress

HELD_OUT_SEED = 987_654
"""Seed of the held-out states (no data seed reaches it)."""


def problem_name(family: str, d: int) -> str:
    return f"{family}:d={int(d)}"


# ----------------------------------------------------------------------------- problems and references

@functools.lru_cache(maxsize=32)
def case(family: str, d: int, held_out: int):
    """(spec, problem, held-out states (m, d), exact V^π there) of ``family:d=d``, cached."""
    from pde_solvers.reference import family_reference

    name = problem_name(family, d)
    with jax.enable_x64(True):
        sp = problems.spec(name)
        problem = sp.make()
        ref = family_reference(name)
        states = np.asarray(sp.sample_states(held_out, HELD_OUT_SEED), np.float64)
        exact = np.asarray(ref.exact(states), np.float64)
    return sp, problem, states, exact


@functools.lru_cache(maxsize=32)
def _kernel(family: str, d: int, steps: int, branch: bool):
    sp = problems.spec(problem_name(family, d))
    if family == "lq":
        kernel = make_kernel(sp.sde, steps, policy=sp.policy, domain=RealSpace(d), branch=branch)
    else:
        with jax.enable_x64(True):
            problem = sp.make()
        kernel = make_kernel(problem, steps, domain=RealSpace(d), branch=branch)
    return jax.jit(kernel)


def simulate_cell(family: str, d: int, dt: float, n: int, steps: int, seed: int, branch: bool = False) -> Transitions:
    """The transitions of data seed ``seed`` (module docstring, step 1), float32, ``dt`` set."""
    sp = problems.spec(problem_name(family, d))
    paths = n // steps
    s0 = np.asarray(sp.sample_states(paths, seed), np.float32)
    with jax.enable_x64(False), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Explicitly requested dtype float64")
        tr = _kernel(family, d, steps, branch)(jax.random.PRNGKey(int(seed)), jnp.asarray(s0), jnp.float32(dt))
    return replace(tr, dt=float(dt))


# ----------------------------------------------------------------------------- the methods

#: Bytes of the per-row vectors rl.least_squares.weighted_system forms in one call (φ, its two
#: directional derivatives, the factors u, v and b of each row: at most :data:`ROW_VECTORS` vectors
#: of p floats; the system itself is one GEMM per call since issue 32, not (rows, p, p) outer
#: products): the rows are handed to it in slices of at most this size; every slice has the same
#: length (zero weights pad the last) so that it compiles once per (method, d).
SLICE_BYTES = 1 << 28
ROW_VECTORS = 16


def slice_rows(d: int) -> int:
    """Rows per weighted_system call at dimension d (:data:`SLICE_BYTES` / (8·p·ROW_VECTORS), at most
    2¹⁶, weighted_system's own chunk; at least 1)."""
    return max(1, min(1 << 16, SLICE_BYTES // (8 * quadratic_features(d) * ROW_VECTORS)))


def _least_squares(name, d, tr, config, states, discount_rate):
    """rl.least_squares with the quadratic monomials: ``transition_rows``, the system summed over
    fixed-size slices of rows by ``weighted_system`` (weights 1/N: the sample mean, as ``solve``),
    ``solve_system``; refused beyond ``feature_work_budget``."""
    from rl.least_squares import solve_system, transition_rows, weighted_system

    method = METHODS[name].detail
    features = quadratic_feature_map(d)
    rows, clean = transition_rows(method, tr)
    w = clean / clean.sum()
    size = slice_rows(d)
    p = features.size
    A, b = np.zeros((p, p)), np.zeros(p)
    for start in range(0, len(w), size):
        part = {k: v[start:start + size] for k, v in rows.items()}
        wp = w[start:start + size]
        pad = size - len(wp)
        if pad:
            part = {k: np.concatenate([v, np.repeat(v[:1], pad, axis=0)]) for k, v in part.items()}
            wp = np.concatenate([wp, np.zeros(pad)])
        a_s, b_s = weighted_system(method, part, wp, features, discount_rate=discount_rate, dt=tr.dt)
        A += a_s
        b += b_s
    theta = solve_system(A, b, config.ridge)
    with jax.enable_x64(True):
        value = np.asarray(features(states), np.float64) @ theta
    return value, {}


def _model_lg(sp, tr, states):
    from hjb_toolkit.identify import fit_linear_gaussian, linear_gaussian_lq

    with jax.enable_x64(True):
        model = fit_linear_gaussian(tr, use_actions=False, standard_errors=False)
        lq_hat = linear_gaussian_lq(model, sp.lq)
        return np.asarray(lq_hat.value(states), np.float64), {}


def _neural_model(tr, config, seed):
    from hjb_toolkit.identify import fit_neural_drift

    return fit_neural_drift(tr, use_actions=False, diffusion="constant", hidden=tuple(config.network_hidden),
                            steps=config.network_updates, batch=config.network_batch,
                            lr=config.network_learning_rate, seed=seed)


def _training_states(tr, m: int = 4096) -> np.ndarray:
    obs = np.asarray(tr.obs, np.float64).reshape(-1, tr.obs.shape[-1])
    return obs[:: max(1, -(-obs.shape[0] // m))]


def _model_meshfree(model, problem, tr, config, states, seed):
    from pde_solvers.meshfree import solve_network

    d = problem.dim
    fitted = model.fixed_policy_problem(problem.reward_rate, problem.discount_rate, RealSpace(d))
    sol = solve_network(fitted, _training_states(tr), key=jax.random.PRNGKey(int(seed) + 1),
                        hidden=tuple(config.network_hidden), steps=config.network_updates,
                        batch_size=config.network_batch, learning_rate=config.network_learning_rate,
                        lbfgs_steps=0, dtype="float32")
    return np.asarray(sol(states), np.float64), dict(trace=sol.trace)


def _model_sim(model, problem, config, states, exact, seed):
    from hjb_toolkit.simulate import learned_simulator_value

    d = problem.dim
    fitted = model.fixed_policy_problem(problem.reward_rate, problem.discount_rate, RealSpace(d))
    out = learned_simulator_value(fitted, states, n_rollouts=config.mc_rollouts, horizon=config.mc_horizon,
                                  dt=config.mc_dt, seed=int(seed), exact=exact, noise_apply=model.noise_apply())
    return np.asarray(out["value"], np.float64), dict(mc_part=float(out["mc"]), time_step_part=float(out["time_step"]))


class _Refused(ValueError):
    """A cell the method does not run on (the reason is its row's ``failure``)."""


def refusal(name: str, family: str, d: int, n: int, config: DimensionConfig) -> str:
    """Why method ``name`` does not run on (family, d, N), or "" where it does: least squares beyond
    ``feature_work_budget``, the linear-Gaussian closed form off the lq family."""
    m = METHODS[name]
    if m.family == "least-squares":
        work = feature_work(n, d)
        if work > config.feature_work_budget:
            return (f"refused: N·p² = {work:.3g} (p = {quadratic_features(d)} quadratic features) exceeds "
                    f"feature_work_budget = {config.feature_work_budget:.3g}")
    if m.lq_only and family != "lq":
        return "refused: the linear-Gaussian closed form needs the lq family (a quadratic reward)"
    return ""


def _method_value(name, family, d, tr, config, sp, problem, states, exact, seed, shared):
    """(V̂ at the held-out states, notes) of method ``name`` on the transitions ``tr``."""
    m = METHODS[name]
    if m.family == "least-squares":
        return _least_squares(name, d, tr, config, states, problem.discount_rate)
    if name == "model-lg":
        return _model_lg(sp, tr, states)
    if m.family == "network":
        fit = fit_critic(tr.as_batch(), m.detail, dt=tr.dt, discount_rate=problem.discount_rate,
                         updates=config.network_updates, batch_size=config.network_batch,
                         learning_rate=config.network_learning_rate, hidden=tuple(config.network_hidden), seed=seed)
        if fit["diverged"]:
            shared["diverged"] = fit["message"]
        return fit["value"](states), dict(final_loss=fit["final_loss"], diverged=fit["diverged"])
    # neural model-based: one fit shared by model-meshfree and model-sim (its time counted in both)
    if "neural" not in shared:
        with PeakMemory() as pm:
            shared["neural"] = _neural_model(tr, config, seed)
        shared["neural_seconds"], shared["neural_mb"] = pm.seconds, pm.peak_bytes / 1e6
    model = shared["neural"]
    if name == "model-meshfree":
        return _model_meshfree(model, problem, tr, config, states, seed)
    return _model_sim(model, problem, config, states, exact, seed)


def unit_rows(config: DimensionConfig, family: str, d: int, dt: float, n: int, seed: int, todo: list[str],
              log: Progress | None = None) -> list[dict]:
    """The rows of methods ``todo`` on one unit's data (module docstring); ``log`` gets a line per method."""
    sp, problem, states, exact = case(family, d, config.held_out)
    reasons = {name: refusal(name, family, d, n, config) for name in todo}
    t0 = time.perf_counter()
    tr = None
    if not all(reasons.values()):  # simulate only where some method runs
        tr = simulate_cell(family, d, dt, n, config.steps_per_path, seed, branch="ds-dtd" in todo)
    sim_seconds = time.perf_counter() - t0
    rows, shared = [], {}
    for name in todo:
        m = METHODS[name]
        notes: dict = {}
        try:
            if reasons[name]:
                raise _Refused(reasons[name])
            with PeakMemory() as pm:
                value, notes = _method_value(name, family, d, tr, config, sp, problem, states, exact, seed, shared)
            error = float(value_errors(value, exact)["relative"])
            failure = "" if math.isfinite(error) else "non-finite value"
            if notes.get("diverged"):
                failure = f"diverged: {shared.get('diverged', '')}"
            seconds, peak = pm.seconds, pm.peak_bytes / 1e6
        except _Refused as e:
            error, failure, seconds, peak = math.nan, str(e), 0.0, 0.0
        except (ValueError, FloatingPointError, np.linalg.LinAlgError) as e:
            text = str(e).strip().splitlines()[0] if str(e).strip() else ""
            error, failure, seconds, peak = math.nan, f"{type(e).__name__}: {text}", math.nan, math.nan
        if m.detail.startswith("neural") and "neural_seconds" in shared and math.isfinite(seconds):
            notes.update(fit_seconds=shared["neural_seconds"], solve_seconds=seconds)
            seconds += shared["neural_seconds"]
            peak = max(peak, shared["neural_mb"])
        rows.append(dict(problem=family, d=int(d), dt=float(dt), n_transitions=int(n), seed=int(seed), method=name,
                         family=m.family, kind=m.kind, relative_error=error, seconds=float(seconds),
                         peak_mb=float(peak), simulate_seconds=float(sim_seconds),
                         features=quadratic_features(d) if m.family == "least-squares" else 0,
                         held_out=int(config.held_out), failure=failure,
                         **{k: v for k, v in notes.items() if k != "diverged"}))
        if log is not None:
            log(f"  {family}:d={d} Δt={dt:g} N={n} seed {seed} {name}: error {error:.3g}, {seconds:.1f} s"
                + (f" ({failure})" if failure else ""))
    return rows


# ----------------------------------------------------------------------------- the grid

def units(config: DimensionConfig) -> list[tuple]:
    """(family, d, Δt, N, seed, methods) of every unit of the closed-form grid and the network subset
    (a unit of both grids is one unit, so the data are simulated once), in the order of ``rank`` below."""
    plan: dict[tuple, list[str]] = {}
    for fam in config.problems:
        for d in config.dims:
            for dt in config.dts:
                for n in config.sizes:
                    for seed in range(config.seeds):
                        plan.setdefault((fam, d, dt, n, seed), []).extend(config.methods)
    if config.network_methods:
        for fam in config.network_problems:
            for d in config.network_dims:
                for dt in config.network_dts:
                    for n in config.network_sizes:
                        for seed in range(config.network_seeds):
                            plan.setdefault((fam, d, dt, n, seed), []).extend(config.network_methods)
    # the smallest N of the closed-form grid first (every d), then the units with networks (the costly
    # ones, family by family and seed by seed), then the rest by N and d: a run stopped early has
    # every d at the smallest N and whole network seeds
    smallest = min(config.sizes)
    nets = set(config.network_methods)

    def rank(k):
        has_net = bool(nets & set(plan[k]))
        tier = 0 if (k[3] == smallest and not has_net) else 1 if has_net else 2
        return (tier, k[0], k[4], k[3], k[1], k[2]) if tier == 1 else (tier, k[3], k[1], k[2], k[0], k[4])

    order = sorted(plan, key=rank)
    return [(*k, tuple(dict.fromkeys(plan[k]))) for k in order]


def cell_key(family, d, dt, n, method, seed) -> list:
    return [family, int(d), float(dt), int(n), method, int(seed)]


def _run_unit(item: dict) -> int:
    """One unit (an executor task): compute the missing cells and write them. Returns the count."""
    config = DimensionConfig(**item["config"])
    cells = outdir.Cells(item["out"])
    fam, d, dt, n, seed = item["unit"]
    rows = unit_rows(config, fam, d, dt, n, seed, list(item["todo"]), log=print if item.get("verbose") else None)
    for r in rows:
        cells.write(cell_key(fam, d, dt, n, r["method"], seed), r)
    return len(rows)


def _jsonable_config(config: DimensionConfig) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()}


def run(config: DimensionConfig, out: str | Path, *, progress: Progress | bool | None = None, executor=None,
        render: Render | None = None, compute: bool = True) -> StudyResult:
    """Run the study into ``out`` (resuming per cell) and return its tables and headline.

    ``executor`` (studies.runtime.executor; default: a local one) runs the units; ``render`` draws
    the figures and summary.md from the tables (studies.dimension.render, passed in by the package).
    ``compute=False`` computes nothing: the tables and figures of the cells finished so far (a run
    stopped early; ``partial`` in the settings says how many cells are missing)."""
    from studies.dimension.tables import headline, make_tables
    from studies.runtime.executor import resolve_executor

    log = resolve_progress(progress)
    ex = resolve_executor(executor)  # a name is refused before anything is written
    t_start = time.perf_counter()
    with outdir.claim(out, STUDY, asdict(config)) as out:
        cells = outdir.Cells(out)
        plan = units(config)
        items, skipped = [], 0
        for fam, d, dt, n, seed, methods in plan:
            todo = [m for m in methods if cell_key(fam, d, dt, n, m, seed) not in cells]
            skipped += len(methods) - len(todo)
            if todo:
                items.append(dict(config=_jsonable_config(config), out=str(out), unit=(fam, d, dt, n, seed),
                                  todo=todo, verbose=progress not in (None, False)))
        missing = sum(len(i['todo']) for i in items)
        if not compute:
            items = []
        log(f"{len(plan)} units, {sum(len(i['todo']) for i in items)} cells to compute, {skipped} finished earlier")
        done = [0]

        def on_result(i, count):
            done[0] += 1
            fam, d, dt, n, seed = items[i]["unit"]
            log(f"[{done[0]}/{len(items)}] {fam}:d={d} Δt={dt:g} N={n} seed {seed}: {count} methods "
                f"({time.perf_counter() - t_start:.0f} s)")

        ex.map(_run_unit, items, on_result=on_result,
               names=[f"{i['unit'][0]}:d={i['unit'][1]} dt={i['unit'][2]:g} N={i['unit'][3]} seed={i['unit'][4]}"
                      for i in items])
        rows = collect(out, plan)
        tables = make_tables(rows)
        for name, tab in tables.items():
            io.write_csv(out / f"{name}.csv", tab)
        seconds = time.perf_counter() - t_start
        computed = sum(len(i["todo"]) for i in items)
        if not compute:
            tables["missing"] = [dict(missing_cells=missing)]
            io.write_csv(out / "missing.csv", tables["missing"])
        elif (out / "missing.csv").exists():  # a --tables-only render of a partial grid, now finished
            (out / "missing.csv").unlink()
        figures = render(tables, out, config, seconds=seconds, computed=computed, skipped=skipped) if render else []
        log(f"{computed} cells computed, {skipped} finished earlier; {seconds:.0f} s; wrote {out}")
        return StudyResult(study=STUDY, out=out, tables=tables, figures=figures, headline=headline(tables),
                           summary=out / "summary.md" if render else None)


def collect(out, plan) -> list[dict]:
    """The rows of every cell of the plan, in the grid's order (a resumed run writes the same tables)."""
    cells = outdir.Cells(out)
    order = {m: i for i, m in enumerate(METHODS)}
    rows = []
    for fam, d, dt, n, seed, methods in plan:
        for m in methods:
            key = cell_key(fam, d, dt, n, m, seed)
            if key in cells:
                rows.append(cells.read(key))
    return sorted(rows, key=lambda r: (r["problem"], r["d"], r["dt"], r["n_transitions"], order[r["method"]],
                                       r["seed"]))


__all__ = ["CLOSED_FORM", "HELD_OUT_SEED", "NETWORK_KIND", "case", "cell_key", "collect", "problem_name", "run",
           "simulate_cell", "unit_rows", "units"]
