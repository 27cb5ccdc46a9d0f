"""Linear-quadratic ground truth: the value of a linear-Gaussian policy in closed form.

Model (DESIGN.md §2), on the whole space Rⁿ:

    dS = (A S + B a) dt + σ dB,    a = −K S + ξ,  ξ ~ N(0, Σ_a) (resampled, held for Δt → 0),
    ρ(s, a) = −(sᵀQs + aᵀRa),      V(s) = E[∫₀^∞ e^{−γt} ρ(S_t, a_t) dt | S_0 = s].

Averaging over the policy (the action noise adds no diffusion in the limit Δt → 0):
μ̄(s) = A_cl s with A_cl = A − BK, D = σσᵀ, ρ̄(s) = −(sᵀWs + tr(RΣ_a)) with W = Q + KᵀRK
(because E[aᵀRa] = sᵀKᵀRKs + tr(RΣ_a)).

Derivation of the closed form: put V(s) = sᵀPs + c (P symmetric) into (γ − L)V = ρ̄ with
L V = (A_cl s)·∇V + ½ D:∇²V = sᵀ(A_clᵀP + PA_cl)s + tr(DP). Matching the quadratic and the
constant parts,

    (A_cl − γ/2 I)ᵀ P + P (A_cl − γ/2 I) = W,        c = (tr(σσᵀP) − tr(RΣ_a)) / γ.

The Lyapunov equation has a unique solution iff M = A_cl − γ/2 I has no pair of eigenvalues with
λ_i + λ_j = 0, and the integral defining V converges iff M is Hurwitz; then P = −∫₀^∞ e^{Mᵀt} W
e^{Mt} dt is negative semi-definite (V ≤ 0: rewards are costs with a minus sign). A gain with M not
Hurwitz makes V = −∞ for some state: that is an error here, not a number.

The optimal gain of the discounted problem (maximise reward = minimise ∫ e^{−γt}(sᵀQs + aᵀRa)):
with x̃ = e^{−γt/2}s, ã = e^{−γt/2}a the cost is undiscounted for the system
dx̃ = (A − γ/2 I)x̃ + Bã, so K* = lqr(A − γ/2 I, B, Q, R) (certainty equivalence: the noise does not
change K*).

Two independent computations are kept side by side so that tests cross-check, not trust:
python-control (``control.lyap`` / ``control.lqr``, Bartels–Stewart / Schur methods) and casadi's
CVODES integrator applied to the finite-horizon (backward) equations, integrated until stationary.
"""

from __future__ import annotations

import casadi as ca
import control
import jax.numpy as jnp
import numpy as np

from hjb_toolkit.domain import Box, Domain
from hjb_toolkit.problem import FixedPolicyProblem, check_discount_rate
from hjb_toolkit.sde import ControlledSDE, LinearGaussianPolicy


