"""How fast the idealised dynamics ∂V/∂t = TV − V really converge, next to the paper's bound.

The paper (Proposition 2, appendix A.3) proves ‖V(t) − V^π‖_{L²} ≤ e^{−λt}‖V(0) − V^π‖_{L²} with
λ = c/γ, c = min(γ − b²/α, α/4), under the condition γ > b²/α. The error e = V − V^π obeys
∂e/∂t = −(1/γ)(γ − L)e, so e(t) = e^{−t}·e^{(t/γ)L}e(0): since e^{sL} is a Markov semigroup and
L1 = 0 (constant functions are invariant), the asymptotic rate is exactly 1 for every γ > 0,
whatever the paper's condition says (DESIGN.md §2–3). This module measures that on the Galerkin
discretisation of the same bilinear form B (``pde_solvers.assemble_fem``):

    M de/dt = −(1/γ) K e,    K = the matrix of B (row = test function), M = the mass matrix.

Four rates, all divided by γ so that they are rates in the time t of ∂V/∂t = TV − V:

- ``paper_rate`` c/γ and ``l2_bound_rate`` (γ − b²/α)/γ from :func:`hjb_toolkit.theory.coercivity`;
- ``numerical_abscissa`` ω = min eig(½(K + Kᵀ), M)/γ: the exact worst-case *instantaneous* decay
  rate of ‖e‖_M, since d/dt ½‖e‖²_M = −eᵀKe/γ = −eᵀ½(K + Kᵀ)e/γ ≤ −ω‖e‖²_M, hence
  ‖e(t)‖_M ≤ e^{−ωt}‖e(0)‖_M (the discrete analogue of the paper's Grönwall step);
- ``spectral_abscissa`` min Re λ over K x = λ M x, divided by γ: the asymptotic rate;
- ``empirical_rate``: the fitted late-time slope of −log‖e(t)‖_M from integrating the dynamics
  (an L-stable second-order SDIRK scheme, :func:`integrate_error`).

The ordering, and why it holds:

- ``paper_rate ≤ l2_bound_rate``: c ≤ γ − b²/α by definition of c.
- ``l2_bound_rate ≤ numerical_abscissa``: pointwise, ½∇VᵀD∇V + (w·∇V)V ≥ −|w|²V²/(2α) with
  w = −μ̄ + ½ div D, |w| ≤ b, so B(V, V) ≥ (γ − b²/(2α))‖V‖² for every V in H¹, and hence for every
  V in the finite-element subspace: the Galerkin Rayleigh quotient is bounded by the same constant
  (with a factor 2 to spare over the paper's b²/α).
- ``numerical_abscissa ≤ spectral_abscissa``: for an eigenpair K x = λ M x,
  Re λ = x*½(K + Kᵀ)x / x*Mx ≥ ω γ.
- ``spectral_abscissa ≤ 1``: K1 = γM1 exactly (every term of B but γ∫Vv differentiates the trial
  function), so λ = γ is an eigenvalue; ω ≤ 1 likewise (the Rayleigh quotient at 1 is γ).
- ``empirical_rate`` → ``spectral_abscissa`` as the fit window moves to late times, for an initial
  error with a component along the slowest mode; over a finite window it can differ by the
  contamination of the next modes (and, for non-normal K, be a little below), so it is compared
  within a tolerance, not as a strict inequality.

The eigensolvers are :mod:`pde_solvers.spectrum`; the explicit iteration V_{k+1} = V_k + η(TV_k − V_k)
and its largest stable step are :mod:`pde_solvers.step_bound` (its names are re-exported here).

References:
  Paper, Proposition 2 and appendix A.3 (coercivity of B and the Grönwall argument).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse.linalg as spla

from hjb_toolkit.checks import check_positive_real
from hjb_toolkit.problem import check_discount_rate
from hjb_toolkit.theory import coercivity as _coercivity
from pde_solvers.fem import assemble_fem, mesh_size
from pde_solvers.spectrum import (_check_matrices, _check_n_eigs, _check_positive_int,
                                  _dense_standard, _use_dense, spectrum, symmetric_spectrum, top_spectrum)

# ---------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True, eq=False)
class ConvergenceRates:
    """Rates of ∂V/∂t = TV − V on one discretisation (all rates divided by γ).

    Fields (arrays are float64 NumPy):
      problem: the problem's name (None for bare matrices).
      discount_rate: γ.
      cells, order, dofs, h: the mesh (cells, order and h are None for bare matrices).
      paper_rate: c/γ, c = min(γ − b²/α, α/4) (≤ 0 when the paper's condition fails; NaN
        without coercivity constants).
      l2_bound_rate: (γ − b²/α)/γ, the paper's L² estimate without the H¹ cap α/4.
      paper_condition_holds: γ > b²/α (None without coercivity constants).
      threshold: b²/α (NaN without coercivity constants).
      numerical_abscissa: min eig(½(K + Kᵀ), M)/γ, the worst-case instantaneous decay rate of ‖e‖_M.
      spectral_abscissa: min Re eig(K, M)/γ, the asymptotic decay rate.
      empirical_rate: fitted decay rate of ‖e(t)‖_M over ``fit_window`` (see ``trajectory_start``).
      eigenvalues: (k,) complex, the computed eigenvalues of (K, M)/γ with the smallest real parts,
        ascending real part.
      symmetric_eigenvalues: (k,) the smallest eigenvalues of (½(K + Kᵀ), M)/γ, ascending.
      times: (steps + 1,) the time grid of the integration, t_j = j·t_final/steps.
      error: (steps + 1,) ‖V(t_j) − V^π‖_M along the trajectory.
      envelope: (steps + 1,) max over ``n_random`` random initial errors of ‖e(t_j)‖_M/‖e(0)‖_M (a
        sampled lower estimate of the worst case ‖exp(−tM⁻¹K/γ)‖_M ≤ e^{−ω t}); NaN with n_random=0.
      trajectory_start: what V(0) was: "zero" (V(0) = 0, the error is −V^π) or "random" (no load).
      fit_window: (t_start, t_end) of the empirical fit.
      t_final, steps: the integration window and its number of (SDIRK) time steps.
      n_random, seed: the random initial errors of the envelope.
      seconds: wall time per phase (assemble, coercivity, eig, integrate, total).
    """

    problem: str | None
    discount_rate: float
    cells: Any
    order: int | None
    dofs: int
    h: float | None
    paper_rate: float
    l2_bound_rate: float
    paper_condition_holds: bool | None
    threshold: float
    numerical_abscissa: float
    spectral_abscissa: float
    empirical_rate: float
    eigenvalues: np.ndarray
    symmetric_eigenvalues: np.ndarray
    times: np.ndarray
    error: np.ndarray
    envelope: np.ndarray
    trajectory_start: str
    fit_window: tuple[float, float]
    t_final: float
    steps: int
    n_random: int
    seed: int
    seconds: dict = field(default_factory=dict)

    @property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(t, ‖V(t) − V^π‖_M), for plotting."""
        return self.times, self.error

    @property
    def ratio_empirical_to_paper(self) -> float:
        """empirical_rate / paper_rate (NaN where the paper gives no positive rate)."""
        return self.empirical_rate / self.paper_rate if self.paper_rate > 0 else float("nan")

    @property
    def structural_rate(self) -> float:
        """The asymptotic rate (spectral abscissa): 1 by structure (the constant mode, L1 = 0), so
        measuring it checks the discretisation (K1 = γM1), not the paper."""
        return self.spectral_abscissa

    @property
    def shape_rate(self) -> float:
        """Re of the second eigenvalue of (K, M)/γ: the asymptotic rate of every error with no
        component along the slowest (constant) mode, i.e. of the shape of V. NaN if only one was computed."""
        return float(self.eigenvalues[1].real) if self.eigenvalues.size > 1 else float("nan")

    @property
    def verdict(self) -> str | None:
        """:func:`bound_verdict` of this row (None without the paper's constants)."""
        if self.paper_condition_holds is None:
            return None
        return bound_verdict(self.paper_rate, self.paper_condition_holds, self.numerical_abscissa)

    @property
    def tightness(self) -> float:
        """ω/(c/γ) where the paper's condition holds (≥ 1 when its bound holds; 1 would be tight), else NaN."""
        return bound_tightness(self.paper_rate, self.paper_condition_holds, self.numerical_abscissa)

    @property
    def errors_grow(self) -> bool:
        """ω < 0: some initial error grows in L²(M) at first (possible only where the condition fails)."""
        return bool(self.numerical_abscissa < 0.0)

    def summary(self) -> dict:
        """The scalar fields, JSON-ready (the field names of issue 3)."""
        return {
            "problem": self.problem,
            "discount_rate": self.discount_rate,
            "cells": self.cells,
            "order": self.order,
            "dofs": self.dofs,
            "h": self.h,
            "paper_rate": self.paper_rate,
            "l2_bound_rate": self.l2_bound_rate,
            "numerical_abscissa": self.numerical_abscissa,
            "spectral_abscissa": self.spectral_abscissa,
            "empirical_rate": self.empirical_rate,
            "paper_condition_holds": self.paper_condition_holds,
            "threshold": self.threshold,
            "ratio_empirical_to_paper": self.ratio_empirical_to_paper,
            "structural_rate": self.structural_rate,
            "shape_rate": self.shape_rate,
            "verdict": self.verdict,
            "tightness": self.tightness,
            "errors_grow": self.errors_grow,
            "fit_window": list(self.fit_window),
            "trajectory_start": self.trajectory_start,
            "t_final": self.t_final,
            "steps": self.steps,
            "n_random": self.n_random,
            "seed": self.seed,
            "envelope_max": float(np.nanmax(self.envelope)) if np.isfinite(self.envelope).any() else float("nan"),
        }

    def to_dict(self) -> dict:
        """Every field, JSON-ready: the summary plus the spectra, the trajectory and the envelope."""
        d = self.summary()
        d["eigenvalues"] = {"real": self.eigenvalues.real, "imag": self.eigenvalues.imag}
        d["symmetric_eigenvalues"] = self.symmetric_eigenvalues
        d["trajectory"] = {"t": self.times, "error": self.error, "envelope": self.envelope}
        d["seconds"] = self.seconds
        return d


