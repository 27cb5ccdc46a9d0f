"""The value-error study's settings (docs/DESIGN.md §5): the sweeps (`ValueErrorConfig`), the cells'
key and the names the tables use."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

from hjb_toolkit import problems
from hjb_toolkit.simulate import check_dt
from rl import losses as L
from rl.evaluation import FitConfig


STUDY = "value-error"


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
    """Total degree of the analyser's polynomial features; None: studies.runtime.values.FEATURE_DEGREES
    for the problem's dimension."""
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


#: Settings that only the prediction reads (the analyser runs again on every run; nothing of it is kept
#: per cell): a rerun may change them and keep the finished fits (studies.runtime.outdir.claim's ``free``).
PREDICTION_SETTINGS = ("predict", "predicted_degree", "predicted_points")


def preflight(config: ValueErrorConfig) -> None:
    """Refuse, before any folder is claimed or array allocated, a study that would not fit in memory
    (studies.runtime.resources, one line naming the flag and the largest value that fits): per
    problem, the P2 FEM reference (``--fem-cells``; none above 3-D: the mesh-free method), the
    evaluation grid (``--grid-points``), the vmapped fits' transitions (``--seeds``) and the
    analyser's quadrature rows (``--predicted-points``)."""
    from studies.runtime import resources
    from studies.runtime.values import FEATURE_DEGREES

    per_sweep = {"dt": len(config.dts), "noise": len(config.noise_levels), "beta": len(config.betas),
                 "samples": len(config.n_paths_sweep)}
    settings = max(1, sum(per_sweep[s] for s in config.sweeps))  # a group's distinct settings, at most
    max_paths = max((config.fit.n_paths, *config.n_paths_sweep))
    steps = config.fit.n_steps
    for name in config.problems:
        spec = problems.spec(name)
        n = spec.dim
        if spec.lq is None:
            if n > 3:
                raise ValueError(f"problem {name!r} is {n}-D and has no closed form: the P2 FEM reference meshes "
                                 f"1- to 3-D boxes; use the mesh-free method (pde_solvers.meshfree)")
            resources.check_mesh(config.fem_cells, n, 2, flag="--fem-cells")
        resources.check_count(config.grid_points, lambda g: resources.grid_bytes(g, n, copies=4),
                              flag="--grid-points", what=f"{name}'s {config.grid_points}^{n}-point evaluation grid")
        resources.check_count(config.seeds, lambda k: resources.transitions_bytes(k * settings * max_paths * steps, n),
                              flag="--seeds", what=f"{name}'s fits ({config.seeds} seeds x {settings} settings x "
                                               f"{max_paths} paths x {steps} steps of transitions)")
        if config.predict:
            degree = config.predicted_degree if config.predicted_degree is not None else FEATURE_DEGREES.get(n, 2)
            p = resources.polynomial_count(n, degree)
            states = min(config.predicted_points, config.fit.n_paths * steps)
            for loss in config.losses if "beta" not in config.sweeps else (*config.losses, "beta-dtd"):
                needs = L.spec(loss).needs
                resources.check_analyser(states, n, needs, p, flag="--predicted-points",
                                         what=f"{name}, {loss}, {states} of {config.fit.n_paths * steps} "
                                              f"training states")


def beta_of(config: ValueErrorConfig, loss: str):
    return config.beta if L.spec(loss).takes_beta else None


def cell_key(cell: dict) -> tuple:
    return (cell["problem"], cell["loss"], cell["beta"], cell["dt"], cell["noise"], cell["n_paths"])


__all__ = ["AGREEMENT_VERDICTS", "PREDICTION_SETTINGS", "beta_of", "preflight", "cell_key", "STUDY", "SWEEPS", "TABLES", "TIMING_COLUMNS",
           "ValueErrorConfig"]
