"""The dimension study's settings (docs/DESIGN.md §4.3, §5): the methods (:data:`METHODS`) and the grid
(:class:`DimensionConfig`), validated before anything is simulated."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from hjb_toolkit import highdim
from hjb_toolkit.checks import MEMORY_FRACTION, available_memory, format_bytes
from hjb_toolkit.simulate import check_dt
from studies.runtime.contract import check_names

STUDY = "dimension"


@dataclass(frozen=True)
class Method:
    """One method of the study.

    ``family``: "network" (a critic trained on the transitions), "least-squares" (quadratic features,
    rl.least_squares) or "model-based" (identify the SDE, then solve its HJB); ``kind``: "closed-form"
    (cheap: the whole grid, ``seeds`` seeds) or "network" (an Adam fit somewhere: the network subset,
    ``network_seeds`` seeds); ``detail``: the loss, least-squares method or model + solver;
    ``lq_only``: needs the linear-quadratic structure (the closed form of the fitted LQ)."""

    name: str
    family: str
    kind: str
    detail: str
    lq_only: bool = False


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("lstd", "least-squares", "closed-form", "lstd"),
    Method("phibe1", "least-squares", "closed-form", "phibe1"),
    Method("phibe2", "least-squares", "closed-form", "phibe2"),
    Method("model-lg", "model-based", "closed-form", "linear-Gaussian fit + Lyapunov closed form", lq_only=True),
    Method("td", "network", "network", "td"),
    Method("naive-dtd", "network", "network", "naive-dtd"),
    Method("ds-dtd", "network", "network", "ds-dtd"),
    Method("model-meshfree", "model-based", "network", "neural drift fit + mesh-free residual network"),
    Method("model-sim", "model-based", "network", "neural drift fit + Monte Carlo on the fitted SDE"),
)}

CLOSED_FORM = tuple(n for n, m in METHODS.items() if m.kind == "closed-form")
NETWORK_KIND = tuple(n for n, m in METHODS.items() if m.kind == "network")

#: The relative L² error at which "N to reach" is read off (the issue's 5 %).
TARGET_ERROR = 0.05


def method(name: str) -> Method:
    return METHODS[name]


def quadratic_features(d: int) -> int:
    """p = (d + 1)(d + 2)/2, the monomials of total degree ≤ 2 in d variables."""
    return (d + 1) * (d + 2) // 2


def feature_work(n: int, d: int) -> float:
    """Floating-point work of one least-squares system with quadratic features from n rows: n·p²
    (the matrix product Uᵀ·diag(w)·V that builds the p × p matrix; the features' own jets are O(n·p·d))."""
    return float(n) * quadratic_features(d) ** 2


def data_bytes(n: int, d: int, branch: bool) -> int:
    """Bytes one cell's transitions hold while they are used: states, successors (and a second
    successor with ``branch``) in float32, their float64 copies in the identification and the
    least-squares rows, about 12 (16 with ``branch``) d-vectors of 8 bytes per transition."""
    return int(n) * int(d) * 8 * (16 if branch else 12)


def _is_count(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, np.integer)) and v >= 1


def _is_dt(v) -> bool:
    try:
        check_dt(v)
    except (TypeError, ValueError):
        return False
    return True


