"""System identification: fit the drift μ̂ and the diffusion D̂ of an SDE from its transitions.

Model-based learning from samples (docs/DESIGN.md §4.2): the same transitions a model-free critic
learns from are used to estimate the SDE, whose fixed-policy HJB the ground-truth solvers then
solve (the composition "fit, then solve" lives in ``studies.model_based``; this module imports no
solver).

Regression targets, per row (a state s_t, its action a_t where there is one, and the increments
Δ₁ = s_{t+1} − s_t, Δ₂ = s_{t+2} − s_t of the same path):

* order 1 (one step):   y = Δ₁/Δt,   Z = (Δ₁ − μ̂Δt)(Δ₁ − μ̂Δt)ᵀ/Δt;
* order 2 (two steps, Richardson extrapolation as in PhiBE's higher orders):
  y = (4Δ₁ − Δ₂)/(2Δt),   Z = (4C₁ − C₂)/(2Δt),   C_k = (Δ_k − kΔt μ̂)(Δ_k − kΔt μ̂)ᵀ,
  with μ̂ = μ̂(s_t) the order-2 drift.

Why order 2 works: for the continuous-time process sampled every Δt, any conditional moment of
the increment over a time h is a smooth function of h vanishing at 0,
f(h) = E[g(X_h − x) | X_0 = x] = a h + b h² + O(h³) (Dynkin/Itô–Taylor expansion: for g(y) = y,
a = μ, b = ½Lμ; for g(y) = (y − h μ̂)(y − h μ̂)ᵀ, a = D and b collects ½L²(y − x)(y − x)ᵀ, the
μμᵀ and the centring terms). Then (4f(Δt) − f(2Δt))/(2Δt) = a + O(Δt²), whereas
f(Δt)/Δt = a + O(Δt). The same algebra holds for the centred second moment because the centring
function μ̂ is fixed (it does not depend on h), so C_k is again a moment of the h-increment.

What the targets estimate on the toolkit's own Euler–Maruyama data (hjb_toolkit.simulate): an
EM step is exactly Δ₁ = μ(s, a)Δt + σ(s, a)√Δt ξ, so the ORDER-1 estimate is unbiased for the
simulator's μ and D (away from the walls; the O(Δt) bias of order 1 is with respect to data from
the continuous-time process, e.g. a finer simulation sampled every Δt). Order 2 on EM data is
biased by −½(Lμ)Δt (the two-step EM chain is not the SDE), so use it on data from the
continuous-time process (finely simulated or measured), where its bias is O(Δt²).

Actions: with a ControlledSDE the simulator samples a_t ~ π(·|s_t) and holds it for Δt.

* order 1 with ``use_actions=True`` regresses on (s, a) and estimates μ(s, a) and D(s, a);
* ``use_actions=False`` regresses on s only and estimates the POLICY-AVERAGED μ̄(s) = E_π μ(s, A)
  exactly (order 1), and D(s) + Cov_π[μ(s, A)]Δt: the action noise adds an O(Δt) bias to D̂;
* order 2 spans two actions, a_{t+1} ~ π(·|s_{t+1}) resampled, so E[Δ₂ | s_t, a_t] is not an
  increment of the (s, a)-drift: order 2 with actions is refused (ValueError); with
  ``use_actions=False`` it estimates μ̄(s) (the policy-averaged drift) and D(s) up to the same
  O(Δt) action-noise term Cov_π[μ(s, A)]Δt (Richardson does not remove it: it comes from the
  resampling every Δt, not from the time expansion).

Model classes (least squares on stated features):

* ``"polynomial"``: μ̂ and each entry of D̂ a polynomial of total degree ≤ ``degree`` in (s, a)
  (monomials, graded order, :func:`monomial_exponents`);
* ``"linear-gaussian"``: μ̂(s, a) = A s + B a + c and a constant D̂ (the LQ problems' class).

In d dimensions (docs/DESIGN.md §4.2):

* :func:`fit_linear_gaussian`: the LQ class itself, μ̂ = Âs + B̂a (d(d + k) drift coefficients,
  no intercept) and a constant D̂ (d(d + 1)/2), by normal equations and the residuals' second
  moments, in O(N(d + k)) memory; :func:`linear_gaussian_lq` turns it, with the known reward and
  policy, into a :class:`LinearQuadraticProblem` whose V^π is the closed form;
* the polynomial class: :func:`polynomial_fit_bytes` estimates the design's memory before anything
  is allocated and :func:`fit_drift_diffusion` refuses (one line naming ``degree`` and the largest
  degree that fits) what does not fit in half the available memory;
* :func:`fit_neural_drift`: an MLP μ̂(s, a) (flax + optax) fitted to Δs/Δt, with a constant D̂
  or an MLP Cholesky factor L̂(s, a), D̂ = L̂L̂ᵀ, fitted to the centred second moments.

Walls: a reflected step's increment is not an SDE increment (docs/DESIGN.md §4.2). The default
treatment (``walls="unmirror"``) keeps every row: for a row whose step was reflected, each
coordinate whose start lies within reach of a wall (4·√(d̄_iΔt), d̄_i the diagonal of the mean of
Δ₁Δ₁ᵀ/Δt) has its observed end point mirrored back across the wall nearer that end point,
s′ ↦ 2w − s′. For a single Euler–Maruyama step this is exactly the free Euler end point the
reflection folded (one fold unless a step is longer than the box), so the increments are free
Euler increments, with no selection on the response and no row lost. In a corner a coordinate
that did not cross can be mirrored too.

On data from the continuous process (a path monitored at many substeps, or measured), a flagged
step's path may have touched the wall and come back: by the reflection principle (zero local
drift), of the paths that touched and end at distance d from the wall, half have their free end
across and half inside. ``walls="split"`` uses that posterior: each flagged row counts as two
rows, observed and mirrored back, of weight ½ each (the least squares then fits the conditional
mean of the first and second moments). Measured on the sample-efficiency data (10 substeps per
step; docs/results/sample-efficiency/README.md, "walls"): "split" is as good as dropping where
dropping works and far better where it does not (statediff1d at Δt = 0.1: value error ≈ 0.03
against 1.05–1.45), while "unmirror" is 1.5–3× worse than dropping at Δt ≤ 0.01 on these data.

The older treatment (``walls="drop"``) drops the rows whose step was reflected (both steps for
order 2) and every row whose state lies within ``wall_margin`` of a wall, and warns once per fit
with the fraction dropped. Dropping only the reflected rows does NOT remove the wall bias: it
is selection on the response. A step from within ≈ √(DΔt) of a wall that would have crossed it
is dropped, one that stayed is kept, so the kept increments near a wall are biased away from
it, by ≈ σ/√Δt per row over a layer of width ≈ σ√Δt: an O(1) bias of the coefficients that does
not vanish as Δt → 0 (measured on statediff1d, degree 3, Δt = 0.01, 10⁶ rows: the cubic drift
coefficient comes out −3.5 for a true 0, 67 standard errors off, with or without dropping the
reflected rows). Selection on the REGRESSOR is harmless for a class that contains the truth, so
the margin ("auto": 4·√(order·d̄·Δt), d̄ the largest diagonal entry of the mean of Δ₁Δ₁ᵀ/Δt)
removes the bias there, at a price: at Δt = 0.1 it drops up to 82–87 % of the rows and the fit
is then an extrapolation over the box (statediff1d at Δt = 0.1 keeps |s| < 0.18).

Uncertainty: standard errors from the cluster-robust sandwich, clustered by path,
Cov(β̂) = (XᵀX)⁻¹ [Σ_paths (X_pᵀe_p)(X_pᵀe_p)ᵀ] (XᵀX)⁻¹. The residuals are heteroscedastic
(Var(y | s) = D(s)/Δt varies with s) so the homoscedastic OLS formula would be wrong; for order 1
they are martingale differences, so clustering by path equals the heteroscedasticity-robust
(HC0) formula in expectation; for order 2 consecutive rows share a step (lag-1 correlation),
which clustering by path covers. The diffusion's standard errors treat the centring μ̂Δt as
known (its estimation error enters Z at order Δt·(μ̂ − μ), negligible against Z's own noise).

Positive definiteness: D̂ is a regression and can be indefinite somewhere. The diffusion the
model hands to the solvers, :meth:`IdentifiedModel.diffusion`, clips the eigenvalues of the raw
fit D̂_raw(s) pointwise to a floor (U diag(max(λ, floor)) Uᵀ); the fit reports on a check grid of
the box where (fraction, bounding box of the clipped points) and by how much (largest shortfall
floor − λ_min) it clipped.

All coefficients are float64; the jnp functions are evaluated under ``jax.enable_x64``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings
from dataclasses import dataclass, field
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit.checks import MEMORY_FRACTION, available_memory, format_bytes
from hjb_toolkit.domain import Box, Domain
from hjb_toolkit.lq import LinearQuadraticProblem
from hjb_toolkit.problem import FixedPolicyProblem
from hjb_toolkit.sde import ControlledSDE
from hjb_toolkit.simulate import Transitions

MODEL_CLASSES = ("polynomial", "linear-gaussian")
ORDERS = (1, 2)
_CHECK_POINTS = 4096  # check grid of the clipping report
_DEFAULT_FLOOR = 1e-2  # default floor: this fraction of the mean eigenvalue of D̂_raw on the check grid


def monomial_exponents(n_vars: int, degree: int) -> np.ndarray:
    """Exponents (p, n_vars) of every monomial of total degree ≤ ``degree`` (graded, then
    lexicographic): row 0 is the constant, then the linear terms x_0 … x_{d−1}, …"""
    rows = [e for total in range(degree + 1)
            for e in sorted(_compositions(n_vars, total), reverse=True)]
    return np.asarray(rows, dtype=np.int64).reshape(len(rows), n_vars)


def _compositions(n_vars: int, total: int):
    for c in itertools.combinations_with_replacement(range(n_vars), total):
        e = [0] * n_vars
        for j in c:
            e[j] += 1
        yield tuple(e)


def _features(x, exponents: np.ndarray):
    """Monomials of x (..., d) → (..., p); works on NumPy and jax arrays (static integer powers,
    so derivatives are exact, also at 0)."""
    xp = jnp if isinstance(x, jax.Array) else np
    cols = []
    for e in exponents:
        term = xp.ones(x.shape[:-1], dtype=x.dtype)
        for j, k in enumerate(e):
            if k:
                term = term * x[..., j] ** int(k)
        cols.append(term)
    return xp.stack(cols, axis=-1)


def _triu(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i ≤ j) of the upper triangle: the entries of D̂ that are fitted."""
    return np.triu_indices(n)


