"""Model-based policy evaluation (studies.model_based, hjbtk evaluate --method model-based)."""

import json

import numpy as np
import pytest

from hjb_toolkit import problems
from hjb_toolkit.identify import model_from_coefficients
from hjb_toolkit.simulate import Transitions
from pde_solvers import solve_fem
from studies.cli.main import main
from studies.runtime.values import reference
from studies.sample_efficiency.model_based import (evaluate_model_based, model_based_metrics, model_based_value,
                                                   simulate_transitions, solve_identified, training_states)


@pytest.mark.parametrize("name,cells", [("ou1d", 200), ("lq2d", 24)])
def test_true_coefficients_reproduce_solve_fem(name, cells):
    # The linear-Gaussian class holds the truth exactly (μ̄ = A_cl s, constant D): the fitted-problem
    # path with the true coefficients must give solve_fem's solution of the true problem.
    problem = problems.get(name)
    n = problem.dim
    c = problem.coefficients(np.vstack([np.zeros(n), np.eye(n)]))
    drift = np.vstack([c.drift[0], c.drift[1:] - c.drift[0]])  # rows: constant, then ∂μ/∂s_j
    iu = np.triu_indices(n)
    model = model_from_coefficients(drift, c.diffusion[0][iu][None], state_dim=n, model_class="linear-gaussian")
    ours, exact = solve_identified(problem, model, cells), solve_fem(problem, cells, order=2)
    assert ours.dofs == exact.dofs
    np.testing.assert_allclose(ours.values, exact.values, rtol=0, atol=1e-10 * np.abs(exact.values).max())


def _ou1d_errors(n_paths, seeds, model_class="linear-gaussian", degree=1):
    ref = reference(problems.spec("ou1d"), 1.0, 400, 401)
    return [evaluate_model_based(ref, 0.01, n_paths=n_paths, n_steps=100, seed=s, model_class=model_class,
                                 degree=degree, cells=200)["metrics"]["relative_grid"] for s in range(seeds)]


def test_error_against_v_pi_falls_with_the_number_of_transitions_on_ou1d():
    # 10³ against 10⁵ transitions (Δt = 0.01), 3 independent groups of paths of one simulation: the
    # geometric mean of the error must fall by a clear factor (the coefficient errors fall like
    # 1/√N, ×10 here; asked: at least ×3).
    problem = problems.get("ou1d")
    ref = reference(problems.spec("ou1d"), 1.0, 400, 401)
    data = simulate_transitions(problem, 0.01, 3000, 100, seed=0)

    def error(start, stop):
        sub = Transitions(obs=data.obs[start:stop], action=data.action[start:stop], reward=data.reward[start:stop],
                          next_obs=data.next_obs[start:stop], reflected=data.reflected[start:stop], dt=data.dt)
        solution, model = model_based_value(problem, sub, model_class="linear-gaussian", cells=100)
        return model_based_metrics(solution, model, ref, training_states(sub))["relative_grid"]

    small = [error(1000 * g, 1000 * g + 10) for g in range(3)]
    large = [error(1000 * g, 1000 * (g + 1)) for g in range(3)]
    g = lambda x: float(np.exp(np.mean(np.log(x))))
    assert g(large) < g(small) / 3, (small, large)


@pytest.mark.slow
def test_error_at_a_million_transitions_on_ou1d():
    # 10⁶ transitions (10⁴ paths × 100 steps, Δt = 0.01), linear-Gaussian and quadratic classes,
    # seed 0: the relative L² error against the closed form on the inner half of the box.
    for model_class, degree in (("linear-gaussian", 1), ("polynomial", 2)):
        err = _ou1d_errors(10_000, 1, model_class, degree)[0]
        print(f"ou1d model-based {model_class} degree {degree}, 10^6 transitions, dt=0.01: relative L2 {err:.4g}")
        assert err < 0.05


