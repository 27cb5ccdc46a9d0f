"""The constants of the paper's convergence theory (paper §4.2, appendix A.3; DESIGN.md §2).

For the fixed-policy problem on a box S with averaged drift μ̄ and diffusion D:

    α = inf_{s∈S} λ_min(D(s))                                 (uniform ellipticity)
    b = sup_{s∈S} ‖μ̄(s)‖₂ + ½ sup_{s∈S} ‖div D(s)‖₂          ((div D)_j = Σ_i ∂_i D^{ij})
    coercivity of the bilinear form needs γ > b²/α (the threshold),
    c = min(γ − b²/α, α/4),       paper_rate λ = c/γ:  ‖V(t) − V^π‖_{L²} ≤ e^{−λt}‖V(0) − V^π‖.

``l2_bound_rate = (γ − b²/α)/γ`` is the rate the same energy estimate gives before the min with
α/4. These are reported exactly as the paper defines them; DESIGN.md §2 explains why the true
asymptotic rate of the idealised dynamics is 1 regardless.

How sup/inf over the box are taken (recorded in ``Coercivity.method``): the three functions
λ_min(D(s)), ‖μ̄(s)‖₂ and ‖div D(s)‖₂ are evaluated on a dense tensor grid of the box (walls
included), then each is refined by L-BFGS-B (bounds = the box, finite-difference gradients,
because λ_min is not differentiable where eigenvalues cross) started from its best few grid
points; the best value found is kept. This is a numerical sup/inf: exact for constant or
monotone coefficients (the extremum is on the grid), accurate to the optimiser's tolerance at
interior smooth extrema, and could in principle miss a narrow extremum between grid points.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from hjb_toolkit.domain import Box
from hjb_toolkit.problem import FixedPolicyProblem, check_discount_rate


@dataclass(frozen=True)
class Coercivity:
    """The paper's constants for one problem (see the module docstring for the definitions)."""

    alpha: float  # inf_s λ_min(D(s))
    mu_sup: float  # sup_s ‖μ̄(s)‖₂
    div_sup: float  # sup_s ‖div D(s)‖₂
    b: float  # mu_sup + div_sup / 2
    threshold: float  # b² / α: coercivity needs discount_rate > threshold
    discount_rate: float  # γ
    c: float  # min(γ − b²/α, α/4); may be ≤ 0 (then the paper's bound says nothing)
    paper_rate: float  # c / γ
    l2_bound_rate: float  # (γ − b²/α) / γ
    condition_holds: bool  # γ > b²/α
    method: str  # how sup/inf over the box were taken

    @classmethod
    def from_bounds(cls, alpha: float, mu_sup: float, div_sup: float, discount_rate: float,
                    method: str) -> "Coercivity":
        """The paper's constants from α, sup‖μ̄‖, sup‖div D‖ and γ (appendix A.3)."""
        b = mu_sup + 0.5 * div_sup
        undetermined = dict(c=math.nan, paper_rate=math.nan, l2_bound_rate=math.nan, condition_holds=False)
        return cls(alpha=alpha, mu_sup=mu_sup, div_sup=div_sup, b=b, threshold=b * b / alpha,
                   discount_rate=discount_rate, method=method, **undetermined).at(discount_rate)

    def at(self, discount_rate: float) -> "Coercivity":
        """The same problem's constants at another γ: α, b and b²/α do not depend on γ, so no
        sup/inf over the box is recomputed; c = min(γ − b²/α, α/4), c/γ, (γ − b²/α)/γ and the
        condition are."""
        g = check_discount_rate(discount_rate)
        c = min(g - self.threshold, self.alpha / 4.0)
        return dataclasses.replace(self, discount_rate=g, c=c, paper_rate=c / g,
                                   l2_bound_rate=(g - self.threshold) / g, condition_holds=bool(g > self.threshold))


def _grid_points(box: Box, max_points: int) -> np.ndarray:
    per_axis = int(np.clip(np.floor(max_points ** (1.0 / box.dim)), 2, 513))
    return box.grid(per_axis)


