"""What each critic loss's expected dynamics actually do, against Δt (issue 11, part 3).

The paper's Proposition 2 analyses V ← V + η(TV − V), which is naive-dTD's expected update; TD,
dTD and the other losses have their own expected-update operators. For every loss in the registry
(``rl.losses.LOSSES``: new losses appear here the moment they are registered), every problem and
every Δt, :func:`rl.expected.analyse` gives, with polynomial features and ν = the states
``fit_value`` trains on:

- ``rate``: the rate of the expected flow per unit of simulated time (one update of unit step per
  transition, loss in the paper's discrete units, Gram-preconditioned so that it does not depend
  on the basis; see :mod:`rl.expected`);
- ``eta_max`` (the largest stable step of expected SGD on θ) and ``contraction`` (e-folds per update
  at half of it, independent of the loss's scale);
- the fixed point's errors against V^π (relative, centred, h1 on ν), V^π the P2 FEM solution.

The Galerkin case: :func:`fem_features` builds the P1/P2 (Q1/Q2) tensor Lagrange basis of the FEM
solver's own mesh (``pde_solvers.fem.tensor_mesh``) as a feature map for the analyser; ``rl`` does
not import ``pde_solvers``, this module joins them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import jax.numpy as jnp
import numpy as np

import studies.figures  # noqa: F401  (sets the Agg backend before pyplot is imported)

import matplotlib.pyplot as plt  # noqa: E402

from hjb_toolkit import problems  # noqa: E402
from hjb_toolkit.domain import Box  # noqa: E402
from hjb_toolkit.io import save_figure  # noqa: E402
from pde_solvers.fem import tensor_mesh  # noqa: E402
from pde_solvers.reference import ExactReference, exact_reference  # noqa: E402
from rl import expected as E  # noqa: E402
from rl import losses as L  # noqa: E402
from studies.contract import format_value  # noqa: E402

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
    degree_1d: int = 6
    degree_2d: int = 4
    degree_3d: int = 2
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


def beta_for(name: str, beta: float) -> float | None:
    """``beta`` for the losses that take it, None for the others."""
    return beta if L.LOSSES[name].takes_beta else None


#: Half-width of truth()'s central differences, relative to the box's width per axis (far below a
#: cell: the derivative of the element a point lies in).
TRUTH_REL_STEP = 1e-6


def truth(problem, cells: int) -> ExactReference:
    """V^π (P2 FEM on the box) and its gradient (central differences of it, one-sided at the walls),
    as a :class:`pde_solvers.reference.ExactReference` (``exact``, ``exact_grad``)."""
    step = TRUTH_REL_STEP * np.asarray(problem.domain.widths, np.float64)
    return exact_reference(problem, cells, gradient_step=step)


def analyse_loss(problem, name: str, dt: float, features: E.FeatureMap, states: E.StateDistribution, beta: float,
                 exact=None, exact_grad=None) -> E.ExpectedDynamics:
    """:func:`rl.expected.analyse` of a registered loss, with β where it takes one."""
    return E.analyse(problem, name, dt, features, beta=beta_for(name, beta), states=states, exact=exact,
                     exact_grad=exact_grad)


def run_dynamics(config: DynamicsConfig, progress: Callable[[str], None] | None = print) -> list[dict]:
    """One row per problem × loss × Δt (the :meth:`rl.expected.ExpectedDynamics.summary` fields)."""
    config = config.validate()
    rows = []
    for pname in config.problems:
        problem = problems.get(pname)
        ref = truth(problem, config.truth_cells_for(problem.dim))
        features = E.polynomial_features(problem.domain, config.degree_for(problem.dim))
        for dt in config.dts:
            states = E.fit_states(problem, dt, seed=config.seed, max_points=config.max_points)
            for name in config.loss_names():
                t0 = time.perf_counter()
                r = analyse_loss(problem, name, dt, features, states, config.beta, ref.exact, ref.exact_grad)
                rows.append(dict(r.summary(), seconds=time.perf_counter() - t0))
                if progress:
                    progress(f"{pname:13s} {name:15s} Δt={dt:<6g} rate {r.rate:+.4g}  eta_max {r.eta_max:.3g}  "
                             f"relative {r.errors['relative']:.3g}  centred {r.errors['centred']:.3g}"
                             f"{'  null ' + str(r.null_dim) if r.null_dim else ''}")
    return rows


# ---------------------------------------------------------------------------------------------
# The FEM basis as features (the Galerkin case)


def _lagrange_1d(axis: np.ndarray, order: int) -> Callable:
    """x () → (p,) the P1 (p = cells + 1) or P2 (p = 2 cells + 1) Lagrange basis on the nodes ``axis``.

    P2 numbering along the axis: vertex k is 2k, the midpoint of cell e is 2e + 1.
    """
    x0, h, cells = float(axis[0]), float(axis[1] - axis[0]), axis.size - 1
    size = cells + 1 if order == 1 else 2 * cells + 1

    def basis(x):
        e = jnp.clip(jnp.floor((x - x0) / h), 0, cells - 1).astype(jnp.int32)
        t = (x - x0) / h - e
        if order == 1:
            idx, vals = jnp.stack([e, e + 1]), jnp.stack([1.0 - t, t])
        else:
            idx = jnp.stack([2 * e, 2 * e + 1, 2 * e + 2])
            vals = jnp.stack([(1.0 - t) * (1.0 - 2.0 * t), 4.0 * t * (1.0 - t), t * (2.0 * t - 1.0)])
        return jnp.zeros(size, x.dtype).at[idx].add(vals)

    return basis, size


def fem_features(box: Box, cells, order: int = 1) -> E.FeatureMap:
    """The P1/P2 (Q1/Q2 in 2-D/3-D) Lagrange basis of the FEM solver's tensor mesh of ``box``.

    The same nodes as ``pde_solvers.fem.tensor_mesh`` (so the same space as the Galerkin solve);
    the tensor product of the 1-D bases, flattened with the first axis slowest. Inside each cell
    the functions are smooth, so the dTD terms see their cell-wise derivatives; P1 has ∇²φ = 0 there,
    so the Taylor-expanded losses (naive-dTD, dTD) see no diffusion with P1 features at all.
    """
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    cells = tuple(int(c) for c in np.broadcast_to(np.asarray(cells), (box.dim,)))
    if any(c < 1 for c in cells):
        raise ValueError(f"cells must be >= 1 per axis, got {cells}")
    _, axes = tensor_mesh(box, cells)
    bases = [_lagrange_1d(np.asarray(ax), order) for ax in axes]

    def fn(s):
        out = bases[0][0](s[0])
        for d in range(1, box.dim):
            out = jnp.outer(out, bases[d][0](s[d])).reshape(-1)
        return out

    size = int(np.prod([b[1] for b in bases]))
    return E.FeatureMap(fn=fn, size=size, dim=box.dim, label=f"P{order} FEM basis, cells {cells}")


# ---------------------------------------------------------------------------------------------
# Outputs


_STYLES = {"td": ("k", "o"), "naive-dtd": ("tab:green", "s"), "dtd": ("tab:red", "^"),
           "beta-dtd": ("tab:purple", "v"), "beta-naive-dtd": ("tab:olive", "D")}


def _style(name: str, i: int):
    colors = ("tab:blue", "tab:orange", "tab:brown", "tab:pink", "tab:cyan", "tab:gray")
    return _STYLES.get(name, (colors[i % len(colors)], "x"))


def plot_dynamics(pname: str, rows: list[dict], path_stem) -> list:
    """Rate of the expected flow against Δt, and the fixed point's bias against Δt, one line per loss."""
    rs = [r for r in rows if r["problem"] == pname]
    fig, (ax_rate, ax_bias) = plt.subplots(1, 2, figsize=(10, 3.8), layout="constrained")
    for i, name in enumerate(dict.fromkeys(r["loss"] for r in rs)):
        sel = sorted((r for r in rs if r["loss"] == name), key=lambda r: r["dt"])
        dt = np.array([r["dt"] for r in sel])
        color, marker = _style(name, i)
        rate = np.array([r["rate"] for r in sel])
        ax_rate.loglog(dt, np.where(rate > 0, rate, np.nan), color=color, marker=marker, label=name)
        if np.any(rate <= 0):
            ax_rate.loglog(dt[rate <= 0], np.abs(rate[rate <= 0]), color=color, marker=marker, ls="none", mfc="none")
        ax_bias.loglog(dt, [r["error_relative"] for r in sel], color=color, marker=marker, label=f"{name} relative")
        ax_bias.loglog(dt, [r["error_centred"] for r in sel], color=color, marker=marker, ls=":", mfc="none")
    floor = sorted({(r["dt"], r["projection_relative"]) for r in rs})
    if floor:
        ax_bias.loglog([f[0] for f in floor], [f[1] for f in floor], color="0.6", lw=3, alpha=0.5,
                       label="best in the span (L²(ν) projection)")
    ax_rate.set_xlabel("Δt")
    ax_rate.set_ylabel("rate of the expected flow (1/simulated time)")
    ax_rate.set_title("rate: min Re eig(G⁻¹A)/Δt (hollow: |rate| of an unstable flow)", fontsize=9)
    ax_bias.set_xlabel("Δt")
    ax_bias.set_ylabel("fixed-point error against V^π on ν")
    ax_bias.set_title("bias: relative (solid), centred (dotted)", fontsize=9)
    for ax in (ax_rate, ax_bias):
        ax.grid(alpha=0.3, which="both")
    ax_rate.legend(fontsize=7)
    ax_bias.legend(fontsize=6)
    feats = rs[0]["features"] if rs else ""
    fig.suptitle(f"{pname}: expected dynamics of each critic loss ({feats}, ν = fit_value's states)")
    return save_figure(fig, path_stem)


