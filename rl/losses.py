"""Critic losses: TD(0), naive-dTD, dTD, their β-mixtures, and the unbiased dTD variants
(iv-dTD, ds-dTD; the oracle-dTD diagnostic), as small pure functions.

Every loss has the signature ::

    loss(value_fn, params, batch, *, discount, **opts) -> (scalar, metrics dict)

with ``value_fn(params, s (n,)) -> ()`` a value of ONE state (the losses vmap it) and ``batch`` a
dict of arrays with leading dimension B:

- ``obs (B, n)``, ``next_obs (B, n)``: s and s′, Δs = s′ − s;
- ``reward (B,)``: the per-step reward r = ρΔt (discrete scaling, paper §6.1);
- ``terminal (B,)``: 1.0 where s′ is terminal (TD does not bootstrap from it);
- ``successor (B,)``: 1.0 where s′ is the true successor of s; 0.0 across resets, truncation and
  termination. Such rows are masked out of every dTD term (Δs is meaningless there);
- ``target (B,)`` (optional): a precomputed TD target (e.g. the GAE return in PPO); when present
  TD regresses on it instead of r + γ_d(1 − terminal)V̄(s′).

``discount`` is the DISCRETE factor γ_d = e^{−γΔt} (never the continuous rate γ). With the paper's
discrete scaling (§6.1, "Modification for discrete environment compatibility") ρ = r/Δt and
γ = −log(γ_d)/Δt, so every dTD quantity below is the paper's continuous expression multiplied by
Δt. Targets are held fixed with ``jax.lax.stop_gradient`` (a semi-gradient, Table 1's "target").

Losses that need more than one transition (``LossSpec.needs``) read more keys:

- ``prev_obs (B, n)`` = s_{t−1} and ``prev_successor (B,)`` (iv-dtd, beta-iv-dtd: "previous");
- ``next_obs2 (B, n)``, ``reward2 (B,)``, ``successor2 (B,)``: a second, independent successor of
  ``obs`` (ds-dtd: "two-successors");
- ``drift (B, n)`` = μ̄(s)·Δt and ``diffusion (B, n, n)`` = D(s)·Δt (oracle-dtd: "model").

Reflection marks (optional; ``hjb_toolkit.simulate.Transitions.as_batch`` gives them): ``reflected (B,)``
= 1.0 where the step s → s′ left the box and was mirrored back, ``prev_reflected (B,)`` the same for
s_{t−1} → s_t and ``reflected2 (B,)`` for s → s′₂. The increment-based losses (naive-dtd, dtd,
iv-dtd, ds-dtd and the dTD halves of the β-mixtures) take ``mask_reflected=True`` to leave out the
rows whose increments were reflected; TD and oracle-dtd do not (their s′ enters only through
V̄(s′), which is right for the reflected chain).

Masked means are Σ mask·err² / max(Σ mask, 1): a batch with no valid row gives loss 0.

What each converges to on SDE samples (DESIGN.md §4.1; the fixed points are pinned by
tests/rl/test_fixed_points.py): dtd is biased by a Dirichlet term that flattens V like Δt and
never learns the level; beta-dtd's bias does not depend on Δt; naive-dtd, iv-dtd and ds-dtd are
unbiased (to O(Δt)) and learn the level; oracle-dtd has no noise bias but no level either.

The losses are in the paper's discrete units and are NOT rescaled by Δt (they do not know Δt).
Callers that want a Δt-independent learning rate wrap them with :func:`scaled` (see
``rl.evaluation.fit_value``).

References:
  Table 1 (table:target) and eq. (dtd) of the paper (shared/paper/dtd_paper.tex); §6.1 for the
  discrete scaling; §5.3 for the O(n) Hessian-vector product; DESIGN.md §4 and §6.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

ValueFn = Callable[..., jax.Array]
Batch = Mapping[str, jax.Array]
Loss = Callable[..., tuple[jax.Array, dict]]

#: Where dTD bootstraps from: V̄(s′) ("next", the paper) or V̄(s) ("current", the public code).
TARGET_STATES = ("next", "current")


# ----------------------------------------------------------------------------- helpers

def _check_discount(discount) -> None:
    """γ_d must lie in (0, 1); only checked when it is a concrete number (not a tracer)."""
    if isinstance(discount, jax.core.Tracer):
        return
    try:
        d = float(discount)
    except (TypeError, ValueError):
        raise TypeError(f"discount must be a real number γ_d = exp(−γΔt) in (0, 1), got {discount!r}") from None
    if not (np.isfinite(d) and 0.0 < d < 1.0):
        raise ValueError(f"discount must be the discrete factor γ_d = exp(−γΔt) in the open interval (0, 1), "
                         f"got {discount!r}")


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Σ mask·x / max(Σ mask, 1); ``x`` is zeroed where mask = 0 so NaNs there cannot leak."""
    x = jnp.where(mask > 0, x, 0.0)
    return jnp.sum(mask * x) / jnp.maximum(jnp.sum(mask), 1.0)


def _successor_states(batch: Batch) -> jax.Array:
    """next_obs, with s′ := s on rows that are not successors (Δs = 0 there).

    Those rows are masked out anyway; replacing them keeps garbage (NaN, a reset state) out of the
    forward pass, where a NaN times a zero cotangent would still poison the gradient.
    """
    successor = _row_mask(batch, "successor")
    return jnp.where(successor[:, None] > 0, batch["next_obs"], batch["obs"])


