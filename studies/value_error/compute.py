"""Study: how close do model-free critics get to the exact V^π, and which of them are unbiased?

Every registered critic loss can be swept (rl.losses.LOSSES; the default: TD, naive-dTD, dTD,
β-dTD, the unbiased iv-dTD and ds-dTD, the oracle-dTD diagnostic and β-iv-dTD). For each problem
the learned value (rl.evaluation.fit_grid, Algorithm 1) is compared with the exact value by
hjb_toolkit.errors (the one error module):

- ``relative``: ‖V_θ − V^π‖/‖V^π‖;
- ``centred``: the error of the shape, each function's own mean removed, over the centred norm
  ‖V^π − mean V^π‖ under the same weights (a flat V_θ scores 1; dTD cannot learn the level);
- ``h1``: ‖∇V_θ − ∇V^π‖/‖∇V^π‖ (dTD claims to learn ∇V);

each on the uniform evaluation grid (suffix ``_grid``) and weighted by the training-state
distribution (``_train``: a sample of the states the fit was trained on, restricted to where the
exact value is valid). Exact values:

- linear-quadratic problems (``spec.lq`` present): the whole-space closed form sᵀPs + c (∇ = 2Ps),
  compared on the INNER HALF of the box, where the reflecting walls do not matter (DESIGN.md §3);
- other problems: the P2 FEM solution on the box (pde_solvers.solve_fem), its gradient by central
  differences well inside each element.

Both come from :func:`pde_solvers.reference.exact_reference` (an
:class:`~pde_solvers.reference.ExactReference`; :data:`Reference` here is that class).

Sweeps (each at the reference values of the others): Δt (10⁻¹ … 10⁻³), noise level c (D → c²D),
β of β-dTD, and the number of transitions (paths). Every row reports its number of transitions:
the dTD family's gradient signal-to-noise ratio per sample falls like Δt (against √Δt for TD),
so compare losses at equal counts. Every cell is ``seeds`` independent seeds, vmapped in one
jitted program; errors are summarised by their geometric mean with a 95 % t-interval computed on
the log scale (so it stays positive), dTD-vs-TD differences by Welch intervals (studies.stats).

Measured against predicted (issue 11, item 4): every cell is also PREDICTED by the exact
expected-dynamics analyser (:func:`rl.expected.analyse`): the fixed point of the same loss's
expected semi-gradient (same β, Δt and noise level, the options fit_value passes it) with
polynomial features, ν = the states fit_value trains on (seed 0, thinned), and infinite samples.
Its fixed point V_θ* is measured exactly as a fit is (:func:`value_metrics`, the same exact value,
grid and training weighting), so predicted and measured numbers differ only by what differs
between the two learners: a network instead of a linear class, finite samples and a finite
optimisation. :func:`disagreement` says by how much (measured/predicted, and whether the
prediction lies inside the measured 95 % interval). The comparison is a step of this study, not a
separate one reading two CSVs, because only here are the cell's exact value, metric and ν at hand:
a comparison rebuilt from files could silently compare different references. The analyser is
cheap next to the fits (one compilation per loss).

Computation is here; figures and summary.md are drawn from the tables alone by
:mod:`studies.value_error_render`. Measured numbers are in docs/results/value-error/ and the README.

Outputs in ``out``: config.json, results.csv (one row per seed), summary.csv (one row per cell),
values.csv (the value figure's curves: the exact V and each loss's seed-0 fit at the reference cell),
figures (PNG + PDF) error_vs_dt_<problem> (relative and H¹ side by side, log-log),
error_vs_noise_<problem>, error_vs_beta_<problem>, error_vs_samples_<problem>, value_<problem>, and
summary.md (tables and the findings); with ``predict``: predicted.csv (one row per distinct
problem × loss × β × Δt × noise: the analyser's rate, largest stable step, null space and the
errors of its fixed point), comparison.csv (one row per cell and metric: predicted, measured with
its interval, ratio, verdict), predicted_vs_dt_<problem> (measured points with intervals over the
predicted lines) and a "Measured against predicted" section of summary.md.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from hjb_toolkit import LinearQuadraticProblem, io, problems
from hjb_toolkit.errors import METRICS, errors_on
from hjb_toolkit.simulate import check_dt
from pde_solvers.reference import ExactReference, exact_reference
from rl import expected as E
from rl import losses as L
from rl.evaluation import Cell, FitConfig, fit_grid, loss_options
from studies import outdir
from studies.contract import Progress, StudyResult, resolve_progress
from studies.dynamics import DynamicsConfig
from studies.figures import value_points
from studies.stats import log_interval

STUDY = "value-error"
#: Metric columns of every row: each error of hjb_toolkit.errors, on the grid and training-weighted.
WEIGHTINGS = ("grid", "train")
COLUMNS = tuple(f"{m}_{w}" for w in WEIGHTINGS for m in METRICS)
#: The sweeps a study can run (``ValueErrorConfig.sweeps``).
SWEEPS = ("dt", "noise", "beta", "samples")
#: The study's tables (a CSV each; predicted and comparison only with ``predict``).
TABLES = ("results", "summary", "values", "predicted", "comparison")
#: How a measured error stands against its prediction (:func:`disagreement`). Not
#: pde_solvers.rates.VERDICTS, which says whether the paper's rate bound holds.
AGREEMENT_VERDICTS = ("agrees", "measured above", "measured below", "not compared")
#: Timing columns (differ from run to run; everything else is reproducible).
TIMING_COLUMNS = ("seconds_per_fit", "seconds")
_FIT_FIELDS = tuple(f.name for f in fields(FitConfig))
#: The exact value, its gradient and where they are valid (pde_solvers.reference); the name is
#: kept for the studies that import it from here.
Reference = ExactReference


@dataclass(frozen=True)
class ValueErrorConfig:
    """Configuration of the value-error study (field by field)."""

    problems: tuple[str, ...] = ("ou1d", "doublewell1d")
    """Registered problem names (hjb_toolkit.problems) or module:function / file.py:function references to your
    own factories."""
    losses: tuple[str, ...] = ("td", "naive-dtd", "dtd", "beta-dtd", "iv-dtd", "ds-dtd", "oracle-dtd", "beta-iv-dtd")
    """Critic losses (rl.losses.LOSSES) compared in every sweep but the β sweep."""
    beta: float = 0.5
    """β of the β-losses outside the β sweep."""
    dts: tuple[float, ...] = (0.1, 0.03, 0.01, 0.003, 0.001)
    """The Δt sweep."""
    dt: float = 0.01
    """Reference Δt of the noise, β and transitions sweeps."""
    noise_levels: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0)
    """Noise sweep: D → c²D on the same box (c = 1 is the registered problem)."""
    betas: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    """The β sweep (β-dTD)."""
    n_paths_sweep: tuple[int, ...] = (100, 300, 1000, 3000)
    """Transitions sweep: number of paths (× fit.n_steps transitions each)."""
    seeds: int = 5
    """Independent seeds per cell (≥ 2 for an interval; ≥ 5 for the full study)."""
    fit: FitConfig = field(default_factory=FitConfig)
    """The fit of every cell (rl.evaluation.FitConfig): ``fit.n_paths`` paths is the reference;
    the transitions sweep simulates max(n_paths_sweep) and uses the first n of them."""
    grid_points: int = 401
    """Evaluation points per axis (tensor grid)."""
    fem_cells: int = 400
    """FEM cells per axis for the exact value (P2)."""
    sweeps: tuple[str, ...] = SWEEPS
    """Which sweeps to run (dt, noise, beta, samples)."""
    predict: bool = True
    """Also predict every cell with rl.expected (linear features, infinite samples) and compare the
    prediction with the measured errors (module docstring: measured against predicted)."""
    predicted_degree: int | None = None
    """Total degree of the analyser's polynomial features; None: studies.dynamics.DynamicsConfig's
    degree for the problem's dimension."""
    predicted_points: int = 100_000
    """States of the analyser's ν: fit_value's training states for seed 0, a uniform random subset of
    this many when there are more (default: all of the default 1000 × 100). Fewer leave sampling noise
    in the prediction: doublewell1d naive-dTD at Δt = 0.1 gave relative errors 0.14–1.55 over three
    seeds at 1000 states, 0.18–0.50 at 4000, 0.26 on all 100 000 (25 s on 2 cores)."""

    def __post_init__(self):
        for p in self.problems:
            problems.spec(p)  # a registered name or a module:function reference, else the valid names
        for name in self.losses:
            L.spec(name)  # "unknown loss ...; valid names: ..."
        for d in (*self.dts, self.dt):
            check_dt(d)
        for b in (*self.betas, self.beta):
            if not (math.isfinite(b) and 0.0 <= b <= 1.0):
                raise ValueError(f"beta must be in [0, 1], got {b!r}")
        for c in self.noise_levels:
            if not (math.isfinite(c) and c > 0):
                raise ValueError(f"noise levels must be finite and > 0, got {c!r}")
        for name in ("seeds", "grid_points", "fem_cells", "predicted_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        d = self.predicted_degree
        if d is not None and (isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 1):
            raise ValueError(f"predicted_degree must be None or an integer >= 1, got {d!r}")
        if not isinstance(self.fit, FitConfig):
            raise TypeError(f"fit must be a rl.evaluation.FitConfig, got {type(self.fit).__name__}")
        if any((not isinstance(n, (int, np.integer))) or n < 1 for n in self.n_paths_sweep):
            raise ValueError(f"n_paths_sweep must hold integers >= 1 (number of paths), got {self.n_paths_sweep}")
        bad = set(self.sweeps) - set(SWEEPS)
        if bad:
            raise ValueError(f"unknown sweep(s) {sorted(bad)}; valid: {', '.join(SWEEPS)}")

    @classmethod
    def create(cls, **overrides) -> "ValueErrorConfig":
        """Like the constructor, with FitConfig's fields (n_updates, n_paths, ...) accepted as
        overrides of ``fit`` as well (``fit=`` itself also works)."""
        fit_kw = {k: overrides.pop(k) for k in list(overrides) if k in _FIT_FIELDS}
        base = overrides.pop("fit", FitConfig())
        return cls(fit=replace(base, **fit_kw), **overrides)

    @classmethod
    def quick(cls, **overrides) -> "ValueErrorConfig":
        """The CI preset (runs inside ``hjbtk demo``): ou1d, TD, dTD, β-dTD and iv-dTD at two Δt,
        three seeds, short fits, each cell predicted on 400 states. FitConfig fields are accepted
        as overrides."""
        kw = dict(problems=("ou1d",), losses=("td", "dtd", "beta-dtd", "iv-dtd"), dts=(0.1, 0.01), dt=0.01,
                  noise_levels=(0.5, 1.0), betas=(0.0, 1.0), n_paths_sweep=(100, 400), seeds=3,
                  fit=FitConfig(n_paths=400, n_steps=50, n_updates=600, batch_size=256, learning_rate=1e-2,
                                hidden=(32, 32)),
                  grid_points=201, fem_cells=200, sweeps=("dt", "samples"), predicted_points=400)
        kw.update(overrides)
        return cls.create(**kw)


# ----------------------------------------------------------------------------- exact values

def with_noise(problem, noise: float):
    """The problem with D → c²D (what the simulator's noise level c does to the dynamics); c = 1
    returns the problem itself."""
    if noise == 1.0:
        return problem
    d0 = problem.diffusion
    return problem.replace(diffusion=lambda s: noise**2 * d0(s), name=f"{problem.name}@noise{noise:g}")


def reference(spec, noise: float, cells: int, grid_points: int) -> ExactReference:
    """The registered problem (``problem`` of the record: training uses it with the simulator's
    noise multiplier c) and the exact value of its dynamics with D → c²D: the LQ closed form on the
    inner half of the box when ``spec.lq`` is present, else the P2 FEM solution on the box."""
    base = spec.make()
    if spec.lq is not None:
        lq = spec.lq
        lq_c = LinearQuadraticProblem(lq.A, lq.B, lq.K, noise * lq.sigma, lq.action_cov, lq.Q, lq.R, lq.discount_rate)
        return exact_reference(base, grid_points=grid_points, lq=lq_c)
    return exact_reference(base, cells, grid_points, solve_problem=with_noise(base, noise))


def value_metrics(result, ref: ExactReference) -> dict[str, float]:
    """Every error of hjb_toolkit.errors for one fit (rl.evaluation.FitResult, or anything with its
    ``value``, ``gradient`` and ``states``): on the uniform grid (``<metric>_grid``) and weighted
    by ``ref.weights`` over the training states (``_train``: equally inside ``ref.region``)."""
    out = {}
    grid = errors_on(result.value, ref.exact, ref.points, value_grad=result.gradient, exact_grad=ref.exact_grad)
    inside = ref.weights(result.states)
    if inside.sum() > 0:
        train = errors_on(result.value, ref.exact, result.states, inside, value_grad=result.gradient,
                          exact_grad=ref.exact_grad)
    else:  # no training state where the exact value is valid
        train = {m: math.nan for m in METRICS}
    for m in METRICS:
        out[f"{m}_grid"] = float(grid[m])
        out[f"{m}_train"] = float(train[m])
    return out


# ----------------------------------------------------------------------------- the cells

def _beta_of(config: ValueErrorConfig, loss: str):
    return config.beta if L.spec(loss).takes_beta else None


def _cells(config: ValueErrorConfig) -> list[dict]:
    """Every (problem, sweep, loss, β, Δt, noise, n_paths) cell, in sweep order (a setting shared by
    two sweeps is a cell of each)."""
    cells = []
    for prob in config.problems:
        base = dict(problem=prob, dt=config.dt, noise=1.0, n_paths=config.fit.n_paths)
        if "dt" in config.sweeps:
            cells += [dict(base, sweep="dt", loss=l, beta=_beta_of(config, l), dt=d)
                      for d in config.dts for l in config.losses]
        if "noise" in config.sweeps:
            cells += [dict(base, sweep="noise", loss=l, beta=_beta_of(config, l), noise=c)
                      for c in config.noise_levels for l in config.losses]
        if "beta" in config.sweeps:
            cells += [dict(base, sweep="beta", loss="beta-dtd", beta=b) for b in config.betas]
        if "samples" in config.sweeps:
            cells += [dict(base, sweep="samples", loss=l, beta=_beta_of(config, l), n_paths=n)
                      for n in config.n_paths_sweep for l in config.losses]
    return cells


def _key(cell: dict) -> tuple:
    return (cell["problem"], cell["loss"], cell["beta"], cell["dt"], cell["noise"], cell["n_paths"])


def _groups(cells: list[dict]) -> dict[tuple, list[tuple]]:
    """(problem, loss, β) → its distinct settings: one compiled, vmapped program each."""
    groups: dict[tuple, list[tuple]] = {}
    for key in dict.fromkeys(_key(c) for c in cells):
        groups.setdefault(key[:3], []).append(key)
    return groups


def _references(config: ValueErrorConfig, cells: list[dict]) -> dict[tuple, ExactReference]:
    """(problem, noise) → its exact reference, for every problem and noise level of ``cells``."""
    pairs = dict.fromkeys((c["problem"], c["noise"]) for c in cells)
    return {(p, c): reference(problems.spec(p), c, config.fem_cells, config.grid_points) for p, c in pairs}


# ----------------------------------------------------------------------------- the study

def run(config: ValueErrorConfig, out: str | Path, *, progress: Progress | bool | None = None,
        executor=None) -> StudyResult:
    """Run the study into ``out`` and render it; returns the tables, figures and headline.

    The unit of work is a (problem, loss, β) group of cells, fitted in one vmapped program; each
    group's rows (and the seed-0 learned value that the value figure draws, tabulated on the
    figure's points) are recorded in ``out/cells`` as it finishes (:class:`studies.outdir.Cells`).
    A rerun with the same settings skips finished groups and writes the same tables; a folder of
    another grid is refused (studies.outdir). ``executor`` is accepted for the study contract: the
    groups run here one after another (each already vmaps its seeds and JAX uses every core).
    """
    log = resolve_progress(progress)
    with outdir.claim(out, STUDY, asdict(config)) as folder:
        return _run(config, folder, log)


def _run(config: ValueErrorConfig, out: Path, log: Progress) -> StudyResult:
    from studies import value_error_render as render

    t_start = time.perf_counter()
    cells = _cells(config)
    refs = _references(config, cells)
    rows, curves = _fit_all(config, out, cells, refs, log)
    tables = {"results": rows, "summary": summarise(cells, rows), "values": value_table(config, refs, curves)}
    if config.predict:
        tables["predicted"] = predict_cells(config, cells, refs, log)
        tables["comparison"] = compare(tables["summary"], tables["predicted"])
    for name, table in tables.items():
        io.write_csv(out / f"{name}.csv", table)
    figures = render.render(tables, config, out, seconds=time.perf_counter() - t_start)
    return StudyResult(study=STUDY, out=out, tables=tables, figures=figures, headline=headline(tables),
                       summary=out / "summary.md")


def _fit_all(config: ValueErrorConfig, out: Path, cells: list[dict], refs: dict, log: Progress
             ) -> tuple[list[dict], dict[tuple, tuple]]:
    """Fit (or read back) every group: the per-seed rows, and {reference key: (points, seed-0
    values)} of the reference cells for the value figure."""
    groups = _groups(cells)
    done = outdir.Cells(out)
    finished = sum(g in done for g in groups)
    if finished:
        log(f"value-error: {finished} of {len(groups)} groups already finished in {out}, skipped")
    seeds = list(range(config.seeds))
    max_paths = max((config.fit.n_paths, *config.n_paths_sweep))
    fc = replace(config.fit, n_paths=max_paths, log_every=min(config.fit.log_every, config.fit.n_updates))
    rows, curves = [], {}
    for g, (group, keys) in enumerate(groups.items()):
        if group in done:
            record = done.read(group)
        else:
            record = _fit_group(config, *group, keys, refs, seeds, fc)
            done.write_object(group, record)
            prob, loss, beta = group
            log(f"[{g + 1}/{len(groups)}] {prob} {loss}{'' if beta is None else f' β={beta:g}'}: "
                f"{len(keys)} settings × {len(seeds)} seeds in {record['seconds']:.1f} s")
        rows += record["rows"]
        curves.update(record["values"])
    return rows, curves


def _fit_group(config: ValueErrorConfig, prob: str, loss: str, beta, keys: list[tuple], refs: dict, seeds: list[int],
               fc: FitConfig) -> dict:
    """Fit one (problem, loss, β) group: {"rows": per-seed rows, "values": {reference key: (points,
    seed-0 values)} for the value figure, "seconds"}."""
    problem = refs[(prob, keys[0][4])].problem
    grid = [Cell(dt=k[3], noise=k[4], n_paths=k[5]) for k in keys]
    t0 = time.perf_counter()
    results = fit_grid(problem, loss, grid, beta=beta, seeds=seeds, config=fc)
    seconds = time.perf_counter() - t0
    rows, values = [], {}
    for key, res in zip(keys, results):
        ref = refs[(prob, key[4])]
        for r in res:
            rows.append(dict(problem=prob, loss=loss, beta=beta if beta is not None else "", dt=key[3],
                             noise=key[4], n_paths=key[5], n_transitions=key[5] * config.fit.n_steps, seed=r.seed,
                             **value_metrics(r, ref), final_loss=float(r.history["loss"][-1]),
                             seconds_per_fit=seconds / (len(keys) * len(seeds)), exact=ref.method))
        if key == (prob, loss, beta, config.dt, 1.0, config.fit.n_paths):
            points = value_points(ref.region)
            values[key] = (points, np.asarray(res[0].value(points), np.float64))
    return {"rows": rows, "values": values, "seconds": seconds}


# ----------------------------------------------------------------------------- tables (pure functions)

def summarise(cells: list[dict], rows: list[dict]) -> list[dict]:
    """One row per cell: its seeds' geometric mean and 95 % log-scale interval of every COLUMNS metric."""
    by_key: dict[tuple, list[dict]] = {}
    for r in rows:
        by_key.setdefault((r["problem"], r["loss"], r["beta"] if r["beta"] != "" else None, r["dt"], r["noise"],
                           r["n_paths"]), []).append(r)
    out = []
    for c in cells:
        rs = by_key[_key(c)]
        row = dict(problem=c["problem"], sweep=c["sweep"], loss=c["loss"],
                   beta=c["beta"] if c["beta"] is not None else "", dt=c["dt"], noise=c["noise"],
                   n_paths=c["n_paths"], n_transitions=rs[0]["n_transitions"], n_seeds=len(rs))
        for col in COLUMNS:
            i = log_interval([r[col] for r in rs])
            row.update({f"{col}_gmean": i.mean, f"{col}_low": i.low, f"{col}_high": i.high})
        out.append(row)
    return out


def label(row) -> str:
    """A loss with its β where it takes one: ``td``, ``beta-dtd (β=0.5)``."""
    return row["loss"] if row["beta"] in ("", None) else f"{row['loss']} (β={row['beta']:g})"


def value_table(config: ValueErrorConfig, refs: dict, curves: dict) -> list[dict]:
    """The value figure's curves, one row per problem × curve × point (s1, …, sn, value): the exact
    V ("exact (<method>)") and each loss's seed-0 fit at the reference cell, on
    studies.figures.value_points of the reference's region."""
    out = []
    for prob in config.problems:
        ref = refs.get((prob, 1.0))
        if ref is None:
            continue
        points = value_points(ref.region)
        named = {f"exact ({ref.method})": np.asarray(ref.exact(points), np.float64)}
        for loss in config.losses:
            beta = _beta_of(config, loss)
            key = (prob, loss, beta, config.dt, 1.0, config.fit.n_paths)
            if key in curves:
                named[label(dict(loss=loss, beta=beta))] = curves[key][1]
        for curve, vals in named.items():
            out += [dict(problem=prob, curve=curve, **{f"s{d + 1}": float(x) for d, x in enumerate(p)},
                         value=float(v)) for p, v in zip(points, vals)]
    return out


def headline(tables) -> dict[str, object]:
    """The Δt sweep's relative L² error on the grid (geometric mean over seeds) per problem, loss and
    Δt, keyed ``"<problem> <loss> Δt=<dt>"``; with the prediction, how many of those settings agree
    with it (``"prediction agrees (Δt sweep)"``) of how many compared (``"prediction compared (Δt sweep)"``)."""
    out: dict[str, object] = {}
    for r in tables.get("summary", ()):
        if r["sweep"] == "dt":
            out[f"{r['problem']} {label(r)} Δt={float(r['dt']):g}"] = float(r["relative_grid_gmean"])
    if "comparison" in tables:
        rows = [r for r in tables["comparison"] if r["metric"] == "relative_grid" and r["sweep"] == "dt"]
        out["prediction agrees (Δt sweep)"] = sum(r["verdict"] == "agrees" for r in rows)
        out["prediction compared (Δt sweep)"] = len(rows)
    return out


# ----------------------------------------------------------------------------- measured against predicted

def predicted_degree(config: ValueErrorConfig, dim: int) -> int:
    """The analyser's feature degree for a problem of dimension ``dim``."""
    return config.predicted_degree if config.predicted_degree is not None else DynamicsConfig().degree_for(dim)


def predict(problem, loss: str, dt: float, ref: ExactReference, features: E.FeatureMap, states: E.StateDistribution, *,
            beta: float | None = None, fit: FitConfig | None = None) -> dict:
    """The analyser's prediction of one cell, measured as a fit is.

    :func:`rl.expected.analyse` of ``loss`` (with the options ``fit`` gives fit_value: second_order,
    target_state) with linear ``features`` on ν = ``states``; its fixed point V_θ* (the one the
    expected flow reaches from θ = 0) goes through :func:`value_metrics` against ``ref``, so each
    ``<metric>_<weighting>`` of COLUMNS means what it means for a fit. ``states`` must be equally
    weighted (as :func:`rl.expected.fit_states` gives them): value_metrics weights training states
    equally.

    Returns the analyser's rate (per unit of simulated time; < 0: the expected flow is unstable and
    does not reach the fixed point), eta_max, contraction, stable, null_dim, residual, the features
    and every COLUMNS error of V_θ*.
    """
    if np.ptp(states.weights) > 1e-12 * states.weights.max():
        raise ValueError("predict needs equally weighted states (value_metrics weights training states equally)")
    fit = FitConfig() if fit is None else fit
    r = E.analyse(problem, loss, dt, features, beta=beta, states=states, options=loss_options(L.get(loss, beta), fit))
    # value_metrics reads a fit's value, gradient and states; the fixed point has all three.
    fixed_point = SimpleNamespace(value=r.value, gradient=r.value_grad, states=r.states.points)
    summary = r.summary()
    return {**{k: summary[k] for k in ("features", "p", "rate", "stable", "eta_max", "contraction", "null_dim",
                                       "residual")},
            "n_states": int(states.points.shape[0]), **value_metrics(fixed_point, ref)}


def predict_cells(config: ValueErrorConfig, cells: list[dict], refs: dict, progress: Progress | None = None
                  ) -> list[dict]:
    """One prediction per distinct (problem, loss, β, Δt, noise) of ``cells`` (the number of paths
    does not enter: a prediction is the infinite-sample limit); ``refs``: (problem, noise) → its
    exact reference, as :func:`run` builds them."""
    log = resolve_progress(progress)
    rows = []
    bases, features, states = {}, {}, {}
    for prob, loss, beta, dt, noise in dict.fromkeys(_key(c)[:5] for c in cells):
        t0 = time.perf_counter()
        ref = refs[(prob, noise)]
        base = bases.setdefault(prob, ref.problem)  # one object per problem: rl.expected caches per problem
        problem = bases.setdefault((prob, noise), with_noise(base, noise))
        if prob not in features:
            features[prob] = E.polynomial_features(base.domain, predicted_degree(config, base.dim))
        if (prob, noise, dt) not in states:
            states[(prob, noise, dt)] = E.fit_states(problem, dt, seed=0, config=config.fit,
                                                     max_points=config.predicted_points)
        p = predict(problem, loss, dt, ref, features[prob], states[(prob, noise, dt)], beta=beta, fit=config.fit)
        rows.append(dict(problem=prob, loss=loss, beta=beta if beta is not None else "", dt=dt, noise=noise, **p,
                         seconds=time.perf_counter() - t0))
    if rows:
        log(f"predicted {len(rows)} settings with rl.expected in {sum(r['seconds'] for r in rows):.1f} s")
    return rows


def disagreement(predicted: float, measured: float, low: float, high: float) -> dict:
    """How a measured error (geometric mean, 95 % interval [low, high]) stands against a prediction.

    Returns ``ratio`` = measured/predicted, ``inside`` (low ≤ predicted ≤ high) and ``verdict``:
    "agrees" (inside), "measured above" (low > predicted), "measured below" (high < predicted), or
    "not compared" when a number is missing (NaN, or no interval: fewer than two seeds).
    """
    values = (predicted, measured, low, high)
    if not all(isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) for v in values):
        return {"ratio": math.nan, "inside": False, "verdict": "not compared"}
    ratio = measured / predicted if predicted > 0 else (math.inf if measured > 0 else math.nan)
    inside = low <= predicted <= high
    verdict = "agrees" if inside else "measured above" if low > predicted else "measured below"
    return {"ratio": float(ratio), "inside": bool(inside), "verdict": verdict}