@dataclass(frozen=True)
class ClippingReport:
    """Where and by how much the eigenvalues of D̂_raw were clipped, on a check grid.

    Fields:
      floor: the eigenvalue floor.
      points: number of check-grid points (a tensor grid of the check box, corners included).
      fraction: fraction of them where λ_min(D̂_raw) < floor (0: no clipping there).
      min_eigenvalue: the smallest eigenvalue of D̂_raw on the grid.
      max_shortfall: max(floor − λ_min, 0) over the grid (how much was added at worst).
      clipped_lower, clipped_upper: bounding box of the clipped grid points in (s, a), or None.
      check_lower, check_upper: the check box.
    """

    floor: float
    points: int
    fraction: float
    min_eigenvalue: float
    max_shortfall: float
    clipped_lower: tuple[float, ...] | None
    clipped_upper: tuple[float, ...] | None
    check_lower: tuple[float, ...]
    check_upper: tuple[float, ...]

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True, eq=False)
class IdentifiedModel:
    """A fitted SDE: μ̂(s, a) = φ(s, a)ᵀ·drift_coef, D̂_raw^{ij}(s, a) = ψ(s, a)ᵀ·diffusion_coef[:, (ij)].

    Fields:
      model_class, degree, order: the class and estimator (module docstring).
      state_dim n, action_dim k (0 when fitted on states only).
      dt: Δt of the transitions.
      drift_exponents (p, n+k), diffusion_exponents (q, n+k): the monomials φ, ψ.
      drift_coef (p, n), drift_se (p, n): coefficients and their standard errors.
      diffusion_coef (q, n(n+1)/2), diffusion_se: coefficients of the upper-triangle entries
        (i ≤ j, in ``numpy.triu_indices`` order) of D̂_raw, and their standard errors.
      n_rows_total, n_rows_used, n_dropped: rows available, used, dropped (reflected steps and
        the wall margin); n_reflected_dropped: those dropped because a step was reflected.
      wall_margin: the distance from the walls within which rows were dropped (0: none).
      clip_floor: the eigenvalue floor of :meth:`diffusion`.
      clipping: the :class:`ClippingReport` on the check box.
      walls: the wall treatment ("unmirror", "drop"; module docstring).
      n_unmirrored: rows whose end point(s) were mirrored back across a wall ("unmirror").
    """

    model_class: str
    degree: int
    order: int
    state_dim: int
    action_dim: int
    dt: float
    drift_exponents: np.ndarray
    diffusion_exponents: np.ndarray
    drift_coef: np.ndarray
    drift_se: np.ndarray
    diffusion_coef: np.ndarray
    diffusion_se: np.ndarray
    n_rows_total: int
    n_rows_used: int
    n_dropped: int
    n_reflected_dropped: int
    wall_margin: float
    clip_floor: float
    clipping: ClippingReport = field(repr=False)
    walls: str = "drop"
    n_unmirrored: int = 0

    # --- evaluation --------------------------------------------------------------------------
    def _inputs(self, s, a):
        if self.action_dim == 0:
            if a is not None and np.shape(a)[-1] != 0:
                raise ValueError("this model was fitted on states only: call it without an action")
            return s
        if a is None:
            raise ValueError(f"this model was fitted on (s, a): give an action of dimension {self.action_dim}")
        xp = jnp if isinstance(s, jax.Array) or isinstance(a, jax.Array) else np
        return xp.concatenate([xp.asarray(s), xp.asarray(a, dtype=xp.asarray(s).dtype)], axis=-1)

    def drift(self, s, a=None):
        """μ̂: s (..., n) [and a (..., k)] → (..., n); NumPy in, NumPy out; jax in, jax out."""
        x = self._inputs(s, a)
        return _features(x, self.drift_exponents) @ _as(x, self.drift_coef)

    def raw_diffusion(self, s, a=None):
        """The unclipped least-squares D̂_raw: (..., n, n), symmetric, possibly indefinite."""
        return _symmetric(self._inputs(s, a), self.diffusion_exponents, self.diffusion_coef, self.state_dim)

    def diffusion(self, s, a=None):
        """D̂ = D̂_raw with its eigenvalues clipped to ``clip_floor`` where they fall below it:
        (..., n, n), symmetric positive definite."""
        return _clip(self.raw_diffusion(s, a), self.clip_floor)

    # --- hand-over to the solvers --------------------------------------------------------------
    def fixed_policy_problem(self, reward_rate: Callable, discount_rate: float, domain: Domain,
                             name: str | None = None, description: str = "") -> FixedPolicyProblem:
        """The fitted :class:`FixedPolicyProblem` (μ̂, D̂ clipped, the KNOWN reward rate ρ̄(s) and γ)
        on ``domain``, which every solver takes unchanged. Needs a fit on states only
        (``use_actions=False`` for transitions with actions: it is then the policy-averaged model)."""
        if self.action_dim:
            raise ValueError("fixed_policy_problem needs a model fitted on states only (the policy-averaged "
                             "drift); refit with use_actions=False, or use controlled_sde for a fit on (s, a)")
        if domain.dim != self.state_dim:
            raise ValueError(f"domain has dimension {domain.dim}, the model's state has {self.state_dim}")
        drift, diffusion = self._jnp_functions()
        label = name or "identified"
        desc = description or (f"identified from {self.n_rows_used} transitions (Δt={self.dt:g}): {self.model_class}"
                               f" degree {self.degree}, order {self.order}")
        return FixedPolicyProblem(domain, lambda s: drift(s), lambda s: diffusion(s), reward_rate, discount_rate,
                                  name=label, description=desc)

    def structure(self) -> tuple:
        """Everything that fixes this model's functions but its coefficient values (class, degree,
        dimensions, exponents): fits with equal structures differ only in ``drift_coef``,
        ``diffusion_coef`` and ``clip_floor``, so one compiled program can serve them all
        (:meth:`with_coefficients`)."""
        return (self.model_class, self.degree, self.state_dim, self.action_dim,
                self.drift_exponents.tobytes(), self.drift_exponents.shape,
                self.diffusion_exponents.tobytes(), self.diffusion_exponents.shape)

    def coefficients(self) -> dict:
        """The values :meth:`with_coefficients` takes: ``drift``, ``diffusion`` (float64 arrays) and
        ``floor`` (the eigenvalue floor)."""
        return {"drift": np.asarray(self.drift_coef, np.float64), "diffusion": np.asarray(self.diffusion_coef, np.float64),
                "floor": np.float64(self.clip_floor)}

    def with_coefficients(self, coefficients: dict) -> "IdentifiedModel":
        """This model with :meth:`coefficients` replaced (arrays or tracers: a compiled program's
        arguments); the standard errors and the reports are this model's."""
        return dataclasses.replace(self, drift_coef=coefficients["drift"], diffusion_coef=coefficients["diffusion"],
                                   clip_floor=coefficients["floor"])

    def controlled_sde(self, reward_rate: Callable) -> ControlledSDE:
        """The fitted :class:`ControlledSDE`: μ̂(s, a), σ̂(s, a) = chol D̂(s, a) (clipped) and the KNOWN
        reward rate ρ(s, a). Needs a fit on (s, a) (transitions with actions, ``use_actions=True``)."""
        if not self.action_dim:
            raise ValueError("controlled_sde needs a model fitted on (s, a) (transitions with actions)")
        drift, diffusion = self._jnp_functions()
        return ControlledSDE(drift=lambda s, a: drift(s, a),
                             diffusion=lambda s, a: jnp.linalg.cholesky(diffusion(s, a)),
                             reward_rate=reward_rate)

    def _jnp_functions(self):
        """μ̂ and D̂ as jax.numpy functions of one point (float64 constants baked in)."""
        def drift(s, a=None):
            return self.drift(jnp.asarray(s), None if a is None else jnp.asarray(a))

        def diffusion(s, a=None):
            return self.diffusion(jnp.asarray(s), None if a is None else jnp.asarray(a))

        return drift, diffusion

    def summary(self) -> dict:
        """JSON-ready description: class, order, rows, coefficients with standard errors, clipping."""
        return dict(model_class=self.model_class, degree=self.degree, order=self.order, dt=self.dt,
                    state_dim=self.state_dim, action_dim=self.action_dim,
                    n_rows_total=self.n_rows_total, n_rows_used=self.n_rows_used, n_dropped=self.n_dropped,
                    n_reflected_dropped=self.n_reflected_dropped, wall_margin=self.wall_margin,
                    walls=self.walls, n_unmirrored=self.n_unmirrored,
                    drift_exponents=self.drift_exponents.tolist(), drift_coef=self.drift_coef.tolist(),
                    drift_se=self.drift_se.tolist(), diffusion_exponents=self.diffusion_exponents.tolist(),
                    diffusion_coef=self.diffusion_coef.tolist(), diffusion_se=self.diffusion_se.tolist(),
                    clipping=self.clipping.as_dict())


