"""Study: given the same N transitions at step Δt, which is more accurate — learning V directly,
least squares with features, or learning the SDE and solving its HJB?

Methods (:data:`METHODS`), all scored against the exact V^π by :func:`studies.runtime.values.value_metrics`
(relative, centred and H¹ errors on the evaluation grid and weighted by the training states; the exact
value is :func:`studies.runtime.values.reference`: the LQ closed form on the inner half of the box, else
P2 FEM on the box):

- **networks** (``rl.evaluation.fit_grid``, Algorithm 1): TD, naive-dTD, ds-dTD, iv-dTD;
- **least squares with linear features** (``rl.least_squares.solve``; polynomial features of
  ``rl.expected.polynomial_features``, total degree by dimension as ``studies.convergence.dynamics.DynamicsConfig``):
  LSTD (the discrete Bellman equation), PhiBE of first and second order;
- **model-based** (``studies.sample_efficiency.model_based.model_based_value``): fit μ̂ and D̂ from the increments by
  least squares on a class (polynomials of degree ``identify_degree``; for the LQ problems ou1d and lq2d
  also the linear-Gaussian class), at order 1 or 2 in Δt, then solve the fitted HJB by P2 FEM on the
  reference's own mesh (so with the true coefficients it would reproduce the reference exactly, and
  its error is the identification's alone).

The data (the same for every method of a cell): seed k gives ``N / steps_per_path`` paths of
``steps_per_path`` recorded steps of Δt, each ``substeps`` Euler–Maruyama substeps of Δt/substeps
(10 by default), started uniformly in the box, simulated exactly as ``fit_value`` collects them
(same keys, same kernel, float32), so a network and a least-squares fit with the same seed see the
same transitions. The substeps make the data stand for samples of the continuous SDE at spacing Δt:
on single Euler steps E[Δs | s] = μ̄(s)Δt exactly, which makes every first-order estimator of μ̄
(PhiBE-1, the first-order model) exact on the simulator's own data and biases the second-order ones
by −½Δt·Lμ̄ (= −½Δt(∇μ̄)μ̄ for a linear drift) — a property of the simulator, not of the methods; ds-dTD also gets a second, independent successor of every
state (the simulator branches; the first successors are the same). Paths are short (10 steps by
default) so that the states stay close to uniform in the box at every Δt (10 steps cover 1, 0.1 and
0.01 time units at Δt = 0.1, 0.01, 0.001): the Δt sweep then changes the step, not the state
distribution. Identification keeps the rows reflected at a wall, their end points mirrored back across
it (``identify_walls``, hjb_toolkit.identify); the least-squares and network methods keep them unless
``mask_reflected``. Every metric is scored on two regions, the whole box (the headline's, ``PRIMARY``) and
its inner half, against the P2 FEM value on the box for every problem (:func:`score`).

What PhiBE predicts (Y. Zhu, arXiv 2405.12535), and what is compared with it:

- at fixed Δt, the error falls like N^{−1/2} while the sample error dominates, down to a floor: the
  discretisation error O(Δt) for first-order methods (LSTD, PhiBE-1, first-order identification), O(Δt²)
  for second order (PhiBE-2, second-order identification), plus the misspecification of the class —
  :func:`n_slopes` fits the slope of log error against log N per seed and gives its t-interval over
  seeds, next to −½;
- the sample error of PhiBE scales like (NΔt)^{−1/2} (the increments' drift signal is O(Δt) against a
  noise O(√Δt)): a sample complexity N = O(Δt^{−1}ε^{−2}), against O(Δt^{−4}) for the earlier
  continuous-time estimators. At a fixed N where sampling dominates, the error should therefore grow
  like Δt^{−1/2} as Δt falls; where the floor dominates it falls like Δt^k — :func:`dt_slopes` fits
  the slope of log error against log Δt at each N, next to −½ and +k;
- hence a trade-off: for a fixed N the best Δt balances Δt^k against (NΔt)^{−1/2}, Δt* ∝ N^{−1/(2k+1)}
  (N^{−1/3} first order, N^{−1/5} second): it should not grow with N — :func:`best_dt` picks it.

Outputs in ``out``: ``cells/`` (one JSON per problem × method × Δt × N holding every seed, written
atomically when finished; a rerun skips them, so a killed run resumes), ``results.csv`` (one row per
problem × method × Δt × N × seed, every metric), ``summary.csv`` (per cell: geometric means with 95 %
log-scale t-intervals), ``n_slopes.csv``, ``dt_slopes.csv``, ``tradeoff.csv``, ``winners.csv``, the
figures and ``summary.md`` (:mod:`studies.sample_efficiency.render`, from these tables alone).
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import asdict, replace
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit import io, problems
from hjb_toolkit.simulate import Transitions, make_kernel
from rl import expected as E
from rl.evaluation import Cell, fit_grid
from studies.runtime import outdir
from studies.runtime.contract import Progress, Render, StudyResult, resolve_progress
from studies.runtime.executor import Executor, resolve_executor
from pde_solvers.reference import exact_reference
from studies.runtime.values import Reference, value_metrics
from studies.sample_efficiency.config import (CLOSED_FORM, METHODS, NETWORKS, PRIMARY, SCORE_COLUMNS, STUDY, Method,
                                              SampleEfficiencyConfig, method, preflight)
from studies.sample_efficiency.tables import (best_dt, dt_slopes, headline, loglog_slope, make_tables, n_slopes,
                                              summarise, winners)


# ----------------------------------------------------------------------------- the data

@functools.lru_cache(maxsize=16)
def _kernel(problem, steps: int, substeps: int = 1):
    """fit_value's simulation kernel, jitted (Δt traced: one compilation per problem and shape)."""
    return jax.jit(make_kernel(problem, steps, substeps=substeps))


