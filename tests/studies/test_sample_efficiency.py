"""studies.sample_efficiency: a tiny study end to end (tables, sanity, resume, render from tables) and
its analysis on synthetic data with known answers."""

import math

import numpy as np
import pytest

from hjb_toolkit import problems
from rl import expected as E
from rl.evaluation import FitConfig
from studies import sample_efficiency as S
from studies.sample_efficiency import render as R
from studies.value_error import COLUMNS

from studies.sample_efficiency.config import SCORE_COLUMNS

RESULT_COLUMNS = ("problem", "method", "family", "order", "dt", "n_transitions", "n_paths", "steps_per_path", "seed",
                  *SCORE_COLUMNS, "seconds")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """One tiny run on ou1d at Δt = 0.01 (every family), and the progress lines of a second run."""
    out = tmp_path_factory.mktemp("sample_efficiency")
    config = S.SampleEfficiencyConfig(
        problems=("ou1d",), methods=("lstd", "phibe1", "phibe2", "model-lg1"), dts=(0.01,),
        sizes=(1_000, 100_000), seeds=3, network_methods=("td",), network_problems=("ou1d",),
        network_dts=(0.01,), network_sizes=(10_000,), network_updates=50, network_batch=128,
        network_hidden=(16, 16), fem_cells_1d=100, grid_points_1d=101, state_sample=512)
    first = S.run(config, out)
    lines = []
    second = S.run(config, out, progress=lines.append)
    return config, out, first, second, lines


def test_tables_have_the_stated_columns(tiny):
    config, out, result, _, _ = tiny
    rows = result.tables["results"]
    # 4 closed-form methods × 2 N × 3 seeds + the network at one N × 3 seeds
    assert len(rows) == 4 * 2 * 3 + 3
    for row in rows:
        assert set(RESULT_COLUMNS) <= set(row), set(RESULT_COLUMNS) - set(row)
        assert row["n_paths"] * row["steps_per_path"] == row["n_transitions"]
    assert {r["family"] for r in rows} == {"least-squares", "model-based", "network"}
    summary = result.tables["summary"]
    assert len(summary) == 4 * 2 + 1
    for row in summary:
        for col in SCORE_COLUMNS:  # both regions, whole box and inner half
            assert row[f"{col}_low"] <= row[f"{col}_gmean"] <= row[f"{col}_high"]
    for name in ("config.json", "results.csv", "summary.csv", "n_slopes.csv", "tradeoff.csv", "winners.csv",
                 "summary.md", "error_vs_n_ou1d.png", "error_vs_n_ou1d.pdf"):
        assert (out / name).is_file(), name
    assert set(result.headline) == {"ou1d Δt=0.01"}


def test_least_squares_and_model_errors_fall_with_n(tiny):
    _, _, result, _, _ = tiny
    by = {(r["method"], r["n_transitions"]): r["relative_grid_gmean"] for r in result.tables["summary"]}
    for m in ("lstd", "phibe1", "phibe2", "model-lg1"):
        # 10³ → 10⁵ transitions: the sample error alone would fall 10×; ask for 2× (the floor at Δt = 0.01 is
        # far below these errors).
        assert by[(m, 100_000)] < 0.5 * by[(m, 1_000)], (m, by[(m, 1_000)], by[(m, 100_000)])
    slopes = {r["method"]: r for r in result.tables["n_slopes"]}
    assert slopes["phibe1"]["slope"] < -0.2


def test_rerun_resumes_and_computes_nothing(tiny):
    config, out, first, second, lines = tiny
    assert any("finished earlier, skipped" in line for line in lines)
    assert lines[-1].startswith("0 cells computed")
    assert second.tables["results"] == first.tables["results"]


def test_render_from_tables_alone(tiny, tmp_path):
    _, out, result, _, _ = tiny
    tables = R.read_tables(out)
    assert len(tables["results"]) == len(result.tables["results"])
    figures = R.render(tables, tmp_path)
    assert (tmp_path / "summary.md").is_file() and (tmp_path / "error_vs_n_ou1d.png") in figures
    text = (tmp_path / "summary.md").read_text()
    assert "Headline" in text and "ou1d Δt=0.01" in text


def test_both_regions_are_scored_against_the_box_value_for_every_problem(tiny):
    # ou1d is LQ: its reference is now the P2 FEM value on the box like every problem's (the data are
    # reflected), so the whole-box and inner-half errors are different numbers of one truth.
    from studies.sample_efficiency.compute import INNER_FRACTION, reference_of
    config, _, result, _, _ = tiny
    ref = reference_of(config, "ou1d")
    assert ref.method.startswith("fem") and ref.region == problems.get("ou1d").domain
    assert INNER_FRACTION == 0.5
    rows = result.tables["results"]
    assert any(r["relative_grid"] != r["relative_inner"] for r in rows)