def _symmetric(x, exponents: np.ndarray, coef: np.ndarray, n: int):
    """The symmetric (..., n, n) matrix whose upper-triangle entries are ψ(x)ᵀ·coef."""
    xp = jnp if isinstance(x, jax.Array) else np
    entries = _features(x, exponents) @ _as(x, coef)  # (..., n(n+1)/2)
    iu, ju = _triu(n)
    out = xp.zeros(entries.shape[:-1] + (n, n), dtype=entries.dtype)
    if xp is np:
        out[..., iu, ju] = entries
        out[..., ju, iu] = entries
        return out
    return out.at[..., iu, ju].set(entries).at[..., ju, iu].set(entries)


def _as(x, coef: np.ndarray):
    return jnp.asarray(coef, dtype=x.dtype) if isinstance(x, jax.Array) else np.asarray(coef, dtype=x.dtype)


def _clip(d, floor: float):
    """U diag(max(λ, floor)) Uᵀ where λ_min < floor, else d unchanged (so the unclipped region keeps
    D̂_raw exactly, and its derivatives)."""
    if isinstance(d, jax.Array):
        lam, u = jnp.linalg.eigh(d)
        fixed = (u * jnp.maximum(lam, floor)[..., None, :]) @ jnp.swapaxes(u, -1, -2)
        # a select, not arithmetic: the eigenvector tangents of the unused branch (NaN where
        # eigenvalues coincide) do not reach the result
        return jnp.where((lam[..., :1] < floor)[..., None], fixed, d)
    lam, u = np.linalg.eigh(d)
    fixed = (u * np.maximum(lam, floor)[..., None, :]) @ np.swapaxes(u, -1, -2)
    return np.where((lam[..., :1] < floor)[..., None], fixed, d)


# ----------------------------------------------------------------------------- the fit

def _check_choice(name, value, valid):
    if value not in valid:
        raise ValueError(f"{name} must be one of {', '.join(map(str, valid))}, got {value!r}")


def _rows(transitions: Transitions, order: int, drop_reflected: bool, free: np.ndarray | None = None):
    """Per-row arrays in the (P, T') layout of the paths: states, actions, Δ₁, Δ₂ (order 2), and
    the reflected mark of the row (either step for order 2). ``free``: the (P, T, n) free increments
    of :func:`_unmirrored` in place of the observed ones (then Δ₂ = Δ₁(t) + Δ₁(t+1), no marks)."""
    s = np.asarray(transitions.obs, np.float64)
    nxt = np.asarray(transitions.next_obs, np.float64)
    act = np.asarray(transitions.action, np.float64)
    if s.ndim != 3:
        raise ValueError(f"transitions must have leading shape (n_paths, n_steps), got obs shape {s.shape}")
    refl = (np.zeros(s.shape[:2], bool) if transitions.reflected is None
            else np.asarray(transitions.reflected, bool))
    d1 = nxt - s if free is None else free
    if free is not None:
        refl = np.zeros_like(refl)
    if order == 1:
        return s, act, d1, None, refl
    if s.shape[1] < 2:
        raise ValueError("order 2 needs paths of at least 2 steps (two consecutive steps per row)")
    d2 = nxt[:, 1:] - s[:, :-1] if free is None else free[:, :-1] + free[:, 1:]
    return s[:, :-1], act[:, :-1], d1[:, :-1], d2, refl[:, :-1] | refl[:, 1:]


def _near_wall(s: np.ndarray, domain: Domain | None, margin: float | None) -> np.ndarray:
    if not margin:
        return np.zeros(s.shape[:-1], bool)
    if not isinstance(domain, Box):
        raise ValueError("wall_margin needs the domain (a Box) whose walls it measures from")
    lo, hi = np.asarray(domain.lower), np.asarray(domain.upper)
    return np.any((s - lo < margin) | (hi - s < margin), axis=-1)


WALLS = ("unmirror", "split", "bridge", "drop")

#: The weight of the mirrored-back end point of a flagged step under walls="split": the reflection
#: principle's posterior for a continuously monitored path with negligible local drift (of the paths
#: that touched the wall and end at distance d from it, half have their free end across, half inside).
SPLIT_WEIGHT = 0.5
"""The wall treatments of :func:`fit_drift_diffusion` (module docstring)."""


def unmirror(start: np.ndarray, end: np.ndarray, reflected: np.ndarray, lower, upper, reach) -> tuple:
    """End points of reflected steps mirrored back across the wall they were folded at.

    For a row with ``reflected`` set, each coordinate i whose start lies within ``reach[i]`` of its
    nearer wall w (the wall nearer to the observed end point) gets end_i ↦ 2w − end_i: the
    inverse of one mirror fold, which for a single Euler step returns the free Euler end point.
    start, end (..., n), reflected (...) → (the new end points, the (...) mask of rows changed)."""
    lo, hi = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
    reach = np.broadcast_to(np.asarray(reach, np.float64), lo.shape)
    near_lo = (end - lo) <= (hi - end)
    wall = np.where(near_lo, lo, hi)
    within = np.abs(start - wall) < reach
    flip = np.asarray(reflected, bool)[..., None] & within
    return np.where(flip, 2.0 * wall - end, end), flip.any(axis=-1)


def _warn_dropped(dropped: int, total: int, margin: float) -> None:
    """One warning per fit: the share of rows the "drop" treatment discarded."""
    if dropped:
        warnings.warn(f"identification dropped {dropped} of {total} rows ({100.0 * dropped / total:.1f} %) at the "
                      f"walls (reflected steps and a wall margin of {margin:.3g}); walls='unmirror' keeps them",
                      stacklevel=3)


def _least_squares(x: np.ndarray, y: np.ndarray, w: np.ndarray):
    """Weighted (0/1) least squares per column of y with standard errors clustered by path.

    x (P, T, p), y (P, T, r), w (P, T) in {0, 1} → coef (p, r), se (p, r), residuals (P, T, r)."""
    p, r = x.shape[-1], y.shape[-1]
    xw = x * w[..., None]
    flat_x, flat_y, flat_xw = x.reshape(-1, p), y.reshape(-1, r), xw.reshape(-1, p)
    # scale the columns (monomials of different degree differ by orders of magnitude)
    scale = np.sqrt(np.maximum((flat_xw ** 2).sum(0), 1e-300))
    gram = (flat_xw / scale).T @ (flat_x / scale)
    rank = np.linalg.matrix_rank(gram)
    if rank < p:
        raise ValueError(f"the design is rank deficient ({rank} < {p} features) on the rows used: too few rows, "
                         "or a degree too high for the data (e.g. actions that are a function of the state)")
    gram_inv = np.linalg.inv(gram)
    coef = (gram_inv @ ((flat_xw / scale).T @ flat_y)) / scale[:, None]
    resid = (y - x @ coef) * w[..., None]
    scores = np.einsum("ptf,ptr->prf", xw / scale, resid)  # (P, r, p): per-path X_pᵀe_p
    meat = np.einsum("prf,prg->rfg", scores, scores)  # (r, p, p)
    cov = gram_inv[None] @ meat @ gram_inv[None]
    se = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0)).T / scale[:, None]
    return coef, se, resid


