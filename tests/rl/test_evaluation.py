"""rl.evaluation.fit_value (Algorithm 1) on ou1d against the LQ closed form, with a small budget."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import problems
from hjb_toolkit.errors import value_errors
from rl import losses
from rl.evaluation import Cell, FitConfig, check_needs, fit_grid, fit_value, make_loss

# A small budget: ≈ 10 s per loss on 2 shared cores (compilation included).
SMALL = FitConfig(n_paths=400, n_steps=50, n_updates=1500, batch_size=256, learning_rate=1e-2, hidden=(32, 32),
                  log_every=250)
DT = 0.05


@pytest.fixture(scope="module")
def ou1d():
    spec = problems.spec("ou1d")
    problem = spec.make()
    points = problem.domain.shrink(0.5).grid(201)  # inner half: the box walls do not matter there
    return problem, spec.lq.value, points


def _errors(value, exact, points):
    v, e = value(points), exact(points)
    norm = np.sqrt(np.mean(e**2))
    return np.sqrt(np.mean((v - e) ** 2)) / norm, np.sqrt(np.mean(((v - v.mean()) - (e - e.mean())) ** 2)) / norm


def test_td_reaches_ten_percent(ou1d):
    problem, exact, points = ou1d
    result = fit_value(problem, "td", DT, seed=0, config=SMALL)
    rel, _ = _errors(result.value, exact, points)
    # Measured ≈ 0.03–0.06 over seeds with this budget; 0.10 leaves room for seed variation.
    assert rel < 0.10, rel
    assert result.history["loss"].shape == (6,) and np.all(np.isfinite(result.history["loss"]))
    assert result.value(points).dtype == np.float64


def test_dtd_learns_the_shape_but_not_the_level(ou1d):
    problem, exact, points = ou1d
    result = fit_value(problem, "dtd", DT, seed=0, config=SMALL)
    rel, centred = _errors(result.value, exact, points)
    # dTD's prediction has no V(s) term, so the constant part of V is never trained, and its
    # semi-gradient carries the Itô-noise bias Δt·E|σᵀ∇V|² (rl.evaluation docstring). Measured
    # at this budget: this file's centred error ≈ 0.45–0.48 (seeds 0–4), relative error ≈ 5.5.
    # NOTE: this file's _errors divides the centred error by the UNcentred norm, under which a
    # network that learned nothing (V ≡ const) scores 0.57 on ou1d, not 1.0 — so the threshold
    # 0.7 below does not separate dTD from a flat V. The assertion after it uses the error module.
    assert centred < 0.7, (rel, centred)
    assert np.isfinite(rel)
    # hjb_toolkit.errors: centred error over the CENTRED norm (a flat V scores exactly 1). dTD is
    # barely better than flat: measured 0.78–0.84 over seeds 0–4 (seed std ≈ 0.02).
    proper = value_errors(result.value(points), exact(points))["centred"]
    assert 0.7 < proper < 0.95, proper


def test_fit_grid_trains_cells_and_seeds_in_one_program(ou1d):
    problem, _, points = ou1d
    cfg = FitConfig(n_paths=50, n_steps=20, n_updates=50, batch_size=64, hidden=(8,), log_every=25)
    grid = fit_grid(problem, "td", [Cell(DT), Cell(0.01, noise=0.5, n_paths=10)], seeds=[1, 2], config=cfg)
    assert [[r.seed for r in row] for row in grid] == [[1, 2], [1, 2]]
    assert grid[1][1].dt == 0.01 and grid[1][1].history["loss"].shape == (2,)
    assert not np.allclose(grid[0][0].value(points), grid[0][1].value(points))  # seeds differ
    with pytest.raises(ValueError, match="n_paths of a cell"):
        fit_grid(problem, "td", [Cell(DT, n_paths=51)], config=cfg)


@pytest.mark.parametrize("kwargs,match", [
    (dict(loss="gae"), "valid names"), (dict(loss="beta-dtd", beta=1.5), "beta"), (dict(loss="beta-dtd"), "needs beta"),
    (dict(dt=0.0), "dt"), (dict(dt=float("inf")), "dt"), (dict(n_paths=0), "n_paths"), (dict(n_updates=0), "n_updates"),
])
def test_bad_inputs(ou1d, kwargs, match):
    problem = ou1d[0]
    args = dict(loss="td", dt=DT)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        fit_value(problem, args.pop("loss"), args.pop("dt"), **args)


def test_make_loss_scaling():
    batch = {"obs": jnp.ones((4, 1)), "next_obs": 1.1 * jnp.ones((4, 1)), "reward": jnp.ones(4),
             "terminal": jnp.zeros(4), "successor": jnp.ones(4)}
    v = lambda p, s: p * s[0] ** 2
    d = float(np.exp(-0.1))
    raw = float(losses.dtd(v, 2.0, batch, discount=d)[0])
    assert float(make_loss("dtd", 0.1)(v, 2.0, batch, discount=d)[0]) == pytest.approx(raw / 0.01)
    raw_td = float(losses.td(v, 2.0, batch, discount=d)[0])
    assert float(make_loss("td", 0.1)(v, 2.0, batch, discount=d)[0]) == pytest.approx(raw_td / 0.1)


def test_fit_grid_keeps_equal_cells_apart(ou1d):
    # Two equal cells must each get their own results (the old out[cells.index(c)] put both
    # cells' results into the first slot and left the second empty).
    problem = ou1d[0]
    cfg = FitConfig(n_paths=20, n_steps=5, n_updates=10, batch_size=16, hidden=(4,), log_every=10)
    grid = fit_grid(problem, "td", [Cell(DT), Cell(DT)], seeds=[3], config=cfg)
    assert [len(row) for row in grid] == [1, 1] and grid[1][0].seed == 3
    assert grid[0][0].states.shape == (100, 1) and grid[0][0].gradient(np.zeros((2, 1))).shape == (2, 1)


@pytest.mark.slow
def test_every_registered_loss_fits(ou1d):
    # fit_value takes every loss of the registry by name and simulates what it needs
    # (≈ 10 s of compilation per loss here; the default suite fits oracle-dtd, iv-dtd, ds-dtd).
    problem = ou1d[0]
    cfg = FitConfig(n_paths=20, n_steps=5, n_updates=4, batch_size=16, hidden=(4,), log_every=2)
    for name in losses.loss_names():
        beta = 0.5 if losses.spec(name).takes_beta else None
        res = fit_value(problem, name, DT, beta=beta, config=cfg)
        assert np.all(np.isfinite(res.history["loss"])), name


def test_oracle_dtd_gets_the_model_keys(ou1d, monkeypatch):
    # needs="model": the loss's batch holds μ̄(s)Δt and D(s)Δt of the problem at the batch's states
    # (noise 1: D unscaled). A spy in the registry records what fit_value feeds the real loss.
    problem = ou1d[0]
    seen = []
    real = losses.oracle_dtd

    @functools.wraps(real)  # the same signature: fit_value passes the options it takes
    def spy(value_fn, params, batch, **kw):
        jax.debug.callback(lambda *a: seen.append([np.asarray(x) for x in a]),
                           batch["obs"], batch["drift"], batch["diffusion"])
        return real(value_fn, params, batch, **kw)

    monkeypatch.setitem(losses.LOSSES, "oracle-dtd",
                        dataclasses.replace(losses.LOSSES["oracle-dtd"], build=lambda beta: spy))
    cfg = FitConfig(n_paths=20, n_steps=5, n_updates=4, batch_size=16, hidden=(4,), log_every=2)
    res = fit_value(problem, "oracle-dtd", DT, config=cfg)
    assert np.all(np.isfinite(res.history["loss"]))
    assert len(seen) >= cfg.n_updates  # once per update (more if a guard re-evaluates)
    for obs, drift, diffusion in seen:
        assert obs.shape == (16, 1) and drift.shape == (16, 1) and diffusion.shape == (16, 1, 1)
        # float32 on both sides (the fit's data are float32): a few ulps
        np.testing.assert_allclose(drift, np.asarray(jax.vmap(problem.drift)(jnp.asarray(obs))) * DT,
                                   rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(diffusion, np.asarray(jax.vmap(problem.diffusion)(jnp.asarray(obs))) * DT,
                                   rtol=1e-5, atol=1e-7)
    assert np.ptp(np.concatenate([d[1] for d in seen])) > 0  # the drift varies with s: not a constant stand-in


def test_a_loss_the_data_cannot_feed_is_refused():
    with pytest.raises(ValueError, match="second, independent successor.*cannot provide"):
        check_needs("ds-dtd", provides=("transition", "previous"), source="a Brax rollout")
    check_needs("ds-dtd")  # the simulator branches
