"""hjb_toolkit — the model side: problems, policies, generator and HJB operator, theory, LQ closed forms."""

from hjb_toolkit.domain import Box, RealSpace
from hjb_toolkit.problem import Coefficients, FixedPolicyProblem, check_discount_rate
from hjb_toolkit.lq import LinearQuadraticProblem
from hjb_toolkit.operators import generator, hjb_operator, residual
from hjb_toolkit.sde import ActionStructure, ControlledSDE, GaussianPolicy, LinearGaussianPolicy
from hjb_toolkit import highdim, problems, theory
from hjb_toolkit.theory import Coercivity, coercivity, require_coercive
from hjb_toolkit.simulate import Transitions, make_simulator, monte_carlo_value, simulate

__all__ = ["Box", "RealSpace", "Coefficients", "FixedPolicyProblem", "check_discount_rate",
           "LinearQuadraticProblem", "generator", "hjb_operator", "residual",
           "ActionStructure", "ControlledSDE", "GaussianPolicy", "LinearGaussianPolicy",
           "highdim", "problems", "theory", "Coercivity", "coercivity", "require_coercive",
           "Transitions", "make_simulator", "monte_carlo_value", "simulate",
           "identify"]  # imported on first use (below)
"""What users may rely on (docs/api/hjb_toolkit): the names above, and each listed module's own ``__all__``."""


def __getattr__(name: str):
    """``hjb_toolkit.identify`` (drift and diffusion from data), imported on first use (PEP 562)."""
    import importlib

    if name == "identify":
        return importlib.import_module("hjb_toolkit.identify")
    raise AttributeError(f"module 'hjb_toolkit' has no attribute {name!r}")
