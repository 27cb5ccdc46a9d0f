"""Study: given the same N transitions at step Δt, which is more accurate — learning V directly,
least squares with features, or learning the SDE and solving its HJB?

Methods (:data:`METHODS`), all scored against the exact V^π by :func:`studies.value_error.value_metrics`
(relative, centred and H¹ errors on the evaluation grid and weighted by the training states; the exact
value is :func:`studies.value_error.reference`: the LQ closed form on the inner half of the box, else
P2 FEM on the box):

- **networks** (``rl.evaluation.fit_grid``, Algorithm 1): TD, naive-dTD, ds-dTD, iv-dTD;
- **least squares with linear features** (``rl.least_squares.solve``; polynomial features of
  ``rl.expected.polynomial_features``, total degree by dimension as ``studies.dynamics.DynamicsConfig``):
  LSTD (the discrete Bellman equation), PhiBE of first and second order;
- **model-based** (``studies.model_based.model_based_value``): fit μ̂ and D̂ from the increments by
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
by −½Δt(∇μ̄)μ̄ — a property of the simulator, not of the methods; ds-dTD also gets a second, independent successor of every
state (the simulator branches; the first successors are the same). Paths are short (10 steps by
default) so that the states stay close to uniform in the box at every Δt (10 steps cover 1, 0.1 and
0.01 time units at Δt = 0.1, 0.01, 0.001): the Δt sweep then changes the step, not the state
distribution. Identification drops the rows reflected at a wall; the least-squares and network methods keep
them unless ``mask_reflected``.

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
figures and ``summary.md`` (:mod:`studies.sample_efficiency_render`, from these tables alone).
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit import io, problems
from hjb_toolkit.simulate import Transitions, check_dt, make_kernel
from rl import expected as E
from rl import losses as L
from rl.evaluation import SIMULATOR_PROVIDES, Cell, FitConfig, fit_grid
from studies import outdir
from studies.configargs import check_names
from studies.contract import Progress, StudyResult, resolve_progress
from studies.stats import Interval, difference_interval, log_interval, mean_interval
from studies.value_error import COLUMNS, Reference, reference, value_metrics

STUDY = "sample-efficiency"

#: The metric the winners, slopes and trade-off are decided on (every metric is in the tables).
PRIMARY = "relative_grid"


@dataclass(frozen=True)
class Method:
    """One method of the study: ``family`` ("network", "least-squares", "model-based"), ``order`` (its
    discretisation error is O(Δt^order)), ``detail`` (the loss, least-squares method or model class)
    and ``lq_only`` (the linear-Gaussian class: only where the problem is linear-quadratic)."""

    name: str
    family: str
    order: int
    detail: str
    lq_only: bool = False


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("td", "network", 1, "td"),
    Method("naive-dtd", "network", 1, "naive-dtd"),
    Method("ds-dtd", "network", 1, "ds-dtd"),
    Method("iv-dtd", "network", 1, "iv-dtd"),
    Method("lstd", "least-squares", 1, "lstd"),
    Method("phibe1", "least-squares", 1, "phibe1"),
    Method("phibe2", "least-squares", 2, "phibe2"),
    Method("model-poly1", "model-based", 1, "polynomial"),
    Method("model-poly2", "model-based", 2, "polynomial"),
    Method("model-lg1", "model-based", 1, "linear-gaussian", lq_only=True),
    Method("model-lg2", "model-based", 2, "linear-gaussian", lq_only=True),
)}
CLOSED_FORM = tuple(n for n, m in METHODS.items() if m.family != "network")
NETWORKS = tuple(n for n, m in METHODS.items() if m.family == "network")

#: PhiBE's predictions (module docstring): the slope of log error in log N where sampling dominates,
#: and the exponent of Δt in the sample error (error ∝ (NΔt)^{-1/2}).
PREDICTED_N_SLOPE = -0.5
PREDICTED_DT_SAMPLE_SLOPE = -0.5


def method(name: str) -> Method:
    """The study's method ``name``; a registered critic loss not in :data:`METHODS` is a network of order 1."""
    if name in METHODS:
        return METHODS[name]
    L.spec(name)
    return Method(name, "network", 1, name)


def _is_count(v) -> bool:
    """An integer >= 1 (not a bool)."""
    return not isinstance(v, bool) and isinstance(v, (int, np.integer)) and v >= 1


