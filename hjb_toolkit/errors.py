"""Errors of an approximate value function against the exact V^π — the one error module.

Every study, ``hjbtk evaluate``, ``rl.expected`` and the tests measure value error through
:func:`value_errors`, so that a number means the same thing everywhere. Given values (and
optionally gradients) at points with weights w (normalised to sum to 1; uniform if omitted):

- ``relative``: ‖v − V‖ / ‖V‖, the relative L²(w) error;
- ``centred``: ‖(v − w̄v) − (V − w̄V)‖ / ‖V − w̄V‖, the error of the *shape* once each function's
  own weighted mean is removed, normalised by the centred norm under the same weights. A flat v
  scores exactly 1; a v that is V plus a constant scores 0;
- ``h1``: ‖∇v − ∇V‖ / ‖∇V‖, the relative H¹-seminorm error (dTD claims to learn ∇V).

Weights are the quadrature of the norm: uniform on an evaluation grid, or the empirical
distribution of the states the learner was trained on (``weights=None`` with those states as
``points``).

:func:`errors_on` evaluates callables (values and, optionally, gradients) on points first;
:func:`finite_difference_gradient` gives a gradient callable for an exact value that has none
(e.g. a FEM solution).
"""

from __future__ import annotations

import math

import numpy as np

METRICS = ("relative", "centred", "h1")


def _weights(n: int, weights) -> np.ndarray:
    if weights is None:
        return np.full(n, 1.0 / n)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (n,):
        raise ValueError(f"weights must have one entry per point ({n}), got shape {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("weights must be finite, non-negative and not all zero")
    return w / w.sum()


def _norm(x: np.ndarray, w: np.ndarray) -> float:
    x = x.reshape(len(w), -1)
    return math.sqrt(float(np.sum(w * np.sum(x * x, axis=1))))


def _ratio(num: float, den: float) -> float:
    if den > 0:
        return num / den
    return 0.0 if num == 0 else math.inf


def value_errors(value, exact, weights=None, *, value_grad=None, exact_grad=None) -> dict[str, float]:
    """The relative, centred and (if both gradients are given) H¹-seminorm errors of ``value``.

    Args:
      value, exact: arrays (N,) of the approximate and exact value at the same N points.
      weights: (N,) non-negative quadrature weights, normalised here; ``None`` is uniform.
      value_grad, exact_grad: optional (N, n) gradients at the same points.

    Returns:
      ``{"relative", "centred", "h1"}``; ``h1`` is NaN when the gradients are not given. A zero
      denominator gives 0 for a zero numerator and inf otherwise.
    """
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    ve = np.asarray(exact, dtype=np.float64).reshape(-1)
    if v.shape != ve.shape:
        raise ValueError(f"value and exact must have the same shape, got {v.shape} and {ve.shape}")
    if v.size == 0:
        raise ValueError("value_errors needs at least one point")
    w = _weights(v.size, weights)
    out = {
        "relative": _ratio(_norm(v - ve, w), _norm(ve, w)),
        "centred": _ratio(_norm((v - w @ v) - (ve - w @ ve), w), _norm(ve - w @ ve, w)),
        "h1": math.nan,
    }
    if (value_grad is None) != (exact_grad is None):
        raise ValueError("give both value_grad and exact_grad, or neither")
    if value_grad is not None:
        g = np.asarray(value_grad, dtype=np.float64).reshape(v.size, -1)
        ge = np.asarray(exact_grad, dtype=np.float64).reshape(v.size, -1)
        if g.shape != ge.shape:
            raise ValueError(f"value_grad and exact_grad must have the same shape, got {g.shape} and {ge.shape}")
        out["h1"] = _ratio(_norm(g - ge, w), _norm(ge, w))
    return out


def errors_on(value, exact, points, weights=None, *, value_grad=None, exact_grad=None) -> dict[str, float]:
    """:func:`value_errors` of callables on ``points`` (m, n).

    Args:
      value, exact: callables points (m, n) → (m,).
      weights: (m,) quadrature weights or ``None`` (uniform).
      value_grad, exact_grad: optional callables points (m, n) → (m, n) (both or neither).
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] == 0:
        raise ValueError(f"points must have shape (m, n) with m >= 1, got {p.shape}")
    if (value_grad is None) != (exact_grad is None):
        raise ValueError("give both value_grad and exact_grad, or neither")
    grads = {} if value_grad is None else {"value_grad": value_grad(p), "exact_grad": exact_grad(p)}
    return value_errors(value(p), exact(p), weights, **grads)


def finite_difference_gradient(value, step: float, lower=None, upper=None):
    """A gradient callable points (m, n) → (m, n) for ``value``, by central differences of width
    2·``step`` along each axis; one-sided where a central point would leave [lower, upper].

    For a piecewise polynomial (FEM) value take ``step`` well below the cell width: the result is
    then the derivative of the element the points lie in (averaged across an element face).
    """
    h = float(step)
    if not (math.isfinite(h) and h > 0):
        raise ValueError(f"step must be finite and > 0, got {step!r}")

    def gradient(points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2:
            raise ValueError(f"points must have shape (m, n), got {p.shape}")
        lo = np.full(p.shape[1], -np.inf) if lower is None else np.asarray(lower, np.float64)
        hi = np.full(p.shape[1], np.inf) if upper is None else np.asarray(upper, np.float64)
        out = np.empty_like(p)
        for i in range(p.shape[1]):
            plus, minus = p.copy(), p.copy()
            plus[:, i] = np.minimum(p[:, i] + h, hi[i])
            minus[:, i] = np.maximum(p[:, i] - h, lo[i])
            out[:, i] = (value(plus) - value(minus)) / (plus[:, i] - minus[:, i])
        return out

    return gradient


__all__ = ["METRICS", "errors_on", "finite_difference_gradient", "value_errors"]