def test_metrics_carry_the_value_errors_and_the_coefficient_errors():
    problem = problems.get("statediff1d")
    data = simulate_transitions(problem, 0.01, 100, 50, seed=0)
    solution, model = model_based_value(problem, data, degree=3, cells=100)
    ref = reference(problems.spec("statediff1d"), 1.0, 200, 101)
    m = model_based_metrics(solution, model, ref, training_states(data))
    for key in ("relative_grid", "centred_grid", "h1_grid", "relative_train", "centred_train", "h1_train"):
        assert np.isfinite(m[key]) and m[key] >= 0
    assert set(m["coefficients"]) == {"drift", "diffusion", "diffusion_raw"}
    assert model.n_rows_used + model.n_dropped == 5000


def test_evaluate_model_based_end_to_end(tmp_path, capsys):
    out = tmp_path / "mb"
    assert main(["evaluate", "ou1d", "--method", "model-based", "--model-class", "linear-gaussian", "--dt", "0.01",
                 "--paths", "50", "--out", str(out)]) == 0
    rec = json.loads((out / "evaluation.json").read_text())
    assert rec["method"] == "model-based" and rec["model_class"] == "linear-gaussian" and rec["order"] == 1
    for key in ("relative_l2_error", "centred_l2_error", "errors", "coefficient_errors", "clipping", "n_dropped",
                "n_rows_used", "exact_method", "n_transitions"):
        assert key in rec
    assert rec["n_transitions"] == 5000 and rec["n_rows_used"] + rec["n_dropped"] == 5000
    assert {"relative_grid", "h1_train"} <= set(rec["errors"]) and "drift" in rec["coefficient_errors"]
    assert "relative L2 error" in capsys.readouterr().out


@pytest.mark.parametrize("flags,message", [(["--degree", "12"], "--degree must be auto or an integer in 0..8"),
                                           (["--degree", "two"], "--degree must be auto or an integer in 0..8"),
                                           (["--order", "3"], "--order must be 1 or 2"),
                                           (["--transitions", "150"], "--transitions must be a positive multiple"),
                                           (["--transitions", "1000", "--paths", "10"],
                                            "give --paths or --transitions, not both")])
def test_evaluate_model_based_bad_degree_or_order_exits_2(tmp_path, capsys, flags, message):
    code = main(["evaluate", "ou1d", "--method", "model-based", "--dt", "0.01", "--out", str(tmp_path / "x"), *flags])
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and len(err.splitlines()) == 1


def test_evaluate_model_based_chooses_the_degree_and_takes_transitions(tmp_path, capsys):
    # --transitions N (= N/100 paths of the fit's 100 steps) and the default --degree auto: the chosen
    # degree is printed and recorded with its held-out scores (one per degree 1..6 the data support).
    out = tmp_path / "auto"
    assert main(["evaluate", "doublewell1d", "--method", "model-based", "--dt", "0.01", "--transitions", "20000",
                 "--out", str(out)]) == 0
    rec = json.loads((out / "evaluation.json").read_text())
    printed = capsys.readouterr().out
    assert rec["n_transitions"] == 20000 and rec["degree_chosen"] is True
    assert f"degree {rec['degree']} chosen from the data" in printed
    assert set(rec["degree_scores"]) <= {str(d) for d in range(1, 7)} and str(rec["degree"]) in rec["degree_scores"]
    assert rec["degree_scores"][str(rec["degree"])] == min(rec["degree_scores"].values())


def test_select_degree_finds_the_cubic_drift_of_the_double_well():
    # doublewell1d's μ̄ is a cubic: with 10⁵ rows the held-out drift error of degree 1 and 2 exceeds
    # the cubic's by far more than the noise (each held-out score is a mean of 2·10⁴ rows of
    # variance ≈ D/Δt; the misfit of a line to s − s³ on [−2, 2] is O(1) per row), so the choice is ≥ 3.
    from hjb_toolkit.identify import select_degree
    problem = problems.get("doublewell1d")
    data = simulate_transitions(problem, 0.01, 2000, 50, seed=0)
    degree, scores = select_degree(data, domain=problem.domain, use_actions=False)
    assert degree >= 3 and scores[1] > scores[3] and scores[2] > scores[3], scores


def test_evaluate_model_free_still_needs_a_loss(tmp_path, capsys):
    assert main(["evaluate", "ou1d", "--dt", "0.01", "--out", str(tmp_path / "x")]) == 2
    assert "--loss is required" in capsys.readouterr().err
