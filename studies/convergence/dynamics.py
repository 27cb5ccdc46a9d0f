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

import time
from typing import Callable

import jax.numpy as jnp
import numpy as np

from hjb_toolkit import problems
from hjb_toolkit.domain import Box
from pde_solvers.fem import tensor_mesh
from pde_solvers.reference import ExactReference, exact_reference
from rl import expected as E
from rl import losses as L
from studies.convergence.config import DynamicsConfig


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


__all__ = ["analyse_loss", "beta_for", "fem_features", "run_dynamics", "truth", "TRUTH_REL_STEP"]