def simulate_cell(problem, dt: float, n_transitions: int, steps_per_path: int, seed: int, substeps: int = 1
                  ) -> Transitions:
    """The transitions of seed ``seed``: n_transitions/steps_per_path paths of steps_per_path steps, started
    uniformly in the box — the same keys, kernel and float32 as ``rl.evaluation.fit_grid`` (a network
    fit with this seed and ``SampleEfficiencyConfig.fit_config`` trains on these transitions).
    ``Transitions.dt`` is set to Δt."""
    box = problem.domain
    n_paths = n_transitions // steps_per_path
    with jax.enable_x64(False), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Explicitly requested dtype float64")
        k_init, k_data, _, _ = jax.random.split(jax.random.PRNGKey(int(seed)), 4)
        lower = jnp.asarray(box.lower, jnp.float32)
        width = jnp.asarray(box.widths, jnp.float32)
        s0 = lower + width * jax.random.uniform(k_init, (n_paths, box.dim), jnp.float32)
        tr = _kernel(problem, steps_per_path, substeps)(k_data, s0, jnp.float32(dt))
    return replace(tr, dt=float(dt))


def _state_sample(tr: Transitions, count: int, seed: int = 0) -> np.ndarray:
    """A uniform random subset (without replacement) of ``count`` of all path states, every time
    of every path alike (a stride over the flattened (path, step) array would alias with the path
    length: a stride of 25 over 10-step paths sees only t ∈ {0, 5})."""
    obs = np.asarray(tr.obs, np.float64).reshape(-1, tr.obs.shape[-1])
    if obs.shape[0] <= count:
        return obs
    return obs[np.random.default_rng(seed).choice(obs.shape[0], size=count, replace=False)]


INNER_FRACTION = 0.5
"""The inner region every table reports beside the whole box: the box shrunk about its centre to
this fraction of its widths (the region where the whole-space LQ closed form agrees with the box's
reflected value, pde_solvers.reference)."""


