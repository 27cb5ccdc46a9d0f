"""The registry: every problem constructs and validates; LQ problems sit on the 8-std box; CLI."""

import numpy as np
import pytest

from hjb_toolkit import FixedPolicyProblem, problems, theory
from studies.cli.main import main

EXPECTED = ["ou1d", "lq2d", "lq3d", "doublewell1d", "doublewell2d", "pendulum", "statediff1d", "statediff2d",
            "merton"]


def test_names_and_descriptions():
    assert problems.names() == EXPECTED
    desc = dict(problems.describe())
    # the registered names, then the families in any d (hjb_toolkit.highdim), which names() omits
    assert list(desc) == EXPECTED + ["lq:d=D[,seed=K]", "sepwell:d=D[,seed=K]"]
    assert all(d and "\n" not in d for d in desc.values())


@pytest.mark.parametrize("name", EXPECTED)
def test_problem_constructs_and_validates(name):
    sp = problems.spec(name)
    prob = problems.get(name)
    assert isinstance(prob, FixedPolicyProblem)
    assert prob.name == name and prob.dim == sp.dim and prob.domain == sp.domain
    assert prob.discount_rate == sp.discount_rate and 0.5 <= prob.discount_rate <= 2.0
    prob.validate(prob.domain.sample(np.random.default_rng(1), 200))  # off-grid points too
    co = theory.coercivity(prob, refine=False)
    assert co.alpha > 0 and np.isfinite(co.threshold)


def test_lq_specs_on_eight_std_box():
    for name in ["ou1d", "lq2d", "lq3d"]:
        sp = problems.spec(name)
        assert sp.lq is not None
        std = np.sqrt(np.diag(sp.lq.stationary_cov()))
        np.testing.assert_allclose(sp.domain.widths, 8 * std, rtol=1e-12)
    assert all(problems.spec(n).lq is None for n in EXPECTED[3:])


def test_ou1d_is_built_through_the_sde_machinery():
    sp = problems.spec("ou1d")
    assert sp.sde is not None and sp.policy is not None
    prob = sp.make()
    ref = sp.lq.to_fixed_policy(prob.domain)
    pts = prob.domain.grid(9)
    a, b = prob.coefficients(pts), ref.coefficients(pts)
    for f in ("drift", "diffusion", "reward_rate"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-14, err_msg=f)


def test_statediff_problems_have_nonzero_div_diffusion():
    for name in ["statediff1d", "statediff2d"]:
        prob = problems.get(name)
        co = prob.coefficients(prob.domain.grid(5))
        assert np.abs(co.div_diffusion).max() > 0.1


def test_overrides():
    prob = problems.get("lq2d", discount_rate=0.5)
    assert prob.discount_rate == 0.5
    lq = problems.spec("lq2d").make_lq(discount_rate=0.5)
    assert lq.discount_rate == 0.5 and not np.allclose(lq.P, problems.spec("lq2d").lq.P)
    with pytest.raises(ValueError, match="valid overrides"):
        problems.get("pendulum", n_std=3.0)
    with pytest.raises(ValueError, match="discount_rate"):
        problems.get("ou1d", discount_rate=-1.0)


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError, match="valid names: ou1d, lq2d"):
        problems.get("cartpole")


def test_cli_problems(capsys):
    assert main(["problems"]) == 0
    out = capsys.readouterr().out
    for name in EXPECTED:
        assert name in out
    assert "gamma" in out.splitlines()[0]
