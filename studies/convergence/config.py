"""The convergence study's settings (docs/DESIGN.md §5): the rates sweep (`ConvergenceStudyConfig`)
and the per-loss expected-dynamics sweep (`DynamicsConfig`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hjb_toolkit import check_discount_rate, problems
from pde_solvers.rates import _WORST_CASE_MAX_DOFS
from rl import losses as L
from studies.runtime import resources
from studies.runtime.values import FEATURE_DEGREES

QUICK_PROBLEMS = ("ou1d", "statediff1d")


FULL_PROBLEMS = ("ou1d", "statediff1d", "doublewell1d", "doublewell2d")


DTS = (0.1, 0.01, 0.001)


@dataclass(frozen=True)
class DynamicsConfig:
    """The per-loss expected-dynamics sweep (field by field).

    Fields:
      problems: registry names.
      losses: registry names; empty = every registered loss.
      beta: β of the losses that take one.
      dts: the Δt sweep.
      degree_1d, degree_2d, degree_3d: total degree of the polynomial features by dimension.
      max_points: states of ν (thinned from fit_value's).
      truth_cells_1d, truth_cells_2d, truth_cells_3d: cells of the P2 FEM solution used as V^π.
      seed: fit_value's seed whose states are ν.
    """

    problems: tuple[str, ...] = FULL_PROBLEMS
    losses: tuple[str, ...] = ()
    beta: float = 0.5
    dts: tuple[float, ...] = DTS
    degree_1d: int = FEATURE_DEGREES[1]
    degree_2d: int = FEATURE_DEGREES[2]
    degree_3d: int = FEATURE_DEGREES[3]
    max_points: int = 1000
    truth_cells_1d: int = 256
    truth_cells_2d: int = 48
    truth_cells_3d: int = 12
    seed: int = 0

    @classmethod
    def quick(cls, **changes) -> "DynamicsConfig":
        kw = dict(problems=QUICK_PROBLEMS, max_points=400, truth_cells_1d=128)
        kw.update(changes)
        return cls(**kw)

    def loss_names(self) -> tuple[str, ...]:
        return tuple(self.losses) or L.loss_names()

    def degree_for(self, dim: int) -> int:
        return {1: self.degree_1d, 2: self.degree_2d, 3: self.degree_3d}[dim]

    def truth_cells_for(self, dim: int) -> int:
        return {1: self.truth_cells_1d, 2: self.truth_cells_2d, 3: self.truth_cells_3d}[dim]

    def validate(self) -> "DynamicsConfig":
        for name in self.problems:
            problems.spec(name)
        for name in self.loss_names():
            L.spec(name)
        L.check_beta_for("beta-dtd", self.beta)
        if not self.dts:
            raise ValueError("dts must hold at least one Δt > 0")
        for d in self.dts:
            if not (math.isfinite(d) and d > 0):
                raise ValueError(f"dts must be finite and > 0, got {d!r}")
        for fname in ("degree_1d", "degree_2d", "degree_3d", "max_points", "truth_cells_1d", "truth_cells_2d",
                      "truth_cells_3d"):
            v = getattr(self, fname)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{fname} must be a positive integer, got {v!r}")
        return self


STUDY = "convergence"


#: The tables of :func:`run`, each written as ``<name>.csv`` (worst_case and dynamics only when not empty).
TABLES = ("rates", "trajectories", "worst_case", "dynamics")


FULL_DISCOUNT_RATES = (0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)


QUICK_DISCOUNT_RATES = (0.3, 1.0, 10.0, 1000.0)
QUICK_STUDY_PROBLEMS = ("ou1d", "lq2d", "lq3d", "doublewell1d", "doublewell2d", "pendulum", "statediff1d", "statediff2d")
"""The quick preset's problems: the registry as its golden tables were written (before merton joined
it); the full study (problems=()) takes every registered problem."""


_POSITIVE_INTS = ("cells_1d", "cells_2d", "cells_3d", "n_random", "n_eigs", "trajectory_points", "worst_cells_1d",
                  "worst_cells_2d", "worst_cells_3d", "worst_points")


@dataclass(frozen=True)
class ConvergenceStudyConfig:
    """What the convergence study runs (field by field; validated on construction)."""

    problems: tuple[str, ...] = ()
    """Registry names or module:function / file.py:function references to your own factories (empty: every
    registered problem); on the command line the per-loss dynamics then run on these too."""
    discount_rates: tuple[float, ...] = FULL_DISCOUNT_RATES
    """The γ sweep (default: 0.1 ... 3000; --quick: 0.3 1 10 1000); it should reach below the smallest and
    above the largest threshold b²/α so that the paper's condition both fails and holds for every problem."""
    cells_1d: int = 128
    """Cells of the 1-D meshes."""
    cells_2d: int = 32
    """Cells per axis of the 2-D meshes."""
    cells_3d: int = 12
    """Cells per axis of the 3-D meshes."""
    order: int = 1
    """Finite-element order (1 or 2)."""
    n_random: int = 8
    """Random initial errors per case for the sampled envelope (0: none)."""
    seed: int = 0
    """Seed of the random initial errors."""
    step_size: float = 0.05
    """Target time step τ of the SDIRK integrator (the fitted rate is bias-corrected for τ)."""
    n_eigs: int = 6
    """Eigenvalues per spectrum."""
    trajectory_points: int = 200
    """At most this many points per case in trajectories.csv."""
    worst_cells_1d: int = 48
    """Cells of the small 1-D mesh of the (dense) worst-case decay curve ‖exp(−tA)‖_M."""
    worst_cells_2d: int = 12
    """... per axis in 2-D."""
    worst_cells_3d: int = 5
    """... per axis in 3-D."""
    worst_t_final: float = 4.0
    """End of the worst-case curve's time grid [0, worst_t_final]."""
    worst_points: int = 41
    """Equally spaced times of the worst-case curve (>= 2)."""
    step_bound: bool = True
    """Compute the discrete iteration's largest stable η on each row's mesh."""
    dynamics: DynamicsConfig | None = field(default_factory=DynamicsConfig)
    """The per-loss expected-dynamics sweep (:class:`DynamicsConfig`), or None to skip it."""

    def __post_init__(self):
        for name in self.problems:
            problems.spec(name)  # ValueError listing the valid names
        if not self.discount_rates:
            raise ValueError("discount_rates must hold at least one γ > 0")
        for g in self.discount_rates:
            check_discount_rate(g)
        for fname in _POSITIVE_INTS:
            v = getattr(self, fname)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if fname == "n_random" else 1):
                raise ValueError(f"{fname} must be a positive integer, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        if self.order not in (1, 2):
            raise ValueError(f"order must be 1 or 2, got {self.order!r}")
        if not (math.isfinite(self.step_size) and self.step_size > 0):
            raise ValueError(f"step_size must be > 0, got {self.step_size!r}")
        if not (math.isfinite(self.worst_t_final) and self.worst_t_final > 0):
            raise ValueError(f"worst_t_final must be > 0, got {self.worst_t_final!r}")
        if self.worst_points < 2:
            raise ValueError(f"worst_points must be >= 2, got {self.worst_points!r}")
        self._check_meshes()
        if self.dynamics is not None:
            self.dynamics.validate()

    def _check_meshes(self) -> None:
        """Refuse, before any work, a mesh of the problems' dimensions that would not fit in memory, and a
        small mesh too large for the dense worst-case curve."""
        for dim in sorted({problems.spec(name).dim for name in (self.problems or problems.names())}):
            if dim > 3:
                bad = next(n for n in (self.problems or problems.names()) if problems.spec(n).dim == dim)
                raise ValueError(f"problems: {bad!r} is {dim}-D; the convergence study meshes 1- to 3-D boxes (FEM): "
                                 f"use the mesh-free method (pde_solvers.meshfree)")
            resources.check_mesh(self.cells_for(dim), dim, self.order, what="rates", flag=f"--cells-{dim}d")
            w_dofs = resources.mesh_dofs(self.worst_cells_for(dim), dim, self.order)
            if w_dofs > _WORST_CASE_MAX_DOFS:
                best = resources.largest(lambda c: resources.mesh_dofs(c, dim, self.order) <= _WORST_CASE_MAX_DOFS)
                raise ValueError(f"worst_cells_{dim}d={self.worst_cells_for(dim)} gives {w_dofs} unknowns; the "
                                 f"worst-case curve is dense and takes at most {_WORST_CASE_MAX_DOFS}: the largest "
                                 f"worst_cells_{dim}d is {best}")

    @classmethod
    def quick(cls, **changes) -> "ConvergenceStudyConfig":
        """The demo/CI preset: small meshes, four γ per problem, the per-loss dynamics on ou1d only."""
        kw = dict(problems=QUICK_STUDY_PROBLEMS, discount_rates=QUICK_DISCOUNT_RATES, cells_1d=48, cells_2d=20, cells_3d=6, n_random=4,
                  step_size=0.2, n_eigs=4, trajectory_points=120, worst_cells_1d=32, worst_cells_2d=8,
                  worst_cells_3d=3, worst_points=11, dynamics=DynamicsConfig.quick(problems=("ou1d",)))
        kw.update(changes)
        return cls(**kw)

    def worst_cells_for(self, dim: int) -> int:
        return {1: self.worst_cells_1d, 2: self.worst_cells_2d, 3: self.worst_cells_3d}[dim]

    def worst_times(self) -> np.ndarray:
        return np.linspace(0.0, self.worst_t_final, self.worst_points)

    def cells_for(self, dim: int) -> int:
        return {1: self.cells_1d, 2: self.cells_2d, 3: self.cells_3d}[dim]


__all__ = ["ConvergenceStudyConfig", "DTS", "DynamicsConfig", "FULL_DISCOUNT_RATES", "FULL_PROBLEMS",
           "QUICK_DISCOUNT_RATES", "QUICK_PROBLEMS", "STUDY", "TABLES"]