def fit_drift_diffusion(transitions: Transitions, *, model_class: str = "polynomial", degree: int = 2,
                        order: int = 1, drop_reflected: bool = True, clip_floor: float | None = None,
                        use_actions: bool = True, dt: float | None = None, domain: Domain | None = None,
                        wall_margin: float | str | None = "auto", walls: str = "unmirror") -> IdentifiedModel:
    """Least-squares μ̂ and D̂ from transitions (module docstring for the estimators).

    Args:
      transitions: :class:`hjb_toolkit.simulate.Transitions` (P, T); for order 2, consecutive steps
        of each path.
      model_class: ``"polynomial"`` (μ̂ and D̂ of total degree ≤ ``degree`` in (s, a)) or
        ``"linear-gaussian"`` (μ̂ = A s + B a + c, D̂ constant; ``degree`` is ignored).
      degree: total degree ≥ 0 of the polynomial class.
      order: 1 (one-step, bias O(Δt)) or 2 (two-step, bias O(Δt²); no actions).
      drop_reflected: drop the rows whose step (either step for order 2) was reflected at a wall.
      clip_floor: eigenvalue floor of D̂ (> 0); None: 1 % of the mean eigenvalue of D̂_raw on the
        check grid.
      use_actions: regress on (s, a) when the transitions carry actions; False: on s only (the
        policy-averaged model).
      dt: Δt, when ``transitions.dt`` is 0 (transitions from ``make_kernel``).
      domain: the Box of the problem: the check box of the clipping report and the walls of
        ``wall_margin`` (default: the bounding box of the states used, and no margin).
      wall_margin: ``walls="drop"`` only: with a Box ``domain``, drop also every row whose state lies
        within this distance of a wall (state units); "auto" (default): 4·√(order·d̄·Δt) (module
        docstring); None or 0: no margin. A number needs ``domain``; "auto" without a Box domain
        is no margin.
      walls: "unmirror" (default, with a Box ``domain`` and reflection marks: reflected end points
        are mirrored back across the wall and every row is kept; exact on single Euler steps),
        "split" (each reflected row half observed, half mirrored back: for data from the
        continuous process, e.g. substeps), ``drop_reflected`` and ``wall_margin`` then unused; or
        "drop" (drop reflected and near-wall rows; one warning with the fraction dropped). Without
        a Box domain or marks, "unmirror" and "split" change nothing.

    Returns:
      An :class:`IdentifiedModel`.
    """
    _check_choice("model_class", model_class, MODEL_CLASSES)
    _check_choice("order", order, ORDERS)
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 0:
        raise ValueError(f"degree must be an integer >= 0, got {degree!r}")
    step = float(transitions.dt if dt is None else dt)
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"dt must be finite and > 0 (transitions.dt is {transitions.dt!r}; pass dt= for "
                         "transitions from make_kernel)")
    if clip_floor is not None and not (math.isfinite(clip_floor) and clip_floor > 0):
        raise ValueError(f"clip_floor must be None or finite and > 0, got {clip_floor!r}")
    if wall_margin is not None and wall_margin != "auto" and not (
            isinstance(wall_margin, (int, float, np.floating)) and math.isfinite(wall_margin) and wall_margin >= 0):
        raise ValueError(f"wall_margin must be 'auto', None or a finite number >= 0, got {wall_margin!r}")
    _check_choice("walls", walls, WALLS)
    n_unmirrored, weight = 0, None
    if walls in ("unmirror", "split") and isinstance(domain, Box) and transitions.reflected is not None:
        free, changed = _unmirrored(transitions, domain, step)
        n_unmirrored = int(changed.sum())
        drop_reflected, wall_margin = False, None
    else:
        free = None
    s, act, d1, d2, refl = _rows(transitions, order, drop_reflected, free)
    if walls == "bridge" and isinstance(domain, Box):
        observed = np.asarray(transitions.next_obs, np.float64) - np.asarray(transitions.obs, np.float64)
        mirrored, q = _bridge(np.asarray(transitions.obs, np.float64), observed, domain, step)
        n_unmirrored = int(np.sum(q > 0.5))
        s, act, d1, d2, weight = _split_rows(np.asarray(transitions.obs, np.float64),
                                             np.asarray(transitions.action, np.float64), observed, mirrored, q > 0,
                                             order, q)
        refl = np.zeros(s.shape[:2], bool)
        drop_reflected, wall_margin = False, None
    elif free is not None and walls == "split":
        observed = np.asarray(transitions.next_obs, np.float64) - np.asarray(transitions.obs, np.float64)
        s, act, d1, d2, weight = _split_rows(np.asarray(transitions.obs, np.float64),
                                             np.asarray(transitions.action, np.float64), observed, free, changed,
                                             order, SPLIT_WEIGHT)
        refl = np.zeros(s.shape[:2], bool)
    if walls == "drop" and wall_margin == "auto" and not isinstance(domain, Box) and refl.any():
        warnings.warn(f"{int(refl.sum())} steps were reflected at a wall, but no domain was given: the rows near "
                      "the walls bias the fit even with the reflected ones dropped; pass domain= (the Box) for "
                      "the wall margin (hjb_toolkit.identify module docstring)", stacklevel=2)
    if wall_margin == "auto":
        d_bar = float(np.max(np.mean(d1.reshape(-1, d1.shape[-1]) ** 2, axis=0))) / step
        wall_margin = 4.0 * math.sqrt(order * d_bar * step) if isinstance(domain, Box) else None
    n = s.shape[-1]
    k = act.shape[-1] if use_actions else 0
    if order == 2 and k:
        raise ValueError("order 2 with actions is not an increment of the (s, a)-drift (a_{t+1} is resampled); "
                         "use order=1, or use_actions=False to estimate the policy-averaged drift μ̄(s)")
    x_in = np.concatenate([s, act], axis=-1) if k else s
    drop_refl = refl if drop_reflected else np.zeros_like(refl)
    keep = ~(drop_refl | _near_wall(s, domain, wall_margin))
    if keep.sum() == 0:
        raise ValueError("no rows left after dropping the reflected and near-wall steps")
    _warn_dropped(int(keep.size - keep.sum()), int(keep.size), float(wall_margin or 0.0))
    if model_class == "polynomial":
        check_polynomial_memory(keep.size, s.shape[0], n, k, int(degree))
    w = keep.astype(np.float64) if weight is None else weight
    if model_class == "polynomial":
        e_mu = e_d = monomial_exponents(n + k, int(degree))
    else:
        e_mu, e_d = monomial_exponents(n + k, 1), monomial_exponents(n + k, 0)
    phi = _features(x_in, e_mu)
    if order == 1:
        y = d1 / step
    else:
        y = (4.0 * d1 - d2) / (2.0 * step)
    mu_coef, mu_se, _ = _least_squares(phi, y, w)
    mu_hat = phi @ mu_coef  # (P, T, n)
    iu, ju = _triu(n)

    def centred(delta, h):
        c = delta - h * mu_hat
        return c[..., iu] * c[..., ju]

    if order == 1:
        z = centred(d1, step) / step
    else:
        z = (4.0 * centred(d1, step) - centred(d2, 2.0 * step)) / (2.0 * step)
    d_coef, d_se, _ = _least_squares(_features(x_in, e_d), z, w)
    n_total = int(keep.size) if weight is None else int(round(weight.sum()))
    lo, hi = _check_box(x_in[keep], domain, n)
    grid = _check_grid(Box(lo, hi))
    lam = np.linalg.eigvalsh(_symmetric(grid, e_d, d_coef, n))
    floor = float(clip_floor) if clip_floor is not None else _DEFAULT_FLOOR * max(float(lam.mean()), 1e-12)
    return IdentifiedModel(model_class=model_class, degree=int(degree) if model_class == "polynomial" else 1,
                           order=int(order), state_dim=n, action_dim=k, dt=step, drift_exponents=e_mu,
                           diffusion_exponents=e_d, drift_coef=mu_coef, drift_se=mu_se, diffusion_coef=d_coef,
                           diffusion_se=d_se, n_rows_total=n_total, n_rows_used=int(round(w.sum())),
                           n_dropped=n_total - int(round(w.sum())), n_reflected_dropped=int(drop_refl.sum()),
                           wall_margin=float(wall_margin or 0.0), clip_floor=floor,
                           clipping=clipping_report(grid, lam[:, 0], floor, lo, hi), walls=walls,
                           n_unmirrored=int(n_unmirrored))


DEGREE_CHOICES = tuple(range(1, 7))
"""The degrees :func:`select_degree` tries by default."""


def _paths_slice(transitions: Transitions, start: int, stop: int) -> Transitions:
    """Paths [start, stop) of ``transitions`` (the second successor, if any, left out)."""
    cut = lambda x: None if x is None else np.asarray(x)[start:stop]  # noqa: E731
    return Transitions(obs=cut(transitions.obs), action=cut(transitions.action), reward=cut(transitions.reward),
                       next_obs=cut(transitions.next_obs), reflected=cut(transitions.reflected), dt=transitions.dt)


