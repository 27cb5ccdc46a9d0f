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


def available_memory() -> int:
    """Bytes of memory available to a new allocation now: ``MemAvailable`` of /proc/meminfo (Linux),
    else the free physical pages (``os.sysconf``); 8 GiB when neither can be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        import os

        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 8 * 2 ** 30


def format_bytes(n: float) -> str:
    """``n`` bytes as a short human string (e.g. ``"3.2 GB"``, decimal units)."""
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} B"


#: The fraction of :func:`available_memory` a memory check lets one computation plan to use.
MEMORY_FRACTION = 0.5


__all__ = ["MEMORY_FRACTION", "available_memory", "check_positive_real", "format_bytes"]
