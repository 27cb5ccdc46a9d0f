"""Make rliable_fixtures.json: rliable 1.2.0's own numbers, the regression fixtures of
studies.runtime.stats (tests/studies/test_stats.py reads the JSON; this script is NOT run by the
tests).

rliable's dependency ``arch`` fails at import under pandas 3.1 (the project's environment), so this
runs once in a throwaway venv with an older pandas:

    python3 -m venv /tmp/rlvenv
    /tmp/rlvenv/bin/pip install rliable "pandas<2.3" "numpy<2.3" scipy
    /tmp/rlvenv/bin/python tests/studies/data/make_rliable_fixtures.py

Made with rliable 1.2.0, arch 7.2.0, pandas 2.2.3 (2026-12-21). Inputs are score matrices in
rliable's layout, (runs × tasks). It does not import the project.

- ``issue_example``: issue 28's layout trap. X and Y are 3 runs × 4 tasks. rliable's P(X > Y) is
  0.639 (23/36). Read as tasks × runs (3 "tasks" of 4 runs), as studies.stats did before
  issue 28, it gives 0.667 (32/48). The matrices are the first integer draws (fixed RNG) that
  reproduce both numbers the audit reported. ``tasks_x_runs_reading`` is computed here by the plain
  Mann–Whitney formula on the rows, not by rliable.
- ``random``: 5 runs × 3 tasks of X and 4 runs × 3 tasks of Y (normal draws, fixed seed, so that
  no ties occur). It holds rliable's IQM, mean, P(X > Y), the performance profile at a few τ, and
  the 95 % percentile stratified-bootstrap intervals of the IQM and of P(X > Y) with 50 000
  resamples.
"""

import json
from pathlib import Path

import numpy as np
import rliable
from rliable import library as rly
from rliable import metrics

OUT = Path(__file__).with_name("rliable_fixtures.json")


def rows_reading(x, y):
    """P(X > Y) with each ROW read as a task (the old tasks × runs reading), ties ½."""
    per = [np.mean((a[:, None] > b[None, :]) + 0.5 * (a[:, None] == b[None, :])) for a, b in zip(x, y)]
    return float(np.mean(per))


def issue_example():
    rng = np.random.default_rng(0)
    for _ in range(200_000):
        x = rng.integers(0, 10, size=(3, 4)).astype(float)
        y = rng.integers(0, 10, size=(3, 4)).astype(float)
        p = float(metrics.probability_of_improvement(x, y))
        if abs(p - 23 / 36) < 1e-12 and abs(rows_reading(x, y) - 2 / 3) < 1e-12:
            return {"x": x.tolist(), "y": y.tolist(), "rliable_probability_of_improvement": p,
                    "tasks_x_runs_reading": rows_reading(x, y)}
    raise RuntimeError("no example found")


def random_case():
    rng = np.random.default_rng(1)
    x = rng.normal([1.0, 5.0, -2.0], [1.0, 2.0, 0.5], size=(5, 3))
    y = rng.normal([0.5, 4.0, -2.2], [1.0, 2.0, 0.5], size=(4, 3))
    tau = [-2.0, 0.0, 1.0, 4.0]
    profiles, _ = rly.create_performance_profile({"x": x, "y": y}, tau)
    reps = 50_000
    iqm_point, iqm_ci = rly.get_interval_estimates(
        {"x": x}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=reps,
        random_state=np.random.RandomState(0))
    poi_point, poi_ci = rly.get_interval_estimates(
        {"xy": [x, y]}, lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps=reps,
        random_state=np.random.RandomState(0))
    return {"x": x.tolist(), "y": y.tolist(), "tau": tau,
            "iqm_x": float(metrics.aggregate_iqm(x)), "iqm_y": float(metrics.aggregate_iqm(y)),
            "mean_x": float(metrics.aggregate_mean(x)), "mean_y": float(metrics.aggregate_mean(y)),
            "probability_of_improvement": float(metrics.probability_of_improvement(x, y)),
            "profile_x": [float(v) for v in profiles["x"]], "profile_y": [float(v) for v in profiles["y"]],
            "iqm_x_interval": [float(iqm_ci["x"][0, 0]), float(iqm_ci["x"][1, 0])],
            "probability_of_improvement_interval": [float(poi_ci["xy"][0, 0]), float(poi_ci["xy"][1, 0])],
            "bootstrap_resamples": reps}


if __name__ == "__main__":
    import arch
    import pandas
    data = {"made_with": {"rliable": getattr(rliable, "__version__", "1.2.0"), "arch": arch.__version__,
                          "pandas": pandas.__version__, "numpy": np.__version__},
            "layout": "score matrices are (runs x tasks), rliable's layout",
            "issue_example": issue_example(), "random": random_case()}
    OUT.write_text(json.dumps(data, indent=1) + "\n")
    print(json.dumps(data, indent=1))