@dataclass(frozen=True)
class DimensionConfig:
    """The dimension study (field by field). Problems are the families of hjb_toolkit.highdim at
    their seed 0 (``lq:d=D``, ``sepwell:d=D``); the data seeds are 0 … seeds − 1.

    Default (the committed run, docs/results/dimension/README.md): the closed-form and least-squares
    methods on the whole grid 2 families × d ∈ {1, 2, 5, 10, 20, 50} × Δt ∈ {0.1, 0.01} ×
    N ∈ {10⁴, 10⁵, 10⁶} × 5 seeds, least squares refused where N·p² exceeds ``feature_work_budget``
    (1e10: d = 50 everywhere, d = 20 at N = 10⁶); the networks and the neural model-based methods on a
    subset (both families at d = 10, Δt = 0.01, N = 10⁵, 3 seeds, 500 updates per fit). Sized down from
    the issue's 30 minutes for a machine shared by five sessions (about a quarter of a core each,
    measured: 10–20 s per unit at d = 10). The larger network subset of the issue:
    ``hjbtk study dimension --network-dims 2 10 20 --network-dts 0.1 0.01 --network-updates 2000 --out OUT2``.
    """

    problems: tuple[str, ...] = highdim.FAMILIES
    """Families (hjb_toolkit.highdim): lq, sepwell."""
    dims: tuple[int, ...] = (1, 2, 5, 10, 20, 50)
    """State dimensions d of the closed-form grid."""
    dts: tuple[float, ...] = (0.1, 0.01)
    """Time steps Δt of the closed-form grid."""
    sizes: tuple[int, ...] = (10_000, 100_000, 1_000_000)
    """Numbers of transitions N of the closed-form grid (multiples of steps_per_path)."""
    seeds: int = 5
    """Data seeds of the closed-form and least-squares methods (seed k: the same transitions for every method)."""
    methods: tuple[str, ...] = CLOSED_FORM
    """Closed-form and least-squares methods, run on the whole grid (model-lg: the lq family only)."""
    network_methods: tuple[str, ...] = NETWORK_KIND
    """Methods with an Adam fit (TD/naive-dTD/ds-dTD critics, the neural model), run on the network subset."""
    network_problems: tuple[str, ...] = highdim.FAMILIES
    """Families of the network subset (empty: no networks)."""
    network_dims: tuple[int, ...] = (10,)
    """d of the network subset."""
    network_dts: tuple[float, ...] = (0.01,)
    """Δt of the network subset."""
    network_sizes: tuple[int, ...] = (100_000,)
    """N of the network subset."""
    network_seeds: int = 3
    """Data seeds of the network subset (the first of the closed-form seeds: the same transitions)."""
    network_updates: int = 500
    """Adam updates of every network fit (critics, the neural drift, the mesh-free residual network)."""
    network_batch: int = 512
    """Minibatch of every network fit."""
    network_learning_rate: float = 3e-3
    """Adam's initial learning rate (cosine-decayed)."""
    network_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of every MLP."""
    held_out: int = 500
    """Held-out test states, drawn once per (family, d) from the policy's stationary law; every method is scored on them."""
    steps_per_path: int = 10
    """Steps per path: N transitions are N/steps_per_path paths started from the stationary law."""
    feature_work_budget: float = 1e10
    """Largest N·p² (p = (d+1)(d+2)/2 quadratic features) a least-squares cell may cost; beyond it the cell is refused with its reason recorded."""
    mc_rollouts: int = 64
    """Rollouts per held-out state of the learned simulator."""
    mc_horizon: float = 6.0
    """Horizon T of the learned simulator (the tail beyond T weighs e^{-γT})."""
    mc_dt: float = 0.05
    """Coarse step h of the learned simulator (Richardson with h/2 on the same noise)."""
    ridge: float = 0.0
    """Ridge of the least-squares solves."""

    def __post_init__(self):
        check_names("problems", self.problems, highdim.FAMILIES)
        if self.methods:
            check_names("methods", self.methods, CLOSED_FORM)
        if self.network_methods:
            check_names("network_methods", self.network_methods, NETWORK_KIND)
        if self.network_problems:
            check_names("network_problems", self.network_problems, highdim.FAMILIES)
        if not self.methods and not (self.network_methods and self.network_problems and self.network_dims):
            raise ValueError("methods and network_methods/network_problems/network_dims are all empty: nothing to run")
        for name in ("dims", "network_dims"):
            for d in getattr(self, name):
                if not _is_count(d):
                    raise ValueError(f"{name} must hold integers d >= 1, got {d!r}")
        if not self.dims:
            raise ValueError("dims must hold at least one d >= 1")
        for name in ("dts", "network_dts"):
            for v in getattr(self, name):
                if not _is_dt(v):
                    raise ValueError(f"{name} must hold finite Δt > 0, got {v!r}")
        if not self.dts:
            raise ValueError("dts must hold at least one Δt > 0")
        for name in ("seeds", "network_seeds", "network_updates", "network_batch", "held_out", "steps_per_path",
                     "mc_rollouts"):
            v = getattr(self, name)
            if not _is_count(v):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.steps_per_path < 3:
            raise ValueError(f"steps_per_path must be >= 3 (PhiBE-2 needs two steps), got {self.steps_per_path}")
        if self.mc_rollouts < 2:
            raise ValueError(f"mc_rollouts must be >= 2 (a standard error), got {self.mc_rollouts}")
        for name in ("sizes", "network_sizes"):
            for n in getattr(self, name):
                if not (_is_count(n) and n % self.steps_per_path == 0):
                    raise ValueError(f"{name} must hold positive multiples of steps_per_path={self.steps_per_path}, "
                                     f"got {n!r}")
        if not self.sizes:
            raise ValueError("sizes must hold at least one number of transitions")
        for name in ("network_learning_rate", "mc_horizon", "mc_dt", "feature_work_budget"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if isinstance(self.ridge, bool) or not (math.isfinite(self.ridge) and self.ridge >= 0):
            raise ValueError(f"ridge must be finite and >= 0, got {self.ridge!r}")
        if not self.network_hidden or not all(_is_count(h) for h in self.network_hidden):
            raise ValueError(f"network_hidden must hold integers >= 1, got {self.network_hidden!r}")
        self._check_memory()

    def _check_memory(self) -> None:
        """d too big for memory: the families' own estimate (highdim.check_family_dim), then the
        largest cell's transitions (:func:`data_bytes`) against half the available memory."""
        for fam in (*self.problems, *self.network_problems):
            for d in (*self.dims, *(self.network_dims if fam in self.network_problems else ())):
                highdim.check_family_dim(fam, d, f"{fam}:d={d}")
        budget = int(MEMORY_FRACTION * available_memory())
        cells = [(n, d, False) for n in self.sizes for d in self.dims]
        if self.network_problems and self.network_methods:
            cells += [(n, d, "ds-dtd" in self.network_methods) for n in self.network_sizes for d in self.network_dims]
        for n, d, branch in cells:
            need = data_bytes(n, d, branch)
            if need > budget:
                raise ValueError(f"dims/sizes: N={n} transitions at d={d} need about {format_bytes(need)}, more than "
                                 f"half the available memory ({format_bytes(budget)}); lower N or d")

    @classmethod
    def quick(cls, **overrides) -> "DimensionConfig":
        """The demo/CI preset (about a minute on 2 quiet cores): both families at d ∈ {2, 10}, Δt = 0.1,
        N ∈ {10⁴, 10⁵}, 3 seeds, every closed-form method; TD and the mesh-free model at d = 2 on 2
        seeds with short fits."""
        kw = dict(dims=(2, 10), dts=(0.1,), sizes=(10_000, 100_000), seeds=3, network_methods=("td", "model-meshfree"),
                  network_dims=(2,), network_dts=(0.1,), network_sizes=(10_000,), network_seeds=2,
                  network_updates=300, network_batch=256, network_learning_rate=1e-2, network_hidden=(32, 32),
                  held_out=200, mc_rollouts=32)
        kw.update(overrides)
        return cls(**kw)

    def shared(self) -> dict:
        return asdict(self)


__all__ = ["CLOSED_FORM", "DimensionConfig", "METHODS", "Method", "NETWORK_KIND", "STUDY", "TARGET_ERROR",
           "data_bytes", "feature_work", "method", "quadratic_features"]