def score(fit, ref: Reference) -> dict[str, float]:
    """Every metric on both scoring regions: ``<metric>_grid`` and ``<metric>_train`` on the whole box
    (the headline's region, :data:`studies.sample_efficiency.config.PRIMARY`), ``<metric>_inner`` and
    ``<metric>_train_inner`` on the inner region (:data:`INNER_FRACTION`), for every problem alike."""
    out = value_metrics(fit, ref)
    inner = ref.region.shrink(INNER_FRACTION)
    side = round(ref.points.shape[0] ** (1.0 / ref.region.dim))
    for k, v in value_metrics(fit, replace(ref, points=inner.grid(side), region=inner)).items():
        out[k.replace("_grid", "_inner") if k.endswith("_grid") else k.replace("_train", "_train_inner")] = v
    return out


# ----------------------------------------------------------------------------- one fit of each family

def fit_least_squares(name: str, problem, tr: Transitions, features, config: SampleEfficiencyConfig, states):
    """``rl.least_squares.solve`` of method ``name`` on the transitions, as a fit value_metrics reads,
    and what it dropped."""
    from rl.least_squares import solve  # branch `lsq`
    fit = solve(METHODS[name].detail, tr, features, discount_rate=problem.discount_rate, dt=tr.dt,
                ridge=config.ridge, mask_reflected=config.mask_reflected)
    value, gradient = linear_value(features, fit.theta)
    return (SimpleNamespace(value=value, gradient=gradient, states=states),
            dict(rows_used=int(fit.n_rows), rows_masked=int(fit.n_masked)))


@functools.lru_cache(maxsize=8)
def _jitted_features(features):
    """φ and its Jacobian ∇φ at points (m, n) → (m, p), (m, p, n), jitted once per feature map."""
    return jax.jit(jax.vmap(features.fn)), jax.jit(jax.vmap(jax.jacfwd(features.fn)))


def linear_value(features, theta):
    """V_θ = θ·φ and ∇V_θ = θ·∇φ as NumPy callables on points (m, n), in float64 (the same functions as
    ``LeastSquaresFit.value``/``value_grad``, compiled once per feature map instead of per call)."""
    phi, jac = _jitted_features(features)
    theta = np.asarray(theta, np.float64)

    def value(points):
        with jax.enable_x64(True):
            return np.asarray(phi(jnp.asarray(points, jnp.float64)), np.float64) @ theta

    def gradient(points):
        with jax.enable_x64(True):
            return np.einsum("mpn,p->mn", np.asarray(jac(jnp.asarray(points, jnp.float64)), np.float64), theta)

    return value, gradient


def fit_model_based(name: str, problem, tr: Transitions, config: SampleEfficiencyConfig, states):
    """``studies.sample_efficiency.model_based.model_based_value``: fit the model, solve its HJB by P2 FEM on the reference's
    mesh (gradient by central differences inside each element, ``fit_like``), with the fitted
    coefficients' relative L² errors on the box and the clipping of D̂."""
    from hjb_toolkit.identify import coefficient_errors  # branch `identify`
    from studies.sample_efficiency.model_based import fit_like, model_based_value

    m = METHODS[name]
    sol, model = model_based_value(problem, tr, model_class=m.detail, degree=config.identify_degree, order=m.order,
                                   cells=config.cells_for(problem.dim), walls=config.identify_walls)
    box = problem.domain
    coeffs = coefficient_errors(model, problem.drift, problem.diffusion, box.grid(64 if problem.dim == 1 else 16))
    notes = dict(rows_used=int(model.n_rows_used), rows_masked=int(model.n_dropped),
                 rows_unmirrored=int(model.n_unmirrored),
                 drift_error=float(coeffs["drift"]), diffusion_error=float(coeffs["diffusion"]),
                 clipped_fraction=float(model.clipping.fraction))
    return fit_like(sol, states), notes


