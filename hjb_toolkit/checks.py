"""Argument checks shared across the packages: each returns the value converted, or raises with a
message naming the argument.

    check_positive_real("t_final", t_final)                              # -> float
    check_positive_real("discount_rate", g, "a continuous discount rate γ")
"""

from __future__ import annotations

import math


def check_positive_real(name: str, value, meaning: str = "") -> float:
    """``value`` as a float, which must be finite and > 0.

    ``TypeError`` when it is not a real number; ``ValueError`` (``"<name> must be finite and > 0
    (<meaning>), got <value>"``, the parenthesis only with ``meaning``) when it is not finite or ≤ 0.
    """
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a positive real number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        what = f" ({meaning})" if meaning else ""
        raise ValueError(f"{name} must be finite and > 0{what}, got {value!r}")
    return v


__all__ = ["check_positive_real"]