# ---------------------------------------------------------------------------------------------
# The paper's bound judged by the numerical abscissa

VERDICTS = ("bound holds", "bound fails", "condition fails")
_VERDICT_RTOL = 1e-9
"""c/γ ≤ ω is checked up to this relative round-off of the eigen-solver."""


def bound_verdict(paper_rate: float, condition_holds: bool | None, numerical_abscissa: float) -> str:
    """Whether the paper's bound ‖e(t)‖ ≤ e^{−(c/γ)t}‖e(0)‖ holds on this discretisation.

    The bound has prefactor 1 and holds for all t, so it holds for every initial error iff
    c/γ ≤ ω, the numerical abscissa (the worst-case instantaneous L²(M) rate: ‖exp(−tA)‖_M ≤ e^{−ωt}
    with equality to first order at t = 0). On a Galerkin subspace ω_h ≥ ω of the operator, so
    "bound fails" here would refute the theorem, while "bound holds" is what it predicts.

    Returns one of :data:`VERDICTS`: "condition fails" where γ ≤ b²/α (the paper claims nothing),
    else "bound holds" iff c/γ ≤ ω (up to round-off), else "bound fails". ``condition_holds=None``
    (no coercivity constants) raises ``ValueError``.
    """
    if condition_holds is None:
        raise ValueError("condition_holds is None: the paper's constants (coercivity) are needed for a verdict")
    if not condition_holds:
        return "condition fails"
    return "bound holds" if paper_rate <= numerical_abscissa + _VERDICT_RTOL * max(1.0, abs(numerical_abscissa)) \
        else "bound fails"