def applies(name: str, problem_name: str) -> bool:
    """Whether method ``name`` runs on the problem (the linear-Gaussian class: LQ problems only)."""
    return not method(name).lq_only or problems.spec(problem_name).lq is not None


# ----------------------------------------------------------------------------- cells (studies.runtime.outdir.Cells)

def cell_key(problem: str, name: str, dt: float, n: int) -> list:
    """The key of one cell (problem × method × Δt × N, every seed) in ``out/cells``."""
    return [problem, name, float(dt), int(n)]


def grid_keys(config: SampleEfficiencyConfig) -> list[list]:
    """Every cell of the config's grid: the closed-form methods on problems × Δt × N, then the
    networks on their own problems × Δt × N."""
    keys = [cell_key(p, m, d, n) for p in config.problems for d in config.dts for n in config.sizes
            for m in config.methods if applies(m, p)]
    if config.network_dts:
        keys += [cell_key(p, m, d, n) for p in config.network_problems for m in config.network_methods
                 for n in config.network_sizes for d in config.network_dts]
    return keys


def collect(out: str | Path, config: SampleEfficiencyConfig) -> list[dict]:
    """Every row of the grid's finished cells (``out/cells``), sorted."""
    cells = outdir.Cells(out)
    rows = [row for key in grid_keys(config) if key in cells for row in cells.read(key)]
    order = {n: i for i, n in enumerate(METHODS)}
    return sorted(rows, key=lambda r: (r["problem"], order.get(r["method"], len(order)), r["method"], r["dt"],
                                       r["n_transitions"], r["seed"]))


@functools.lru_cache(maxsize=8)
def _reference(problem: str, cells: int, grid_points: int) -> Reference:
    """The exact value of a registered problem for this study: P2 FEM on its box for EVERY problem
    (the LQ problems too: the data are reflected at the walls, so the box's Neumann value is the
    truth on the whole box, and the whole-space closed form only on its inner half), once per
    process (the study and, on a local executor, its cells share it; a Ray worker builds its own)."""
    spec = problems.spec(problem)
    return exact_reference(spec.make(), cells, grid_points)


def reference_of(config: SampleEfficiencyConfig, problem: str) -> Reference:
    dim = problems.spec(problem).dim
    return _reference(problem, config.cells_for(dim), config.grid_points_for(dim))


def _row(problem: str, name: str, dt: float, n: int, seed: int, config: SampleEfficiencyConfig, metrics: dict,
         seconds: float, **extra) -> dict:
    m = method(name)
    return dict(problem=problem, method=name, family=m.family, order=m.order, dt=float(dt), n_transitions=int(n),
                n_paths=n // config.steps_per_path, steps_per_path=config.steps_per_path, seed=int(seed), **metrics,
                seconds=float(seconds), **extra)


# ----------------------------------------------------------------------------- the study

def run(config: SampleEfficiencyConfig, out: str | Path, *, progress: Progress | bool | None = None,
        executor=None, render: Render | None = None) -> StudyResult:
    """Run the study into ``out`` (resuming per cell); returns the tables and headline.

    The cells run through ``executor`` (a `studies.runtime.executor.Executor`; None: local, one after
    another: JAX uses every core, and each network cell already vmaps its seeds), each recorded in
    ``out/cells`` (`studies.runtime.outdir.Cells`) as it finishes; local and Ray give the same tables. ``render(tables, out, config, seconds=, computed=, skipped=)``
    (`studies.sample_efficiency.render.render`, passed in by `studies.sample_efficiency.run`: compute
    never imports render) draws the figures and summary.md; None: tables only."""
    log = resolve_progress(progress)
    ex = resolve_executor(executor)
    # One grid per folder (studies.runtime.outdir): a rerun with the same config resumes, another grid is refused.
    preflight(config)  # memory, before the folder is claimed
    with outdir.claim(out, STUDY, asdict(config)) as out:
        return _run(config, out, log, ex, render)