def compare(summary: list[dict], predicted: list[dict]) -> list[dict]:
    """One row per cell of ``summary`` and metric of COLUMNS: the prediction (``predicted``, as
    :func:`predict_cells` gives it) next to the measured geometric mean and interval, with
    :func:`disagreement` and the analyser's rate, eta_max, stable and null_dim."""
    by_key = {(p["problem"], p["loss"], p["beta"], p["dt"], p["noise"]): p for p in predicted}
    out = []
    for s in summary:
        p = by_key[(s["problem"], s["loss"], s["beta"], s["dt"], s["noise"])]
        cell = {k: s[k] for k in ("problem", "sweep", "loss", "beta", "dt", "noise", "n_paths", "n_transitions",
                                  "n_seeds")}
        for col in COLUMNS:
            m, lo, hi = s[f"{col}_gmean"], s[f"{col}_low"], s[f"{col}_high"]
            out.append(dict(cell, metric=col, predicted=p[col], measured=m, measured_low=lo, measured_high=hi,
                            **disagreement(p[col], m, lo, hi),
                            **{k: p[k] for k in ("rate", "eta_max", "stable", "null_dim", "features")}))
    return out

__all__ = ["AGREEMENT_VERDICTS", "COLUMNS", "Reference", "STUDY", "SWEEPS", "TABLES", "TIMING_COLUMNS",
           "ValueErrorConfig", "compare", "disagreement", "headline", "label", "predict",
           "predict_cells", "predicted_degree", "reference", "run", "summarise", "value_metrics",
           "value_table", "with_noise"]