def select_degree(transitions: Transitions, *, degrees=DEGREE_CHOICES, holdout: float = 0.2, order: int = 1,
                  **fit_options) -> tuple[int, dict[int, float]]:
    """The polynomial degree with the smallest held-out error of the drift target.

    The paths are split (the last ``holdout`` share held out, whole paths, so held-out rows are
    independent of the fit's); each degree is fitted (:func:`fit_drift_diffusion`, ``order`` and
    ``fit_options``) on the rest and scored by the mean of ‖y − μ̂(s)‖² over the held-out rows, y the
    order's drift target (Δ₁/Δt, or (4Δ₁ − Δ₂)/(2Δt)) with the fit's wall treatment (reflected end
    points mirrored back for "unmirror"/"split"; the rows a "drop" fit would drop are not scored).
    E‖y − μ̂‖² = E‖y − μ‖² + E‖μ − μ̂‖²: the first term, the increments' noise, is the same for every
    degree, so the ranking is by the fitted drift's error on the data's state distribution. The
    diffusion takes the same degree. A degree the data cannot support (rank deficient) is skipped.
    Returns (the degree, {degree: held-out mean squared error})."""
    p = np.asarray(transitions.obs).shape[0]
    cut = int(round(p * (1.0 - holdout)))
    if not (0.0 < holdout < 1.0) or cut < 1 or cut >= p:
        raise ValueError(f"select_degree needs at least 2 paths and holdout in (0, 1), got {p} paths, {holdout!r}")
    train, test = _paths_slice(transitions, 0, cut), _paths_slice(transitions, cut, p)
    step = float(transitions.dt if fit_options.get("dt") is None else fit_options["dt"])
    domain = fit_options.get("domain")
    walls = fit_options.get("walls", "unmirror")
    free = None
    if walls != "drop" and isinstance(domain, Box) and test.reflected is not None:
        free, _ = _unmirrored(test, domain, step)
    s, _, d1, d2, refl = _rows(test, order, walls == "drop", free)
    y = d1 / step if order == 1 else (4.0 * d1 - d2) / (2.0 * step)
    use = ~refl if walls == "drop" else np.ones(refl.shape, bool)
    scores: dict[int, float] = {}
    for degree in degrees:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model = fit_drift_diffusion(train, model_class="polynomial", degree=int(degree), order=order,
                                            **fit_options)
        except ValueError:
            continue
        mu = model.drift(s[use]) if model.action_dim == 0 else None
        if mu is None:
            raise ValueError("select_degree scores state-only fits: pass use_actions=False")
        scores[int(degree)] = float(np.mean(np.sum((y[use] - np.asarray(mu)) ** 2, axis=-1)))
    if not scores:
        raise ValueError(f"no degree in {tuple(degrees)} could be fitted on {cut} paths")
    return min(scores, key=scores.get), scores


def _unmirrored(transitions: Transitions, domain: Box, step: float) -> tuple[np.ndarray, np.ndarray, int]:
    """The free increments of every step (reflected end points mirrored back, :func:`unmirror`,
    reach per coordinate 4·√(d̄_iΔt), d̄_i the mean of Δ₁,i²/Δt over all rows), the rows'
    reflection marks cleared, and how many rows changed."""
    s = np.asarray(transitions.obs, np.float64)
    nxt = np.asarray(transitions.next_obs, np.float64)
    if s.ndim != 3:
        raise ValueError(f"transitions must have leading shape (n_paths, n_steps), got obs shape {s.shape}")
    refl = np.asarray(transitions.reflected, bool)
    d_bar = np.mean((nxt - s).reshape(-1, s.shape[-1]) ** 2, axis=0) / step
    new_end, changed = unmirror(s, nxt, refl, domain.lower, domain.upper, 4.0 * np.sqrt(d_bar * step))
    return new_end - s, changed


def _bridge(s: np.ndarray, observed: np.ndarray, domain: Box, step: float) -> tuple[np.ndarray, np.ndarray]:
    """walls="bridge": per row, the increment mirrored back across the wall nearest its end point in
    the coordinate most likely to have crossed, and that posterior q = 1/(1 + exp(2ab/(d̄_iΔt))), a and
    b the start's and the end point's distances to that wall (a Gaussian step of variance d̄_iΔt,
    no local drift: the free end at −b against +b). Needs no reflection marks."""
    lo, hi = np.asarray(domain.lower, np.float64), np.asarray(domain.upper, np.float64)
    end = s + observed
    d_bar = np.maximum(np.mean(observed.reshape(-1, s.shape[-1]) ** 2, axis=0) / step, 1e-300)
    wall = np.where((end - lo) <= (hi - end), lo, hi)
    a, b = np.abs(s - wall), np.abs(end - wall)
    q_all = 1.0 / (1.0 + np.exp(np.minimum(2.0 * a * b / (d_bar * step), 700.0)))
    i = np.argmax(q_all, axis=-1)[..., None]
    q = np.take_along_axis(q_all, i, axis=-1)[..., 0]
    q = np.where(q > 1e-12, q, 0.0)
    onehot = np.arange(s.shape[-1]) == i
    mirrored = np.where(onehot, 2.0 * wall - end, end) - s
    return mirrored, q


def _split_rows(s, act, observed, free, changed, order: int, q: float):
    """walls="split": every flagged step stands for two weighted rows, its observed increment
    (weight 1 − q) and its mirrored-back one (weight q); unflagged steps one row of weight 1 (the
    second copy weight 0). Least squares with these weights uses the conditional mean of each row's
    targets under the posterior q (first AND second moments, so μ̂ and D̂ alike). Order 2 combines
    the two steps' choices (four copies, weights multiplied). The copies sit along the time axis, so
    the standard errors still cluster by path. Returns s, actions, Δ₁, Δ₂ (or None), weights."""
    wb = np.where(changed, q, 0.0)  # q: a number, or per row (walls="bridge")
    wa = 1.0 - wb
    if order == 1:
        return (np.concatenate([s, s], axis=1), np.concatenate([act, act], axis=1),
                np.concatenate([observed, free], axis=1), None, np.concatenate([wa, wb], axis=1))
    inc, wts = (observed, free), (wa, wb)
    d1s, d2s, ws = [], [], []
    for i in (0, 1):
        for j in (0, 1):
            d1s.append(inc[i][:, :-1])
            d2s.append(inc[i][:, :-1] + inc[j][:, 1:])
            ws.append(wts[i][:, :-1] * wts[j][:, 1:])
    return (np.concatenate([s[:, :-1]] * 4, axis=1), np.concatenate([act[:, :-1]] * 4, axis=1),
            np.concatenate(d1s, axis=1), np.concatenate(d2s, axis=1), np.concatenate(ws, axis=1))


def _check_grid(box: Box) -> np.ndarray:
    """The check points of the clipping report: a tensor grid of ``box`` (corners included) with at
    most :data:`_CHECK_POINTS` points; in a dimension where even 2 per axis exceed them, the centre
    and uniform draws (seeded)."""
    dim = box.dim
    per_axis = max(2, int(np.floor(_CHECK_POINTS ** (1.0 / dim))))
    if per_axis ** dim <= _CHECK_POINTS:
        return box.grid(per_axis)
    return np.vstack([box.center[None], box.sample(np.random.default_rng(0), _CHECK_POINTS - 1)])


def n_monomials(n_vars: int, degree: int) -> int:
    """C(n_vars + degree, degree): the number of monomials of total degree ≤ ``degree``."""
    return math.comb(int(n_vars) + int(degree), int(degree))


def polynomial_fit_bytes(n_rows: int, n_paths: int, state_dim: int, action_dim: int, degree: int,
                         diffusion_degree: int | None = None) -> int:
    """Estimated peak bytes of :func:`fit_drift_diffusion` (float64): the features (p drift, q
    diffusion monomials of the n + k inputs), targets and residuals of N rows, the diffusion's
    n(n+1)/2 targets, the per-path scores (P × r × p) and the r sandwich matrices (p × p) of the
    cluster-robust standard errors."""
    n, k = int(state_dim), int(action_dim)
    p = n_monomials(n + k, degree)
    q = n_monomials(n + k, degree if diffusion_degree is None else diffusion_degree)
    r = n * (n + 1) // 2
    rows = int(n_rows) * (4 * max(p, q) + 3 * r + 4 * n + (n + k))
    sandwich = int(n_paths) * max(r * q, n * p) + 3 * max(r * q * q, n * p * p) + 2 * max(p, q) ** 2
    return 8 * (rows + sandwich)


