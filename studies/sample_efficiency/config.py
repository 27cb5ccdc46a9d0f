"""The sample-efficiency study's settings (docs/DESIGN.md §5): the methods (`METHODS`), the grid
(`SampleEfficiencyConfig`) and the predictions the slopes are compared with."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from hjb_toolkit import problems
from hjb_toolkit.identify import WALLS
from hjb_toolkit.simulate import check_dt
from rl import losses as L
from rl.evaluation import SIMULATOR_PROVIDES, FitConfig
from studies.runtime.contract import check_names, check_problems
from studies.runtime.values import COLUMNS


STUDY = "sample-efficiency"


#: The metric the winners, slopes, trade-off and headline are decided on: the relative L² error on the
#: uniform grid of the WHOLE box, for every problem (every metric on both regions is in the tables).
PRIMARY = "relative_grid"

#: The region :data:`PRIMARY` is scored on, as the summary states it.
PRIMARY_REGION = "the whole box"

#: Every metric column of a row: studies.runtime.values.COLUMNS on the whole box (``_grid``, ``_train``)
#: and the same on the inner half of the box (``_inner``, ``_train_inner``; compute.score).
SCORE_COLUMNS = COLUMNS + tuple(c.replace("_grid", "_inner") for c in COLUMNS if c.endswith("_grid")) + tuple(
    c.replace("_train", "_train_inner") for c in COLUMNS if c.endswith("_train"))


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
    --network-dts 0.1 0.01 0.001 --out OUT2`` (a new folder: a folder holds one grid, studies.runtime.outdir).
    """

    problems: tuple[str, ...] = ("ou1d", "doublewell1d", "statediff1d", "lq2d", "pendulum")
    """Registered problem names (hjb_toolkit.problems) or file.py:function / module:function references to your own
    factories (1-D or 2-D)."""
    methods: tuple[str, ...] = CLOSED_FORM
    """Least-squares and model-based methods, run on the whole grid (model-lg*: LQ problems only; empty: the
    networks only)."""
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
    carry an O(Δt) bias −½Δt·Lμ̄ (−½Δt(∇μ̄)μ̄ for a linear drift) — a property of the simulator, not of the methods (module docstring)."""
    network_methods: tuple[str, ...] = NETWORKS
    """Critic losses trained as networks (rl.evaluation.fit_grid) on the network subset (empty: no networks)."""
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
    identify_walls: str = "bridge"
    """The model-based methods' wall treatment (hjb_toolkit.identify): "bridge" (default) keeps every row and
    counts each as observed and as mirrored back across the nearest wall, weighted by the posterior that a
    Gaussian step crossed (no reflection marks needed); "split" (flagged rows half and half), "unmirror"
    (every flagged end point mirrored back: exact on single Euler steps, these data are 10 substeps per
    step) and "drop" (reflected and near-wall rows dropped, the treatment before issue 29) are measured
    against it in docs/results/sample-efficiency/README.md."""
    mask_reflected: bool = False
    """Drop the transitions reflected at a wall from PhiBE-1/2 and the dTD losses' increment terms (off by
    default: rl.least_squares measured that masking worsens their fixed points; LSTD's and TD's bootstrap
    are never masked). Identification keeps them (``identify_walls``)."""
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
        check_problems("problems", self.problems)  # registered names or file.py:function references
        if self.methods:
            check_names("methods", self.methods, CLOSED_FORM)
        if self.network_methods:
            check_names("network_methods", self.network_methods, L.loss_names(needs=SIMULATOR_PROVIDES))
        if self.network_problems:
            check_problems("network_problems", self.network_problems)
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
        if self.identify_walls not in WALLS:
            raise ValueError(f"identify_walls must be one of {', '.join(WALLS)}, got {self.identify_walls!r}")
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


def preflight(config: SampleEfficiencyConfig) -> None:
    """Refuse, before the folder is claimed, a study that would not fit in memory
    (studies.runtime.resources: one line naming the flag and the largest value that fits): per problem
    the P2 FEM reference and the model-based solve (``--fem-cells-{1,2}d``), the evaluation grid
    (``--grid-points-{1,2}d``), the largest N of the closed-form methods (``--sizes``: the transitions
    and three rows of polynomial features per transition, φ(s), φ(s′) and φ(s″), in float64) and of
    the networks, whose seeds are vmapped (``--network-sizes``)."""
    from studies.runtime import resources

    for name in dict.fromkeys((*config.problems, *config.network_problems)):
        n = problems.spec(name).dim
        d = f"{n}d"
        resources.check_mesh(config.cells_for(n), n, 2, flag=f"--fem-cells-{d}")
        resources.check_count(config.grid_points_for(n), lambda g: resources.grid_bytes(g, n, copies=4),
                              flag=f"--grid-points-{d}", what=f"{name}'s evaluation grid")
        p = resources.polynomial_count(n, config.degree_for(n))
        if name in config.problems and config.methods:
            resources.check_count(max(config.sizes), lambda N: resources.transitions_bytes(N, n) + 3 * 8.0 * N * p,
                                  flag="--sizes", what=f"{name}'s transitions and features")
        if name in config.network_problems and config.network_methods:
            resources.check_count(max(config.network_sizes),
                                  lambda N: resources.transitions_bytes(N * config.seeds, n), flag="--network-sizes",
                                  what=f"{name}'s transitions of {config.seeds} vmapped seeds")


__all__ = ["CLOSED_FORM", "Method", "method", "METHODS", "NETWORKS", "PREDICTED_DT_SAMPLE_SLOPE",
           "PREDICTED_N_SLOPE", "PRIMARY", "PRIMARY_REGION", "preflight", "SCORE_COLUMNS", "SampleEfficiencyConfig", "STUDY"]