def _values(value_fn: ValueFn, params, states: jax.Array) -> jax.Array:
    """(B, n) → (B,)."""
    return jax.vmap(value_fn, in_axes=(None, 0))(params, states)


def _row_mask(batch: Batch, key: str) -> jax.Array:
    return jnp.asarray(batch[key], dtype=jnp.result_type(batch["reward"]))


#: The batch keys marking a reflected increment (hjb_toolkit.simulate.Transitions.as_batch): the
#: step s → s′ (``reflected``), s_{t−1} → s_t (``prev_reflected``), s → s′₂ (``reflected2``).
REFLECTION_KEYS = ("reflected", "prev_reflected", "reflected2")


def _clean(batch: Batch, keys: Sequence[str], mask_reflected: bool, loss: str):
    """Π_k (1 − batch[k]) over the reflection marks ``keys`` when ``mask_reflected``, else 1.

    A step whose Euler–Maruyama point left the box and was mirrored back has an increment that
    is not an SDE increment (DESIGN.md §4.2); with ``mask_reflected`` the increment-based terms
    leave such rows out. TD's bootstrap V̄(s′) is not masked by it: s′ is still the successor of
    s in the reflected chain whose value TD learns."""
    if not mask_reflected:
        return jnp.ones((), jnp.result_type(batch["reward"]))
    _require(batch, keys, loss, "the simulator's reflection marks (hjb_toolkit.simulate.Transitions.as_batch)")
    out = jnp.ones_like(_row_mask(batch, keys[0]))
    for k in keys:
        out = out * (1.0 - _row_mask(batch, k))
    return out


def _regression(prediction, target, mask, extra: dict | None = None) -> tuple[jax.Array, dict]:
    err = jnp.where(mask > 0, prediction - jax.lax.stop_gradient(target), 0.0)
    loss = _masked_mean(err**2, mask)
    metrics = {
        "loss": loss,
        "prediction_mean": _masked_mean(prediction, mask),
        "target_mean": _masked_mean(target, mask),
        "valid_fraction": jnp.mean(mask),
    }
    if extra:
        metrics.update(extra)
    return loss, metrics


# ----------------------------------------------------------------------------- dTD prediction

#: How the dTD terms ∇V·Δs and ΔsᵀHΔs are computed (the ``mode`` option of every dTD-family loss):
#:
#: - ``"auto"`` (the default): ``"fused"`` when the value function offers it, else
#:   ``"forward-over-forward"``;
#: - ``"fused"``: the value function's own one-pass Taylor forward, ``value_fn.taylor(params, s, ds,
#:   second_order) -> (V, ∇V·Δs, ΔsᵀHΔs)`` (rl.networks.MLPValueFn: the MLP critics of rl.ppo and
#:   rl.evaluation.fit_value), three streams through each layer, differentiated by reverse mode
#:   (issue 32); a value function without it is an error;
#: - ``"forward-over-forward"``: nested ``jax.jvp`` along Δs per row (the reference, any value_fn);
#: - ``"forward-over-reverse"``: ``jax.jvp`` of ``jax.value_and_grad`` (one HVP) per row.
#:
#: All agree to round-off (tests/rl/test_networks.py, tests/rl/test_losses.py).
MODES = ("auto", "fused", "forward-over-forward", "forward-over-reverse")
_MODES = MODES
DEFAULT_MODE = "auto"


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {list(MODES)}, got {mode!r}")


def _taylor_of(value_fn: ValueFn, mode: str):
    """The value function's fused pass when ``mode`` asks for it (``auto``, ``fused``), else None."""
    _check_mode(mode)
    if mode not in ("auto", "fused"):
        return None
    taylor = getattr(value_fn, "taylor", None)
    if taylor is None and mode == "fused":
        raise ValueError("mode='fused' needs a value function with a fused Taylor pass (a `taylor` method, e.g. "
                         "rl.networks.MLPValueFn); this one has none: use mode 'auto' or 'forward-over-forward'")
    return taylor


def _dtd_row(value_fn: ValueFn, params, s: jax.Array, ds: jax.Array, second_order: bool,
             mode: str = "forward-over-forward"):
    """(V(s), ∇V(s)·Δs + ½ΔsᵀH(s)Δs) for one state, sharing one forward pass.

    ``forward-over-forward`` (the reference, and ``"auto"``'s choice for a value function without a
    fused pass, :data:`MODES`): the inner ``jax.jvp`` along Δs gives (V, ∇V·Δs); the
    outer ``jax.jvp`` of that, again along Δs, gives (∇V·Δs, ΔsᵀHΔs) — the second directional
    derivative, i.e. ΔsᵀHΔs without ever forming HΔs. Everything is forward mode along one
    direction, O(n) like the HVP of the paper's §5.3 but cheaper under the parameter gradient that
    wraps it (benchmarks/bench_losses.py: 2.5–2.8× a TD step against 3.1–3.2× for
    forward-over-reverse, 2×256 MLP, quiet machine).

    ``forward-over-reverse``: ``jax.jvp`` of ``value_and_grad`` along Δs, giving (V, ∇V) and
    (∇V·Δs, HΔs) — one Hessian-vector product, then Δsᵀ(HΔs).

    Δs is a constant of this computation in both modes.
    """
    ds = jax.lax.stop_gradient(ds)
    f = lambda x: value_fn(params, x)  # noqa: E731
    if not second_order:
        return jax.jvp(f, (s,), (ds,))
    if mode == "forward-over-forward":
        inner = lambda x: jax.jvp(f, (x,), (ds,))  # noqa: E731
        (v, dv), (_, dsHds) = jax.jvp(inner, (s,), (ds,))
        return v, dv + 0.5 * dsHds
    (v, _), (dv, hds) = jax.jvp(jax.value_and_grad(f), (s,), (ds,))
    return v, dv + 0.5 * jnp.vdot(ds, hds)