def test_state_sample_is_uniform_over_the_times_of_a_path():
    # 1000 paths × 10 steps with obs = the step index: a stride of ⌈10000/400⌉ = 25 would see only
    # t ∈ {0, 5}; a uniform random subset sees every t, each about 40 times (binomial sd ≈ 6; the
    # bound 15..65 is four sd either side).
    from hjb_toolkit.simulate import Transitions
    from studies.sample_efficiency.compute import _state_sample
    obs = np.broadcast_to(np.arange(10.0)[None, :, None], (1000, 10, 1))
    tr = Transitions(obs=obs, action=np.zeros((1000, 10, 0)), reward=np.zeros((1000, 10)), next_obs=obs)
    counts = np.bincount(_state_sample(tr, 400, seed=0)[:, 0].astype(int), minlength=10)
    assert counts.sum() == 400 and np.all((counts >= 15) & (counts <= 65)), counts
    assert _state_sample(tr, 20_000).shape == (10_000, 1)  # fewer states than asked: all of them


def test_cells_see_the_same_transitions_as_fit_value():
    problem = problems.get("ou1d")
    tr = S.simulate_cell(problem, 0.01, 2_000, 10, seed=3)
    states = E.fit_states(problem, 0.01, seed=3, config=FitConfig(n_paths=200, n_steps=10), max_points=2_000)
    np.testing.assert_array_equal(np.asarray(tr.obs, np.float64).reshape(-1, 1), states.points)
    assert tr.dt == 0.01


def test_loglog_slope_recovers_a_known_slope():
    rng = np.random.default_rng(0)
    n = np.array([1e3, 1e4, 1e5, 1e6])
    x, y, g = [], [], []
    for seed in range(8):
        x += list(n)
        y += list(3.0 * n ** -0.5 * np.exp(0.1 * rng.standard_normal(n.size)))
        g += [seed] * n.size
    i = S.loglog_slope(x, y, g)
    assert i.n == 8 and i.low <= -0.5 <= i.high and i.high - i.low < 0.1
    assert math.isnan(S.loglog_slope([1e3, 1e3], [1.0, 2.0], [0, 1]).mean)  # one N: no slope


def _summary_row(method, dt, n, err, spread=1.1, order=1):
    row = dict(problem="p", method=method, family="least-squares", order=order, dt=dt, n_transitions=n, n_seeds=5,
               seconds_per_fit=0.0)
    for col in COLUMNS:
        row.update({f"{col}_gmean": err, f"{col}_low": err / spread, f"{col}_high": err * spread})
    return row


def test_best_dt_picks_the_trade_off():
    # error = Δt + 1/√(NΔt): the best Δt balances the two, Δt* ∝ N^(−1/3) falls with N: 0.1 at N = 10³, 0.01 at 10⁶
    rows = [_summary_row("phibe1", dt, n, dt + 1.0 / math.sqrt(n * dt)) for dt in (0.1, 0.01, 0.001)
            for n in (1_000, 1_000_000)]
    best = {r["n_transitions"]: r for r in S.best_dt(rows)}
    assert best[1_000]["best_dt"] == 0.1 and best[1_000_000]["best_dt"] == 0.01
    assert best[1_000_000]["resolved"] and best[1_000_000]["predicted_exponent"] == pytest.approx(-1 / 3)
    close = [_summary_row("lstd", 0.1, 10, 1.0, spread=2.0), _summary_row("lstd", 0.01, 10, 1.2, spread=2.0)]
    assert not S.best_dt(close)[0]["resolved"]


def test_winners_ratio_and_resolution():
    rows = []
    for seed in range(5):
        for m, e in (("phibe2", 0.01), ("lstd", 0.04), ("td", 0.05)):
            r = dict(problem="p", method=m, family=S.method(m).family, order=1, dt=0.01, n_transitions=1000, seed=seed)
            r.update({c: e * (1 + 0.05 * seed) for c in COLUMNS})
            rows.append(r)
    (w,) = S.winners(rows)
    assert w["winner"] == "phibe2" and w["runner_up"] == "lstd"
    assert w["ratio"] == pytest.approx(4.0) and w["resolved"]
    assert "network: td" in w["best_per_family"]


@pytest.mark.parametrize("kwargs,match", [
    (dict(problems=("nope",)), "problems"), (dict(methods=("td",)), "methods"), (dict(dts=(0.0,)), "dts"),
    (dict(sizes=(1005,)), "sizes"), (dict(seeds=0), "seeds"), (dict(steps_per_path=2), "steps_per_path"),
    (dict(network_methods=("gae",)), "network_methods"), (dict(problems=("lq3d",)), "dimension"),
])
def test_bad_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        S.SampleEfficiencyConfig(**kwargs)


def test_quick_preset_is_valid_and_small():
    q = S.SampleEfficiencyConfig.quick()
    assert q.problems == ("ou1d",) and max(q.sizes) <= 100_000 and q.seeds >= 3 and len(q.methods) <= 5


def test_demo_headline_quotes_the_study_headline(tiny):
    from studies.cli import demo

    _, out, result, _, _ = tiny
    part = next(p for p in demo.parts() if p.key == "sample_efficiency")
    text = demo.headline_line(part, result)
    # the demo's headline is the study's sentence (issue 32): the winner at the largest N and its error
    win = max(result.tables["winners"], key=lambda r: r["n_transitions"])
    assert text == "- **sample efficiency** — " + S.headline_sentence(result.tables)
    assert win["winner"] in text and f"{win['error']:.3g}" in text