def check_polynomial_memory(n_rows: int, n_paths: int, state_dim: int, action_dim: int, degree: int,
                            diffusion_degree: int | None = None, *, label: str = "degree") -> None:
    """ValueError (one line naming ``label`` and the largest degree that fits) when
    :func:`polynomial_fit_bytes` exceeds half the available memory."""
    budget = int(MEMORY_FRACTION * available_memory())
    need = polynomial_fit_bytes(n_rows, n_paths, state_dim, action_dim, degree, diffusion_degree)
    if need <= budget:
        return
    largest = -1
    for g in range(int(degree) - 1, -1, -1):
        if polynomial_fit_bytes(n_rows, n_paths, state_dim, action_dim, g, min(g, diffusion_degree or g)) <= budget:
            largest = g
            break
    p = n_monomials(state_dim + action_dim, degree)
    hint = (f"the largest degree that fits is {largest}" if largest >= 0
            else f"no degree fits at {n_rows} rows: use fewer rows")
    raise ValueError(f"{label}={degree} in {state_dim + action_dim} variables ({p} monomials per coefficient, "
                     f"{n_rows} rows) needs about {format_bytes(need)}, more than half the available memory "
                     f"({format_bytes(budget)}); {hint}")


def _check_box(x: np.ndarray, domain: Domain | None, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The check box in (s, a): the domain's box for s (else the states' bounding box) × the
    actions' bounding box."""
    lo, hi = x.min(axis=0), x.max(axis=0)
    if isinstance(domain, Box):
        lo[:n], hi[:n] = domain.lower, domain.upper
    hi = np.where(hi > lo, hi, lo + 1e-12)
    return lo, hi


def clipping_report(points: np.ndarray, lam_min: np.ndarray, floor: float, lower, upper) -> ClippingReport:
    """The :class:`ClippingReport` of eigenvalues ``lam_min`` (m,) at ``points`` (m, d)."""
    bad = lam_min < floor
    where = points[bad]
    return ClippingReport(floor=float(floor), points=int(points.shape[0]), fraction=float(bad.mean()),
                          min_eigenvalue=float(lam_min.min()),
                          max_shortfall=float(max(floor - lam_min.min(), 0.0)),
                          clipped_lower=tuple(map(float, where.min(0))) if bad.any() else None,
                          clipped_upper=tuple(map(float, where.max(0))) if bad.any() else None,
                          check_lower=tuple(map(float, lower)), check_upper=tuple(map(float, upper)))


# ----------------------------------------------------------------------------- the LQ class in d dimensions

def _flat_rows(transitions: Transitions, use_actions: bool, drop_reflected: bool):
    s = np.asarray(transitions.obs, np.float64)
    if s.ndim != 3:
        raise ValueError(f"transitions must have leading shape (n_paths, n_steps), got obs shape {s.shape}")
    n = s.shape[-1]
    delta = (np.asarray(transitions.next_obs, np.float64) - s).reshape(-1, n)
    act = np.asarray(transitions.action, np.float64)
    x = s.reshape(-1, n)
    if use_actions and act.shape[-1]:
        x = np.concatenate([x, act.reshape(x.shape[0], -1)], axis=1)
    keep = np.ones(x.shape[0], bool)
    if drop_reflected and transitions.reflected is not None:
        keep = ~np.asarray(transitions.reflected, bool).reshape(-1)
    return x[keep], delta[keep], int(keep.size), int((~keep).sum())


def fit_linear_gaussian(transitions: Transitions, *, use_actions: bool = True, dt: float | None = None,
                        drop_reflected: bool = True, clip_floor: float | None = None,
                        standard_errors: bool = True) -> IdentifiedModel:
    """The linear-Gaussian class in any d: μ̂(s, a) = Âs + B̂a (no intercept: the LQ family's
    class, d(d + k) coefficients) and a constant D̂ (d(d + 1)/2), order 1, for data on the whole
    space (reflected rows, if any, are dropped).

    Estimators, with x = (s, a) (or s with ``use_actions=False``), y = Δs/Δt, N rows:
    [Â B̂]ᵀ = (XᵀX)⁻¹Xᵀy (normal equations, (d + k)² memory) and D̂ = CᵀC/(NΔt) with
    C = Δs − μ̂Δt, the least-squares constant fit of the centred second moments, formed without
    the N × d(d + 1)/2 targets. On the simulator's Euler data both are unbiased (module docstring;
    with ``use_actions=False`` D̂ carries the O(Δt) action-noise term). Standard errors: HC0
    (heteroscedasticity-robust; the order-1 residuals are martingale differences) for the drift,
    and sd(cᵢcⱼ/Δt)/√N for D̂ (from (C∘C)ᵀ(C∘C), d² memory).

    Returns an :class:`IdentifiedModel` (``model_class="linear-gaussian"``, drift exponents the
    d + k linear monomials, diffusion exponent the constant); :func:`linear_gaussian_lq` makes
    it an LQ problem.
    """
    step = float(transitions.dt if dt is None else dt)
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"dt must be finite and > 0 (transitions.dt is {transitions.dt!r}; pass dt= for "
                         "transitions from make_kernel)")
    x, delta, n_total, n_refl = _flat_rows(transitions, use_actions, drop_reflected)
    n_rows, n = delta.shape
    p = x.shape[1]
    k = p - n
    if n_rows <= p:
        raise ValueError(f"fit_linear_gaussian needs more rows than the {p} regressors, got {n_rows}")
    gram = x.T @ x
    if np.linalg.matrix_rank(gram) < p:
        raise ValueError(f"the design is rank deficient (< {p} regressors): too few rows, or actions that are a "
                         "function of the state (use use_actions=False)")
    coef = np.linalg.solve(gram, x.T @ (delta / step))  # (p, n)
    c = delta - step * (x @ coef)  # (N, n) centred increments
    d_hat = c.T @ c / (n_rows * step)
    iu, ju = _triu(n)
    d_coef = d_hat[iu, ju][None, :]
    if standard_errors:
        gram_inv = np.linalg.inv(gram)
        e = c / step  # drift residuals
        se = np.empty_like(coef)
        for j in range(n):  # HC0: (XᵀX)⁻¹ Xᵀdiag(e_j²)X (XᵀX)⁻¹
            meat = (x * e[:, j:j + 1] ** 2).T @ x
            se[:, j] = np.sqrt(np.maximum(np.diag(gram_inv @ meat @ gram_inv), 0.0))
        c2 = c * c
        second = (c2.T @ c2) / (n_rows * step ** 2)
        d_se = np.sqrt(np.maximum(second[iu, ju] - d_coef[0] ** 2, 0.0) / n_rows)[None, :]
    else:
        se, d_se = np.full_like(coef, np.nan), np.full_like(d_coef, np.nan)
    lam = np.linalg.eigvalsh(d_hat)
    floor = float(clip_floor) if clip_floor is not None else _DEFAULT_FLOOR * max(float(lam.mean()), 1e-12)
    e_mu = monomial_exponents(p, 1)[1:]
    e_d = monomial_exponents(p, 0)
    origin = np.zeros((1, p))
    return IdentifiedModel(model_class="linear-gaussian", degree=1, order=1, state_dim=n, action_dim=k, dt=step,
                           drift_exponents=e_mu, diffusion_exponents=e_d, drift_coef=coef, drift_se=se,
                           diffusion_coef=d_coef, diffusion_se=d_se, n_rows_total=n_total, n_rows_used=n_rows,
                           n_dropped=n_total - n_rows, n_reflected_dropped=n_refl, wall_margin=0.0, clip_floor=floor,
                           clipping=clipping_report(origin, lam[:1], floor, origin[0], origin[0]))


def linear_gaussian_lq(model: IdentifiedModel, known: LinearQuadraticProblem) -> LinearQuadraticProblem:
    """The fitted linear-Gaussian model as an LQ problem, whose V^π then has the closed form
    ("model-based, closed form"): Â, B̂ and σ̂ = chol D̂ (clipped) from the fit; the reward (Q, R),
    the policy (K, Σ_a) and γ from ``known`` (they are not learned).

    A fit on states only (``use_actions=False``) estimates the closed loop Â_cl directly: the
    problem is then (A = Â_cl, B = 0, K), for which A − BK = Â_cl and the reward keeps KᵀRK and
    tr(RΣ_a). Raises ValueError (from :class:`LinearQuadraticProblem`) when Â_cl − γ/2 I is not
    Hurwitz (a fit from too few rows can be unstable: V̂ is then infinite)."""
    if not isinstance(model, IdentifiedModel) or model.model_class != "linear-gaussian":
        raise ValueError("linear_gaussian_lq needs a linear-gaussian IdentifiedModel (fit_linear_gaussian)")
    n = model.state_dim
    if known.dim != n:
        raise ValueError(f"the known problem has dimension {known.dim}, the model {n}")
    exps = model.drift_exponents
    if exps.shape[0] != n + model.action_dim or np.any(exps.sum(axis=1) != 1):
        raise ValueError("linear_gaussian_lq needs the intercept-free class of fit_linear_gaussian")
    coef = model.drift_coef
    a_hat = coef[:n].T
    if model.action_dim:
        if model.action_dim != known.action_dim:
            raise ValueError(f"the model has {model.action_dim} actions, the known problem {known.action_dim}")
        b_hat = coef[n:].T
    else:
        b_hat = np.zeros((n, known.action_dim))
    d_hat = _clip(model.raw_diffusion(np.zeros(n), np.zeros(model.action_dim) if model.action_dim else None),
                  model.clip_floor)
    sigma = np.linalg.cholesky(0.5 * (d_hat + d_hat.T))
    return LinearQuadraticProblem(a_hat, b_hat, known.K, sigma, known.action_cov, known.Q, known.R,
                                  known.discount_rate)


