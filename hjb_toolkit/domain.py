"""State spaces: a box S = Π[lo_i, hi_i] with reflecting walls, or the whole of Rⁿ."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Box:
    """The closed box Π_i [lower_i, upper_i] ⊂ Rⁿ; the SDE reflects normally at its walls.

    Args:
      lower: (n,) lower corner.
      upper: (n,) upper corner, ``upper > lower`` component-wise.
    """

    lower: np.ndarray
    upper: np.ndarray

    def __init__(self, lower, upper):
        lo = np.atleast_1d(np.asarray(lower, dtype=np.float64))
        hi = np.atleast_1d(np.asarray(upper, dtype=np.float64))
        if lo.ndim != 1 or hi.ndim != 1:
            raise ValueError(f"Box: lower and upper must be 1-D sequences, got shapes {lo.shape} and {hi.shape}")
        if lo.shape != hi.shape:
            raise ValueError(f"Box: lower and upper must have the same length, got {lo.size} and {hi.size}")
        if lo.size == 0:
            raise ValueError("Box: lower and upper must have at least one component")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"Box: bounds must be finite, got lower={lo.tolist()}, upper={hi.tolist()}")
        bad = np.flatnonzero(lo >= hi)
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"Box: need lower < upper in every component; component {i} has lower={lo[i]} >= upper={hi[i]}")
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @property
    def dim(self) -> int:
        return int(self.lower.size)

    @property
    def widths(self) -> np.ndarray:
        return self.upper - self.lower

    @property
    def volume(self) -> float:
        return float(np.prod(self.widths))

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.lower + self.upper)

    @property
    def bounded(self) -> bool:
        return True

    def contains(self, points: np.ndarray, atol: float = 1e-12) -> np.ndarray:
        """(m, n) points → (m,) bool."""
        p = np.asarray(points, dtype=np.float64)
        return np.all((p >= self.lower - atol) & (p <= self.upper + atol), axis=-1)

    def grid(self, points_per_axis: int) -> np.ndarray:
        """Tensor grid including the walls, shape (points_per_axis**n, n)."""
        axes = [np.linspace(lo, hi, points_per_axis) for lo, hi in zip(self.lower, self.upper)]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=-1)

    def shrink(self, fraction: float) -> "Box":
        """The concentric box with each side scaled by ``fraction`` (e.g. 0.5: the inner half)."""
        half = 0.5 * fraction * self.widths
        return Box(self.center - half, self.center + half)

    def sample(self, rng: np.random.Generator, m: int) -> np.ndarray:
        return rng.uniform(self.lower, self.upper, size=(m, self.dim))

    def __repr__(self) -> str:
        return f"Box(lower={self.lower.tolist()}, upper={self.upper.tolist()})"

    def __eq__(self, other) -> bool:
        return isinstance(other, Box) and np.array_equal(self.lower, other.lower) and np.array_equal(self.upper, other.upper)

    def __hash__(self) -> int:
        return hash((tuple(self.lower), tuple(self.upper)))


@dataclass(frozen=True)
class RealSpace:
    """The whole space Rⁿ (no walls): for linear-quadratic problems with closed forms."""

    dim: int

    def __post_init__(self):
        if not isinstance(self.dim, (int, np.integer)) or self.dim < 1:
            raise ValueError(f"RealSpace: dim must be an integer >= 1, got {self.dim!r}")

    @property
    def bounded(self) -> bool:
        return False


Domain = Box | RealSpace