def _matrix(name: str, x, shape: tuple[int | None, int | None]) -> np.ndarray:
    """x as a finite float64 2-D array of the given shape (None: any size); scalars become (1, 1)."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real matrix, got {x!r}") from None
    if a.ndim == 0:
        a = a.reshape(1, 1)
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got an array of shape {a.shape}")
    for axis, want in enumerate(shape):
        if want is not None and a.shape[axis] != want:
            expected = tuple("any" if w is None else w for w in shape)
            raise ValueError(f"{name} must have shape {expected}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return a


def _symmetric(name: str, a: np.ndarray, definite: bool) -> np.ndarray:
    if not np.allclose(a, a.T, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(a).max())):
        raise ValueError(f"{name} must be symmetric, got {a.tolist()}")
    a = 0.5 * (a + a.T)
    lam = np.linalg.eigvalsh(a)[0]
    tol = 1e-12 * max(1.0, np.abs(a).max())
    if definite and lam <= tol:
        raise ValueError(f"{name} must be symmetric positive definite; its smallest eigenvalue is {lam:.3g}")
    if not definite and lam < -tol:
        raise ValueError(f"{name} must be symmetric positive semi-definite; its smallest eigenvalue is {lam:.3g}")
    return a


def _is_hurwitz(m: np.ndarray) -> bool:
    return bool(np.max(np.linalg.eigvals(m).real) < 0.0)


class LinearQuadraticProblem:
    """The value of the linear-Gaussian policy a = −Ks + N(0, Σ_a) for a linear SDE, in closed form.

    Args:
      A: (n, n) drift matrix.
      B: (n, k) control matrix.
      K: (k, n) feedback gain of the policy, a = −K s + noise.
      sigma: (n, m) constant diffusion factor σ (D = σσᵀ).
      action_cov: (k, k) covariance Σ_a of the action noise, symmetric positive semi-definite.
      Q: (n, n) state cost, symmetric positive semi-definite.
      R: (k, k) action cost, symmetric positive definite.
      discount_rate: γ > 0.

    Raises:
      ValueError: on shapes that do not fit together, non-finite entries, R not positive
        definite, Q or Σ_a not positive semi-definite, γ ≤ 0, or a gain for which the value is
        infinite (A − BK − γ/2·I not Hurwitz).

    Attributes:
      P: (n, n) negative semi-definite, V(s) = sᵀPs + c.
      c: the constant (tr(σσᵀP) − tr(RΣ_a))/γ.
    """

    def __init__(self, A, B, K, sigma, action_cov, Q, R, discount_rate):
        self.A = _matrix("A", A, (None, None))
        n = self.A.shape[0]
        if self.A.shape[1] != n:
            raise ValueError(f"A must be square (n, n), got {self.A.shape}")
        self.B = _matrix("B", B, (n, None))
        k = self.B.shape[1]
        self.K = _matrix("K", K, (k, n))
        self.sigma = _matrix("sigma", sigma, (n, None))
        self.action_cov = _symmetric("action_cov", _matrix("action_cov", action_cov, (k, k)), definite=False)
        self.Q = _symmetric("Q", _matrix("Q", Q, (n, n)), definite=False)
        self.R = _symmetric("R", _matrix("R", R, (k, k)), definite=True)
        self.discount_rate = check_discount_rate(discount_rate)
        self.dim = n
        self.action_dim = k
        m = self.shifted_closed_loop
        if not _is_hurwitz(m):
            lam = np.linalg.eigvals(m)
            raise ValueError(
                f"the value is infinite for this gain K: A − BK − (γ/2)I must be Hurwitz (all eigenvalues with "
                f"negative real part) for discount_rate γ={self.discount_rate}; its eigenvalues are "
                f"{np.round(lam, 6).tolist()}")
        self.P, self.c = self._control_value_params()

    # --- derived matrices -------------------------------------------------------------------
    @property
    def closed_loop(self) -> np.ndarray:
        """A_cl = A − BK, (n, n)."""
        return self.A - self.B @ self.K

    @property
    def shifted_closed_loop(self) -> np.ndarray:
        """M = A_cl − (γ/2) I, (n, n): the Lyapunov operator of the discounted value."""
        return self.closed_loop - 0.5 * self.discount_rate * np.eye(self.dim)

    @property
    def diffusion_matrix(self) -> np.ndarray:
        """D = σσᵀ, (n, n)."""
        return self.sigma @ self.sigma.T

    @property
    def state_weight(self) -> np.ndarray:
        """W = Q + KᵀRK, (n, n): ρ̄(s) = −(sᵀWs + tr(RΣ_a))."""
        return self.Q + self.K.T @ self.R @ self.K

    @property
    def action_noise_cost(self) -> float:
        """tr(RΣ_a) = E[ξᵀRξ]."""
        return float(np.trace(self.R @ self.action_cov))

    # --- closed form (python-control) --------------------------------------------------------
    def _control_value_params(self) -> tuple[np.ndarray, float]:
        m, w = self.shifted_closed_loop, self.state_weight
        # control.lyap(X, Y) solves X P + P Xᵀ + Y = 0; with X = Mᵀ, Y = −W this is MᵀP + PM = W.
        p = np.asarray(control.lyap(m.T, -w), dtype=np.float64)
        p = 0.5 * (p + p.T)
        c = (float(np.trace(self.diffusion_matrix @ p)) - self.action_noise_cost) / self.discount_rate
        return p, c

    def value(self, points) -> np.ndarray:
        """V(s) = sᵀPs + c on points (m, n) → (m,), float64 (the whole-space value)."""
        s = np.asarray(points, dtype=np.float64)
        if s.ndim != 2 or s.shape[1] != self.dim:
            raise ValueError(f"points must have shape (m, {self.dim}), got {s.shape}")
        return np.einsum("mi,ij,mj->m", s, self.P, s) + self.c

    def value_fn(self):
        """V as a ``jax.numpy`` function of one state s (n,) → () (for autodiff, e.g. residuals)."""
        p, c = self.P, self.c
        return lambda s: jnp.dot(s, jnp.asarray(p) @ s) + c

    def optimal_gain(self) -> np.ndarray:
        """The discounted-LQR gain K* (k, n) = lqr(A − γ/2 I, B, Q, R), by python-control.

        Raises ValueError when no stabilising solution exists ((A − γ/2 I, B) not stabilisable or
        (A − γ/2 I, Q) with an unobservable mode on the imaginary axis)."""
        a = self.A - 0.5 * self.discount_rate * np.eye(self.dim)
        try:
            k, _, _ = control.lqr(a, self.B, self.Q, self.R)
        except Exception as e:  # control raises its own ControlArgument / LinAlgError types
            raise ValueError(f"no stabilising discounted-LQR gain for (A − γ/2 I, B, Q, R): {e}") from None
        return np.asarray(k, dtype=np.float64)

    def optimal(self) -> "LinearQuadraticProblem":
        """The discounted-LQR optimum as a problem: the deterministic feedback a = −K*s (no action
        noise, Σ_a = 0), whose ``P``, ``c`` give V*(s) = sᵀP*s + c*, the best value any policy reaches.

        Cross-checked by :meth:`casadi_optimal_gain` + :meth:`casadi_value_params` (tests)."""
        return LinearQuadraticProblem(self.A, self.B, self.optimal_gain(), self.sigma,
                                      np.zeros_like(self.action_cov), self.Q, self.R, self.discount_rate)

    def controlled_sde(self) -> ControlledSDE:
        """The controlled SDE before averaging: μ(s, a) = As + Ba, σ constant, ρ(s, a) = −(sᵀQs + aᵀRa)."""
        a_mat, b_mat, sig, q, r = (jnp.asarray(x) for x in (self.A, self.B, self.sigma, self.Q, self.R))
        return ControlledSDE(drift=lambda s, a: a_mat @ s + b_mat @ a,
                             diffusion=lambda s, a: sig + 0.0 * s[0],
                             reward_rate=lambda s, a: -(jnp.dot(s, q @ s) + jnp.dot(a, r @ a)))

    def policy(self) -> LinearGaussianPolicy:
        """The policy a = −Ks + N(0, Σ_a) whose value this problem is."""
        return LinearGaussianPolicy(self.K, self.action_cov)

    def euler_chain_value(self, dt: float, sampled_actions: bool = True) -> tuple[np.ndarray, float]:
        """(P_Δt, c_Δt) of the value V_Δt(s) = sᵀP_Δt s + c_Δt of the Euler–Maruyama chain of this
        policy at step Δt on the whole space, what a simulator at that Δt computes:

            s′ = F s + BΔt ξ_a + σ√Δt ξ,   F = I + (A − BK)Δt,   r = −(sᵀQs + aᵀRa)Δt,
            V_Δt(s) = E[Σ_k γ_d^k r_k],   γ_d = e^{−γΔt}.

        With E r = −(sᵀWs + tr RΣ_a)Δt and Cov(s′ | s) = Σ = BΣ_aBᵀΔt² + σσᵀΔt, the Bellman
        equation V = E r + γ_d E V(s′) gives the discrete Lyapunov equation
        P − γ_d FᵀPF = −WΔt and c = (γ_d tr(PΣ) − tr(RΣ_a)Δt)/(1 − γ_d). V_Δt → V as Δt → 0.

        With ``sampled_actions=False`` the chain is that of the policy-averaged problem
        (:meth:`to_fixed_policy` simulated: s′ = F s + σ√Δt ξ, r = ρ̄(s)Δt), so Σ = σσᵀΔt."""
        from scipy.linalg import solve_discrete_lyapunov

        dt = float(dt)
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        gd = float(np.exp(-self.discount_rate * dt))
        f = np.eye(self.dim) + (self.A - self.B @ self.K) * dt
        if np.max(np.abs(np.linalg.eigvals(f))) * np.sqrt(gd) >= 1.0:
            raise ValueError(f"the Euler chain at dt={dt:g} is not stable under the discount (|eig F|·√γ_d >= 1)")
        w = self.Q + self.K.T @ self.R @ self.K
        p = solve_discrete_lyapunov(np.sqrt(gd) * f.T, -w * dt)
        cov = self.sigma @ self.sigma.T * dt
        if sampled_actions:
            cov = cov + self.B @ self.action_cov @ self.B.T * dt ** 2
        c = (gd * np.trace(p @ cov) - np.trace(self.R @ self.action_cov) * dt) / (1.0 - gd)
        return 0.5 * (p + p.T), float(c)

    def with_gain(self, K) -> "LinearQuadraticProblem":
        """The same system under another gain (e.g. ``self.with_gain(self.optimal_gain())``)."""
        return LinearQuadraticProblem(self.A, self.B, K, self.sigma, self.action_cov, self.Q, self.R,
                                      self.discount_rate)

    # --- independent computation (casadi) ----------------------------------------------------
    def casadi_value_params(self, tol: float = 1e-12) -> tuple[np.ndarray, float]:
        """(P, c) computed independently of python-control: the finite-horizon value
        V_τ = sᵀP_τ s + c_τ solves the backward equation ∂_τ V = ρ̄ + LV − γV, V_0 = 0, i.e.

            dP/dτ = MᵀP + PM − W,      dc/dτ = tr(DP) − tr(RΣ_a) − γc,

        integrated by casadi's CVODES (BDF) from P = 0, c = 0 until the right-hand side vanishes
        (relative size < ``tol``). Converges because M is Hurwitz and γ > 0.
        """
        n = self.dim
        m, w, d = self.shifted_closed_loop, self.state_weight, self.diffusion_matrix
        x = ca.SX.sym("x", n * n + 1)
        p = ca.reshape(x[: n * n], n, n)
        dp = ca.mtimes(m.T, p) + ca.mtimes(p, m) - w
        dc = ca.trace(ca.mtimes(d, p)) - self.action_noise_cost - self.discount_rate * x[n * n]
        rhs = ca.vertcat(ca.reshape(dp, n * n, 1), dc)
        rates = [self.discount_rate, -2.0 * float(np.max(np.linalg.eigvals(m).real))]
        xf = _integrate_to_steady(x, rhs, np.zeros(n * n + 1), time_scale=1.0 / min(rates), tol=tol)
        p_inf = xf[: n * n].reshape(n, n, order="F")  # casadi reshapes column-major
        return 0.5 * (p_inf + p_inf.T), float(xf[n * n])

    def casadi_optimal_gain(self, tol: float = 1e-12) -> np.ndarray:
        """K* (k, n) independently of python-control: the cost-to-go matrix S_τ of the discounted
        finite-horizon LQR solves the Riccati differential equation

            dS/dτ = ÃᵀS + SÃ − S B R⁻¹ Bᵀ S + Q,   S_0 = 0,   Ã = A − γ/2 I,

        integrated by casadi's CVODES until stationary; K* = R⁻¹BᵀS_∞."""
        n = self.dim
        a = self.A - 0.5 * self.discount_rate * np.eye(n)
        g = self.B @ np.linalg.solve(self.R, self.B.T)
        x = ca.SX.sym("x", n * n)
        s = ca.reshape(x, n, n)
        ds = ca.mtimes(a.T, s) + ca.mtimes(s, a) - ca.mtimes(ca.mtimes(s, g), s) + self.Q
        scale = 1.0 / max(1e-3, float(np.max(np.abs(np.linalg.eigvals(a)))))
        sf = _integrate_to_steady(x, ca.reshape(ds, n * n, 1), np.zeros(n * n), time_scale=scale, tol=tol)
        s_inf = sf.reshape(n, n, order="F")
        return np.linalg.solve(self.R, self.B.T @ (0.5 * (s_inf + s_inf.T)))

    # --- as a problem on a box ---------------------------------------------------------------
    def stationary_cov(self) -> np.ndarray:
        """Σ (n, n) of the stationary law of dS = A_cl S dt + σ dB: A_cl Σ + Σ A_clᵀ + σσᵀ = 0.

        Raises ValueError when A_cl is not Hurwitz (no stationary law)."""
        a = self.closed_loop
        if not _is_hurwitz(a):
            raise ValueError(f"stationary_cov needs a stable closed loop: A − BK must be Hurwitz, its eigenvalues "
                             f"are {np.round(np.linalg.eigvals(a), 6).tolist()}")
        cov = np.asarray(control.lyap(a, self.diffusion_matrix), dtype=np.float64)
        return 0.5 * (cov + cov.T)

    def box(self, n_std: float = 4.0) -> Box:
        """The box ±n_std stationary standard deviations per axis around 0 (2·n_std std wide)."""
        if not (np.isfinite(n_std) and n_std > 0):
            raise ValueError(f"n_std must be finite and > 0, got {n_std!r}")
        std = np.sqrt(np.diag(self.stationary_cov()))
        if np.any(std <= 0):
            raise ValueError(f"box: the stationary law is degenerate along an axis (std {std.tolist()}); "
                             "sigma must excite every coordinate")
        return Box(-n_std * std, n_std * std)

    def to_fixed_policy(self, domain: Domain | None = None, name: str | None = None,
                        description: str = "") -> FixedPolicyProblem:
        """The policy-averaged problem: μ̄ = A_cl s, D = σσᵀ, ρ̄ = −(sᵀWs + tr(RΣ_a)).

        ``domain`` defaults to :meth:`box` (±4 stationary std). On a box the Neumann solution
        differs from :meth:`value` near the walls (DESIGN.md §3)."""

        domain = self.box() if domain is None else domain
        if domain.dim != self.dim:
            raise ValueError(f"domain has dimension {domain.dim}, the LQ problem has dimension {self.dim}")
        a_cl, d, w, k0 = self.closed_loop, self.diffusion_matrix, self.state_weight, self.action_noise_cost

        def drift(s):
            return jnp.asarray(a_cl) @ s

        def diffusion(s):
            return jnp.asarray(d) + 0.0 * s[0]

        def reward_rate(s):
            return -(jnp.dot(s, jnp.asarray(w) @ s) + k0)

        return FixedPolicyProblem(domain, drift, diffusion, reward_rate, self.discount_rate,
                                  name=name, description=description)

    def __repr__(self) -> str:
        return f"LinearQuadraticProblem(n={self.dim}, k={self.action_dim}, discount_rate={self.discount_rate})"


def _integrate_to_steady(x, rhs, x0: np.ndarray, time_scale: float, tol: float) -> np.ndarray:
    """Integrate dx/dt = rhs(x) with CVODES in chunks of 10·time_scale until ‖rhs‖ ≤ tol·(1 + ‖x‖)."""
    chunk = 10.0 * time_scale
    f = ca.integrator("f", "cvodes", {"x": x, "ode": rhs}, 0.0, chunk,
                      {"abstol": 1e-14, "reltol": 1e-12, "max_num_steps": 100000})
    g = ca.Function("g", [x], [rhs])
    xs = np.asarray(x0, dtype=np.float64)
    for _ in range(200):
        xs = np.asarray(f(x0=xs)["xf"], dtype=np.float64).ravel()
        if np.linalg.norm(np.asarray(g(xs)).ravel()) <= tol * (1.0 + np.linalg.norm(xs)) / time_scale:
            return xs
    raise RuntimeError("casadi integration did not reach a steady state in 2000 time scales")


__all__ = ["LinearQuadraticProblem"]
