"""The result of a ground-truth solve: a value function V^π you can evaluate anywhere in the box."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from hjb_toolkit import Box, Coefficients


@dataclass(frozen=True, eq=False)
class ValueSolution:
    """A discrete solution of the fixed-policy HJB ``(γ − L)V = ρ̄`` on a box.

    Call it on points ``(m, n)`` to get V there, shape ``(m,)``, float64; points outside the box
    raise ``ValueError``.

    Fields:
      method: ``"fem"`` or ``"fd"``.
      problem: the :class:`hjb_toolkit.FixedPolicyProblem` that was solved.
      dofs: number of unknowns.
      cells: cells per axis, a tuple of length n.
      order: polynomial order of the FEM basis (1 or 2); 2 for FD (its consistency order).
      seconds: wall-clock timings, keys ``mesh``, ``assemble``, ``solve``, ``total`` (FEM adds the
        parts of ``assemble``: ``basis``, ``coefficients``, ``forms``).
      mesh: the skfem mesh (FEM) or the tuple of 1-D node coordinates per axis (FD).
      coeffs: the :class:`hjb_toolkit.Coefficients` the system was built from (quadrature points
        for FEM, grid nodes for FD).
      values: the solution vector (DOF values).
      info: solver details (e.g. ``solver``, ``iterations``, ``residual``).
    """

    method: str
    problem: Any
    dofs: int
    cells: tuple[int, ...]
    order: int
    seconds: dict
    mesh: Any
    coeffs: Any
    values: np.ndarray
    evaluate: Callable[[np.ndarray], np.ndarray] = field(repr=False)
    info: dict = field(default_factory=dict)

    @property
    def domain(self):
        return self.problem.domain

    def __call__(self, points) -> np.ndarray:
        """V at points (m, n) → (m,). Points must lie in the box (walls included)."""
        p = np.asarray(points, dtype=np.float64)
        n = self.problem.dim
        if p.ndim == 1 and n == 1:
            p = p[:, None]
        if p.ndim != 2 or p.shape[1] != n:
            raise ValueError(f"points must have shape (m, {n}), got {np.shape(points)}")
        box = self.problem.domain
        tol = 1e-9 * float(np.max(box.widths))
        inside = box.contains(p, atol=tol)
        if not np.all(inside):
            i = int(np.flatnonzero(~inside)[0])
            raise ValueError(f"points must lie in the box {box!r}; point {i} = {p[i].tolist()} is outside")
        if p.shape[0] == 0:
            return np.zeros(0)
        p = np.clip(p, box.lower, box.upper)
        return np.asarray(self.evaluate(p), dtype=np.float64).reshape(-1)

    def __repr__(self) -> str:
        return (f"ValueSolution(method={self.method!r}, problem={getattr(self.problem, 'name', None)!r}, "
                f"dofs={self.dofs}, cells={self.cells}, order={self.order}, "
                f"total={self.seconds.get('total', float('nan')):.3g}s)")


def check_box_problem(problem):
    """The problem's domain must be a bounded :class:`hjb_toolkit.Box`; returns it."""
    domain = getattr(problem, "domain", None)
    if not isinstance(domain, Box):
        raise ValueError(f"problem.domain must be a bounded Box (the solvers discretise a box with reflecting "
                         f"walls), got {domain!r}; put the problem on a Box first")
    return domain


def check_cells(cells, dim: int) -> tuple[int, ...]:
    """``cells``: an int ≥ 1 (cells per axis) or a sequence of ``dim`` such ints → tuple of length dim."""
    seq = (cells,) * dim if np.ndim(cells) == 0 else tuple(cells)
    if len(seq) != dim:
        raise ValueError(f"cells must be an int or a sequence of {dim} ints (one per axis), got {cells!r}")
    out = []
    for c in seq:
        if isinstance(c, (bool, np.bool_)) or not isinstance(c, (int, np.integer)):
            raise ValueError(f"cells must be integers >= 1 (cells per axis), got {cells!r}")
        if c < 1:
            raise ValueError(f"cells must be >= 1 in every axis (cells per axis), got {cells!r}")
        out.append(int(c))
    return tuple(out)


COEFFICIENT_BLOCK = 1 << 15
"""Points per call of the problem's jitted coefficient evaluator (see :func:`evaluate_coefficients`)."""


def evaluate_coefficients(problem, points: np.ndarray, block: int = COEFFICIENT_BLOCK, threads: int = 2):
    """``problem.coefficients(points, check=True)``, evaluated in blocks of a fixed size.

    The problem's evaluator is jitted and recompiles for every new number of points (≈ 0.2–1 s
    each). Feeding it blocks of exactly ``block`` points (the last one padded with copies of the
    first point) means one compilation per problem, whatever the mesh, at the cost of evaluating
    at most ``block − 1`` padding points. Blocks are evaluated on ``threads`` threads.
    """
    points = np.asarray(points, dtype=np.float64)
    m, n = points.shape
    out = {"drift": np.empty((m, n)), "diffusion": np.empty((m, n, n)), "div_diffusion": np.empty((m, n)),
           "reward_rate": np.empty(m)}

    def fill(start: int) -> None:
        chunk = points[start:start + block]
        k = chunk.shape[0]
        if k < block:
            chunk = np.concatenate([chunk, np.broadcast_to(points[:1], (block - k, n))])
        c = problem.coefficients(chunk, check=True)
        for name, arr in out.items():
            arr[start:start + k] = getattr(c, name)[:k]

    starts = range(0, m, block)
    if len(starts) > 1 and threads > 1:  # XLA and LAPACK release the GIL: blocks run in parallel
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(fill, starts))
    else:
        for start in starts:
            fill(start)
    return Coefficients(points=points, **out)


__all__ = ["ValueSolution", "check_box_problem", "check_cells", "evaluate_coefficients"]