def _dtd_terms(value_fn: ValueFn, params, s: jax.Array, ds: jax.Array, second_order: bool,
               mode: str = DEFAULT_MODE):
    """(B, n), (B, n) → ((B,) values V(s), (B,) predictions ∇V·Δs + ½ΔsᵀHΔs): the value function's
    fused pass for the whole batch (:data:`MODES`), else :func:`_dtd_row` vmapped over the rows.
    Δs is a constant of the computation either way."""
    taylor = _taylor_of(value_fn, mode)
    if taylor is not None:
        v, first, second = taylor(params, s, jax.lax.stop_gradient(ds), second_order)
        return v, (first + 0.5 * second if second_order else first)
    row_mode = "forward-over-forward" if mode == "auto" else mode
    return jax.vmap(_dtd_row, in_axes=(None, None, 0, 0, None, None))(value_fn, params, s, ds, second_order, row_mode)


def dtd_prediction(value_fn: ValueFn, params, s: jax.Array, ds: jax.Array, second_order: bool = True,
                   mode: str = DEFAULT_MODE) -> jax.Array:
    """The dTD prediction ∇V(s)·Δs + ½ ΔsᵀH(s)Δs for a batch, H = ∇²V.

    Args:
      value_fn: ``(params, s (n,)) -> ()``.
      params: the value parameters (differentiable).
      s: (B, n) states.
      ds: (B, n) increments Δs = s′ − s; a CONSTANT of the computation (``stop_gradient``), so the
        Hessian term is ΔsᵀHΔs and not the public code's ΔsᵀHΔs − ∇V·Δs (DESIGN.md §6).
      second_order: include ½ΔsᵀHΔs (the SDE case); ``False`` gives ∇V·Δs (the ODE case, §4.1).

    Returns:
      (B,) predictions: the paper's Table 1 dTD prediction multiplied by Δt (§6.1 scaling).

      mode: one of :data:`MODES`: "auto" (default: the value function's fused one-pass Taylor
        forward where it has one, rl.networks.MLPValueFn, else the nested jvp), "fused" (that pass,
        required), "forward-over-forward" (nested ``jax.jvp`` along Δs, the second directional
        derivative ΔsᵀHΔs directly: the reference) or "forward-over-reverse" (``jax.jvp`` of
        ``jax.value_and_grad``: one Hessian-vector product HΔs, then Δsᵀ(HΔs)). All are O(n) per
        row (paper §5.3) and agree to round-off; the fused pass is the cheapest (issue 32).
    """
    s = jnp.asarray(s)
    ds = jnp.asarray(ds)
    if s.ndim != 2 or ds.shape != s.shape:
        raise ValueError(f"s and ds must both have shape (batch, n); got s {s.shape} and ds {ds.shape}")
    return _dtd_terms(value_fn, params, s, ds, second_order, mode)[1]


# ----------------------------------------------------------------------------- losses

def td(value_fn: ValueFn, params, batch: Batch, *, discount) -> tuple[jax.Array, dict]:
    """TD(0): prediction V(s), target r + γ_d (1 − terminal) V̄(s′) (paper Table 1, first row).

    With ``batch["target"]`` present the target is that array (e.g. a GAE return) and every row
    counts. Otherwise a row counts where s′ is the successor of s or s′ is terminal: across an
    auto-reset or a truncation s′ is not the next state and bootstrapping from it would be wrong.

    Returns (masked mean of (V(s) − target)², metrics).
    """
    _check_discount(discount)
    prediction = _values(value_fn, params, batch["obs"])
    if "target" in batch:
        target = jnp.asarray(batch["target"])
        mask = jnp.ones_like(prediction)
    else:
        terminal = _row_mask(batch, "terminal")
        next_v = jax.lax.stop_gradient(_values(value_fn, params, _successor_states(batch)))
        target = batch["reward"] + discount * (1.0 - terminal) * next_v
        mask = jnp.maximum(_row_mask(batch, "successor"), terminal)
    return _regression(prediction, target, mask)


def naive_dtd(value_fn: ValueFn, params, batch: Batch, *, discount, second_order: bool = True,
              mode: str = DEFAULT_MODE, mask_reflected: bool = False) -> tuple[jax.Array, dict]:
    """naive-dTD: prediction −log(γ_d)·V(s), target r + ∇V̄(s)·Δs + ½ΔsᵀH̄(s)Δs.

    Table 1, second row (γV(s_t) against ρ + Δs/Δt·∇V + ½ΔsΔsᵀ/Δt:∇²V), times Δt by §6.1:
    γΔt = −log γ_d, ρΔt = r. The derivative terms are held fixed (stop-gradient); rows whose s′
    is not the successor of s are masked out, and with ``mask_reflected`` the rows whose step was
    reflected at a wall (batch key ``reflected``).
    """
    _check_discount(discount)
    s = batch["obs"]
    v, pred_dtd = _dtd_terms(value_fn, params, s, _successor_states(batch) - s, second_order, mode)
    prediction = -jnp.log(discount) * v
    target = batch["reward"] + jax.lax.stop_gradient(pred_dtd)
    mask = _row_mask(batch, "successor") * _clean(batch, ("reflected",), mask_reflected, "naive-dtd")
    return _regression(prediction, target, mask)


