"""studies.value_error, measured against predicted: the analyser's prediction of every cell, the
disagreement measure, and the comparison the study writes (issue 11, item 4)."""

from __future__ import annotations

import csv
import math

import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import Box, FixedPolicyProblem, RealSpace
from rl import expected as E
from studies.cli.main import main
from studies.cli.commands import study_value_error
from pde_solvers import ExactReference
from studies.value_error import (AGREEMENT_VERDICTS, COLUMNS, ValueErrorConfig, compare, disagreement, predict, run,
                                 with_noise)
from test_value_error import FLOAT32_FIT_RTOL, assert_same_tables

# --- the disagreement measure, on given numbers ---------------------------------------------------


@pytest.mark.parametrize("predicted,interval,ratio,inside,verdict", [
    (0.1, (0.2, 0.15, 0.3), 2.0, False, "measured above"),
    (0.4, (0.2, 0.15, 0.3), 0.5, False, "measured below"),
    (0.2, (0.25, 0.15, 0.3), 1.25, True, "agrees"),
    (0.15, (0.2, 0.15, 0.3), 0.2 / 0.15, True, "agrees"),  # an end of the interval is inside
    (0.0, (0.2, 0.15, 0.3), math.inf, False, "measured above"),
])
def test_disagreement_from_given_numbers(predicted, interval, ratio, inside, verdict):
    d = disagreement(predicted, *interval)
    assert d["ratio"] == pytest.approx(ratio) and d["inside"] is inside and d["verdict"] == verdict


@pytest.mark.parametrize("numbers", [(math.nan, 0.2, 0.1, 0.3), (0.1, 0.2, math.nan, math.nan),
                                     (0.1, 0.2, 0.1, math.inf)])
def test_disagreement_without_a_number_is_not_compared(numbers):
    d = disagreement(*numbers)
    assert d["verdict"] == "not compared" and d["inside"] is False and math.isnan(d["ratio"])


# --- a prediction with a known answer: TD and naive-dTD on the whole-space OU process -------------

ALPHA, SIGMA2, W, K, GAMMA = -1.0, 0.5, 1.25, 0.25, 1.0
P = W / (2 * ALPHA - GAMMA)  # V^π = P s² + c
C = (SIGMA2 * P - K) / GAMMA


def _ou_reference() -> ExactReference:
    """ds = αs dt + σ dB on R, ρ̄ = −(w s² + k), with its closed form, compared on a grid of [−2, 2]."""
    problem = FixedPolicyProblem(RealSpace(1), drift=lambda s: ALPHA * s,
                                 diffusion=lambda s: jnp.full((1, 1), SIGMA2) + 0.0 * s[0],
                                 reward_rate=lambda s: -(W * s[0] ** 2 + K), discount_rate=GAMMA, name="ou-R")
    region = Box([-2.0], [2.0])
    return ExactReference(problem, lambda x: P * x[:, 0] ** 2 + C, lambda x: 2.0 * P * x, region.grid(101), region,
                     "closed form")


def _closed_form_errors(a: float, c: float, grid: np.ndarray) -> tuple[float, float]:
    """Relative L² and H¹ errors of a s² + c against P s² + C on the grid, written out by hand."""
    s2 = grid[:, 0] ** 2
    rel = np.sqrt(np.mean(((a - P) * s2 + (c - C)) ** 2) / np.mean((P * s2 + C) ** 2))
    return float(rel), abs(a - P) / abs(P)  # ∇: 2as against 2Ps