def bound_tightness(paper_rate: float, condition_holds: bool | None, numerical_abscissa: float) -> float:
    """ω/(c/γ) where the condition holds (the factor by which the bound's rate could be larger), else NaN."""
    if not condition_holds or not paper_rate > 0:
        return float("nan")
    return float(numerical_abscissa / paper_rate)


_WORST_CASE_MAX_DOFS = 1500


def worst_case_decay(K, M, discount_rate: float, times) -> np.ndarray:
    """sup_{e(0)} ‖e(t)‖_M/‖e(0)‖_M = ‖exp(−tA)‖_M, A = M⁻¹K/γ, at each t of ``times`` (ascending, ≥ 0).

    With M = LLᵀ, ‖exp(−tA)‖_M = ‖exp(−tB)‖₂ for B = L⁻¹KL⁻ᵀ/γ. The times must be equally spaced
    from 0 (t_j = jτ): exp(−τB) is formed once (``scipy.linalg.expm``) and powered. Dense, so for
    small meshes only (at most 1500 DOFs).

    The curve starts at 1 with slope −ω (the numerical abscissa) and decays like e^{−(spectral
    abscissa)·t} late; ≤ e^{−ωt} throughout.
    """
    g = check_discount_rate(discount_rate)
    K, M = _check_matrices(K, M)
    n = K.shape[0]
    if n > _WORST_CASE_MAX_DOFS:
        raise ValueError(f"worst_case_decay is dense: dofs={n} exceeds {_WORST_CASE_MAX_DOFS}; use a coarser mesh")
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if t.size < 2 or t[0] != 0.0 or np.any(~np.isfinite(t)):
        raise ValueError("times must start at 0 and hold at least 2 finite, equally spaced values")
    tau = t[1] - t[0]
    if tau <= 0 or not np.allclose(np.diff(t), tau, rtol=1e-9, atol=0.0):
        raise ValueError("times must be equally spaced and ascending (t_j = j·τ)")
    B = _dense_standard(K / g, M)
    step = sla.expm(-tau * B)
    powers = [np.eye(n)]
    for _ in range(1, t.size):
        powers.append(step @ powers[-1])
    # One batched SVD: per-matrix LAPACK calls were measured 3–5× slower on a loaded 2-core machine
    # (BLAS threads oversubscribed), and the SVDs, not the products, dominate.
    return np.linalg.svd(np.stack(powers), compute_uv=False)[:, 0]