def dtd(value_fn: ValueFn, params, batch: Batch, *, discount, second_order: bool = True,
        target_state: str = "next", mode: str = DEFAULT_MODE, mask_reflected: bool = False
        ) -> tuple[jax.Array, dict]:
    """dTD: prediction ∇V(s)·Δs + ½ΔsᵀH(s)Δs, target −r − log(γ_d)·V̄(s′).

    Table 1, third row, in the discrete scaling of §6.1 ("dTD Target: −r − log(γ_d)V(s_{t+Δt}),
    dTD Prediction: Σ Δs^i ∂_iV + ½ Σ Δs^iΔs^j ∂_ij V"). The Hessian term is one
    Hessian-vector product with Δs a constant (:func:`dtd_prediction`).

    Args:
      second_order: include ½ΔsᵀHΔs (``False``: the ODE variant, paper §4.1).
      mode: how ΔsᵀHΔs is differentiated, see :func:`dtd_prediction`.
      target_state: ``"next"`` bootstraps from V̄(s′) as the paper writes; ``"current"`` from
        V̄(s), which is what the public code does (an ablation, DESIGN.md §6).
      mask_reflected: also mask the rows whose step was reflected at a wall (batch key
        ``reflected``, :func:`_clean`).

    Rows whose s′ is not the successor of s are masked out.
    """
    _check_discount(discount)
    if target_state not in TARGET_STATES:
        raise ValueError(f"target_state must be one of {list(TARGET_STATES)}, got {target_state!r}")
    s, s_next = batch["obs"], _successor_states(batch)
    _, prediction = _dtd_terms(value_fn, params, s, s_next - s, second_order, mode)
    bootstrap = s_next if target_state == "next" else s
    target = -batch["reward"] - jnp.log(discount) * jax.lax.stop_gradient(_values(value_fn, params, bootstrap))
    mask = _row_mask(batch, "successor") * _clean(batch, ("reflected",), mask_reflected, "dtd")
    return _regression(prediction, target, mask)


# ----------------------------------------------------------------------------- unbiased dTD variants

def _require(batch: Batch, keys: Sequence[str], loss: str, needs: str) -> None:
    """A clear error when a batch lacks the keys a loss needs (e.g. no second successor)."""
    missing = [k for k in keys if k not in batch]
    if missing:
        raise ValueError(f"loss {loss!r} needs batch key(s) {missing} ({needs}); the batch has {sorted(batch)}")


def _residual(value_fn: ValueFn, params, s, ds, reward, discount, second_order: bool, mode: str):
    """δ = r + ∇V(s)·Δs + ½ΔsᵀH(s)Δs + log(γ_d)·V(s), (B,): γΔt times eq. (dtd) (DESIGN.md §4.1).

    Its conditional mean is Δt·((L − γ)V + ρ̄)(s) + O(Δt²); its noise ∇V·σΔB is O(√Δt). Δs is a
    constant of the computation (:func:`_dtd_row`)."""
    v, pred = _dtd_terms(value_fn, params, s, ds, second_order, mode)
    return reward + pred + jnp.log(discount) * v


def iv_dtd(value_fn: ValueFn, params, batch: Batch, *, discount, second_order: bool = True,
           mode: str = DEFAULT_MODE, mask_reflected: bool = False) -> tuple[jax.Array, dict]:
    """Lagged-instrument dTD: the surrogate masked mean of sg(δ_t)·z_t (one trajectory, model-free).

    - δ_t = r_t + ∇V(s_t)·Δs_t + ½Δs_tᵀH(s_t)Δs_t + log(γ_d)·V(s_t), held fixed (stop-gradient);
    - z_t = ∇V(s_t)·Δs_{t−1} + ½Δs_{t−1}ᵀH(s_t)Δs_{t−1} + log(γ_d)·V(s_t), the same expression
      built at s_t on the PREVIOUS increment Δs_{t−1} = s_t − s_{t−1} of the same path.

    The gradient is δ_t·∂θz_t. Δs_{t−1} is independent of the noise in Δs_t, so its expectation is
    Δt²·E[((L − γ)V + ρ̄)(s_t)·(L̃ − γ)∂θV(s_t)] + O(Δt³), with L̃ the generator built on the
    backward increment's moments: a Petrov–Galerkin projection of the HJB, with no Dirichlet term
    (dTD's bias, DESIGN.md §4.1) and exact whenever V^π lies in the function class. The trial and
    test functions have the same sign structure ((L − γ)φ against (L̃ − γ)φ, both ≈ −γφ + O(D)),
    which is why DEScent on sg(δ)·z (not on −sg(δ)·z) moves toward the fixed point; checked on
    ou1d by the normal equations in tests/rl/test_fixed_points.py. Unlike ``dtd`` it learns the
    level (∂θz carries log(γ_d)·∂θV).

    Batch keys besides the transition: ``prev_obs (B, n)`` = s_{t−1}, ``prev_successor (B,)`` = 1
    where s_t is the true successor of s_{t−1}. A row counts only where prev_successor·successor
    = 1 (the first step of a path, of an episode and of a rollout has no Δs_{t−1}). With
    ``mask_reflected`` both increments must also be clean: batch keys ``reflected`` (Δs_t) and
    ``prev_reflected`` (Δs_{t−1}) are 0.

    Returns (surrogate, metrics). The surrogate's value is not a loss to watch (it can be
    negative); ``residual_sq`` (masked mean δ²) is.
    """
    _check_discount(discount)
    _require(batch, ("prev_obs", "prev_successor"), "iv-dtd", "s_{t−1} of the same path")
    s = batch["obs"]
    mask = (_row_mask(batch, "successor") * _row_mask(batch, "prev_successor")
            * _clean(batch, ("reflected", "prev_reflected"), mask_reflected, "iv-dtd"))
    ds = _successor_states(batch) - s
    ds_prev = jnp.where(mask[:, None] > 0, s - batch["prev_obs"], 0.0)
    delta = jax.lax.stop_gradient(_residual(value_fn, params, s, ds, batch["reward"], discount, second_order, mode))
    z = _residual(value_fn, params, s, ds_prev, jnp.zeros_like(batch["reward"]), discount, second_order, mode)
    delta = jnp.where(mask > 0, delta, 0.0)
    loss = _masked_mean(delta * z, mask)
    return loss, {"loss": loss, "residual_sq": _masked_mean(delta**2, mask), "residual_mean": _masked_mean(delta, mask),
                  "valid_fraction": jnp.mean(mask)}


