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


__all__ = ["METRICS", "value_errors"]