# ---------------------------------------------------------------------------------------------
# Time integration


_SDIRK_GAMMA = 1.0 - math.sqrt(0.5)
"""Alexander's two-stage SDIRK: L-stable, second order, stiffly accurate, one matrix for both stages."""


def sdirk_factor(x):
    """The per-step amplification R(−x) of the scheme for a mode of rate λ, x = τλ:
    R(−x) = (1 − (1 − 2g)x)/(1 + gx)², g = 1 − 1/√2 (→ 0 as x → ∞: L-stable)."""
    g = _SDIRK_GAMMA
    return (1.0 - (1.0 - 2.0 * g) * x) / (1.0 + g * x) ** 2


def integrate_error(K, M, discount_rate: float, initial_errors, t_final: float, steps: int):
    """Integrate M de/dt = −(1/γ) K e with ``steps`` equal steps of an L-stable SDIRK scheme.

    The scheme is Alexander's two-stage SDIRK (second order, L-stable: a mode of rate λ is damped by
    :func:`sdirk_factor` (τλ) per step, which → 0 for stiff modes, so none lingers; Crank–Nicolson's
    factor → −1 would give a false late-time rate). Implicit Euler is L-stable too, but first order:
    its rate for the slowest mode is log(1 + τ)/τ (0.976 at τ = 0.05), which bends a trajectory
    plotted over t ~ 100 visibly away from e^{−t}; here the rate is accurate to ~τ²/6·λ³ (1.6e-3 at
    τ = 0.2). Each column is renormalised every step and its log-norm accumulated, so the result
    neither underflows nor loses digits: the scheme is linear, so this is exact.

    Integrating the error e = V − V^π is the same as integrating M dV/dt = −(1/γ)(K V − F) and
    subtracting V^π: the scheme is affine and V^π (K V^π = F) is its fixed point; it avoids the
    cancellation that would floor ‖V − V^π‖ at round-off long before the slow mode has been seen.

    Args:
      K: (n, n), M: (n, n) sparse. discount_rate: γ.
      initial_errors: (n,) or (n, m) initial errors (nonzero columns).
      t_final: > 0. steps: >= 1.

    Returns:
      times (steps + 1,), log_norms (steps + 1, m): log(‖e(t_j)‖_M/‖e(0)‖_M) per column.
    """
    g = check_discount_rate(discount_rate)
    t_final = check_positive_real("t_final", t_final)
    steps = _check_positive_int("steps", steps)
    K, M = _check_matrices(K, M)
    E = np.array(initial_errors, dtype=np.float64)
    if E.ndim == 1:
        E = E[:, None]
    if E.ndim != 2 or E.shape[0] != K.shape[0]:
        raise ValueError(f"initial_errors must have shape ({K.shape[0]},) or ({K.shape[0]}, m), got {np.shape(initial_errors)}")
    tau = t_final / steps
    A = (K * (1.0 / g)).tocsr()
    lu = spla.splu((M + (_SDIRK_GAMMA * tau) * A).tocsc())
    ME = M @ E
    norms = np.sqrt(np.einsum("ij,ij->j", E, ME))
    if np.any(norms <= 0.0) or not np.all(np.isfinite(norms)):
        raise ValueError("initial_errors: every column must be a finite, nonzero vector")
    ME = ME / norms
    c2 = (1.0 - _SDIRK_GAMMA) * tau
    log_norms = np.zeros((steps + 1, E.shape[1]))
    for j in range(1, steps + 1):
        Y1 = lu.solve(ME)                       # (M + gτA) Y1 = M e_n
        E = lu.solve(ME - c2 * (A @ Y1))        # (M + gτA) Y2 = M e_n − (1 − g)τ A Y1, e_{n+1} = Y2
        ME = M @ E
        nrm = np.sqrt(np.einsum("ij,ij->j", E, ME))
        log_norms[j] = log_norms[j - 1] + np.log(nrm)
        ME = ME / nrm
    return np.linspace(0.0, t_final, steps + 1), log_norms