def ds_dtd(value_fn: ValueFn, params, batch: Batch, *, discount, second_order: bool = True,
           mode: str = DEFAULT_MODE, mask_reflected: bool = False) -> tuple[jax.Array, dict]:
    """Double-sampled dTD: masked mean of δ(s, s′₁)·δ(s, s′₂), gradients through both factors.

    δ(s, s′) = r + ∇V(s)·Δs + ½ΔsᵀH(s)Δs + log(γ_d)·V(s) with Δs = s′ − s (:func:`iv_dtd`). The two
    successors are independent given s, so E[δ₁δ₂ | s] = E[δ | s]² = Δt²((L − γ)V + ρ̄)² + O(Δt³):
    an unbiased estimate of least-squares HJB, Δt²‖(γ − L)V − ρ̄‖²_ν (DESIGN.md §4.1), the
    residual-gradient method without its double-sampling bias.

    Batch keys besides the transition: ``next_obs2 (B, n)``, a second successor of ``obs`` drawn
    with independent noise, ``reward2 (B,)`` its reward and ``successor2 (B,)``. A row counts only
    where successor·successor2 = 1 (with ``mask_reflected``, also where neither successor's step
    was reflected: batch keys ``reflected``, ``reflected2``). Needs a simulator that can branch
    (``hjb_toolkit.simulate(..., branch=True)``).
    """
    _check_discount(discount)
    _require(batch, ("next_obs2", "reward2", "successor2"), "ds-dtd",
             "a second, independent successor of the same state: a simulator that can branch")
    s = batch["obs"]
    mask = (_row_mask(batch, "successor") * _row_mask(batch, "successor2")
            * _clean(batch, ("reflected", "reflected2"), mask_reflected, "ds-dtd"))
    s2 = jnp.where(mask[:, None] > 0, batch["next_obs2"], s)
    d1 = _residual(value_fn, params, s, _successor_states(batch) - s, batch["reward"], discount, second_order, mode)
    d2 = _residual(value_fn, params, s, s2 - s, batch["reward2"], discount, second_order, mode)
    d1, d2 = jnp.where(mask > 0, d1, 0.0), jnp.where(mask > 0, d2, 0.0)
    loss = _masked_mean(d1 * d2, mask)
    return loss, {"loss": loss, "residual_sq": _masked_mean(0.5 * (d1**2 + d2**2), mask),
                  "residual_mean": _masked_mean(0.5 * (d1 + d2), mask), "valid_fraction": jnp.mean(mask)}


def _generator_row(value_fn: ValueFn, params, s, drift, diffusion):
    """Δt·(LV)(s) = ∇V·(μ̄Δt) + ½(DΔt):∇²V for one state; ½D:H as Σ_k ½c_kᵀHc_k over the columns
    c_k of the Cholesky factor of DΔt (n second directional derivatives: O(n²), a diagnostic)."""
    f = lambda x: value_fn(params, x)  # noqa: E731
    drift, diffusion = jax.lax.stop_gradient(drift), jax.lax.stop_gradient(diffusion)
    _, first = jax.jvp(f, (s,), (drift,))
    chol = jnp.linalg.cholesky(diffusion)

    def second(c):
        return jax.jvp(lambda x: jax.jvp(f, (x,), (c,))[1], (s,), (c,))[1]

    return first + 0.5 * jnp.sum(jax.vmap(second)(chol.T))


def oracle_dtd(value_fn: ValueFn, params, batch: Batch, *, discount, target_state: str = "next"
               ) -> tuple[jax.Array, dict]:
    """A diagnostic, not a method: dTD with the prediction Δt·(LV)(s) from the known model.

    Prediction ∇V(s)·μ̄(s)Δt + ½(D(s)Δt):∇²V(s), target −r − log(γ_d)·V̄(s′) (as :func:`dtd`). The
    prediction holds no Itô noise, so the expected semi-gradient is
    Δt²·E[((L − γ)V + ρ̄)·∂θLV] + O(Δt³): no Dirichlet term. It is still blind to the level
    (∂θLV = 0 for a constant), which separates dTD's noise bias from its missing level.

    Batch keys: ``drift (B, n)`` = μ̄(s)·Δt and ``diffusion (B, n, n)`` = D(s)·Δt (already times Δt,
    so the loss stays in the discrete units of §6.1). Rows whose s′ is not a successor are masked.
    """
    _check_discount(discount)
    _require(batch, ("drift", "diffusion"), "oracle-dtd", "the model's μ̄Δt and DΔt")
    if target_state not in TARGET_STATES:
        raise ValueError(f"target_state must be one of {list(TARGET_STATES)}, got {target_state!r}")
    s, s_next = batch["obs"], _successor_states(batch)
    prediction = jax.vmap(_generator_row, in_axes=(None, None, 0, 0, 0))(
        value_fn, params, s, batch["drift"], batch["diffusion"])
    bootstrap = s_next if target_state == "next" else s
    target = -batch["reward"] - jnp.log(discount) * jax.lax.stop_gradient(_values(value_fn, params, bootstrap))
    return _regression(prediction, target, _row_mask(batch, "successor"))


