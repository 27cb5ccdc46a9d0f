"""hjb_toolkit — the model side: problems, policies, generator and HJB operator, theory, LQ closed forms."""

from hjb_toolkit.domain import Box, RealSpace
from hjb_toolkit.problem import Coefficients, FixedPolicyProblem, check_discount_rate

__all__ = ["Box", "RealSpace", "Coefficients", "FixedPolicyProblem", "check_discount_rate"]