def _fit_rate(times: np.ndarray, log_norm: np.ndarray, tau: float, window: tuple[float, float]) -> float:
    """The decay rate λ of the dominant mode from the slope s of −log‖e‖ over ``window``.

    The scheme damps a mode λ by q = R(−τλ) per step (:func:`sdirk_factor`); with q = e^{−sτ}
    measured, λ is the root x/τ of q(1 + gx)² = 1 − (1 − 2g)x nearest 0 (a quadratic), which
    removes the scheme's O(τ²) bias for the dominant mode.
    """
    sel = (times >= window[0] - 1e-12) & (times <= window[1] + 1e-12)
    slope = -np.polyfit(times[sel], log_norm[sel], 1)[0]
    q = math.exp(-slope * tau)
    g = _SDIRK_GAMMA
    a, b, c = q * g * g, 2.0 * q * g + 1.0 - 2.0 * g, q - 1.0
    x = 2.0 * c / (-b - math.sqrt(b * b - 4.0 * a * c))  # the root nearest 0, without cancellation
    return float(x / tau)


def _default_t_final(eigenvalues: np.ndarray) -> float:
    """A window long enough for the slowest mode to dominate over its second half.

    With gap = (next distinct real part − smallest real part), the next mode is down by
    e^{−gap·t_final/2} ≤ e^{−6} relative at the start of the fit window (times its initial
    amplitude ratio). Clipped to [10, 300]: beyond, the gap is < 0.04 and the contamination of the
    fitted rate, ≈ gap·(amplitude ratio)·e^{−gap·t}, is below ~1e-2·(amplitude ratio) anyway.
    """
    re = np.unique(np.round(eigenvalues.real, 10))
    gap = re[1] - re[0] if re.size > 1 else 1.0
    return float(np.clip(12.0 / max(gap, 1e-12), 10.0, 300.0))


# ---------------------------------------------------------------------------------------------
# Rates


def _coercivity_fields(coercivity) -> dict:
    if coercivity is None:
        return dict(paper_rate=float("nan"), l2_bound_rate=float("nan"), paper_condition_holds=None, threshold=float("nan"))
    return dict(paper_rate=float(coercivity.paper_rate), l2_bound_rate=float(coercivity.l2_bound_rate),
                paper_condition_holds=bool(coercivity.condition_holds), threshold=float(coercivity.threshold))


