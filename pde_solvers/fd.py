"""Finite differences for the fixed-policy HJB: an independent cross-check of the FEM.

The equation is discretised in its non-divergence form (no div D, no integration by parts, so
it shares nothing with the weak form but the problem's coefficients):

    γV − μ̄·∇V − ½ Σ_i D_ii ∂_iiV − Σ_{i<j} D_ij ∂_ijV = ρ̄

at every node of the uniform vertex grid (walls included), with second-order central
differences

    ∂_iV ≈ (V_{+i} − V_{−i}) / 2h_i,   ∂_iiV ≈ (V_{+i} − 2V + V_{−i}) / h_i²,
    ∂_ijV ≈ (V_{+i+j} − V_{+i−j} − V_{−i+j} + V_{−i−j}) / 4h_ih_j.

Reflecting walls use ghost points mirrored through the wall, V_{−1} = V_{+1} (second order
for ∂V/∂n = 0): a stencil entry outside the box is folded back onto its mirror image. This is
the boundary condition n·(D∇V) = 0 exactly when D is diagonal at the walls. For a non-diagonal
D at a wall the conormal condition is D_nn∂_nV + Σ_t D_nt∂_tV = 0, which the mirror does not
impose (it imposes ∂_nV = 0 and makes the mixed derivative vanish on the wall): the FD solution
then differs from the FEM (which imposes the conormal condition naturally) in a boundary layer,
and :func:`solve_fd` warns and reports the size of the off-diagonal part in ``info``.

The discrete solution is interpolated by a cubic spline through the nodes (``scipy.ndimage``,
mirror extension at the walls, matching the even reflection of the ghost points). The spline's
O(h⁴) interpolation error is below the O(h²) error of the scheme, so comparisons off the grid
measure the scheme, not the interpolation (linear interpolation would add an O(h²) term of the
same order). Grids with fewer than 4 nodes on an axis fall back to linear interpolation.
"""

from __future__ import annotations

import itertools
import time
import warnings

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from pde_solvers.fem import solve_linear
from pde_solvers.solution import ValueSolution, check_box_problem, check_cells, evaluate_coefficients

WALL_OFFDIAGONAL_TOL = 1e-8
"""Relative size |D_nt|/√(D_nn D_tt) at a wall above which :func:`solve_fd` warns that its
mirror boundary is not the conormal condition."""


def grid_axes(box, cells: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    """Node coordinates per axis: ``cells[d] + 1`` uniformly spaced nodes, walls included."""
    return tuple(np.linspace(lo, hi, c + 1) for lo, hi, c in zip(box.lower, box.upper, cells))


def _mirror(j: np.ndarray, last: int) -> np.ndarray:
    """Fold indices −1 → 1 and last + 1 → last − 1 (the ghost point is the mirror image)."""
    j = np.where(j < 0, -j, j)
    return np.where(j > last, 2 * last - j, j)


def assemble_fd(problem, cells) -> tuple[sp.csr_matrix, np.ndarray, tuple, object]:
    """The FD system ``A V = ρ̄`` on the vertex grid.

    Returns ``(A, rhs, axes, coeffs)``: A (N, N) CSR, rhs (N,), nodes in C order of the grid
    ``np.meshgrid(*axes, indexing="ij")``, coeffs at the nodes.
    """
    box = check_box_problem(problem)
    cells = check_cells(cells, box.dim)
    n = box.dim
    axes = grid_axes(box, cells)
    h = np.array([ax[1] - ax[0] for ax in axes])
    shape = tuple(c + 1 for c in cells)
    grids = np.meshgrid(*axes, indexing="ij")
    nodes = np.stack([g.ravel() for g in grids], axis=-1)
    c = evaluate_coefficients(problem, nodes)
    mu, d = c.drift, c.diffusion
    index = np.indices(shape).reshape(n, -1)  # (n, N) multi-index of every node
    rows, cols, vals = [], [], []

    def add(offset: dict, coef: np.ndarray) -> None:
        j = index.copy()
        for axis, step in offset.items():
            j[axis] = _mirror(j[axis] + step, cells[axis])
        rows.append(np.arange(nodes.shape[0]))
        cols.append(np.ravel_multi_index(tuple(j), shape))
        vals.append(coef)

    add({}, problem.discount_rate + np.einsum("mii->m", d / (h * h)[None, :, None]))
    for i in range(n):
        for s in (-1, 1):
            add({i: s}, -0.5 * d[:, i, i] / h[i] ** 2 - s * mu[:, i] / (2 * h[i]))
    for i, j in itertools.combinations(range(n), 2):
        for si, sj in itertools.product((-1, 1), repeat=2):
            add({i: si, j: sj}, -d[:, i, j] * si * sj / (4 * h[i] * h[j]))
    size = nodes.shape[0]
    A = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(size, size)).tocsr()
    return A, c.reward_rate.copy(), axes, c


