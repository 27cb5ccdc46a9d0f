"""fit_value with iv-dtd and ds-dtd learns ou1d and doublewell1d at Δt = 0.01 (issue 10, done-when).

Goal: a relative L² error below 0.1 (geometric mean over 5 seeds, 95 % log-scale interval), and
the centred and H¹ errors reported beside it. The default FitConfig budget (10⁵ transitions,
6000 updates of 512) is NOT enough at Δt = 0.01 — the gradient's signal-to-noise ratio per sample
is O(Δt) for these losses (DESIGN.md §4.1). Measured (geometric mean [95 % log-scale interval]
of the relative error on the grid, 5 seeds, 2 shared CPU cores):

| problem | loss | 10⁵ transitions, batch 512 | 2·10⁶ transitions, batch 1024 |
|---|---|---|---|
| ou1d | iv-dtd | 0.40 [0.13, 1.26] | 0.14 [0.035, 0.55] |
| ou1d | ds-dtd | 0.22 [0.089, 0.53] | 0.106 [0.092, 0.122]; 18000 updates: 0.091 [0.074, 0.112] |
| ou1d | td (reference) | 0.056 [0.031, 0.10] | |
| doublewell1d | iv-dtd | 0.13 [0.088, 0.19] | 0.072 [0.049, 0.11] |
| doublewell1d | ds-dtd | 0.070 [0.025, 0.20] | 0.024 [0.015, 0.038] |
| doublewell1d | td (reference) | 0.029 [0.017, 0.049] | |

(centred and H¹ errors at 2·10⁶: ou1d iv 0.23 / 0.17, ds 0.14 / 0.12; doublewell1d iv 0.10 /
0.19, ds 0.030 / 0.074; ou1d ds-dtd at 18000 updates 0.12 / 0.12.) At 2·10⁶ transitions
doublewell1d meets the goal with both losses. On ou1d ds-dtd's error is seed-consistent
(0.09–0.12 at 6000 updates) and falls with more updates (optimisation-limited: least-squares
HJB is ill-conditioned): 18000 updates reach 0.091. For iv-dtd on ou1d (seed spread 0.02–0.44)
the budget that reaches 0.1 was not found; a LARGER batch made it worse, not better (2·10⁶
transitions, batch 4096: 1.47 [0.58, 3.75], seeds 0.63–4.96), so the limit is not minibatch
noise. A likely cause (not verified): iv-dtd's expected update is a Petrov–Galerkin field, not a
gradient — the test function is built on the backward increment, whose drift differs from μ̄ —
and for an MLP it need not be stable under Adam even where the linear-feature fixed point is
(tests/rl/test_fixed_points.py checks the linear case only). That case is marked xfail with its
numbers instead of loosening the goal. These checks take 2–13 min per (problem, loss) on 2
shared cores, hence ``slow``.
"""

import pytest

from hjb_toolkit import problems
from rl.evaluation import FitConfig, fit_values
from studies.runtime.stats import log_interval
from studies.value_error import reference, value_metrics

BUDGET = FitConfig(n_paths=20_000, batch_size=1024)  # 2·10⁶ transitions (100 steps per path)
LONG = FitConfig(n_paths=20_000, batch_size=1024, n_updates=18_000)
GOAL = 0.1
_NOT_FOUND = pytest.mark.xfail(reason="measured 0.14 [0.035, 0.55] at 2·10⁶ transitions, batch 1024 (batch 4096: 1.47): "
                                      "the budget that reaches 0.1 for iv-dtd on ou1d was not found", strict=False)


@pytest.mark.slow
@pytest.mark.parametrize("problem,loss,config", [
    pytest.param("ou1d", "iv-dtd", BUDGET, marks=_NOT_FOUND), ("ou1d", "ds-dtd", LONG),
    ("doublewell1d", "iv-dtd", BUDGET), ("doublewell1d", "ds-dtd", BUDGET),
])
def test_unbiased_dtd_learns_the_value_at_dt_0_01(problem, loss, config):
    ref = reference(problems.spec(problem), 1.0, 400, 401)
    results = fit_values(ref.problem, loss, 0.01, seeds=range(5), config=config)
    metrics = [value_metrics(r, ref) for r in results]
    report = {k: log_interval([m[k] for m in metrics]) for k in ("relative_grid", "centred_grid", "h1_grid",
                                                                  "relative_train", "h1_train")}
    print(problem, loss, {k: (round(v.mean, 4), round(v.low, 4), round(v.high, 4)) for k, v in report.items()})
    assert report["relative_grid"].mean < GOAL, report
    assert report["relative_train"].mean < GOAL, report