def _is_dt(d) -> bool:
    """A time step :func:`hjb_toolkit.simulate.check_dt` takes (finite, > 0)."""
    try:
        check_dt(d)
    except (TypeError, ValueError):
        return False
    return True


def _check_grid(name: str, values, valid, what: str, *, empty: str | None = None) -> None:
    """Every entry of the grid ``values`` passes ``valid``, else ``ValueError("<name> must hold <what>, got
    <entry>")``; with ``empty``, the grid may not be empty (``"<name> must hold <empty>"``)."""
    if empty is not None and not values:
        raise ValueError(f"{name} must hold {empty}")
    for v in values:
        if not valid(v):
            raise ValueError(f"{name} must hold {what}, got {v!r}")


@dataclass(frozen=True)
class SampleEfficiencyConfig:
    """The sample-efficiency study (field by field).

    The default, sized to about 30 min on 2 quiet cores: the least-squares and model-based methods on the
    whole grid — 5 problems × 3 Δt × 4 N × 5 seeds (300 simulations, 2 700 fits) — and the networks on a
    subset: ou1d at Δt = 0.01, every N, 5 seeds, 2000 Adam updates of batch 512 (at N = 10⁶ a fit sees
    each transition about once). Measured CPU seconds per fit (2 cores, load average 10–14, so CPU
    time rather than wall time): LSTD/PhiBE 0.01–0.3 s in 1-D and 0.05–3 s in 2-D (linear in N);
    model-based 1.0–1.4 s (polynomial) and 0.5–0.7 s (linear-Gaussian) in 1-D, 3.1–4.5 s and
    0.9–2 s in 2-D (most of it compiling the fitted problem's coefficients, twice per fit); networks
    (5 seeds vmapped, per program) 4 s + 9.5 / 8.7 / 16 / 24 s per 1000 updates for TD / naive-dTD /
    iv-dTD / ds-dTD. Sum: ≈ 9 min for the 1-D closed-form cells, ≈ 21 min for the 2-D ones, ≈ 9 min
    for the networks — ≈ 40 min of CPU, ≈ 30 min of wall on 2 quiet cores (JAX and XLA use both).
    The networks on the whole grid too (≈ 3 h more):
    ``hjbtk study sample-efficiency --network-problems ou1d doublewell1d statediff1d lq2d pendulum
    --network-dts 0.1 0.01 0.001 --out OUT2`` (a new folder: a folder holds one grid, studies.outdir).
    """

    problems: tuple[str, ...] = ("ou1d", "doublewell1d", "statediff1d", "lq2d", "pendulum")
    """Registered problems (hjb_toolkit.problems)."""
    methods: tuple[str, ...] = CLOSED_FORM
    """Least-squares and model-based methods, run on the whole grid (model-lg*: LQ problems only)."""
    dts: tuple[float, ...] = (0.1, 0.01, 0.001)
    """The Δt sweep."""
    sizes: tuple[int, ...] = (1_000, 10_000, 100_000, 1_000_000)
    """Numbers of transitions N (each a multiple of steps_per_path)."""
    seeds: int = 5
    """Independent seeds per cell (seed k: the same transitions for every method)."""
    steps_per_path: int = 10
    """Steps per path: N transitions are N/steps_per_path paths started uniformly in the box."""
    substeps: int = 10
    """Euler–Maruyama substeps per recorded step (hjb_toolkit.simulate.make_kernel): the data stand for
    samples of the continuous SDE at spacing Δt. With 1 the data are one Euler step each, on which
    first-order estimators of μ̄ (PhiBE-1, the first-order model) are exact and the second-order ones
    carry an O(Δt) bias −½Δt(∇μ̄)μ̄ — a property of the simulator, not of the methods (module docstring)."""
    network_methods: tuple[str, ...] = NETWORKS
    """Critic losses trained as networks (rl.evaluation.fit_grid) on the network subset."""
    network_problems: tuple[str, ...] = ("ou1d",)
    """Problems of the network subset (empty: no networks)."""
    network_dts: tuple[float, ...] = (0.01,)
    """Δt of the network subset."""
    network_sizes: tuple[int, ...] = (1_000, 10_000, 100_000, 1_000_000)
    """N of the network subset."""
    network_updates: int = 2000
    """Adam updates per network fit."""
    network_batch: int = 512
    """Transitions per minibatch."""
    network_learning_rate: float = 3e-3
    """Adam's initial learning rate (cosine-decayed to 5 %)."""
    network_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the value MLP."""
    feature_degree_1d: int = 6
    """Total degree of the polynomial features of the least-squares methods in 1-D."""
    feature_degree_2d: int = 4
    """... in 2-D."""
    identify_degree: int = 3
    """Degree of the polynomial class of the model-based methods (drift and diffusion)."""
    ridge: float = 0.0
    """Ridge of the least-squares solves (rl.least_squares)."""
    mask_reflected: bool = False
    """Drop the transitions reflected at a wall from PhiBE-1/2 and the dTD losses' increment terms (off by
    default: rl.least_squares measured that masking worsens their fixed points; LSTD's and TD's bootstrap
    are never masked). Identification always drops reflected rows (hjb_toolkit.identify's default)."""
    fem_cells_1d: int = 400
    """P2 FEM cells of the exact value and of the model-based solve in 1-D."""
    fem_cells_2d: int = 48
    """... per axis in 2-D."""
    grid_points_1d: int = 401
    """Evaluation grid points in 1-D."""
    grid_points_2d: int = 81
    """... per axis in 2-D."""
    state_sample: int = 4096
    """Training states kept per fit for the training-weighted errors (as fit_value keeps)."""

    def __post_init__(self):
        check_names("problems", self.problems, problems.names())
        if self.methods:
            check_names("methods", self.methods, CLOSED_FORM)
        if self.network_methods:
            check_names("network_methods", self.network_methods, L.loss_names(needs=SIMULATOR_PROVIDES))
        if self.network_problems:
            check_names("network_problems", self.network_problems, problems.names())
        if not self.methods and not (self.network_methods and self.network_problems):
            raise ValueError("methods and network_methods/network_problems are all empty: nothing to run")
        for p in (*self.problems, *self.network_problems):
            if problems.spec(p).dim > 2:
                raise ValueError(f"problem {p!r} has dimension {problems.spec(p).dim}; this study takes 1-D and 2-D "
                                 f"problems (the model-based FEM solve)")
        _check_grid("dts", self.dts, _is_dt, "finite Δt > 0", empty="at least one Δt > 0")
        _check_grid("network_dts", self.network_dts, _is_dt, "finite Δt > 0")
        for name in ("seeds", "steps_per_path", "substeps", "network_updates", "network_batch", "feature_degree_1d",
                     "feature_degree_2d", "identify_degree", "fem_cells_1d", "fem_cells_2d", "grid_points_1d",
                     "grid_points_2d", "state_sample"):
            v = getattr(self, name)
            if not _is_count(v):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.steps_per_path < 3:
            raise ValueError(f"steps_per_path must be >= 3 (PhiBE-2 and the second-order model need two steps, "
                             f"iv-dTD the previous one), got {self.steps_per_path}")
        multiple = lambda n: _is_count(n) and n % self.steps_per_path == 0  # noqa: E731
        what = f"positive multiples of steps_per_path={self.steps_per_path}"
        _check_grid("sizes", self.sizes, multiple, what, empty="at least one number of transitions")
        _check_grid("network_sizes", self.network_sizes, multiple, what)
        if not (math.isfinite(self.network_learning_rate) and self.network_learning_rate > 0):
            raise ValueError(f"network_learning_rate must be finite and > 0, got {self.network_learning_rate!r}")
        if not (math.isfinite(self.ridge) and self.ridge >= 0):
            raise ValueError(f"ridge must be finite and >= 0, got {self.ridge!r}")
        if not self.network_hidden or not all(_is_count(h) for h in self.network_hidden):
            raise ValueError(f"network_hidden must hold integers >= 1, got {self.network_hidden!r}")

    @classmethod
    def quick(cls, **overrides) -> "SampleEfficiencyConfig":
        """The demo/CI preset (< 1 min on 2 quiet cores): ou1d, Δt ∈ {0.1, 0.01}, N ∈ {10³, 10⁵}, 3 seeds, LSTD,
        PhiBE-1/2 and the first-order model (polynomial and linear-Gaussian), TD and naive-dTD networks
        (short fits) at Δt = 0.01 and N = 10⁵."""
        kw = dict(problems=("ou1d",), methods=("lstd", "phibe1", "phibe2", "model-poly1", "model-lg1"), dts=(0.1, 0.01),
                  sizes=(1_000, 100_000), seeds=3, network_methods=("td", "naive-dtd"), network_problems=("ou1d",),
                  network_dts=(0.01,), network_sizes=(100_000,), network_updates=400, network_batch=256,
                  network_learning_rate=1e-2, network_hidden=(32, 32), fem_cells_1d=200, grid_points_1d=201,
                  state_sample=1024)
        kw.update(overrides)
        return cls(**kw)

    def shared(self) -> dict:
        """The settings every cell of an output folder shares (a rerun into it must match them)."""
        grid = {"problems", "methods", "dts", "sizes", "network_methods", "network_problems", "network_dts",
                "network_sizes"}
        return {k: v for k, v in asdict(self).items() if k not in grid}

    def degree_for(self, dim: int) -> int:
        return {1: self.feature_degree_1d, 2: self.feature_degree_2d}[dim]

    def cells_for(self, dim: int) -> int:
        return {1: self.fem_cells_1d, 2: self.fem_cells_2d}[dim]

    def grid_points_for(self, dim: int) -> int:
        return {1: self.grid_points_1d, 2: self.grid_points_2d}[dim]

    def fit_config(self, n_transitions: int) -> FitConfig:
        """The network fit of a cell with ``n_transitions`` transitions."""
        return FitConfig(n_paths=n_transitions // self.steps_per_path, n_steps=self.steps_per_path,
                         n_updates=self.network_updates, batch_size=self.network_batch,
                         learning_rate=self.network_learning_rate, hidden=tuple(self.network_hidden),
                         log_every=min(200, self.network_updates), mask_reflected=self.mask_reflected,
                         substeps=self.substeps)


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


def _state_sample(tr: Transitions, count: int) -> np.ndarray:
    obs = np.asarray(tr.obs, np.float64).reshape(-1, tr.obs.shape[-1])
    return obs[:: max(1, -(-obs.shape[0] // count))]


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
    """``studies.model_based.model_based_value``: fit the model, solve its HJB by P2 FEM on the reference's
    mesh (gradient by central differences inside each element, ``fit_like``), with the fitted
    coefficients' relative L² errors on the box and the clipping of D̂."""
    from hjb_toolkit.identify import coefficient_errors  # branch `identify`
    from studies.model_based import fit_like, model_based_value

    m = METHODS[name]
    sol, model = model_based_value(problem, tr, model_class=m.detail, degree=config.identify_degree, order=m.order,
                                   cells=config.cells_for(problem.dim))
    box = problem.domain
    coeffs = coefficient_errors(model, problem.drift, problem.diffusion, box.grid(64 if problem.dim == 1 else 16))
    notes = dict(rows_used=int(model.n_rows_used), rows_masked=int(model.n_dropped),
                 drift_error=float(coeffs["drift"]), diffusion_error=float(coeffs["diffusion"]),
                 clipped_fraction=float(model.clipping.fraction))
    return fit_like(sol, states), notes


def applies(name: str, problem_name: str) -> bool:
    """Whether method ``name`` runs on the problem (the linear-Gaussian class: LQ problems only)."""
    return not method(name).lq_only or problems.spec(problem_name).lq is not None


# ----------------------------------------------------------------------------- cells on disk

def cell_path(out: Path, problem: str, name: str, dt: float, n: int) -> Path:
    return Path(out) / "cells" / problem / name / f"dt{dt:g}_n{n}.json"


def _done(out: Path, problem: str, name: str, dt: float, n: int, seeds: int) -> bool:
    path = cell_path(out, problem, name, dt, n)
    if not path.is_file():
        return False
    try:
        return sorted(r["seed"] for r in io.read_json(path)["rows"]) == list(range(seeds))
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _write_cell(out: Path, rows: list[dict]) -> None:
    r = rows[0]
    io.write_json(cell_path(out, r["problem"], r["method"], r["dt"], r["n_transitions"]),
                  {"problem": r["problem"], "method": r["method"], "dt": r["dt"], "n_transitions": r["n_transitions"],
                   "rows": rows})


def collect(out: str | Path) -> list[dict]:
    """Every row of every finished cell under ``out/cells`` (this run's and earlier grids'), sorted."""
    rows = []
    for path in sorted((Path(out) / "cells").glob("*/*/*.json")):
        rows += io.read_json(path)["rows"]
    order = {n: i for i, n in enumerate(METHODS)}
    return sorted(rows, key=lambda r: (r["problem"], order.get(r["method"], len(order)), r["method"], r["dt"],
                                       r["n_transitions"], r["seed"]))


def _row(problem: str, name: str, dt: float, n: int, seed: int, config: SampleEfficiencyConfig, metrics: dict,
         seconds: float, **extra) -> dict:
    m = method(name)
    return dict(problem=problem, method=name, family=m.family, order=m.order, dt=float(dt), n_transitions=int(n),
                n_paths=n // config.steps_per_path, steps_per_path=config.steps_per_path, seed=int(seed), **metrics,
                seconds=float(seconds), **extra)


# ----------------------------------------------------------------------------- the study

def run(config: SampleEfficiencyConfig, out: str | Path, *, progress: Progress | bool | None = None,
        executor=None) -> StudyResult:
    """Run the study into ``out`` (resuming per cell) and render it; returns the tables and headline.

    ``executor`` is accepted for the study contract; the cells run here one after another (JAX uses
    every core, and each network cell already vmaps its seeds)."""
    from studies import sample_efficiency_render as render

    log = resolve_progress(progress)
    # One grid per folder (studies.outdir): a rerun with the same config resumes, another grid is refused.
    with outdir.claim(out, STUDY, asdict(config)) as out:
        return _run(config, out, log, render)


def _run(config: SampleEfficiencyConfig, out: Path, log: Progress, render) -> StudyResult:
    t_start = time.perf_counter()
    refs: dict[str, Reference] = {}

    def ref_of(name: str) -> Reference:
        if name not in refs:
            spec = problems.spec(name)
            refs[name] = reference(spec, 1.0, config.cells_for(spec.dim), config.grid_points_for(spec.dim))
        return refs[name]

    computed, skipped = _closed_form_cells(config, out, log, ref_of)
    net_computed, net_skipped = _network_cells(config, out, log, ref_of)
    computed, skipped = computed + net_computed, skipped + net_skipped
    tables = make_tables(collect(out))
    for name, rows in tables.items():
        io.write_csv(out / f"{name}.csv", rows)
    seconds = time.perf_counter() - t_start
    figures = render.render(tables, out, settings=dict(asdict(config), seconds=seconds, computed=computed,
                                                         skipped=skipped))
    log(f"{computed} cells computed, {skipped} finished earlier; {time.perf_counter() - t_start:.0f} s; wrote {out}")
    return StudyResult(study=STUDY, out=out, tables=tables, figures=figures, headline=headline(tables),
                       summary=out / "summary.md")


def _closed_form_cells(config: SampleEfficiencyConfig, out: Path, log: Progress, ref_of) -> tuple[int, int]:
    """Closed-form methods: one simulation per (problem, Δt, N, seed), shared by every method.
    Returns (cells computed, cells finished earlier)."""
    computed = skipped = 0
    units = [(p, d, n) for p in config.problems for d in config.dts for n in config.sizes]
    for k, (pname, dt, n) in enumerate(units, 1):
        todo = [m for m in config.methods if applies(m, pname) and not _done(out, pname, m, dt, n, config.seeds)]
        if not todo:
            skipped += sum(applies(m, pname) for m in config.methods)
            log(f"[{k}/{len(units)}] {pname} Δt={dt:g} N={n}: finished earlier, skipped")
            continue
        ref = ref_of(pname)
        t0 = time.perf_counter()
        rows = _closed_form_unit(config, ref, pname, dt, n, todo)
        for name in todo:
            _write_cell(out, rows[name])
        computed += len(todo)
        log(f"[{k}/{len(units)}] {pname} Δt={dt:g} N={n}: {len(todo)} methods × {config.seeds} seeds in "
            f"{time.perf_counter() - t0:.1f} s")
    return computed, skipped


def _closed_form_unit(config: SampleEfficiencyConfig, ref: Reference, pname: str, dt: float, n: int,
                      todo: list[str]) -> dict[str, list[dict]]:
    """Rows of the methods ``todo`` at one (problem, Δt, N), every seed: method → rows."""
    problem = ref.problem
    features = E.polynomial_features(problem.domain, config.degree_for(problem.dim))
    rows: dict[str, list[dict]] = {m: [] for m in todo}
    for seed in range(config.seeds):
        tr = simulate_cell(problem, dt, n, config.steps_per_path, seed, config.substeps)
        states = _state_sample(tr, config.state_sample)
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
        metrics = value_metrics(fit, ref)
        notes["failure"] = ""
    except (ValueError, np.linalg.LinAlgError) as e:
        metrics = {c: math.nan for c in COLUMNS}
        notes = dict(failure=f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}")
    return metrics, notes


def _network_cells(config: SampleEfficiencyConfig, out: Path, log: Progress, ref_of) -> tuple[int, int]:
    """Networks: one vmapped program per (problem, loss, N) over the pending Δt × seeds.
    Returns (cells computed, cells finished earlier)."""
    computed = skipped = 0
    net_units = [(p, m, n) for p in config.network_problems for m in config.network_methods
                 for n in config.network_sizes] if config.network_dts else []
    for k, (pname, name, n) in enumerate(net_units, 1):
        dts = [d for d in config.network_dts if not _done(out, pname, name, d, n, config.seeds)]
        if not dts:
            skipped += len(config.network_dts)
            log(f"[net {k}/{len(net_units)}] {pname} {name} N={n}: finished earlier, skipped")
            continue
        ref = ref_of(pname)
        t0 = time.perf_counter()
        seeds = list(range(config.seeds))
        results = fit_grid(ref.problem, method(name).detail, [Cell(dt=d) for d in dts], seeds=seeds,
                           config=config.fit_config(n))
        seconds = time.perf_counter() - t0
        for dt, res in zip(dts, results):
            rows = [_row(pname, name, dt, n, r.seed, config, value_metrics(r, ref), seconds / (len(dts) * len(seeds)),
                         final_loss=float(r.history["loss"][-1]), diverged=bool(r.diverged)) for r in res]
            _write_cell(out, rows)
        computed += len(dts)
        log(f"[net {k}/{len(net_units)}] {pname} {name} N={n}: Δt {', '.join(f'{d:g}' for d in dts)} × "
            f"{len(seeds)} seeds in {seconds:.1f} s")
    return computed, skipped


# ----------------------------------------------------------------------------- tables (pure functions of rows)

def _group(rows, keys) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = {}
    for r in rows:
        out.setdefault(tuple(r[k] for k in keys), []).append(r)
    return out


def summarise(rows: list[dict]) -> list[dict]:
    """One row per problem × method × Δt × N: geometric means of every metric over the seeds with 95 %
    t-intervals computed on the log scale, and the mean seconds per fit."""
    out = []
    for (prob, name, dt, n), rs in _group(rows, ("problem", "method", "dt", "n_transitions")).items():
        row = dict(problem=prob, method=name, family=rs[0]["family"], order=rs[0]["order"], dt=dt, n_transitions=n,
                   n_seeds=len(rs))
        for col in COLUMNS:
            i = log_interval([r[col] for r in rs])
            row.update({f"{col}_gmean": i.mean, f"{col}_low": i.low, f"{col}_high": i.high})
        row["seconds_per_fit"] = float(np.mean([r["seconds"] for r in rs]))
        row["n_failed"] = sum(bool(r.get("failure")) for r in rs)
        row["failure"] = next((r["failure"] for r in rs if r.get("failure")), "")
        out.append(row)
    return out


def loglog_slope(x, y, groups) -> Interval:
    """The slope of log y against log x: an ordinary least-squares slope per group (a seed), then the
    t-interval of their mean over the groups (independent seeds; points of one seed may be correlated).

    Groups with fewer than two distinct x among finite, positive y are left out."""
    x, y, groups = np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(groups)
    slopes = []
    for g in dict.fromkeys(groups.tolist()):
        sel = (groups == g) & np.isfinite(y) & (y > 0) & np.isfinite(x) & (x > 0)
        lx, ly = np.log(x[sel]), np.log(y[sel])
        if np.unique(lx).size >= 2:
            slopes.append(float(np.polyfit(lx, ly, 1)[0]))
    return mean_interval(slopes)


def _n_verdict(i: Interval) -> str:
    if i.n < 2:
        return "not resolved (fewer than 2 seeds)"
    if i.low > 0:
        return "error grows with N"
    if i.high >= 0:
        return "no decrease resolved"
    if i.low <= PREDICTED_N_SLOPE <= i.high:
        return "agrees with −½"
    return "steeper than −½" if i.high < PREDICTED_N_SLOPE else "flatter than −½ (a floor)"


def n_slopes(rows: list[dict], metric: str = PRIMARY) -> list[dict]:
    """Per problem × method × Δt: the fitted slope of log error against log N (:func:`loglog_slope`, per
    seed) next to PhiBE's −½, with a verdict, and the errors at the smallest and largest N."""
    out = []
    for (prob, name, dt), rs in _group(rows, ("problem", "method", "dt")).items():
        sizes = sorted({r["n_transitions"] for r in rs})
        i = loglog_slope([r["n_transitions"] for r in rs], [r[metric] for r in rs], [r["seed"] for r in rs])
        first = log_interval([r[metric] for r in rs if r["n_transitions"] == sizes[0]]).mean
        last = log_interval([r[metric] for r in rs if r["n_transitions"] == sizes[-1]]).mean
        out.append(dict(problem=prob, method=name, family=rs[0]["family"], order=rs[0]["order"], dt=dt, metric=metric,
                        n_min=sizes[0], n_max=sizes[-1], n_points=len(sizes), slope=i.mean, slope_low=i.low,
                        slope_high=i.high, n_seeds=i.n, predicted=PREDICTED_N_SLOPE, verdict=_n_verdict(i),
                        error_at_n_min=first, error_at_n_max=last))
    return out


def _dt_verdict(i: Interval, order: int) -> str:
    if i.n < 2:
        return "not resolved (fewer than 2 seeds)"
    if i.high < 0:
        if i.low <= PREDICTED_DT_SAMPLE_SLOPE <= i.high:
            return "sample-dominated (−½)"
        return "grows as Δt falls, " + ("faster than" if i.high < PREDICTED_DT_SAMPLE_SLOPE else "slower than") + " Δt^(−½)"
    if i.low > 0:
        if i.low <= order <= i.high:
            return f"discretisation-dominated (+{order})"
        return "falls with Δt, " + ("faster" if i.low > order else "slower") + f" than Δt^{order}"
    return "no Δt dependence resolved"


def dt_slopes(rows: list[dict], metric: str = PRIMARY) -> list[dict]:
    """Per problem × method × N: the fitted slope of log error against log Δt (per seed, t-interval over
    seeds), next to −½ (sample error ∝ (NΔt)^{−1/2}) and +order (the discretisation floor)."""
    out = []
    for (prob, name, n), rs in _group(rows, ("problem", "method", "n_transitions")).items():
        if len({r["dt"] for r in rs}) < 2:
            continue
        i = loglog_slope([r["dt"] for r in rs], [r[metric] for r in rs], [r["seed"] for r in rs])
        order = rs[0]["order"]
        out.append(dict(problem=prob, method=name, family=rs[0]["family"], order=order, n_transitions=n, metric=metric,
                        slope=i.mean, slope_low=i.low, slope_high=i.high, n_seeds=i.n,
                        predicted_sample=PREDICTED_DT_SAMPLE_SLOPE, predicted_floor=float(order),
                        verdict=_dt_verdict(i, order)))
    return out


def best_dt(summary: list[dict], metric: str = PRIMARY) -> list[dict]:
    """Per problem × method × N (with at least two Δt): the Δt of the smallest geometric-mean error (PhiBE's
    trade-off), its error and interval, the runner-up Δt, and ``resolved`` (the best's upper bound lies
    below every other Δt's lower bound). ``predicted_exponent`` = −1/(2·order+1): Δt* ∝ N^{that}."""
    out = []
    for (prob, name, n), rs in _group(summary, ("problem", "method", "n_transitions")).items():
        rs = [r for r in rs if math.isfinite(r[f"{metric}_gmean"])]
        if len(rs) < 2:
            continue
        rs = sorted(rs, key=lambda r: r[f"{metric}_gmean"])
        best, second = rs[0], rs[1]
        resolved = all(best[f"{metric}_high"] < r[f"{metric}_low"] for r in rs[1:])
        out.append(dict(problem=prob, method=name, family=best["family"], order=best["order"], n_transitions=n,
                        metric=metric, best_dt=best["dt"], error=best[f"{metric}_gmean"], low=best[f"{metric}_low"],
                        high=best[f"{metric}_high"], runner_up_dt=second["dt"],
                        runner_up_error=second[f"{metric}_gmean"], resolved=resolved,
                        dts=" ".join(f"{r['dt']:g}" for r in sorted(rs, key=lambda r: -r["dt"])),
                        predicted_exponent=-1.0 / (2 * best["order"] + 1)))
    return out


def winners(rows: list[dict], metric: str = PRIMARY) -> list[dict]:
    """Per problem × Δt × N: the method with the smallest geometric-mean error, the runner-up, the ratio
    of their geometric means (runner-up/winner) with its 95 % interval (t-interval of the per-seed log
    ratios: seed k is the same transitions for both), and ``resolved`` when that interval excludes 1."""
    out = []
    for (prob, dt, n), rs in _group(rows, ("problem", "dt", "n_transitions")).items():
        by = _group(rs, ("method",))
        # A method competes only where every seed produced an error (a failed seed, e.g. identification
        # with no row left away from the walls, rules the method out of that cell: listed in ``failed``).
        failed = sorted(m for (m,), v in by.items() if any(not (np.isfinite(r[metric]) and r[metric] > 0) for r in v))
        logs = {m: np.log([r[metric] for r in v]) for (m,), v in by.items() if m not in failed}
        if not logs:
            continue
        ranked = sorted(logs, key=lambda m: float(np.mean(logs[m])))
        w = ranked[0]
        row = dict(problem=prob, dt=dt, n_transitions=n, metric=metric, methods=len(ranked), winner=w,
                   winner_family=method(w).family, error=float(np.exp(np.mean(logs[w]))), failed="; ".join(failed))
        if len(ranked) > 1:
            r2 = ranked[1]
            d = _log_ratio(by[(r2,)], by[(w,)], metric)
            row.update(runner_up=r2, runner_up_family=method(r2).family,
                       runner_up_error=float(np.exp(np.mean(logs[r2]))), ratio=math.exp(d.mean),
                       ratio_low=math.exp(d.low), ratio_high=math.exp(d.high), resolved=bool(d.low > 0))
        else:
            row.update(runner_up="", runner_up_family="", runner_up_error=math.nan, ratio=math.nan,
                       ratio_low=math.nan, ratio_high=math.nan, resolved=False)
        best_by_family = {}
        for m in ranked:
            best_by_family.setdefault(method(m).family, m)
        row["best_per_family"] = "; ".join(f"{f}: {m} {math.exp(np.mean(logs[m])):.3g}" for f, m in best_by_family.items())
        out.append(row)
    return out


def _log_ratio(rows_a: list[dict], rows_b: list[dict], metric: str) -> Interval:
    """Interval of mean log(error_a/error_b): paired by seed where both have the same seeds (the same
    transitions, so the pairing removes the data's share of the spread), else Welch on the log errors."""
    a = {r["seed"]: r[metric] for r in rows_a if np.isfinite(r[metric]) and r[metric] > 0}
    b = {r["seed"]: r[metric] for r in rows_b if np.isfinite(r[metric]) and r[metric] > 0}
    if set(a) == set(b) and len(a) >= 2:
        return mean_interval([math.log(a[k] / b[k]) for k in sorted(a)])
    return difference_interval(np.log(list(a.values())), np.log(list(b.values())))


def make_tables(rows: list[dict]) -> dict[str, list[dict]]:
    """Every table of the study from the per-seed rows."""
    summary = summarise(rows)
    return {"results": rows, "summary": summary, "n_slopes": n_slopes(rows), "dt_slopes": dt_slopes(rows),
            "tradeoff": best_dt(summary), "winners": winners(rows)}


def headline(tables) -> dict[str, str]:
    """Winner per problem and Δt at the largest N of that problem and Δt, and by how much (ratio of the
    runner-up's geometric-mean relative error to the winner's, 95 % interval)."""
    out = {}
    win = list(tables.get("winners", ()))
    for (prob, dt), rs in _group(win, ("problem", "dt")).items():
        r = max(rs, key=lambda r: r["n_transitions"])
        text = f"{r['winner']} {r['error']:.3g} at N={r['n_transitions']:.0e}".replace("e+0", "e")
        if r["runner_up"]:
            text += (f", {r['ratio']:.3g}× [{r['ratio_low']:.3g}, {r['ratio_high']:.3g}] below {r['runner_up']} "
                     f"({r['runner_up_error']:.3g})" + ("" if r["resolved"] else ", not resolved"))
        out[f"{prob} Δt={float(dt):g}"] = text
    return out


__all__ = ["CLOSED_FORM", "METHODS", "Method", "NETWORKS", "PRIMARY", "SampleEfficiencyConfig", "STUDY", "applies",
           "best_dt", "cell_path", "collect", "dt_slopes", "headline", "loglog_slope", "make_tables", "method",
           "n_slopes", "run", "simulate_cell", "summarise", "winners"]
