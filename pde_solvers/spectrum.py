"""Eigenvalues of the discretised generator: the pencil K x = λ M x of ``M de/dt = −(1/γ) K e``.

- :func:`symmetric_spectrum`: the smallest eigenvalues of the symmetric part ½(K + Kᵀ) against M
  (its smallest, divided by γ, is the numerical abscissa);
- :func:`spectrum`: the eigenvalues of smallest real part of the pencil (the spectral abscissa);
- :func:`top_spectrum`: those of largest modulus (≈ C/h², what limits an explicit step).

Eigenvalues come from ARPACK in shift-invert mode (``eigsh``/``eigs`` with a shift and a SuperLU
factorisation), so meshes of 10⁴–10⁵ DOFs work; systems of at most ``_DENSE_MAX_DOFS`` DOFs use
dense LAPACK, which is exact and faster there. The input checks shared by pde_solvers.rates and
pde_solvers.step_bound live here too. (Split out of pde_solvers.rates, issue 21.)
"""

from __future__ import annotations


import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from hjb_toolkit.problem import check_discount_rate


_DENSE_MAX_DOFS = 50
"""Systems up to this many DOFs use dense LAPACK. Kept tiny: on a loaded 2-core machine the
multithreaded dense eigensolvers were measured at 0.4–2 s for 169 unknowns (BLAS threads
oversubscribed), ARPACK with SuperLU at 20–100 ms."""
_MAX_SHIFT_TRIES = 40

# ---------------------------------------------------------------------------------------------
# Input checks