# ----------------------------------------------------------------------------- combinators

def _check_beta(beta) -> float:
    try:
        b = float(beta)
    except (TypeError, ValueError):
        raise TypeError(f"beta must be a real number in [0, 1], got {beta!r}") from None
    if not (np.isfinite(b) and 0.0 <= b <= 1.0):
        raise ValueError(f"beta must be in [0, 1] (the dTD weight of a β-mixture), got {beta!r}")
    return b


def _accepted(loss: Loss, opts: dict) -> dict:
    """The subset of ``opts`` that ``loss`` takes as keyword arguments."""
    params = inspect.signature(loss).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return dict(opts)
    return {k: v for k, v in opts.items() if k in params}


def _name(loss: Loss, default: str) -> str:
    return getattr(loss, "__name__", default) or default


def _mixed_signature(loss_a: Loss, loss_b: Loss) -> inspect.Signature:
    """The signature of a mixture: the common arguments, then every keyword option of either part
    (so that callers can ask a mixture, like any loss, which options it takes)."""
    base = list(inspect.signature(td).parameters.values())
    names = {p.name for p in base}
    options = {}
    for loss in (loss_a, loss_b):
        for p in inspect.signature(loss).parameters.values():
            if p.kind is inspect.Parameter.KEYWORD_ONLY and p.name not in names:
                options.setdefault(p.name, p)
    return inspect.Signature(base + list(options.values()))


def mix(loss_a: Loss, loss_b: Loss, beta: float) -> Loss:
    """β-mixture (1 − β)·loss_a + β·loss_b (paper §5.2, "β-dTD", with a = TD, b = dTD).

    Options (e.g. ``second_order``) are passed to whichever of the two losses accepts them; an
    option neither accepts is a ``TypeError``. Metrics of each part are prefixed with its name.
    """
    b = _check_beta(beta)
    name_a, name_b = _name(loss_a, "a"), _name(loss_b, "b")
    if name_a == name_b:
        name_a, name_b = name_a + "_a", name_b + "_b"

    def mixed(value_fn: ValueFn, params, batch: Batch, *, discount, **opts) -> tuple[jax.Array, dict]:
        opts_a, opts_b = _accepted(loss_a, opts), _accepted(loss_b, opts)
        unknown = set(opts) - set(opts_a) - set(opts_b)
        if unknown:
            raise TypeError(f"option(s) {sorted(unknown)} accepted by neither {name_a} nor {name_b}")
        la, ma = loss_a(value_fn, params, batch, discount=discount, **opts_a)
        lb, mb = loss_b(value_fn, params, batch, discount=discount, **opts_b)
        loss = (1.0 - b) * la + b * lb
        metrics = {"loss": loss, "beta": jnp.asarray(b)}
        metrics.update({f"{name_a}/{k}": v for k, v in ma.items()})
        metrics.update({f"{name_b}/{k}": v for k, v in mb.items()})
        return loss, metrics

    mixed.__name__ = f"mix_{name_a}_{name_b}"
    mixed.__signature__ = _mixed_signature(loss_a, loss_b)
    mixed.__doc__ = f"(1 − {b})·{name_a} + {b}·{name_b}; see rl.losses.mix."
    return mixed


def scaled(loss: Loss, factor: float) -> Loss:
    """``factor``·loss (metrics unchanged except ``loss``), e.g. 1/Δt² to undo the §6.1 scaling."""
    f = float(factor)
    if not (np.isfinite(f) and f > 0.0):
        raise ValueError(f"factor must be finite and > 0, got {factor!r}")

    def wrapped(value_fn: ValueFn, params, batch: Batch, *, discount, **opts) -> tuple[jax.Array, dict]:
        value, metrics = loss(value_fn, params, batch, discount=discount, **opts)
        metrics = dict(metrics, loss=f * value)
        return f * value, metrics

    wrapped.__name__ = _name(loss, "loss")
    wrapped.__signature__ = inspect.signature(loss)
    return wrapped


# ----------------------------------------------------------------------------- fused PPO critics (issue 14)
#
# The β-mixtures of the registry (the ``fused`` field of their LossSpec), computed with one forward pass
# for both halves and with β and the discount allowed to be traced (rl.ppo passes them as runtime
# hyperparameters). Each equals its
# registry loss in value and gradient (tests/rl/test_ppo_speed.py). Options as for the unfused
# losses; a batch may also hold ``bootstrap_value``: V̄ of the dTD target state, precomputed (PPO's
# rollout values, frozen per update), which replaces the forward pass on that state.

def _fused_parts(value_fn: ValueFn, params, batch: Batch, second_order: bool, mode: str, need_next: bool):
    """(V(s) (the jvp's primal), dTD prediction, s′ (successor or s), stop-gradient V̄(s′) or None)."""
    s, s_next = batch["obs"], _successor_states(batch)
    v, prediction = _dtd_terms(value_fn, params, s, s_next - s, second_order, mode)
    next_v = jax.lax.stop_gradient(_values(value_fn, params, s_next)) if need_next else None
    return v, prediction, next_v