# ----------------------------------------------------------------------------- a neural drift

@dataclass(frozen=True, eq=False)
class NeuralModel:
    """A fitted SDE with an MLP drift μ̂(s, a) and a constant or MLP-Cholesky diffusion D̂(s, a).

    Fields:
      state_dim n, action_dim k (0 when fitted on states only), dt.
      diffusion_kind: "constant" or "mlp".
      drift_net, drift_params: the flax module and its parameters (inputs standardised by
        ``x_mean``/``x_scale``, outputs scaled by ``y_scale``: μ̂ = y_scale·net((x − x_mean)/x_scale)).
      diffusion_const: (n, n) D̂ for "constant", else None.
      diffusion_net, diffusion_params: the Cholesky MLP for "mlp" (outputs the n(n+1)/2 lower
        entries of L̂ with a softplus diagonal, times √d_scale), else None.
      floor: the smallest eigenvalue of D̂ ("mlp": added as floor·I).
      n_rows_used; drift_loss, diffusion_loss: the final training losses (held-out 10 %).
    """

    state_dim: int
    action_dim: int
    dt: float
    diffusion_kind: str
    drift_net: object
    drift_params: object
    x_mean: np.ndarray
    x_scale: np.ndarray
    y_scale: np.ndarray
    diffusion_const: np.ndarray | None
    diffusion_net: object | None
    diffusion_params: object | None
    d_scale: float
    floor: float
    n_rows_used: int
    drift_loss: float
    diffusion_loss: float

    def _x(self, s, a):
        s = jnp.asarray(s)
        if self.action_dim == 0:
            return s
        if a is None:
            raise ValueError(f"this model was fitted on (s, a): give an action of dimension {self.action_dim}")
        return jnp.concatenate([s, jnp.asarray(a, s.dtype)], axis=-1)

    def _z(self, x):
        return (x - jnp.asarray(self.x_mean, x.dtype)) / jnp.asarray(self.x_scale, x.dtype)

    def drift(self, s, a=None):
        """μ̂: s (..., n) [and a (..., k)] → (..., n), a jax array."""
        x = self._x(s, a)
        return self.drift_net.apply(self.drift_params, self._z(x)) * jnp.asarray(self.y_scale, x.dtype)

    def cholesky(self, s, a=None):
        """L̂ (..., n, n) with D̂ = L̂L̂ᵀ (+ floor·I for "mlp")."""
        x = self._x(s, a)
        if self.diffusion_kind == "constant":
            chol = jnp.asarray(np.linalg.cholesky(self.diffusion_const), x.dtype)
            return jnp.broadcast_to(chol, x.shape[:-1] + chol.shape)
        return _lower(self.diffusion_net.apply(self.diffusion_params, self._z(x)), self.state_dim) \
            * jnp.sqrt(jnp.asarray(self.d_scale, x.dtype))

    def diffusion(self, s, a=None):
        """D̂: (..., n, n), symmetric positive definite."""
        if self.diffusion_kind == "constant":
            x = self._x(s, a)
            return jnp.broadcast_to(jnp.asarray(self.diffusion_const, x.dtype), x.shape[:-1] + (self.state_dim,) * 2)
        chol = self.cholesky(s, a)
        return chol @ jnp.swapaxes(chol, -1, -2) + self.floor * jnp.eye(self.state_dim, dtype=chol.dtype)

    def fixed_policy_problem(self, reward_rate: Callable, discount_rate: float, domain: Domain,
                             name: str | None = None, description: str = "") -> FixedPolicyProblem:
        """The fitted :class:`FixedPolicyProblem` (μ̂, D̂, the KNOWN ρ̄, γ) on ``domain``; needs a fit on
        states only (the policy-averaged drift)."""
        if self.action_dim:
            raise ValueError("fixed_policy_problem needs a model fitted on states only (use_actions=False)")
        if domain.dim != self.state_dim:
            raise ValueError(f"domain has dimension {domain.dim}, the model's state has {self.state_dim}")
        desc = description or f"neural drift ({self.diffusion_kind} diffusion) from {self.n_rows_used} transitions"
        return FixedPolicyProblem(domain, lambda s: self.drift(s), lambda s: self.diffusion(s), reward_rate,
                                  discount_rate, name=name or "identified-neural", description=desc)

    def noise_apply(self) -> Callable:
        """(s, ξ) ↦ L̂(s)ξ, for :func:`hjb_toolkit.simulate.monte_carlo_values` (states-only fit)."""
        return lambda s, xi: self.cholesky(s) @ xi


def _lower(entries, n: int):
    """The lower-triangular (..., n, n) matrix of the n(n+1)/2 ``entries``, diagonal through softplus."""
    il, jl = np.tril_indices(n)
    out = jnp.zeros(entries.shape[:-1] + (n, n), entries.dtype).at[..., il, jl].set(entries)
    diag = jnp.diagonal(out, axis1=-2, axis2=-1)
    return out + jnp.eye(n, dtype=entries.dtype) * (jax.nn.softplus(diag) - diag)[..., None, :]


def _mlp(hidden: tuple[int, ...], out: int):
    import flax.linen as nn

    class MLP(nn.Module):
        @nn.compact
        def __call__(self, x):
            for width in hidden:
                x = nn.tanh(nn.Dense(width)(x))
            return nn.Dense(out)(x)

    return MLP()


def _train(net, loss_fn, x: np.ndarray, targets: tuple, *, steps: int, batch: int, lr: float, key):
    """Adam on minibatches of the first 90 % of the rows; returns (params, held-out loss)."""
    import optax

    n_rows = x.shape[0]
    n_fit = max(1, int(0.9 * n_rows))
    k_init, k_batch = jax.random.split(key)
    params = net.init(k_init, jnp.asarray(x[:1]))
    sched = optax.cosine_decay_schedule(lr, steps)
    opt = optax.adam(sched)
    state = opt.init(params)
    xj = jnp.asarray(x)
    tj = tuple(jnp.asarray(t) for t in targets)

    @jax.jit
    def update(params, state, idx):
        loss, grads = jax.value_and_grad(lambda p: loss_fn(p, xj[idx], *(t[idx] for t in tj)))(params)
        upd, state = opt.update(grads, state, params)
        return optax.apply_updates(params, upd), state, loss

    size = min(batch, n_fit)
    for i in range(steps):
        idx = jax.random.randint(jax.random.fold_in(k_batch, i), (size,), 0, n_fit)
        params, state, _ = update(params, state, idx)
    held = jnp.arange(n_fit, n_rows) if n_rows > n_fit else jnp.arange(n_rows)
    return params, float(loss_fn(params, xj[held], *(t[held] for t in tj)))


NEURAL_DIFFUSIONS = ("constant", "mlp")