def _cell(x) -> str:
    return format_value(x if isinstance(x, (str, bool)) else float(x), 3)


def dynamics_markdown(rows: list[dict]) -> list[str]:
    """The per-loss table for summary.md."""
    lines = ["## Per-loss expected dynamics (rl.expected)", "",
             "Exact expected semi-gradient Aθ − b of each registered loss (Gauss–Hermite in the increment, "
             "through the simulator's reflection), polynomial features, ν = the states fit_value trains on. "
             "rate = min Re eig(G⁻¹A)/Δt, per unit of simulated time with one unit-step update per transition "
             "(loss in the paper's discrete units); eta_max = largest stable step of expected SGD on θ; "
             "contraction = e-folds per update at eta_max/2; errors of the fixed point against the P2 FEM V^π on ν; "
             "null = dimension of A's null space (dTD: the level of V, which no gradient moves); floor = the "
             "relative error of the L²(ν) projection of V^π onto the features (what no loss can beat).", "",
             "| problem | loss | Δt | rate | eta_max | contraction | relative | centred | h1 | floor | null |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        beta = f" (β={r['beta']:g})" if r.get("beta") is not None else ""
        lines.append(f"| {r['problem']} | {r['loss']}{beta} | {_cell(r['dt'])} | {_cell(r['rate'])} | "
                     f"{_cell(r['eta_max'])} | {_cell(r['contraction'])} | {_cell(r['error_relative'])} | "
                     f"{_cell(r['error_centred'])} | {_cell(r['error_h1'])} | {_cell(r['projection_relative'])} | "
                     f"{r['null_dim']} |")
    return lines + [""]


__all__ = ["DTS", "DynamicsConfig", "analyse_loss", "beta_for", "dynamics_markdown", "fem_features",
           "plot_dynamics", "run_dynamics", "TRUTH_REL_STEP", "truth"]
