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
           "Transitions", "make_simulator", "monte_carlo_value", "simulate"]