@pytest.mark.parametrize("loss,dt", [("td", 0.1), ("td", 0.01), ("naive-dtd", 0.1)])
def test_prediction_is_the_closed_form_fixed_points_error(loss, dt):
    ref = _ou_reference()
    states = E.StateDistribution(np.linspace(-2.0, 2.0, 21)[:, None], np.ones(21))
    got = predict(ref.problem, loss, dt, ref, E.polynomial_features(RealSpace(1), 2), states)
    if loss == "td":  # the discrete chain's value (tests/rl/test_expected.py): V = r + γ_d E V(s′)
        gd = math.exp(-GAMMA * dt)
        a = -W * dt / (1.0 - gd * (1.0 + ALPHA * dt) ** 2)
        c = (gd * a * SIGMA2 * dt - K * dt) / (1.0 - gd)
    else:  # γΔt V = r + V′Δs + ½V″Δs² in expectation: a(γ − 2α − α²Δt) = −w
        a = -W / (GAMMA - 2 * ALPHA - ALPHA**2 * dt)
        c = (SIGMA2 * a - K) / GAMMA
    relative, h1 = _closed_form_errors(a, c, ref.points)
    assert relative > 1e-3  # a bias the comparison can see (O(Δt) at these steps)
    # float64 throughout, also in a float32 session (a float32 γ_d alone gave 3e-6 at Δt = 0.01): round-off
    np.testing.assert_allclose([got["relative_grid"], got["h1_grid"]], [relative, h1], rtol=1e-10)
    assert got["null_dim"] == 0 and got["stable"] and got["rate"] > 0 and got["p"] == 3
    assert set(COLUMNS) <= set(got)


def test_prediction_refuses_unequal_state_weights():
    ref = _ou_reference()
    states = E.StateDistribution(np.linspace(-2.0, 2.0, 5)[:, None], np.arange(1.0, 6.0))
    with pytest.raises(ValueError, match="equally weighted"):
        predict(ref.problem, "td", 0.1, ref, E.polynomial_features(RealSpace(1), 2), states)


def test_with_noise_scales_the_diffusion_as_the_simulator_does():
    problem = _ou_reference().problem
    assert with_noise(problem, 1.0) is problem
    s = jnp.asarray([0.3])
    np.testing.assert_allclose(np.asarray(with_noise(problem, 2.0).diffusion(s)), 4.0 * SIGMA2)


def test_compare_joins_each_cell_with_its_prediction():
    base = dict(problem="p", sweep="dt", beta="", noise=1.0, n_paths=10, n_transitions=100, n_seeds=3)
    summary = [dict(base, loss="td", dt=0.1, **{f"{c}_{k}": v for c in COLUMNS for k, v
                                              in (("gmean", 0.2), ("low", 0.15), ("high", 0.3))}),
               dict(base, loss="td", dt=0.01, **{f"{c}_{k}": v for c in COLUMNS for k, v
                                               in (("gmean", 0.05), ("low", 0.04), ("high", 0.06))})]
    extra = dict(rate=2.0, eta_max=8.0, stable=True, null_dim=0, features="f")
    predicted = [dict(problem="p", loss="td", beta="", dt=0.01, noise=1.0, **{c: 0.1 for c in COLUMNS}, **extra),
                 dict(problem="p", loss="td", beta="", dt=0.1, noise=1.0, **{c: 0.25 for c in COLUMNS}, **extra)]
    rows = compare(summary, predicted)
    assert len(rows) == 2 * len(COLUMNS)
    first = [r for r in rows if r["dt"] == 0.1 and r["metric"] == "relative_grid"][0]
    assert first["predicted"] == 0.25 and first["verdict"] == "agrees" and first["ratio"] == pytest.approx(0.8)
    second = [r for r in rows if r["dt"] == 0.01 and r["metric"] == "h1_grid"][0]
    assert second["predicted"] == 0.1 and second["verdict"] == "measured below"


# --- the study writes the comparison -------------------------------------------------------------