def _run(config: SampleEfficiencyConfig, out: Path, log: Progress, executor: Executor, render: Render | None
         ) -> StudyResult:
    t_start = time.perf_counter()
    cells = outdir.Cells(out)
    computed, skipped = _closed_form_cells(config, cells, log, executor)
    net_computed, net_skipped = _network_cells(config, cells, log, executor)
    computed, skipped = computed + net_computed, skipped + net_skipped
    tables = make_tables(collect(out, config))
    for name, rows in tables.items():
        io.write_csv(out / f"{name}.csv", rows)
    seconds = time.perf_counter() - t_start
    figures = render(tables, out, config, seconds=seconds, computed=computed, skipped=skipped) if render else []
    log(f"{computed} cells computed, {skipped} finished earlier; {time.perf_counter() - t_start:.0f} s; wrote {out}")
    return StudyResult(study=STUDY, out=out, tables=tables, figures=figures, headline=headline(tables),
                       summary=out / "summary.md" if render else None)


def _closed_form_cells(config: SampleEfficiencyConfig, cells: outdir.Cells, log: Progress, executor: Executor
                       ) -> tuple[int, int]:
    """Closed-form methods: one simulation per (problem, Δt, N, seed), shared by every method; one
    executor task per (problem, Δt, N). Returns (cells computed, cells finished earlier)."""
    computed = skipped = 0
    units = [(p, d, n) for p in config.problems for d in config.dts for n in config.sizes]
    tasks, labels = [], []
    for k, (pname, dt, n) in enumerate(units, 1):
        todo = [m for m in config.methods if applies(m, pname) and cell_key(pname, m, dt, n) not in cells]
        if not todo:
            skipped += sum(applies(m, pname) for m in config.methods)
            log(f"[{k}/{len(units)}] {pname} Δt={dt:g} N={n}: finished earlier, skipped")
            continue
        tasks.append({"config": config, "problem": pname, "dt": dt, "n": n, "methods": todo})
        labels.append(f"[{k}/{len(units)}] {pname} Δt={dt:g} N={n}")

    def finished(i: int, result: dict) -> None:
        nonlocal computed
        task = tasks[i]
        for name in task["methods"]:
            cells.write(cell_key(task["problem"], name, task["dt"], task["n"]), result["rows"][name])
        computed += len(task["methods"])
        log(f"{labels[i]}: {len(task['methods'])} methods × {config.seeds} seeds in {result['seconds']:.1f} s")

    if tasks:
        executor.map(closed_form_task, tasks, on_result=finished, names=labels)
    return computed, skipped


def closed_form_task(task: dict) -> dict:
    """One (problem, Δt, N) of the closed-form methods as an executor task (module-level, picklable):
    {"rows": method → rows, "seconds"}."""
    config = task["config"]
    t0 = time.perf_counter()
    rows = _closed_form_unit(config, reference_of(config, task["problem"]), task["problem"], task["dt"], task["n"],
                             task["methods"])
    return {"rows": rows, "seconds": time.perf_counter() - t0}


def _closed_form_unit(config: SampleEfficiencyConfig, ref: Reference, pname: str, dt: float, n: int,
                      todo: list[str]) -> dict[str, list[dict]]:
    """Rows of the methods ``todo`` at one (problem, Δt, N), every seed: method → rows."""
    problem = ref.problem
    features = E.polynomial_features(problem.domain, config.degree_for(problem.dim))
    rows: dict[str, list[dict]] = {m: [] for m in todo}
    for seed in range(config.seeds):
        tr = simulate_cell(problem, dt, n, config.steps_per_path, seed, config.substeps)
        states = _state_sample(tr, config.state_sample, seed)
        reflected = float(np.mean(np.asarray(tr.reflected)))
        for name in todo:
            t = time.perf_counter()
            metrics, notes = _closed_form_fit(name, problem, tr, features, config, states, ref)
            rows[name].append(_row(pname, name, dt, n, seed, config, metrics, time.perf_counter() - t,
                                   reflected_fraction=reflected, **notes))
    return rows