def _wall_offdiagonal(coeffs, axes) -> float:
    """max over wall nodes and tangential t of |D_nt| / √(D_nn D_tt), n the wall's normal axis."""
    n = len(axes)
    if n == 1:
        return 0.0
    p, d = coeffs.points, coeffs.diffusion
    worst = 0.0
    for a in range(n):
        on_wall = np.isclose(p[:, a], axes[a][0]) | np.isclose(p[:, a], axes[a][-1])
        for t in range(n):
            if t != a and on_wall.any():
                ratio = np.abs(d[on_wall, a, t]) / np.sqrt(d[on_wall, a, a] * d[on_wall, t, t])
                worst = max(worst, float(ratio.max()))
    return worst


def fd_evaluator(axes, values: np.ndarray):
    """``points (m, n) -> (m,)``: cubic-spline (mirror-extended) interpolation of nodal values."""
    grid = values.reshape(tuple(ax.size for ax in axes))
    order = 3 if min(ax.size for ax in axes) >= 4 else 1
    spline = ndimage.spline_filter(grid, order=order, mode="mirror") if order > 1 else grid
    lower = np.array([ax[0] for ax in axes])
    step = np.array([ax[1] - ax[0] for ax in axes])

    def evaluate(points: np.ndarray) -> np.ndarray:
        coords = ((points - lower) / step).T
        return ndimage.map_coordinates(spline, coords, order=order, mode="mirror", prefilter=False)

    return evaluate


def solve_fd(problem, cells, solver: str = "auto") -> ValueSolution:
    """Solve ``(γ − L)V = ρ̄`` with reflecting walls by second-order central finite differences.

    Args:
      problem: a :class:`hjb_toolkit.FixedPolicyProblem` on a :class:`hjb_toolkit.Box`.
      cells: cells per axis (an int ≥ 1 or a tuple of n ints); the grid has cells + 1 nodes per axis.
      solver: as for :func:`pde_solvers.solve_fem` (``"auto"``, ``"direct"``, ``"amg"``).

    Returns:
      A :class:`ValueSolution` (``method="fd"``, ``order=2``, ``mesh`` = node coordinates per axis).
    """
    t0 = time.perf_counter()
    A, rhs, axes, coeffs = assemble_fd(problem, cells)
    t1 = time.perf_counter()
    values, info = solve_linear(A, rhs, solver, dim=problem.dim)
    t2 = time.perf_counter()
    info["wall_offdiagonal"] = _wall_offdiagonal(coeffs, axes)
    if info["wall_offdiagonal"] > WALL_OFFDIAGONAL_TOL:
        warnings.warn(f"solve_fd: D is not diagonal at the walls (|D_nt|/sqrt(D_nn D_tt) up to "
                      f"{info['wall_offdiagonal']:.2g}); the mirror boundary imposes dV/dn = 0, not the "
                      f"conormal condition n·(D∇V) = 0, so expect a boundary-layer difference from "
                      f"the FEM near the walls", RuntimeWarning, stacklevel=2)
    seconds = {"mesh": 0.0, "assemble": t1 - t0, "solve": t2 - t1, "total": t2 - t0}
    return ValueSolution(method="fd", problem=problem, dofs=int(values.size), cells=tuple(ax.size - 1 for ax in axes),
                         order=2, seconds=seconds, mesh=axes, coeffs=coeffs, values=values,
                         evaluate=fd_evaluator(axes, values), info=info)


__all__ = ["solve_fd", "assemble_fd", "grid_axes", "fd_evaluator"]
