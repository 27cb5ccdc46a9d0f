"""The discrete iteration V_{k+1} = V_k + η(TV_k − V_k) that the paper's limit comes from.

It is the explicit Euler step of ∂V/∂t = TV − V, with error iteration matrix I − ηA, A = M⁻¹K/γ.
It is stable iff |1 − ηλ| < 1 for every eigenvalue λ of A, i.e. η < min_λ 2 Re λ/|λ|²
(:func:`max_stable_step`, :func:`step_bound_from_matrices`). The largest eigenvalues grow like h⁻²
(T is unbounded), so the bound shrinks like h² (:func:`step_bound_scaling`);
:func:`demonstrate_step_bound` runs the iteration just below and just above it. (Split out of
pde_solvers.rates, issue 21.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np
import scipy.sparse.linalg as spla

from hjb_toolkit.checks import check_positive_real
from hjb_toolkit.problem import check_discount_rate
from pde_solvers.fem import assemble_fem, mesh_size
from pde_solvers.spectrum import (_check_matrices, _check_method, _check_n_eigs, _check_positive_int,
                                  _dense_standard, _use_dense, spectrum, top_spectrum)

@dataclass(frozen=True, eq=False)
class StepBound:
    """The largest stable step of V_{k+1} = V_k + η(TV_k − V_k) on one discretisation.

    Fields:
      eta_max: min over the computed eigenvalues λ of A = M⁻¹K/γ of 2 Re λ/|λ|² (0 if some
        Re λ ≤ 0); the iteration is stable for η < eta_max and diverges for η > eta_max.
      limiting_eigenvalue: the λ attaining the minimum (complex).
      largest_eigenvalue: the computed λ of largest modulus (≈ C/h²).
      dofs, cells, order, h: the mesh (None for bare matrices).
      problem, discount_rate: what was discretised.
    """

    eta_max: float
    limiting_eigenvalue: complex
    largest_eigenvalue: complex
    dofs: int
    discount_rate: float
    problem: str | None = None
    cells: Any = None
    order: int | None = None
    h: float | None = None


@dataclass(frozen=True, eq=False)
class StepDemo:
    """The iteration run at ``factor · eta_max`` for each factor.

    Fields:
      bound: the :class:`StepBound`.
      factors: (f,) multiples of eta_max that were run.
      etas: (f,) the step sizes.
      ratios: (f, iterations + 1) ‖V_k − V^π‖_M/‖V_0 − V^π‖_M.
      stable: (f,) bool, whether the last ratio is below the first (decay) — it must be True below
        the bound and False above it.
    """

    bound: StepBound
    factors: np.ndarray
    etas: np.ndarray
    ratios: np.ndarray
    stable: np.ndarray


@dataclass(frozen=True, eq=False)
class StepScaling:
    """eta_max against the mesh size: eta_max ≈ C·h^exponent (expect exponent ≈ 2).

    Fields: h (k,), eta_max (k,), dofs (k,), cells (list), exponent (the least-squares slope of
    log eta_max against log h over the finest three meshes, where γ no longer matters).
    """

    h: np.ndarray
    eta_max: np.ndarray
    dofs: np.ndarray
    cells: list
    exponent: float


# ---------------------------------------------------------------------------------------------
# The discrete iteration V_{k+1} = V_k + η(TV_k − V_k)


def step_bound_from_matrices(K, M, discount_rate: float, *, n_eigs: int = 6, method: str = "auto") -> StepBound:
    """η_max = min_λ 2 Re λ/|λ|² over the eigenvalues of A = M⁻¹K/γ (0 if some Re λ ≤ 0).

    |1 − ηλ|² = 1 − 2η Re λ + η²|λ|² < 1 ⟺ η < 2 Re λ/|λ|². The minimum is attained at the
    largest eigenvalues (≈ C/h²) on any mesh fine enough to matter; the smallest-real-part ones are
    included as well, so a coarse mesh or an eigenvalue with Re λ ≤ 0 is handled. In the dense
    path every eigenvalue is used.
    """
    g = check_discount_rate(discount_rate)
    K, M = _check_matrices(K, M)
    n = K.shape[0]
    n_eigs = _check_n_eigs(n_eigs, n)
    if _use_dense(_check_method(method), n):
        lam = np.asarray(np.linalg.eigvals(_dense_standard(K / g, M)), dtype=np.complex128)
    else:
        lam = np.concatenate([top_spectrum(K, M, g, n_eigs=2, method="sparse"),
                              spectrum(K, M, g, n_eigs=n_eigs, method="sparse")])
    largest = lam[np.argmax(np.abs(lam))]
    if np.any(lam.real <= 0.0):
        i = int(np.argmin(lam.real))
        return StepBound(eta_max=0.0, limiting_eigenvalue=complex(lam[i]), largest_eigenvalue=complex(largest),
                         dofs=n, discount_rate=g)
    ratio = 2.0 * lam.real / np.abs(lam) ** 2
    i = int(np.argmin(ratio))
    return StepBound(eta_max=float(ratio[i]), limiting_eigenvalue=complex(lam[i]), largest_eigenvalue=complex(largest),
                     dofs=n, discount_rate=g)


def max_stable_step(problem, cells, order: int = 1, *, n_eigs: int = 6, method: str = "auto") -> StepBound:
    """The largest stable η of V_{k+1} = V_k + η(TV_k − V_k) on a P``order`` mesh of ``problem``.

    In the M-discretisation TV − V = −M⁻¹(K V − F)/γ (see :func:`step_bound_from_matrices`).
    """
    system = assemble_fem(problem, cells, order)
    _check_n_eigs(n_eigs, int(system.dofs), cells)
    b = step_bound_from_matrices(system.K, system.M, problem.discount_rate, n_eigs=n_eigs, method=method)
    return replace(b, problem=problem.name, cells=cells, order=order, h=mesh_size(problem, cells))


def iterate(K, M, discount_rate: float, eta: float, iterations: int, *, F=None, V0=None, seed: int = 0) -> np.ndarray:
    """Run V_{k+1} = V_k − (η/γ) M⁻¹(K V_k − F) and return ‖V_k − V^π‖_M/‖V_0 − V^π‖_M.

    Args:
      K, M: (n, n) sparse. discount_rate: γ. eta: the step η > 0. iterations: >= 1.
      F: (n,) load (default 0, so V^π = 0). V0: (n,) start (default: i.i.d. standard normal DOF
        values from ``seed``, which excite the fastest modes that decide stability).

    Returns:
      (iterations + 1,) ratios; inf once the iterate overflows.
    """
    g = check_discount_rate(discount_rate)
    eta = check_positive_real("eta", eta)
    iterations = _check_positive_int("iterations", iterations)
    K, M = _check_matrices(K, M)
    n = K.shape[0]
    F = np.zeros(n) if F is None else np.asarray(F, dtype=np.float64).reshape(n)
    v_pi = spla.splu(K.tocsc()).solve(F) if np.any(F) else np.zeros(n)
    V = np.random.default_rng(seed).standard_normal(n) if V0 is None else np.array(V0, dtype=np.float64).reshape(n)
    m_lu = spla.splu(M)
    e = V - v_pi
    norm0 = math.sqrt(float(e @ (M @ e)))
    if norm0 == 0.0:
        raise ValueError("V0 equals V^π: there is no error to follow")
    out = np.empty(iterations + 1)
    out[0] = 1.0
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(1, iterations + 1):
            V = V - (eta / g) * m_lu.solve(K @ V - F)
            e = V - v_pi
            out[k] = math.sqrt(max(float(e @ (M @ e)), 0.0)) / norm0
            if not math.isfinite(out[k]):
                out[k:] = np.inf
                break
    return out


def demonstrate_step_bound(problem, cells, order: int = 1, *, factors: Sequence[float] = (0.95, 1.05),
                           iterations: int = 400, seed: int = 0, n_eigs: int = 6) -> StepDemo:
    """Run the iteration at ``factor · eta_max`` for each factor: stable below 1, divergent above.

    Just above the bound the limiting mode grows by |1 − ηλ| ≈ 1 + 2(factor − 1) per step (real λ),
    so 400 iterations at 1.05 grow it by ~10¹⁶; just below, every mode contracts.
    """
    iterations = _check_positive_int("iterations", iterations)
    fac = np.asarray(factors, dtype=np.float64).reshape(-1)
    if fac.size == 0 or np.any(~np.isfinite(fac)) or np.any(fac <= 0):
        raise ValueError(f"factors must be positive multiples of eta_max, got {list(factors)!r}")
    system = assemble_fem(problem, cells, order)
    bound = step_bound_from_matrices(system.K, system.M, problem.discount_rate, n_eigs=n_eigs)
    bound = replace(bound, problem=problem.name, cells=cells, order=order, h=mesh_size(problem, cells))
    if bound.eta_max <= 0.0:
        raise ValueError(f"problem {problem.name!r} on cells={cells!r} has an eigenvalue with Re λ ≤ 0: "
                         f"no step size is stable")
    etas = fac * bound.eta_max
    ratios = np.stack([iterate(system.K, system.M, problem.discount_rate, float(eta), iterations, F=system.F, seed=seed)
                       for eta in etas])
    return StepDemo(bound=bound, factors=fac, etas=etas, ratios=ratios, stable=ratios[:, -1] < 1.0)


def step_bound_scaling(problem, cells_list: Sequence, order: int = 1, *, n_eigs: int = 6) -> StepScaling:
    """eta_max on a sequence of meshes and its fitted power of h (≈ 2: T is a second-order operator).

    The exponent is the slope of log eta_max against log h over the finest three meshes: on coarse
    meshes the zero-order term (A = I + …) still matters and the slope is below 2.
    """
    cells_list = list(cells_list)
    if len(cells_list) < 2:
        raise ValueError(f"cells_list must hold at least 2 meshes to fit a slope, got {cells_list!r}")
    bounds = [max_stable_step(problem, c, order, n_eigs=n_eigs) for c in cells_list]
    h = np.array([b.h for b in bounds])
    eta = np.array([b.eta_max for b in bounds])
    finest = np.argsort(h)[:3]
    exponent = float(np.polyfit(np.log(h[finest]), np.log(eta[finest]), 1)[0])
    return StepScaling(h=h, eta_max=eta, dofs=np.array([b.dofs for b in bounds]), cells=cells_list, exponent=exponent)


__all__ = ["StepBound", "StepDemo", "StepScaling", "demonstrate_step_bound", "iterate", "max_stable_step",
           "step_bound_from_matrices", "step_bound_scaling"]