def _closed_form_fit(name: str, problem, tr, features, config: SampleEfficiencyConfig, states,
                     ref: Reference) -> tuple[dict, dict]:
    """(metrics, notes) of one closed-form fit; a method that cannot run here is a result (NaN metrics)."""
    try:
        if METHODS[name].family == "least-squares":
            fit, notes = fit_least_squares(name, problem, tr, features, config, states)
        else:
            fit, notes = fit_model_based(name, problem, tr, config, states)
        metrics = score(fit, ref)
        notes["failure"] = ""
    except (ValueError, np.linalg.LinAlgError) as e:
        metrics = {c: math.nan for c in SCORE_COLUMNS}
        notes = dict(failure=f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}")
    return metrics, notes


def _network_cells(config: SampleEfficiencyConfig, cells: outdir.Cells, log: Progress, executor: Executor
                   ) -> tuple[int, int]:
    """Networks: one vmapped program per (problem, loss, N) over the pending Δt × seeds, one executor
    task each. Returns (cells computed, cells finished earlier)."""
    computed = skipped = 0
    net_units = [(p, m, n) for p in config.network_problems for m in config.network_methods
                 for n in config.network_sizes] if config.network_dts else []
    tasks, labels = [], []
    for k, (pname, name, n) in enumerate(net_units, 1):
        dts = [d for d in config.network_dts if cell_key(pname, name, d, n) not in cells]
        if not dts:
            skipped += len(config.network_dts)
            log(f"[net {k}/{len(net_units)}] {pname} {name} N={n}: finished earlier, skipped")
            continue
        tasks.append({"config": config, "problem": pname, "method": name, "n": n, "dts": dts})
        labels.append(f"[net {k}/{len(net_units)}] {pname} {name} N={n}")

    def finished(i: int, result: dict) -> None:
        nonlocal computed
        task = tasks[i]
        for dt, rows in zip(task["dts"], result["rows"]):
            cells.write(cell_key(task["problem"], task["method"], dt, task["n"]), rows)
        computed += len(task["dts"])
        log(f"{labels[i]}: Δt {', '.join(f'{d:g}' for d in task['dts'])} × {config.seeds} seeds in "
            f"{result['seconds']:.1f} s")

    if tasks:
        executor.map(network_task, tasks, on_result=finished, names=labels)
    return computed, skipped


def network_task(task: dict) -> dict:
    """One (problem, loss, N) of the networks as an executor task (module-level, picklable): {"rows":
    per Δt, the rows of its seeds, "seconds"}."""
    config, pname, name, n, dts = task["config"], task["problem"], task["method"], task["n"], task["dts"]
    ref = reference_of(config, pname)
    t0 = time.perf_counter()
    seeds = list(range(config.seeds))
    results = fit_grid(ref.problem, method(name).detail, [Cell(dt=d) for d in dts], seeds=seeds,
                       config=config.fit_config(n))
    seconds = time.perf_counter() - t0
    rows = [[_row(pname, name, dt, n, r.seed, config, score(r, ref), seconds / (len(dts) * len(seeds)),
                  final_loss=float(r.history["loss"][-1]), diverged=bool(r.diverged)) for r in res]
            for dt, res in zip(dts, results)]
    return {"rows": rows, "seconds": seconds}


__all__ = ["CLOSED_FORM", "METHODS", "Method", "NETWORKS", "PRIMARY", "SampleEfficiencyConfig", "STUDY", "applies",
           "best_dt", "cell_key", "closed_form_task", "collect", "grid_keys", "network_task", "dt_slopes", "headline", "loglog_slope", "make_tables", "method",
           "n_slopes", "run", "simulate_cell", "summarise", "winners"]