def _fused_td_half(v, batch: Batch, discount, next_v) -> tuple[jax.Array, dict]:
    """rl.losses.td from the primal V(s) (and V̄(s′) when the batch has no target)."""
    if "target" in batch:
        return _regression(v, jnp.asarray(batch["target"]), jnp.ones_like(v))
    terminal = _row_mask(batch, "terminal")
    target = batch["reward"] + discount * (1.0 - terminal) * next_v
    return _regression(v, target, jnp.maximum(_row_mask(batch, "successor"), terminal))


def _fused_mix(la, ma, lb, mb, beta, one_minus_beta, name_b: str) -> tuple[jax.Array, dict]:
    w = 1.0 - beta if one_minus_beta is None else one_minus_beta
    loss = w * la + beta * lb
    metrics = {"loss": loss, "beta": jnp.asarray(beta)}
    metrics.update({f"td/{k}": x for k, x in ma.items()})
    metrics.update({f"{name_b}/{k}": x for k, x in mb.items()})
    return loss, metrics


def fused_td(value_fn: ValueFn, params, batch: Batch, *, discount) -> tuple[jax.Array, dict]:
    """rl.losses.td (it already takes a traced discount): the fused implementation of "td"."""
    return td(value_fn, params, batch, discount=discount)


def fused_beta_dtd(value_fn: ValueFn, params, batch: Batch, *, discount, beta, one_minus_beta=None,
                   second_order: bool = True, target_state: str = "next",
                   mode: str = DEFAULT_MODE) -> tuple[jax.Array, dict]:
    """mix(td, dtd, β) with one forward pass: the TD half regresses the dTD jvp's primal V(s).

    V̄(s′) (dTD target, and TD's when the batch has no target) is one forward pass shared by both
    halves, or ``batch["bootstrap_value"]``; with ``target_state="current"`` V̄(s) is the primal.
    ``one_minus_beta``: 1 − β rounded once by the caller (as the registry's Python-float β is).
    """
    _check_discount(discount)
    if target_state not in TARGET_STATES:
        raise ValueError(f"target_state must be one of {list(TARGET_STATES)}, got {target_state!r}")
    frozen = "bootstrap_value" in batch
    need_next = ("target" not in batch) or (target_state == "next" and not frozen)
    v, prediction, next_v = _fused_parts(value_fn, params, batch, second_order, mode, need_next)
    if frozen:
        bootstrap = jax.lax.stop_gradient(jnp.asarray(batch["bootstrap_value"]))
    else:
        bootstrap = next_v if target_state == "next" else jax.lax.stop_gradient(v)
    la, ma = _fused_td_half(v, batch, discount, next_v)
    lb, mb = _regression(prediction, -batch["reward"] - jnp.log(discount) * bootstrap, _row_mask(batch, "successor"))
    return _fused_mix(la, ma, lb, mb, beta, one_minus_beta, "dtd")


def fused_beta_naive_dtd(value_fn: ValueFn, params, batch: Batch, *, discount, beta, one_minus_beta=None,
                         second_order: bool = True, mode: str = DEFAULT_MODE) -> tuple[jax.Array, dict]:
    """mix(td, naive_dtd, β) with one forward pass (both halves use the jvp's primal V(s))."""
    _check_discount(discount)
    v, prediction, next_v = _fused_parts(value_fn, params, batch, second_order, mode, "target" not in batch)
    la, ma = _fused_td_half(v, batch, discount, next_v)
    target = batch["reward"] + jax.lax.stop_gradient(prediction)
    lb, mb = _regression(-jnp.log(discount) * v, target, _row_mask(batch, "successor"))
    return _fused_mix(la, ma, lb, mb, beta, one_minus_beta, "naive_dtd")


# ----------------------------------------------------------------------------- registry

#: What a loss needs besides one transition (s, r, s′): ``"transition"`` (nothing more),
#: ``"previous"`` (s_{t−1} of the same path), ``"two-successors"`` (a second, independent s′ of the
#: same s: a simulator that can branch), ``"model"`` (the known μ̄ and D: a diagnostic only).
NEEDS = ("transition", "previous", "two-successors", "model")


@dataclass(frozen=True)
class LossSpec:
    """One registered critic loss: the single place that knows its name, its β and its needs.

    ``build(beta)`` returns the loss function; ``beta`` is ``None`` unless ``takes_beta``.
    ``ppo_critic`` says whether PPO can use it as its critic (``hjbtk train --critic``).
    ``fused``: ``None``, or the same loss computed with one forward pass for the TD and dTD halves and
    with β and the discount allowed to be traced (keywords ``discount``, and for β-losses ``beta`` and
    ``one_minus_beta``); it equals ``build(beta)`` in value and gradient (tests/rl/test_ppo_speed.py),
    and rl.ppo uses it instead (runtime hyperparameters, one compiled program per shape).
    """

    name: str
    build: Callable[[float | None], Loss]
    takes_beta: bool
    needs: str
    ppo_critic: bool
    summary: str
    fused: Loss | None = None


#: Every critic loss by name. Argparse ``choices``, presets, studies and validation read this.
LOSSES: dict[str, LossSpec] = {}