def _pointwise_quantities(problem: FixedPolicyProblem, points: np.ndarray) -> np.ndarray:
    """(m, 3) columns λ_min(D), ‖μ̄‖₂, ‖div D‖₂ at the points."""
    co = problem.coefficients(points, check=False)
    lam = np.linalg.eigvalsh(0.5 * (co.diffusion + np.swapaxes(co.diffusion, 1, 2)))[:, 0]
    return np.stack([lam, np.linalg.norm(co.drift, axis=1), np.linalg.norm(co.div_diffusion, axis=1)], axis=1)


def coercivity(problem: FixedPolicyProblem, points=None, *, max_grid_points: int = 4096,
               refine: bool = True, n_starts: int = 3) -> Coercivity:
    """α, b, c, the threshold b²/α and the paper's rate c/γ for ``problem`` on its box.

    Args:
      problem: a :class:`FixedPolicyProblem` on a :class:`Box`.
      points: optional (m, n) points replacing the default grid (≈ ``max_grid_points`` points,
        walls included) for the first stage.
      max_grid_points: size of the default grid.
      refine: refine each extremum by L-BFGS-B inside the box from the best ``n_starts`` points.

    Raises:
      ValueError: for a problem on RealSpace (the sup of ‖μ̄‖ is infinite for a linear drift; the
        constants need a bounded box), or points of the wrong shape.
    """
    if not isinstance(problem, FixedPolicyProblem):
        raise TypeError(f"problem must be a FixedPolicyProblem, got {type(problem).__name__}")
    box = problem.domain
    if not isinstance(box, Box):
        raise ValueError("coercivity: the problem's domain must be a bounded Box (the sup/inf in the paper's "
                         f"constants are over the box), got {box!r}")
    if points is None:
        pts = _grid_points(box, max_grid_points)
        method = f"grid of {len(pts)} points ({round(len(pts) ** (1 / box.dim))}^{box.dim}, walls included)"
    else:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != box.dim:
            raise ValueError(f"points must have shape (m, {box.dim}), got {pts.shape}")
        method = f"{len(pts)} given points"
    q = _pointwise_quantities(problem, pts)
    # sign: minimise λ_min, maximise the two norms
    signs = np.array([1.0, -1.0, -1.0])
    best = (signs * q).min(axis=0)
    if refine:
        best = _refine(problem, box, pts, q, signs, best, n_starts)
        method += f" + L-BFGS-B in the box (finite-difference gradients) from the best {n_starts} grid points"
    alpha, mu_sup, div_sup = float(best[0]), float(-best[1]), float(-best[2])
    if alpha <= 0:
        raise ValueError(f"coercivity: D is not uniformly elliptic on the box (inf λ_min(D) = {alpha:.3g} ≤ 0)")
    return Coercivity.from_bounds(alpha, mu_sup, div_sup, problem.discount_rate, method)


def _refine(problem, box, pts, q, signs, best, n_starts) -> np.ndarray:
    best = best.copy()
    bounds = list(zip(box.lower, box.upper))
    for j in range(3):
        def f(s, j=j):
            return float(signs[j] * _pointwise_quantities(problem, s[None])[0, j])

        order = np.argsort(signs[j] * q[:, j])
        starts, seen = [], set()
        for i in order:
            key = tuple(np.round(pts[i], 12))
            if key not in seen:
                seen.add(key)
                starts.append(pts[i])
            if len(starts) == n_starts:
                break
        for x0 in starts:
            res = minimize(f, x0, method="L-BFGS-B", bounds=bounds, options={"maxiter": 200})
            if np.isfinite(res.fun) and box.contains(res.x[None])[0]:
                best[j] = min(best[j], res.fun)
    return best


def require_coercive(problem: FixedPolicyProblem, **kwargs) -> Coercivity:
    """Return :func:`coercivity` of ``problem``, raising ``ValueError`` unless the paper's condition
    γ > b²/α holds (for callers whose guarantee needs it)."""
    co = coercivity(problem, **kwargs)
    if not co.condition_holds:
        raise ValueError(f"discount_rate γ={co.discount_rate:.6g} must exceed the coercivity threshold "
                         f"b²/α={co.threshold:.6g} (α={co.alpha:.4g}, b={co.b:.4g}; paper §4.2)")
    return co


__all__ = ["Coercivity", "coercivity", "require_coercive"]
