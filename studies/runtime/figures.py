"""Figures shared by every study and CLI command (Agg backend; files via :func:`hjb_toolkit.io.save_figure`).

- :func:`pyplot` is **the one place that chooses matplotlib's backend** (Agg: files only, never a
  window, safe on headless CI). Every module that draws gets ``matplotlib.pyplot`` from it (or
  imports this module, which calls it once at import) instead of calling ``matplotlib.use`` itself.
- :func:`plot_value` draws one or more value functions on a box: a line per entry in 1-D, a heat
  map per entry in 2-D (side by side, one colour scale), and three slices through the centre per
  entry in 3-D (one row per entry, one colour scale).
- :func:`value_points` are the points it evaluates, and :func:`tabulated` turns values stored on
  them back into a function, so a study that resumes from stored cells draws the same figure.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Mapping, Sequence

import matplotlib
import numpy as np

from hjb_toolkit.io import save_figure

_backend_set = False


def pyplot():
    """``matplotlib.pyplot`` with the Agg backend, set here once for the whole process."""
    global _backend_set
    if not _backend_set:
        matplotlib.use("Agg")
        _backend_set = True
    import matplotlib.pyplot as plt

    return plt


plt = pyplot()

ValueFn = Callable[[np.ndarray], np.ndarray]

_AXIS_LABELS = ("$s_1$", "$s_2$", "$s_3$")


def _evaluate(fn: ValueFn, points: np.ndarray, label: str) -> np.ndarray:
    values = np.asarray(fn(points), dtype=np.float64).reshape(-1)
    if values.shape != (points.shape[0],):
        raise ValueError(f"plot_value: {label!r} returned {values.size} values for {points.shape[0]} points "
                         f"(expected a callable points (m, n) -> (m,))")
    return values


def _color_range(values: list[np.ndarray]) -> tuple[float, float]:
    finite = np.concatenate([v[np.isfinite(v)] for v in values]) if values else np.array([0.0])
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = float(finite.min()), float(finite.max())
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    return lo, hi


def plot_value(fns: Mapping[str, ValueFn], domain, path_stem: str | os.PathLike, title: str = "",
               points_per_axis: int | None = None, formats: Sequence[str] | None = None,
               quantity: str = "$V(s)$") -> list[Path]:
    """Plot value functions (or any scalar field, named by ``quantity``) on a box and save them.

    Args:
      fns: label → callable ``points (m, n) -> (m,)``.
      domain: the :class:`hjb_toolkit.Box` to draw on (n = 1, 2 or 3).
      path_stem: destination without extension.
      title: figure title.
      points_per_axis: evaluation resolution (default 401 in 1-D, 121 in 2-D, 81 in 3-D).
      formats: file formats (default: hjb_toolkit.io.save_figure's, PNG and PDF).
      quantity: the axis / colour-bar label of the plotted field.

    Returns:
      The written paths.
    """
    if not fns:
        raise ValueError("plot_value: fns must contain at least one value function")
    lower = np.asarray(getattr(domain, "lower", None), dtype=np.float64)
    upper = np.asarray(getattr(domain, "upper", None), dtype=np.float64)
    if lower.ndim != 1 or lower.size not in (1, 2, 3):
        raise ValueError(f"plot_value: domain must be a Box of dimension 1, 2 or 3, got {domain!r}")
    k = points_per_axis or {1: 401, 2: 121, 3: 81}[lower.size]
    axes_1d = [np.linspace(lo, hi, k) for lo, hi in zip(lower, upper)]
    draw = {1: _plot_1d, 2: _plot_2d, 3: _plot_3d}[lower.size]
    fig = draw(fns, axes_1d, lower, upper, quantity)
    if lower.size == 1:
        fig.axes[0].set_title(title)
    else:
        fig.suptitle(title)
    return save_figure(fig, path_stem, formats)


def _plot_1d(fns: Mapping[str, ValueFn], axes_1d, lower, upper, quantity: str):
    """One line per entry."""
    fig, ax = plt.subplots(figsize=(6.0, 4.0), layout="constrained")
    pts = axes_1d[0][:, None]
    for label in fns:
        ax.plot(pts[:, 0], _evaluate(fns[label], pts, label), label=label)
    ax.set_xlabel(_AXIS_LABELS[0])
    ax.set_ylabel(quantity)
    if len(fns) > 1:
        ax.legend()
    ax.grid(alpha=0.3)
    return fig


def _plot_2d(fns: Mapping[str, ValueFn], axes_1d, lower, upper, quantity: str):
    """A heat map per entry, side by side, one colour scale."""
    labels = list(fns)
    x, y = np.meshgrid(axes_1d[0], axes_1d[1], indexing="ij")
    pts = np.stack([x.ravel(), y.ravel()], axis=-1)
    values = [_evaluate(fns[label], pts, label) for label in labels]
    vmin, vmax = _color_range(values)
    fig, axs = plt.subplots(1, len(labels), figsize=(4.6 * len(labels) + 0.8, 4.0), squeeze=False, layout="constrained")
    for ax, label, v in zip(axs[0], labels, values):
        im = ax.pcolormesh(x, y, v.reshape(x.shape), shading="auto", vmin=vmin, vmax=vmax, cmap="viridis", rasterized=True)
        ax.set_title(label)
        ax.set_xlabel(_AXIS_LABELS[0])
        ax.set_ylabel(_AXIS_LABELS[1])
        ax.set_aspect("equal" if _similar(upper - lower) else "auto")
    fig.colorbar(im, ax=axs[0].tolist(), label=quantity)
    return fig


_PLANES = [(1, 2), (0, 2), (0, 1)]
"""The free axes of each 3-D slice through the centre (the fixed axis is the other one)."""


def _slice_points(axes_1d, center: np.ndarray, a: int, b: int):
    """(u, w, points): the grid of the slice with free axes ``a``, ``b`` through ``center``."""
    u, w = np.meshgrid(axes_1d[a], axes_1d[b], indexing="ij")
    pts = np.tile(center, (u.size, 1))
    pts[:, a] = u.ravel()
    pts[:, b] = w.ravel()
    return u, w, pts


def _plot_3d(fns: Mapping[str, ValueFn], axes_1d, lower, upper, quantity: str):
    """For each entry, the three coordinate planes through the centre of the box (one colour scale)."""
    labels = list(fns)
    center = 0.5 * (lower + upper)
    slices = []
    for label in labels:
        row = []
        for a, b in _PLANES:
            u, w, pts = _slice_points(axes_1d, center, a, b)
            row.append((u, w, _evaluate(fns[label], pts, label).reshape(u.shape)))
        slices.append(row)
    vmin, vmax = _color_range([s[2].ravel() for row in slices for s in row])
    fig, axs = plt.subplots(len(labels), 3, figsize=(13.0, 3.8 * len(labels)), squeeze=False, layout="constrained")
    for i, (label, row) in enumerate(zip(labels, slices)):
        for j, ((a, b), (u, w, v)) in enumerate(zip(_PLANES, row)):
            ax = axs[i, j]
            fixed = 3 - a - b
            im = ax.pcolormesh(u, w, v, shading="auto", vmin=vmin, vmax=vmax, cmap="viridis", rasterized=True)
            ax.set_xlabel(_AXIS_LABELS[a])
            ax.set_ylabel(_AXIS_LABELS[b])
            ax.set_title(f"{label}: {_AXIS_LABELS[fixed]} = {center[fixed]:.3g}")
    fig.colorbar(im, ax=axs.ravel().tolist(), label=quantity)
    return fig


def value_points(domain, points_per_axis: int | None = None) -> np.ndarray:
    """(m, n) every point :func:`plot_value` evaluates a function at on ``domain`` (same defaults)."""
    lower = np.asarray(domain.lower, dtype=np.float64)
    upper = np.asarray(domain.upper, dtype=np.float64)
    n = lower.size
    k = points_per_axis or {1: 401, 2: 121, 3: 81}[n]
    axes_1d = [np.linspace(lo, hi, k) for lo, hi in zip(lower, upper)]
    if n == 1:
        return axes_1d[0][:, None]
    if n == 2:
        x, y = np.meshgrid(axes_1d[0], axes_1d[1], indexing="ij")
        return np.stack([x.ravel(), y.ravel()], axis=-1)
    center = 0.5 * (lower + upper)
    return np.concatenate([_slice_points(axes_1d, center, a, b)[2] for a, b in _PLANES])


def tabulated(points: np.ndarray, values: np.ndarray) -> ValueFn:
    """The function ``x -> values`` at the nearest of ``points`` (exact on the points themselves)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(np.asarray(points, np.float64))
    values = np.asarray(values, np.float64)
    return lambda x: values[tree.query(np.asarray(x, np.float64))[1]]


def _similar(widths: np.ndarray) -> bool:
    return float(widths.max() / widths.min()) < 3.0


__all__ = ["save_figure", "plot_value", "pyplot", "tabulated", "value_points"]