def register(spec: LossSpec) -> LossSpec:
    """Add ``spec`` to :data:`LOSSES` under ``spec.name`` (a name registered twice, or an unknown ``needs``, is a ValueError); returns it."""
    if spec.name in LOSSES:
        raise ValueError(f"loss {spec.name!r} is registered already")
    if spec.needs not in NEEDS:
        raise ValueError(f"needs must be one of {NEEDS}, got {spec.needs!r}")
    LOSSES[spec.name] = spec
    return spec


register(LossSpec("td", lambda beta: td, False, "transition", True, "TD(0): V(s) → r + γ_d V̄(s′)",
                  fused=fused_td))
register(LossSpec("naive-dtd", lambda beta: naive_dtd, False, "transition", False,
                  "−log(γ_d)V(s) → r + ∇V̄·Δs + ½ΔsᵀH̄Δs"))
register(LossSpec("dtd", lambda beta: dtd, False, "transition", False,
                  "∇V·Δs + ½ΔsᵀHΔs → −r − log(γ_d)V̄(s′) (biased on SDE samples)"))
register(LossSpec("beta-dtd", lambda beta: mix(td, dtd, beta), True, "transition", True,
                  "(1 − β)·TD + β·dTD", fused=fused_beta_dtd))
register(LossSpec("beta-naive-dtd", lambda beta: mix(td, naive_dtd, beta), True, "transition", True,
                  "(1 − β)·TD + β·naive-dTD", fused=fused_beta_naive_dtd))
register(LossSpec("iv-dtd", lambda beta: iv_dtd, False, "previous", False,
                  "sg(δ_t)·z_t, instrument z_t on the previous increment Δs_{t−1} (unbiased, learns the level)"))
register(LossSpec("ds-dtd", lambda beta: ds_dtd, False, "two-successors", False,
                  "δ(s, s′₁)·δ(s, s′₂), two independent successors (least-squares HJB, unbiased)"))
register(LossSpec("oracle-dtd", lambda beta: oracle_dtd, False, "model", False,
                  "Δt·LV(s) from the known μ̄, D → −r − log(γ_d)V̄(s′) (diagnostic: no noise bias, no level)"))
register(LossSpec("beta-iv-dtd", lambda beta: mix(td, iv_dtd, beta), True, "previous", True,
                  "(1 − β)·TD + β·iv-dTD"))


def dt_order(name: str) -> int:
    """The power of Δt in the expected semi-gradient of loss ``name`` in discrete units (§6.1).

    1 for TD (E[δ | s] = Δt·γ(TV − V)) and for every β-mixture with TD (TD's O(Δt) term sets the
    size); 2 for the dTD family (an O(Δt) residual times an O(Δt) prediction gradient). Dividing
    a loss by Δt^order makes its expected update O(1) as Δt → 0 (rl.evaluation)."""
    s = spec(name)
    return 1 if s.name == "td" or s.takes_beta else 2


def loss_names(*, needs: Sequence[str] | None = None) -> tuple[str, ...]:
    """Registered loss names, optionally only those whose ``needs`` is in ``needs``."""
    return tuple(n for n, s in LOSSES.items() if needs is None or s.needs in needs)


def critic_names() -> tuple[str, ...]:
    """The losses PPO can use as its critic."""
    return tuple(n for n, s in LOSSES.items() if s.ppo_critic)


def beta_names() -> tuple[str, ...]:
    """The losses that take β (the dTD weight of a β-mixture)."""
    return tuple(n for n, s in LOSSES.items() if s.takes_beta)


def fused_names() -> tuple[str, ...]:
    """The losses with a fused implementation (:attr:`LossSpec.fused`)."""
    return tuple(n for n, s in LOSSES.items() if s.fused is not None)


def spec(name: str, *, among: Sequence[str] | None = None, what: str = "loss") -> LossSpec:
    """The registered spec of ``name``; a ``ValueError`` listing the valid names otherwise."""
    valid = tuple(among) if among is not None else loss_names()
    if name not in valid:
        raise ValueError(f"unknown {what} {name!r}; valid names: {', '.join(valid)}")
    return LOSSES[name]


def check_beta_for(name: str, beta) -> float | None:
    """Validate ``beta`` against loss ``name``: required in [0, 1] for β-losses, ``None`` otherwise."""
    s = spec(name)
    if s.takes_beta:
        if beta is None:
            raise ValueError(f"loss {name!r} needs beta in [0, 1] (the dTD weight)")
        return _check_beta(beta)
    if beta is not None:
        raise ValueError(f"beta applies only to the losses {sorted(beta_names())}; got beta={beta!r} for loss {name!r}")
    return None


def get(name: str, beta: float | None = None) -> Loss:
    """A loss by name (see :data:`LOSSES`): ``td``, ``naive-dtd``, ``dtd``, ``beta-dtd`` =
    mix(td, dtd, β), ``beta-naive-dtd`` = mix(td, naive_dtd, β), ...

    ``beta`` is required for the losses that take it and must be left ``None`` for the others.
    """
    return spec(name).build(check_beta_for(name, beta))


__all__ = ["DEFAULT_MODE", "LOSSES", "LossSpec", "MODES", "NEEDS", "REFLECTION_KEYS", "TARGET_STATES", "beta_names", "check_beta_for", "critic_names", "ds_dtd",
           "dt_order", "dtd", "dtd_prediction", "fused_beta_dtd", "fused_beta_naive_dtd", "fused_names", "fused_td", "get",
           "iv_dtd", "loss_names", "mix", "naive_dtd", "oracle_dtd", "register", "scaled", "spec", "td"]

