"""Measured against predicted (value-error study): the analyser's prediction of every cell
(`rl.expected`, linear features, infinite samples), measured as a fit is."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from pde_solvers.reference import ExactReference
from rl import expected as E
from rl import losses as L
from rl.evaluation import FitConfig, loss_options
from studies.runtime.contract import Progress, resolve_progress
from studies.runtime.values import FEATURE_DEGREES, value_metrics, with_noise
from studies.value_error.config import ValueErrorConfig, cell_key


def predicted_degree(config: ValueErrorConfig, dim: int) -> int:
    """The analyser's feature degree for a problem of dimension ``dim``."""
    return config.predicted_degree if config.predicted_degree is not None else FEATURE_DEGREES.get(dim, 2)


def predict(problem, loss: str, dt: float, ref: ExactReference, features: E.FeatureMap, states: E.StateDistribution, *,
            beta: float | None = None, fit: FitConfig | None = None) -> dict:
    """The analyser's prediction of one cell, measured as a fit is.

    :func:`rl.expected.analyse` of ``loss`` (with the options ``fit`` gives fit_value: second_order,
    target_state) with linear ``features`` on ν = ``states``; its fixed point V_θ* (the one the
    expected flow reaches from θ = 0) goes through :func:`value_metrics` against ``ref``, so each
    ``<metric>_<weighting>`` of COLUMNS means what it means for a fit. ``states`` must be equally
    weighted (as :func:`rl.expected.fit_states` gives them): value_metrics weights training states
    equally.

    Returns the analyser's rate (per unit of simulated time; < 0: the expected flow is unstable and
    does not reach the fixed point), eta_max, contraction, stable, null_dim, residual, the features
    and every COLUMNS error of V_θ*.
    """
    if np.ptp(states.weights) > 1e-12 * states.weights.max():
        raise ValueError("predict needs equally weighted states (value_metrics weights training states equally)")
    fit = FitConfig() if fit is None else fit
    r = E.analyse(problem, loss, dt, features, beta=beta, states=states, options=loss_options(L.get(loss, beta), fit))
    # value_metrics reads a fit's value, gradient and states; the fixed point has all three.
    fixed_point = SimpleNamespace(value=r.value, gradient=r.value_grad, states=r.states.points)
    summary = r.summary()
    return {**{k: summary[k] for k in ("features", "p", "rate", "stable", "eta_max", "contraction", "null_dim",
                                       "residual")},
            "n_states": int(states.points.shape[0]), **value_metrics(fixed_point, ref)}


def predict_cells(config: ValueErrorConfig, cells: list[dict], refs: dict, progress: Progress | None = None
                  ) -> list[dict]:
    """One prediction per distinct (problem, loss, β, Δt, noise) of ``cells`` (the number of paths
    does not enter: a prediction is the infinite-sample limit); ``refs``: (problem, noise) → its
    exact reference, as :func:`run` builds them."""
    log = resolve_progress(progress)
    rows = []
    bases, features, states = {}, {}, {}
    for prob, loss, beta, dt, noise in dict.fromkeys(cell_key(c)[:5] for c in cells):
        t0 = time.perf_counter()
        ref = refs[(prob, noise)]
        base = bases.setdefault(prob, ref.problem)  # one object per problem: rl.expected caches per problem
        problem = bases.setdefault((prob, noise), with_noise(base, noise))
        if prob not in features:
            features[prob] = E.polynomial_features(base.domain, predicted_degree(config, base.dim))
        if (prob, noise, dt) not in states:
            states[(prob, noise, dt)] = E.fit_states(problem, dt, seed=0, config=config.fit,
                                                     max_points=config.predicted_points)
        p = predict(problem, loss, dt, ref, features[prob], states[(prob, noise, dt)], beta=beta, fit=config.fit)
        rows.append(dict(problem=prob, loss=loss, beta=beta if beta is not None else "", dt=dt, noise=noise, **p,
                         seconds=time.perf_counter() - t0))
    if rows:
        log(f"predicted {len(rows)} settings with rl.expected in {sum(r['seconds'] for r in rows):.1f} s")
    return rows


__all__ = ["predict", "predict_cells", "predicted_degree"]
