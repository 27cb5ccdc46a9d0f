"""Walls: the increment-based losses leave reflected rows out with ``mask_reflected`` (TD's bootstrap
never), rl.expected's rows carry the simulator's reflection marks, and fit_value's divergence guard
stops a runaway fit, keeps its best iterate and says so (also through ``hjbtk evaluate``)."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import problems
from hjb_toolkit.simulate import simulate
from rl import evaluation as EV
from rl import expected as E
from rl import losses as L

DT = 0.1


@pytest.fixture(scope="module")
def batch():
    """ou1d at a coarse Δt: a few per cent of the steps hit a wall."""
    problem = problems.get("ou1d")
    with jax.enable_x64(True):
        tr = simulate(problem, DT, 200, 8, seed=3, dtype=jnp.float64, branch=True)
        b = {k: v for k, v in tr.as_batch().items() if k != "action"}
    assert 0 < float(b["reflected"].sum()) < 0.2 * b["reflected"].size
    return problem, b


def _value_fn(theta, s):
    return theta[0] + theta[1] * s[0] + theta[2] * s[0] ** 2 + theta[3] * jnp.sin(s[0])


THETA = jnp.asarray([0.3, -1.1, 0.7, 0.4])
#: loss → the reflection marks its rows must be clean of
MARKS = {"naive-dtd": ("reflected",), "dtd": ("reflected",), "iv-dtd": ("reflected", "prev_reflected"),
         "ds-dtd": ("reflected", "reflected2")}


@pytest.mark.parametrize("name", list(MARKS))
def test_masking_equals_dropping_the_reflected_rows(batch, name):
    problem, b = batch
    discount = math.exp(-problem.discount_rate * DT)
    loss = L.get(name)
    with jax.enable_x64(True):
        keep = np.prod([1.0 - np.asarray(b[k]) for k in MARKS[name]], axis=0) > 0
        clean = {k: jnp.asarray(np.asarray(v)[keep]) for k, v in b.items()}
        masked = lambda th: loss(_value_fn, th, b, discount=discount, mask_reflected=True)[0]  # noqa: E731
        dropped = lambda th: loss(_value_fn, th, clean, discount=discount)[0]  # noqa: E731
        np.testing.assert_allclose(jax.grad(masked)(THETA), jax.grad(dropped)(THETA), rtol=1e-10)
        unmasked = jax.grad(lambda th: loss(_value_fn, th, b, discount=discount)[0])(THETA)
        assert not np.allclose(unmasked, jax.grad(masked)(THETA), rtol=1e-6)


def test_masking_leaves_tds_half_of_a_mixture_alone(batch):
    problem, b = batch
    discount = math.exp(-problem.discount_rate * DT)
    with jax.enable_x64(True):
        keep = np.asarray(b["reflected"]) == 0
        clean = {k: jnp.asarray(np.asarray(v)[keep]) for k, v in b.items()}
        mixed = L.get("beta-dtd", 0.3)(_value_fn, THETA, b, discount=discount, mask_reflected=True)[0]
        expect = (0.7 * L.td(_value_fn, THETA, b, discount=discount)[0]
                  + 0.3 * L.dtd(_value_fn, THETA, clean, discount=discount)[0])
        np.testing.assert_allclose(mixed, expect, rtol=1e-12)
    assert "mask_reflected" not in EV.loss_options(L.get("td"), EV.FitConfig(mask_reflected=True))
    assert EV.loss_options(L.get("iv-dtd"), EV.FitConfig(mask_reflected=True))["mask_reflected"] is True


def test_masking_needs_the_marks():
    b = {"obs": jnp.zeros((2, 1)), "next_obs": jnp.ones((2, 1)), "reward": jnp.zeros(2), "terminal": jnp.zeros(2),
         "successor": jnp.ones(2)}
    with pytest.raises(ValueError, match=r"reflected.*reflection marks"):
        L.naive_dtd(_value_fn, THETA, b, discount=0.9, mask_reflected=True)


def test_expected_rows_carry_the_simulators_marks():
    problem = problems.get("ou1d")
    lo, hi = problem.domain.lower[0], problem.domain.upper[0]
    states = E.StateDistribution(np.array([[lo], [0.5 * (lo + hi)], [hi]]), np.ones(3))
    rows, w = E.build_rows(problem, "previous", states, DT)
    raw = np.asarray(rows["obs"])  # s_t after reflection, from s_{t−1} at the wall, the centre, the wall
    per_state = (w * rows["prev_reflected"]).reshape(3, -1).sum(axis=1) / w.reshape(3, -1).sum(axis=1)
    # from the wall about half of the increments leave the box (the drift pulls inward a little); none
    # from the centre (≈ 3 box widths of standard deviations away)
    assert 0.3 < per_state[0] <= 0.5 and per_state[1] == 0 and 0.3 < per_state[2] <= 0.5
    assert np.all((raw >= lo) & (raw <= hi))
    rows2, _ = E.build_rows(problem, "two-successors", states, DT)
    assert {"reflected", "reflected2", "prev_reflected"} <= set(rows2)


def test_masking_moves_the_expected_iv_dtd_system():
    problem = problems.get("ou1d")
    features = E.polynomial_features(problem.domain, 3)
    states = E.StateDistribution(np.linspace(problem.domain.lower[0], problem.domain.upper[0], 9)[:, None], np.ones(9))
    A0, b0, _ = E.expected_system(problem, "iv-dtd", DT, features, states)
    A1, b1, _ = E.expected_system(problem, "iv-dtd", DT, features, states, options={"mask_reflected": True})
    assert not np.allclose(A0, A1)
    At, bt, _ = E.expected_system(problem, "td", DT, features, states)  # TD takes no such option
    with pytest.raises(TypeError):
        E.expected_system(problem, "td", DT, features, states, options={"mask_reflected": True})


# --- the divergence guard -----------------------------------------------------------------------

TINY = EV.FitConfig(n_paths=64, n_steps=20, n_updates=600, batch_size=64, hidden=(8,), log_every=100)


def test_guard_stops_a_runaway_fit_and_keeps_the_best_iterate():
    problem = problems.get("ou1d")
    # Adam at a step of 10⁴ on TD overshoots (measured: stopped within the run, its best iterate finite).
    bad = EV.fit_value(problem, "td", 0.05, seed=0, config=TINY, learning_rate=1e4)
    assert bad.diverged and bad.stopped_at is not None and bad.stopped_at % TINY.log_every == 0
    assert "fit_value diverged" in bad.message and "kept the best iterate" in bad.message
    assert "\n" not in bad.message
    stop = bad.stopped_at // TINY.log_every
    assert np.all(np.isnan(bad.history["loss"][stop + 1:]))
    assert np.all(np.isfinite(bad.value(np.zeros((5, 1)))))
    good = EV.fit_value(problem, "td", 0.05, seed=0, config=TINY)
    assert not good.diverged and good.message is None and good.stopped_at is None
    assert np.all(np.isfinite(good.history["loss"])) and np.all(np.isfinite(good.history["watch"]))


def test_evaluate_warns_on_stderr_and_records_the_guard(tmp_path, capsys, monkeypatch):
    from studies.cli.main import main
    from studies.cli.commands import evaluate

    real = evaluate.fit_value
    monkeypatch.setattr(evaluate, "fit_value", lambda *a, **k: real(*a, **{**k, "config": TINY}, learning_rate=1e4))
    assert main(["evaluate", "ou1d", "--loss", "td", "--dt", "0.05", "--out", str(tmp_path)]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning:")]
    assert len(err) == 1 and "fit_value diverged" in err[0]
    record = json.loads((tmp_path / "evaluation.json").read_text())
    assert record["diverged"] is True and record["warning"] in err[0]