def _check_positive_int(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_matrices(K, M) -> tuple[sp.csc_matrix, sp.csc_matrix]:
    K = sp.csc_matrix(K, dtype=np.float64)
    M = sp.csc_matrix(M, dtype=np.float64)
    if K.shape[0] != K.shape[1] or M.shape != K.shape:
        raise ValueError(f"K and M must be square of the same shape, got K {K.shape} and M {M.shape}")
    return K, M


def _check_n_eigs(n_eigs, dofs: int, cells=None) -> int:
    n_eigs = _check_positive_int("n_eigs", n_eigs)
    # ARPACK's eigs needs k < n − 1; the dense path could do more, but one rule keeps results
    # independent of the solver chosen.
    if n_eigs > dofs - 2:
        where = f"cells={cells!r} gives" if cells is not None else "the matrices have"
        raise ValueError(f"n_eigs={n_eigs} eigenvalues need at least n_eigs + 2 = {n_eigs + 2} degrees of freedom, "
                         f"but {where} dofs={dofs}: refine the mesh (more cells) or ask for fewer eigenvalues")
    return n_eigs


def _check_method(method: str) -> str:
    if method not in ("auto", "dense", "sparse"):
        raise ValueError(f"method must be 'auto', 'dense' or 'sparse', got {method!r}")
    return method


def _use_dense(method: str, dofs: int) -> bool:
    return method == "dense" or (method == "auto" and dofs <= _DENSE_MAX_DOFS)


def _dense_standard(X: sp.spmatrix, M: sp.spmatrix) -> np.ndarray:
    """L⁻¹ X L⁻ᵀ with M = L Lᵀ: the same eigenvalues as the pencil (X, M), symmetric if X is
    (a standard eigenproblem is several times faster than QZ or generalized eigh here)."""
    L = np.linalg.cholesky(M.toarray())
    Y = sla.solve_triangular(L, X.toarray(), lower=True)
    return sla.solve_triangular(L, Y.T, lower=True).T


# ---------------------------------------------------------------------------------------------
# Spectra


def _spd_factor(S: sp.csc_matrix):
    """SuperLU of a symmetric S without pivoting, or None when S is not positive definite.

    With a symmetric permutation and no row interchanges, S = P L D Lᵀ Pᵀ with D = diag(U), so by
    Sylvester's law of inertia S is positive definite iff every pivot is > 0.
    """
    try:
        lu = spla.splu(S, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    except RuntimeError:  # an exactly zero pivot: singular, so not positive definite
        return None
    if not np.array_equal(lu.perm_r, lu.perm_c) or np.any(lu.U.diagonal() <= 0.0):
        return None
    return lu


def _v0(n: int) -> np.ndarray:
    # A fixed start vector makes ARPACK's answers reproducible run to run.
    return np.random.default_rng(12345).standard_normal(n)


def _pencil(K, M, discount_rate, n_eigs):
    """Checked (γ, K, M, A = K/γ, n_eigs) of the pencil A x = λ M x."""
    g = check_discount_rate(discount_rate)
    K, M = _check_matrices(K, M)
    return g, K, M, (K * (1.0 / g)).tocsc(), _check_n_eigs(n_eigs, K.shape[0])


def symmetric_spectrum(K, M, discount_rate: float, *, n_eigs: int = 6, method: str = "auto") -> np.ndarray:
    """The ``n_eigs`` smallest eigenvalues of (½(K + Kᵀ), M), divided by γ, ascending.

    The first is the numerical abscissa ω. Sparse path: a shift σ below the spectrum is found by
    stepping down from the Rayleigh quotient of the constant vector (an upper bound on ω) until
    ½(K + Kᵀ) − σM is positive definite (:func:`_spd_factor`), then ``eigsh`` in shift-invert mode
    returns the eigenvalues nearest σ, which are the smallest.

    Args:
      K: (n, n) sparse, the matrix of B. M: (n, n) sparse SPD mass matrix.
      discount_rate: γ > 0.
      n_eigs: how many eigenvalues.
      method: "auto" (dense LAPACK up to 50 DOFs), "dense" or "sparse".
    """
    g = check_discount_rate(discount_rate)
    K, M = _check_matrices(K, M)
    n = K.shape[0]
    n_eigs = _check_n_eigs(n_eigs, n)
    S = ((K + K.T) * (0.5 / g)).tocsc()
    if _use_dense(_check_method(method), n):
        return sla.eigvalsh(_dense_standard(S, M))[:n_eigs]
    one = np.ones(n)
    q = float(one @ (S @ one)) / float(one @ (M @ one))
    delta = 0.05 * max(abs(q), 1.0)
    for _ in range(_MAX_SHIFT_TRIES):
        sigma = q - delta
        lu = _spd_factor((S - sigma * M).tocsc())
        if lu is not None:
            break
        delta *= 4.0
    else:
        raise RuntimeError(f"no shift below the spectrum of the symmetric part was found (tried down to {q - delta:.3g})")
    op = spla.LinearOperator((n, n), matvec=lu.solve, dtype=np.float64)
    vals = spla.eigsh(S, k=n_eigs, M=M, sigma=sigma, which="LM", OPinv=op, v0=_v0(n),
                      return_eigenvectors=False, tol=1e-10)
    return np.sort(vals.real)


def spectrum(K, M, discount_rate: float, *, n_eigs: int = 6, method: str = "auto",
             shift: float | None = None) -> np.ndarray:
    """The ``n_eigs`` eigenvalues of K x = λ M x with the smallest real parts, divided by γ.

    Sparse path: ``eigs`` in shift-invert mode at a real shift σ left of the spectrum (default:
    the numerical abscissa minus a margin; every eigenvalue has Re λ ≥ ω), returning the eigenvalues
    nearest σ. Nearest-to-σ equals smallest-real-part for spectra in the usual parabolic region of
    an elliptic operator; the dense path (exact) is used up to 50 DOFs and in the tests to check it.

    Args:
      K, M, discount_rate, n_eigs, method: as in :func:`symmetric_spectrum`.
      shift: σ (in units of γ), overriding the default.

    Returns:
      (n_eigs,) complex, ascending real part (ties: ascending imaginary part).
    """
    g, K, M, A, n_eigs = _pencil(K, M, discount_rate, n_eigs)
    n = K.shape[0]
    if _use_dense(_check_method(method), n):
        vals = np.linalg.eigvals(_dense_standard(A, M))
    else:
        if shift is None:
            omega = symmetric_spectrum(K, M, g, n_eigs=1, method="sparse")[0]
            shift = omega - 0.05 * max(abs(omega), 1.0)
        lu = spla.splu((A - shift * M).tocsc())
        op = spla.LinearOperator((n, n), matvec=lu.solve, dtype=np.float64)
        vals = spla.eigs(A, k=n_eigs, M=M, sigma=shift, which="LM", OPinv=op, v0=_v0(n),
                         return_eigenvectors=False, tol=1e-10)
    vals = np.asarray(vals, dtype=np.complex128)
    order = np.lexsort((vals.imag, vals.real))
    return vals[order][:n_eigs]


def top_spectrum(K, M, discount_rate: float, *, n_eigs: int = 2, method: str = "auto", tol: float = 1e-3) -> np.ndarray:
    """The ``n_eigs`` eigenvalues of A = M⁻¹K/γ of largest modulus, descending modulus.

    Sparse path: ``eigs`` in regular mode (M⁻¹ by SuperLU). The top of a discrete elliptic
    spectrum is clustered, so ARPACK's residual test converges slowly there, while the Ritz values
    themselves converge fast: the default loose ``tol`` gives λ_max to ~1e-4 relative (measured on
    a 2-D convection–diffusion toy: 3e-5 at 10⁴ DOFs in 7 s, 1.4e-4 at 9·10⁴ DOFs in 28 s); the
    Ritz values lie inside the spectrum, so η_max built from them errs on the large side by
    about as much. Dense LAPACK up to 50 DOFs (exact).
    """
    g, K, M, A, n_eigs = _pencil(K, M, discount_rate, n_eigs)
    n = K.shape[0]
    if _use_dense(_check_method(method), n):
        vals = np.linalg.eigvals(_dense_standard(A, M))
    else:
        try:
            vals = spla.eigs(A, k=n_eigs, M=M, which="LM", v0=_v0(n), return_eigenvectors=False, tol=tol,
                             ncv=min(n - 1, max(2 * n_eigs + 1, 30)), maxiter=2000)
        except spla.ArpackNoConvergence as e:
            if len(e.eigenvalues) == 0:
                raise RuntimeError(f"ARPACK found no eigenvalue of largest modulus (dofs={n}, tol={tol})") from None
            vals = e.eigenvalues
    vals = np.asarray(vals, dtype=np.complex128)
    return vals[np.argsort(-np.abs(vals), kind="stable")][:n_eigs]


__all__ = ["spectrum", "symmetric_spectrum", "top_spectrum"]