def fit_neural_drift(transitions: Transitions, *, use_actions: bool = False, diffusion: str = "constant",
                     hidden: tuple[int, ...] = (64, 64), steps: int = 3000, batch: int = 1024, lr: float = 3e-3,
                     seed: int = 0, dt: float | None = None, drop_reflected: bool = True,
                     floor: float | None = None) -> NeuralModel:
    """A neural drift class (order 1): an MLP μ̂(s, a) fitted by least squares to y = Δs/Δt, and

    * ``diffusion="constant"``: D̂ = CᵀC/(NΔt), C = Δs − μ̂Δt (the constant least-squares fit of the
      centred second moments);
    * ``diffusion="mlp"``: an MLP Cholesky factor, D̂(x) = L̂(x)L̂(x)ᵀ + floor·I, fitted to the centred
      second moments Z = ccᵀ/Δt by E‖L̂L̂ᵀ − Z‖²_F = E[‖L̂ᵀL̂‖²_F − 2‖L̂ᵀc‖²/Δt + ‖c‖⁴/Δt²] (no n × n
      target is formed); its minimiser is E[Z | x] = D(x) + O(Δt).

    Inputs are standardised and targets scaled by their standard deviations; Adam with a cosine
    schedule on minibatches of 90 % of the rows, the last 10 % held out for the reported losses.
    Training is in float32 (also under x64: the networks are approximations far coarser than its
    round-off, and float32 is about twice as fast on a CPU).

    Args:
      transitions: (P, T) transitions (no walls expected; reflected rows are dropped).
      use_actions: regress on (s, a) (True) or on s (False: the policy-averaged drift).
      diffusion: "constant" or "mlp".
      hidden: widths of the tanh hidden layers (both networks).
      steps, batch, lr, seed: the optimiser's.
      floor: D̂'s eigenvalue floor; None: 1e-3 × the mean diagonal of the constant fit.
    """
    if diffusion not in NEURAL_DIFFUSIONS:
        raise ValueError(f"diffusion must be one of {', '.join(NEURAL_DIFFUSIONS)}, got {diffusion!r}")
    for pname, v in (("steps", steps), ("batch", batch)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{pname} must be an integer >= 1, got {v!r}")
    if not hidden or any(int(w) < 1 for w in hidden):
        raise ValueError(f"hidden must be a non-empty tuple of widths >= 1, got {hidden!r}")
    step = float(transitions.dt if dt is None else dt)
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"dt must be finite and > 0 (transitions.dt is {transitions.dt!r}; pass dt=)")
    x, delta, _, _ = _flat_rows(transitions, use_actions, drop_reflected)
    n_rows, n = delta.shape
    k = x.shape[1] - n
    if n_rows < 10:
        raise ValueError(f"fit_neural_drift needs at least 10 rows, got {n_rows}")
    dtype = np.float32  # training precision (the fitted functions then follow their inputs' dtype)
    x_mean, x_scale = x.mean(0), np.maximum(x.std(0), 1e-12)
    y = delta / step
    y_scale = np.maximum(y.std(0), 1e-12)
    z = ((x - x_mean) / x_scale).astype(dtype)
    key = jax.random.PRNGKey(int(seed))
    k_mu, k_d = jax.random.split(key)
    net = _mlp(tuple(int(w) for w in hidden), n)

    def mu_loss(params, xb, yb):
        return jnp.mean(jnp.sum((net.apply(params, xb) - yb) ** 2, axis=-1))

    params, mu_held = _train(net, mu_loss, z, ((y / y_scale).astype(dtype),), steps=int(steps), batch=int(batch),
                             lr=lr, key=k_mu)
    mu_hat = np.asarray(net.apply(params, jnp.asarray(z)), np.float64) * y_scale
    c = delta - step * mu_hat
    d_const = c.T @ c / (n_rows * step)
    fl = float(floor) if floor is not None else 1e-3 * float(np.mean(np.diag(d_const)))
    d_net = d_params = None
    d_held = float("nan")
    d_scale = float(np.mean(np.diag(d_const)))
    if diffusion == "constant":
        lam, u = np.linalg.eigh(0.5 * (d_const + d_const.T))
        d_const = (u * np.maximum(lam, fl)) @ u.T
    else:
        d_net = _mlp(tuple(int(w) for w in hidden), n * (n + 1) // 2)
        cs = (c / math.sqrt(step * d_scale)).astype(dtype)  # Z/d_scale = cs csᵀ

        def d_loss(p, xb, cb):
            chol = _lower(d_net.apply(p, xb), n)
            ltl = jnp.swapaxes(chol, -1, -2) @ chol
            ltc = jnp.einsum("bji,bj->bi", chol, cb)
            return jnp.mean(jnp.sum(ltl ** 2, axis=(-1, -2)) - 2.0 * jnp.sum(ltc ** 2, -1)
                            + jnp.sum(cb ** 2, -1) ** 2)

        d_params, d_held = _train(d_net, d_loss, z, (cs,), steps=int(steps), batch=int(batch), lr=lr, key=k_d)
        d_const = None
    return NeuralModel(state_dim=n, action_dim=k, dt=step, diffusion_kind=diffusion, drift_net=net,
                       drift_params=params, x_mean=x_mean, x_scale=x_scale, y_scale=y_scale,
                       diffusion_const=d_const, diffusion_net=d_net, diffusion_params=d_params, d_scale=d_scale,
                       floor=fl, n_rows_used=n_rows, drift_loss=float(mu_held), diffusion_loss=d_held)


# ----------------------------------------------------------------------------- given coefficients

def model_from_coefficients(drift_coef, diffusion_coef, *, state_dim: int, action_dim: int = 0,
                            model_class: str = "polynomial", degree: int = 2, dt: float = 0.0,
                            clip_floor: float = 1e-12) -> IdentifiedModel:
    """An :class:`IdentifiedModel` with GIVEN coefficients (no data, zero standard errors): the same
    code path as a fit from there on (e.g. the true coefficients of a problem in the class).

    Args:
      drift_coef: (p, n) on ``monomial_exponents(n + k, degree)`` (degree 1 for linear-gaussian).
      diffusion_coef: (q, n(n+1)/2) on ``monomial_exponents(n + k, degree)`` (degree 0 for
        linear-gaussian), upper-triangle entries in ``numpy.triu_indices`` order.
    """
    _check_choice("model_class", model_class, MODEL_CLASSES)
    d = state_dim + action_dim
    e_mu = monomial_exponents(d, degree if model_class == "polynomial" else 1)
    e_d = monomial_exponents(d, degree if model_class == "polynomial" else 0)
    mu = np.asarray(drift_coef, np.float64).reshape(len(e_mu), state_dim)
    dc = np.asarray(diffusion_coef, np.float64).reshape(len(e_d), state_dim * (state_dim + 1) // 2)
    empty = ClippingReport(floor=float(clip_floor), points=0, fraction=0.0, min_eigenvalue=math.nan,
                           max_shortfall=0.0, clipped_lower=None, clipped_upper=None, check_lower=(),
                           check_upper=())
    return IdentifiedModel(model_class=model_class, degree=degree if model_class == "polynomial" else 1, order=1,
                           state_dim=state_dim, action_dim=action_dim, dt=float(dt), drift_exponents=e_mu,
                           diffusion_exponents=e_d, drift_coef=mu, drift_se=np.zeros_like(mu), diffusion_coef=dc,
                           diffusion_se=np.zeros_like(dc), n_rows_total=0, n_rows_used=0, n_dropped=0,
                           n_reflected_dropped=0, wall_margin=0.0, clip_floor=float(clip_floor), clipping=empty)


def project_on_class(fn: Callable, points, exponents: np.ndarray, actions=None) -> np.ndarray:
    """Least-squares coefficients (p, r) of the values of ``fn`` (one point → array) at ``points``
    on the monomials ``exponents``: the class's best fit of a known function (the pseudo-true
    coefficients a fit on those states converges to), or the exact coefficients of a member."""
    p = np.asarray(points, np.float64)
    x = p if actions is None else np.concatenate([p, np.asarray(actions, np.float64)], axis=-1)
    vals = _evaluate(fn, p, actions)
    vals = vals.reshape(vals.shape[0], -1)
    phi = _features(x, exponents)
    coef, *_ = np.linalg.lstsq(phi, vals, rcond=None)
    return coef


def _evaluate(fn: Callable, points: np.ndarray, actions=None) -> np.ndarray:
    with jax.enable_x64(True):
        if actions is None:
            out = jax.vmap(fn)(jnp.asarray(points, jnp.float64))
        else:
            out = jax.vmap(fn)(jnp.asarray(points, jnp.float64), jnp.asarray(actions, jnp.float64))
        return np.asarray(out, np.float64)


def coefficient_errors(model: IdentifiedModel, true_drift: Callable, true_diffusion: Callable, points,
                       actions=None) -> dict[str, float]:
    """Relative L² errors of the fitted coefficients on ``points`` (m, n) (uniform weights):
    ``drift`` ‖μ̂ − μ‖/‖μ‖, ``diffusion`` ‖D̂ − D‖_F/‖D‖_F (D̂ clipped, as the solvers see it) and
    ``diffusion_raw`` (D̂_raw). ``true_drift``/``true_diffusion`` take one point, s (n,) [, a (k,)]
    (the convention of FixedPolicyProblem and ControlledSDE; a ControlledSDE's ``diffusion`` is σ,
    so pass ``lambda s, a: σσᵀ``); ``actions`` (m, k) when the model was fitted on (s, a)."""
    p = np.asarray(points, np.float64)
    a = None if actions is None else np.asarray(actions, np.float64)
    mu = _evaluate(true_drift, p, a).reshape(p.shape[0], -1)
    d = _evaluate(true_diffusion, p, a).reshape(p.shape[0], -1)

    def rel(x, y):
        den = np.linalg.norm(y)
        return float(np.linalg.norm(x - y) / den) if den > 0 else float(np.linalg.norm(x))

    n = model.state_dim
    return dict(drift=rel(model.drift(p, a).reshape(p.shape[0], -1), mu),
                diffusion=rel(model.diffusion(p, a).reshape(p.shape[0], n * n), d),
                diffusion_raw=rel(model.raw_diffusion(p, a).reshape(p.shape[0], n * n), d))


__all__ = ["ClippingReport", "DEGREE_CHOICES", "IdentifiedModel", "MODEL_CLASSES", "NEURAL_DIFFUSIONS", "NeuralModel",
           "ORDERS", "SPLIT_WEIGHT", "WALLS", "check_polynomial_memory", "select_degree", "unmirror", "clipping_report", "coefficient_errors", "fit_drift_diffusion",
           "fit_linear_gaussian", "fit_neural_drift", "linear_gaussian_lq", "model_from_coefficients",
           "monomial_exponents", "n_monomials", "polynomial_fit_bytes", "project_on_class"]