def rates_from_matrices(K, M, discount_rate: float, F=None, *, coercivity=None, t_final: float | None = None,
                        steps: int | None = None, step_size: float = 0.05, n_random: int = 8, seed: int = 0,
                        n_eigs: int = 6, fit_fraction: float = 0.5, method: str = "auto") -> ConvergenceRates:
    """All rates of M dV/dt = −(1/γ)(K V − F) for given matrices (see the module docstring).

    Args:
      K: (n, n) sparse, the matrix of B (row = test, column = trial). M: (n, n) mass matrix.
      discount_rate: γ > 0 (the γ that K was assembled with).
      F: (n,) load. With it the trajectory starts from V(0) = 0 (error −V^π, V^π = K⁻¹F);
        without it, from the first random initial error.
      coercivity: an object with ``paper_rate, l2_bound_rate, condition_holds, threshold``
        (:class:`hjb_toolkit.theory.Coercivity`), or None (those fields become NaN/None).
      t_final: the integration window (default: long enough for the slowest mode, see
        :func:`_default_t_final`). steps: time steps (default: ceil(t_final/step_size),
        at least 200, at most 6000). step_size: the target τ when ``steps`` is not given; the
        fit removes the scheme's bias for the dominant mode (:func:`_fit_rate`), so τ ≈ 0.05–0.2 is
        accurate to round-off for the rate and to O(τ²) for the plotted trajectory.
      n_random: random initial errors (i.i.d. standard normal DOF values) for the envelope.
      seed: their seed.
      n_eigs: eigenvalues computed per spectrum (needs dofs >= n_eigs + 2).
      fit_fraction: the empirical rate is fitted over the last ``fit_fraction`` of [0, t_final].
      method: eigen-solver, "auto" | "dense" | "sparse".
    """
    t0 = time.perf_counter()
    g = check_discount_rate(discount_rate)
    K, M = _check_matrices(K, M)
    n = K.shape[0]
    n_eigs = _check_n_eigs(n_eigs, n)
    n_random = _check_positive_int("n_random", n_random, minimum=0)
    if t_final is not None:
        t_final = check_positive_real("t_final", t_final)
    if steps is not None:
        steps = _check_positive_int("steps", steps)
    step_size = check_positive_real("step_size", step_size)
    fit_fraction = float(fit_fraction)
    if not 0.0 < fit_fraction <= 1.0:
        raise ValueError(f"fit_fraction must be in (0, 1], got {fit_fraction!r}")
    if F is None and n_random == 0:
        raise ValueError("n_random must be >= 1 when no load F is given (the trajectory starts from a random error)")

    sym = symmetric_spectrum(K, M, g, n_eigs=n_eigs, method=method)
    eig = spectrum(K, M, g, n_eigs=n_eigs, method=method,
                   shift=None if _use_dense(method, n) else sym[0] - 0.05 * max(abs(sym[0]), 1.0))
    t_eig = time.perf_counter()

    if t_final is None:
        t_final = _default_t_final(eig)
    if steps is None:
        steps = int(np.clip(math.ceil(t_final / step_size), 200, 6000))
    if steps < 4:
        raise ValueError(f"steps={steps} is too few: the fit needs at least 4 steps")
    window = (t_final * (1.0 - fit_fraction), t_final)
    if int(np.floor(steps * fit_fraction)) < 3:
        raise ValueError(f"steps={steps} with fit_fraction={fit_fraction} leaves fewer than 3 steps in the fit window")

    rng = np.random.default_rng(seed)
    columns = []
    if F is not None:
        F = np.asarray(F, dtype=np.float64).reshape(-1)
        if F.shape != (n,):
            raise ValueError(f"F must have shape ({n},), got {F.shape}")
        v_pi = spla.splu(K.tocsc()).solve(F)
        if np.any(v_pi != 0.0):
            columns.append(-v_pi)
        else:
            F = None
    start = "zero" if F is not None else "random"
    columns.extend(rng.standard_normal((n, n_random)).T)
    E0 = np.stack(columns, axis=1)
    times, log_norms = integrate_error(K, M, g, E0, t_final, steps)
    tau = t_final / steps
    first = log_norms[:, 0]
    norm0 = float(np.sqrt(E0[:, 0] @ (M @ E0[:, 0])))
    error = norm0 * np.exp(first)
    rand = log_norms[:, 1:] if start == "zero" else log_norms
    envelope = np.exp(rand.max(axis=1)) if n_random else np.full(times.shape, np.nan)
    empirical = _fit_rate(times, first, tau, window)
    t_int = time.perf_counter()

    return ConvergenceRates(
        problem=None, discount_rate=g, cells=None, order=None, dofs=n, h=None,
        **_coercivity_fields(coercivity),
        numerical_abscissa=float(sym[0]), spectral_abscissa=float(eig[0].real), empirical_rate=empirical,
        eigenvalues=eig, symmetric_eigenvalues=sym, times=times, error=error, envelope=envelope,
        trajectory_start=start, fit_window=window, t_final=float(t_final), steps=int(steps),
        n_random=n_random, seed=int(seed),
        seconds={"eig": t_eig - t0, "integrate": t_int - t_eig, "total": t_int - t0},
    )


