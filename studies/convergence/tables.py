"""The convergence study's tables (docs/DESIGN.md §5): pure functions of the measurements (rates,
trajectories, worst case, dynamics) and the headline. No pyplot."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pde_solvers.rates import VERDICTS
from studies.runtime.contract import format_value


@dataclass(frozen=True, eq=False)
class WorstCase:
    """The worst-case decay curve ‖exp(−tA)‖_M of one problem × γ on a small mesh.

    Fields: cells, dofs, times (k,), curve (k,), numerical_abscissa ω of that mesh (the curve is
    ≤ e^{−ωt}), excess = max_t curve(t)·e^{(c/γ)t} (≤ 1 iff the paper's bound holds for every
    initial error at these times; NaN where the condition fails), peak = max_t curve(t) (> 1:
    some error really grows for a while).
    """

    cells: int
    dofs: int
    times: np.ndarray
    curve: np.ndarray
    numerical_abscissa: float
    excess: float

    @property
    def peak(self) -> float:
        return float(np.max(self.curve))


def _plain(value):
    """A NumPy scalar as the Python scalar (NaN stays a float), anything else as it is."""
    return value.item() if isinstance(value, np.generic) else value


def _plain_rows(rows) -> list[dict]:
    return [{k: _plain(v) for k, v in row.items()} for row in rows]


def make_tables(results: list, constants: dict, extras: dict, dynamics_rows: list, trajectory_points: int
                ) -> dict[str, list[dict]]:
    """The study's tables from its measurements: the rows of rates.csv, trajectories.csv and, where
    not empty, worst_case.csv and dynamics.csv."""
    tables = {
        "rates": [_row(r, constants[r.problem], extras.get((r.problem, r.discount_rate))) for r in results],
        "trajectories": [row for r in results for row in _trajectory_rows(r, trajectory_points)],
        "worst_case": [row for r in results if (r.problem, r.discount_rate) in extras
                       for row in _worst_rows(r, extras[(r.problem, r.discount_rate)]["worst"])],
        "dynamics": list(dynamics_rows or ()),
    }
    return {name: _plain_rows(rows) for name, rows in tables.items() if rows or name in ("rates", "trajectories")}


def headline(tables) -> dict[str, object]:
    """The numbers the demo quotes, from the ``rates`` table: how many problems, γ and rows; in how many
    the paper's condition holds; the verdict counts; the range of the tightness ω/(c/γ) where the
    condition holds; in how many rows where it fails some error grows (ω < 0); the range of the
    structural (asymptotic) rate."""
    rows = list(tables.get("rates", ()))
    holds = [r for r in rows if r["paper_condition_holds"] is True]
    fails = [r for r in rows if r["paper_condition_holds"] is not True]
    tight = [float(r["tightness"]) for r in holds]
    structural = [float(r["structural_rate"]) for r in rows]
    out: dict[str, object] = {
        "problems": len({r["problem"] for r in rows}),
        "discount_rates": len({r["discount_rate"] for r in rows}),
        "rows": len(rows),
        "condition_holds": len(holds),
    }
    out.update({v.replace(" ", "_"): sum(r["verdict"] == v for r in rows) for v in VERDICTS})
    out.update({
        "tightness_min": min(tight, default=math.nan),
        "tightness_max": max(tight, default=math.nan),
        "errors_grow_where_condition_fails": sum(float(r["numerical_abscissa"]) < 0 for r in fails),
        "structural_rate_min": min(structural, default=math.nan),
        "structural_rate_max": max(structural, default=math.nan),
    })
    return out


def headline_sentence(tables) -> str:
    """The headline as the demo's report states it: one sentence with :func:`headline`'s numbers."""
    h = headline(tables)
    rows, holds = h["rows"], h["condition_holds"]
    fails = rows - holds
    text = (f"On {h['problems']} problems at {h['discount_rates']} discount rates, the paper's condition "
            f"γ > b²/α holds in {holds} of {rows} cases")
    if holds:
        text += (f", and its rate c/γ stays below the numerical abscissa ω in {h['bound_holds']} of them "
                 f"(ω/(c/γ) from {format_value(h['tightness_min'], 3)} to {format_value(h['tightness_max'], 3)})")
    if fails:
        text += (f"; where it fails ({fails} cases), ω < 0 (some error grows at first) in "
                 f"{h['errors_grow_where_condition_fails']} of them")
    lo, hi = (format_value(h[k], 4) for k in ("structural_rate_min", "structural_rate_max"))
    return text + f"; the asymptotic rate is {lo if lo == hi else f'{lo} to {hi}'} everywhere (structural)."


def _row(r, co, extra: dict | None = None) -> dict:
    extra = extra or {}
    wc = extra.get("worst")
    return {
        "problem": r.problem, "dim": co_dim(r), "cells": r.cells, "order": r.order, "dofs": r.dofs, "h": r.h,
        "discount_rate": r.discount_rate, "alpha": co.alpha, "b": co.b, "threshold": r.threshold,
        "paper_condition_holds": r.paper_condition_holds, "paper_rate": r.paper_rate,
        "l2_bound_rate": r.l2_bound_rate, "numerical_abscissa": r.numerical_abscissa,
        "spectral_abscissa": r.spectral_abscissa, "empirical_rate": r.empirical_rate,
        "ratio_empirical_to_paper": r.ratio_empirical_to_paper,
        "second_eigenvalue_real": float(r.eigenvalues[1].real) if r.eigenvalues.size > 1 else float("nan"),
        "envelope_max": float(np.nanmax(r.envelope)) if np.isfinite(r.envelope).any() else float("nan"),
        "envelope_excess": _envelope_excess(r),
        "fit_t_start": r.fit_window[0], "fit_t_end": r.fit_window[1], "t_final": r.t_final, "steps": r.steps,
        "verdict": r.verdict, "tightness": r.tightness, "errors_grow": r.errors_grow,
        "structural_rate": r.structural_rate, "shape_rate": r.shape_rate,
        "eta_max_iteration": extra.get("eta_max_iteration", float("nan")),
        "worst_cells": wc.cells if wc else None, "worst_dofs": wc.dofs if wc else None,
        "worst_numerical_abscissa": wc.numerical_abscissa if wc else float("nan"),
        "worst_excess": wc.excess if wc else float("nan"),
        "worst_peak": wc.peak if wc else float("nan"),
        "seconds": r.seconds.get("total", float("nan")),
    }


def _worst_rows(r, wc: WorstCase) -> list[dict]:
    return [{"problem": r.problem, "discount_rate": r.discount_rate, "cells": wc.cells, "t": float(t),
             "worst_case": float(c), "paper_bound": float(math.exp(min(-r.paper_rate * t, 700.0))),
             "omega_bound": float(math.exp(min(-wc.numerical_abscissa * t, 700.0)))}
            for t, c in zip(wc.times, wc.curve)]


def co_dim(r) -> int:
    """The dimension of the box of a measurement on a tensor mesh: the length of ``cells`` when it
    is a tuple, else n with (order·cells + 1)ⁿ = dofs (``cells`` an int per axis); −1 without a mesh."""
    if r.cells is None:
        return -1
    if np.size(r.cells) > 1:
        return int(np.size(r.cells))
    per_axis = int(r.order) * int(np.ravel(r.cells)[0]) + 1
    return int(round(math.log(r.dofs) / math.log(per_axis)))


def _envelope_excess(r) -> float:
    """max_t envelope(t)·e^{t}: how far the worst sampled error rises above the e^{−t} of the
    slowest mode (> 1 where some errors decay more slowly at first, as a numerical abscissa below
    1 allows)."""
    if not np.isfinite(r.envelope).any():
        return float("nan")
    return float(np.nanmax(r.envelope * np.exp(np.minimum(r.times, 700.0))))


def _trajectory_rows(r, max_points: int) -> list[dict]:
    idx = np.unique(np.linspace(0, r.times.size - 1, min(max_points, r.times.size)).round().astype(int))
    e0 = r.error[0]
    return [{"problem": r.problem, "discount_rate": r.discount_rate, "t": float(r.times[i]),
             "error_relative": float(r.error[i] / e0), "envelope": float(r.envelope[i])} for i in idx]


__all__ = ["co_dim", "headline", "headline_sentence", "make_tables", "WorstCase"]
