"""studies.dynamics: the per-loss expected dynamics over the registry, the FEM basis as features
(the Galerkin case), and ``hjbtk expected``."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from hjb_toolkit import problems
from pde_solvers.fem import assemble_fem, solve_fem
from pde_solvers.rates import spectrum
from rl import expected as E
from rl import losses as L
from studies.convergence import dynamics as D
from studies.cli.main import main



@pytest.fixture(autouse=True)
def _float64():
    """Ground truth in float64 for this module's tests only (a global switch would turn the rest of
    the session's float32 RL programs into float64 ones)."""
    with jax.enable_x64(True):
        yield


@pytest.mark.parametrize("order", [1, 2])
def test_fem_features_are_the_solvers_lagrange_basis(order):
    p = problems.get("statediff2d")
    f = D.fem_features(p.domain, (3, 4), order)
    assert f.size == (3 * order + 1) * (4 * order + 1)
    pts = p.domain.sample(np.random.default_rng(0), 50)
    phi = f(pts)
    np.testing.assert_allclose(phi.sum(axis=1), 1.0, atol=1e-12)  # a partition of unity
    # Same space as the FEM solver: the P2 solution of a 1-D problem is reproduced exactly.
    q = problems.get("statediff1d")
    sol = solve_fem(q, 6, order)
    f1 = D.fem_features(q.domain, 6, order)
    nodes = np.linspace(q.domain.lower[0], q.domain.upper[0], 6 * order + 1)[:, None]
    theta = sol(nodes)  # Lagrange basis: coefficients = nodal values
    x = np.linspace(q.domain.lower[0], q.domain.upper[0], 97)[:, None]
    np.testing.assert_allclose(f1(x) @ theta, sol(x), atol=1e-10)
    with pytest.raises(ValueError, match="order"):
        D.fem_features(q.domain, 4, 3)


def test_td_with_the_fem_basis_is_the_galerkin_operator():
    # With the P1 basis and ν uniform, TD's expected flow, rescaled by 2 (TD's semi-gradient is
    # 2Δt·Π(γ − L) + O(Δt²) per unit of simulated time), has the Galerkin spectrum of (K, M)/γ —
    # the idealised dynamics ∂V/∂t = TV − V that pde_solvers.rates analyses — to O(Δt).
    p = problems.get("ou1d")
    f = D.fem_features(p.domain, 8, 1)
    system = assemble_fem(p, 8, 1)
    ref = np.sort(spectrum(system.K, system.M, p.discount_rate, n_eigs=3, method="dense").real)
    r = E.analyse(p, "td", 1e-3, f, states=E.uniform_states(p.domain, 400))
    lam = np.sort(r.flow_eigenvalues.real)[:3] / (2.0 * p.discount_rate)
    # 1e-2: O(Δt) = 1e-3 bias plus the midpoint rule of ν across the elements' kinks (measured 4e-3).
    np.testing.assert_allclose(lam, ref, rtol=1e-2)


def _standin(value_fn, params, batch, *, discount):
    return L.naive_dtd(value_fn, params, batch, discount=discount)


def test_the_sweep_loops_over_the_registry(monkeypatch):
    # A loss registered later (here a stand-in with needs="two-successors") appears with no change here.
    spec = L.LossSpec("standin-2s", lambda beta: _standin, False, "two-successors", False, "test stand-in")
    monkeypatch.setitem(L.LOSSES, "standin-2s", spec)
    config = D.DynamicsConfig.quick(problems=("ou1d",), dts=(0.1,), max_points=50)
    assert "standin-2s" in config.loss_names() and "td" in config.loss_names()
    rows = D.run_dynamics(config, progress=None)
    by_loss = {r["loss"]: r for r in rows}
    assert set(by_loss) == set(L.loss_names())
    # The stand-in is naive-dTD on the first successor: the same fixed point and rate.
    assert by_loss["standin-2s"]["rate"] == pytest.approx(by_loss["naive-dtd"]["rate"], rel=1e-9)
    assert by_loss["standin-2s"]["error_relative"] == pytest.approx(by_loss["naive-dtd"]["error_relative"], rel=1e-7)
    assert by_loss["dtd"]["null_dim"] == 1 and by_loss["td"]["null_dim"] == 0
    assert by_loss["beta-dtd"]["beta"] == 0.5 and by_loss["td"]["beta"] is None


def test_expected_command_prints_the_fixed_point_and_rate(tmp_path, capsys):
    rc = main(["expected", "ou1d", "--loss", "dtd", "--dt", "0.01", "--max-points", "100", "--degree", "4",
               "--out", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    for key in ("rate", "eta_max", "null_dim", "error_centred", "theta"):
        assert key in out
    d = json.loads((tmp_path / "expected.json").read_text())
    assert d["null_dim"] == 1 and d["loss"] == "dtd" and len(d["theta"]) == 5
    assert main(["expected", "ou1d", "--loss", "nope", "--dt", "0.01"]) == 2
    assert "valid names" in capsys.readouterr().err
    assert main(["expected", "ou1d", "--loss", "td", "--dt", "0.01", "--beta", "0.5"]) == 2
    assert "beta" in capsys.readouterr().err
    assert main(["expected", "ou1d", "--loss", "td", "--dt", "-1"]) == 2
    assert "dt" in capsys.readouterr().err