def test_study_compares_every_cell_with_the_analyser(tmp_path):
    config = ValueErrorConfig.quick(losses=("td", "dtd"), dts=(0.1, 0.01), n_paths_sweep=(50,), n_paths=100,
                                    n_steps=20, n_updates=100, seeds=2, sweeps=("dt", "samples"),
                                    predicted_points=100)
    result = run(config, tmp_path)
    assert_same_tables(tmp_path, "tiny_predicted", result.tables, rtol=FLOAT32_FIT_RTOL)
    summary, predicted, comparison = (result.tables[k] for k in ("summary", "predicted", "comparison"))
    # 2 losses × 2 Δt; the samples cells (Δt = 0.01, another n_paths) reuse the Δt = 0.01 prediction
    assert len(summary) == 6 and len(predicted) == 4
    assert len(comparison) == len(summary) * len(COLUMNS)
    by_key = {(p["loss"], p["dt"]): p for p in predicted}
    for s in summary:
        rows = [r for r in comparison if (r["loss"], r["dt"], r["n_paths"], r["sweep"])
                == (s["loss"], s["dt"], s["n_paths"], s["sweep"])]
        assert sorted(r["metric"] for r in rows) == sorted(COLUMNS)
        p = by_key[(s["loss"], s["dt"])]
        for r in rows:
            assert r["predicted"] == p[r["metric"]] and r["rate"] == p["rate"]
            assert r["measured"] == s[f"{r['metric']}_gmean"] and r["verdict"] in AGREEMENT_VERDICTS
            assert r["verdict"] == disagreement(r["predicted"], r["measured"], r["measured_low"],
                                                r["measured_high"])["verdict"]
    # what the analyser knows about these losses: dTD's level is a null direction, TD's flow is stable
    for (loss, dt), p in by_key.items():
        assert p["null_dim"] == (1 if loss == "dtd" else 0)
        assert p["n_states"] <= 100 and 0.0 < p["relative_grid"] < 2.0
        if loss == "td":
            assert p["stable"] and p["rate"] > 0 and p["relative_grid"] < 0.2
    with open(tmp_path / "comparison.csv", newline="") as f:
        assert sum(1 for _ in csv.DictReader(f)) == len(comparison)
    for name in ("predicted.csv", "predicted_vs_dt_ou1d.png", "predicted_vs_dt_ou1d.pdf"):
        assert (tmp_path / name).is_file(), name
    assert (tmp_path / "summary.md").is_file()
    assert result.headline["prediction compared (Δt sweep)"] == 4  # 2 losses × 2 Δt
    agree = sum(r["verdict"] == "agrees" for r in comparison if r["metric"] == "relative_grid" and r["sweep"] == "dt")
    assert result.headline["prediction agrees (Δt sweep)"] == agree


def test_cli_passes_the_sweep_and_prediction_flags(monkeypatch, tmp_path, capsys):
    from studies.runtime.contract import StudyResult

    seen = {}

    def fake_run(config, out, *, progress=None, executor=None):
        seen["config"] = config
        return StudyResult("value-error", tmp_path, tables={"results": []}, headline={"ou1d td Δt=0.1": 0.25})

    monkeypatch.setattr(study_value_error, "run", fake_run)
    argv = ["study", "value-error", "--dts", "0.1", "0.02", "--sweeps", "dt", "--out", str(tmp_path)]
    assert main(argv) == 0
    assert seen["config"].dts == (0.1, 0.02) and seen["config"].sweeps == ("dt",) and seen["config"].predict
    assert "ou1d td Δt=0.1: 0.25" in capsys.readouterr().out  # the headline is printed
    assert main(argv + ["--no-prediction"]) == 0 and not seen["config"].predict
    # the older flags and the generated ones: --updates is --n-updates, a FitConfig field is a flag
    assert main(argv + ["--updates", "77", "--hidden", "8", "8", "--seeds", "4", "--problems", "ou1d"]) == 0
    c = seen["config"]
    assert c.fit.n_updates == 77 and c.fit.hidden == (8, 8) and c.seeds == 4 and c.problems == ("ou1d",)
    assert main(argv + ["--quick", "--n-updates", "55", "--losses", "td"]) == 0
    c = seen["config"]
    assert c.fit.n_updates == 55 and c.fit.n_paths == 400 and c.losses == ("td",)  # quick's fit, one field changed
    with pytest.raises(SystemExit) as e:  # argparse's choices: one line naming --sweeps, status 2
        main(["study", "value-error", "--sweeps", "time", "--out", str(tmp_path)])
    assert e.value.code == 2 and "--sweeps" in capsys.readouterr().err