def convergence_rates(problem, cells, order: int = 1, *, t_final: float | None = None, steps: int | None = None,
                      step_size: float = 0.05, n_random: int = 8, seed: int = 0, n_eigs: int = 6,
                      fit_fraction: float = 0.5, method: str = "auto", discount_rate: float | None = None,
                      system=None, coercivity=None) -> ConvergenceRates:
    """Rates of the idealised dynamics ∂V/∂t = TV − V for ``problem`` on a P``order`` FEM mesh.

    Assembles K, M, F with :func:`pde_solvers.fem.assemble_fem` (the correct-sign weak form of
    appendix A.3, DESIGN.md §3), takes α, b and the paper's c from
    :func:`hjb_toolkit.theory.coercivity`, and measures the rates with :func:`rates_from_matrices`
    (the keyword arguments are documented there). The trajectory starts from V(0) = 0.

    Args:
      problem: a :class:`hjb_toolkit.FixedPolicyProblem` on a Box.
      cells: cells per axis (as in ``assemble_fem``).
      order: 1 or 2.
      discount_rate: measure at this γ instead of ``problem.discount_rate``. B depends on γ only
        through γ∫Vv (and F not at all), so K_γ = K + (γ − γ_problem)M exactly, and the constants
        follow from ``Coercivity.at``: a γ sweep needs one assembly and one coercivity.
      system: the ``FEMSystem`` of ``problem`` (at its own γ), if already assembled.
      coercivity: the :class:`hjb_toolkit.theory.Coercivity` of ``problem`` (at its own γ), if known.

    Raises:
      ValueError: bad ``t_final``, ``steps``, ``n_random``, ``fit_fraction``, ``discount_rate``, or
        ``n_eigs`` too many for the mesh (naming ``cells``).
    """
    t0 = time.perf_counter()
    g = problem.discount_rate if discount_rate is None else check_discount_rate(discount_rate)
    if system is None:
        system = assemble_fem(problem, cells, order)
    _check_n_eigs(n_eigs, int(system.dofs), cells)
    K = system.K if g == problem.discount_rate else (system.K + (g - problem.discount_rate) * system.M)
    t_asm = time.perf_counter()
    if coercivity is None:

        coercivity = _coercivity(problem)
    coercivity = coercivity.at(g)
    t_coer = time.perf_counter()
    res = rates_from_matrices(K, system.M, g, system.F, coercivity=coercivity,
                              t_final=t_final, steps=steps, step_size=step_size, n_random=n_random, seed=seed,
                              n_eigs=n_eigs, fit_fraction=fit_fraction, method=method)
    seconds = {"assemble": t_asm - t0, "coercivity": t_coer - t_asm, **res.seconds,
               "total": time.perf_counter() - t0}
    return replace(res, problem=problem.name, cells=cells, order=order, dofs=int(system.dofs),
                   h=mesh_size(problem, cells), seconds=seconds)



# The step bound lives in pde_solvers.step_bound; its names stay importable from here.
from pde_solvers.step_bound import (StepBound, StepDemo, StepScaling, demonstrate_step_bound,  # noqa: E402
                                    iterate, max_stable_step, step_bound_from_matrices, step_bound_scaling)

__all__ = [
    "VERDICTS", "bound_tightness", "bound_verdict", "worst_case_decay", "ConvergenceRates", "convergence_rates",
    "rates_from_matrices", "integrate_error", "mesh_size",
    # re-exported from pde_solvers.spectrum and pde_solvers.step_bound
    "symmetric_spectrum", "spectrum", "top_spectrum", "StepBound", "StepDemo", "StepScaling", "max_stable_step",
    "step_bound_from_matrices", "iterate", "demonstrate_step_bound", "step_bound_scaling",
]
