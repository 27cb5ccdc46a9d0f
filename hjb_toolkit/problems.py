"""The registry of built-in problems: each a name, a one-line description and a factory.

Every problem is smooth, uniformly elliptic on its box and cheap to solve there; discount rates
are moderate (γ = 1 unless stated). Overrides: ``discount_rate`` for every problem, and ``n_std``
(the half-width of the box in stationary standard deviations, default 4, so ≈ 8 std wide) for the
linear-quadratic ones, whose ``spec(name).lq`` is the whole-space closed form (compare with a box
solution only in the inner half of the box, DESIGN.md §3).

Problems and where they sit with respect to the paper's coercivity condition γ > b²/α at the
defaults (``hjbtk problems --theory`` recomputes these; α and the threshold b²/α in brackets):

* ``ou1d``: 1-D OU, open-loop unstable (A = 0.4) stabilised by a linear-Gaussian policy
  (K = 0.5, A_cl = −0.1), built through ControlledSDE + LinearGaussianPolicy + averaged.
  On a ±4 std box b²/α = 8|A_cl| = 0.8 < γ = 1: the condition holds (0.25, 0.8).
* ``lq2d``: lightly damped oscillator under a PD policy with action noise; fails (0.09, 224).
* ``lq3d``: a 3-D system with an unstable open-loop mode, two actuators; fails (0.16, 197).
* ``doublewell1d``: drift s − s³ + a under a Gaussian policy pulling to the right well, built via
  ControlledSDE (closed-form averaging); fails (0.49, 97).
* ``doublewell2d``: gradient flow of (x²−1)²/4 + y²/2, given in averaged form; fails (0.36, 106).
* ``pendulum``: damped pendulum with saturated torque 2·tanh(a/2) (Gauss–Hermite averaging of the
  drift) and noise on angle and velocity, on θ ∈ [−π, π] with reflecting (not periodic) walls;
  fails (0.04, 425).
* ``statediff1d``: weak drift and D(s) = 0.5 + 0.25 sin 2s (div D ≠ 0); holds (0.25, 0.49).
* ``statediff2d``: rotating contraction with a full, state-dependent D = ¼σ(s)σ(s)ᵀ; fails
  (0.086, 33).
* ``merton``: Merton's portfolio problem (:mod:`hjb_toolkit.merton`): wealth x, fraction π in the
  risky asset, CRRA reward x^{1−η}/(1−η) (η = 0.5), under the optimal constant π* = 3 on the wealth
  box [0.25, 4] with reflecting walls, γ = 0.5 (``MERTON_DISCOUNT_RATE``). Its closed form
  V* = C(π*)x^{1−η} is the value on (0, ∞); the box's walls change it (most near them): the
  box is where the registry's solvers can take it, not where Merton's theory lives.

Families with an exact V^π in any dimension (:mod:`hjb_toolkit.highdim`), named with their
parameters after a colon, on the whole space Rᵈ (no box; the exact value is
``pde_solvers.reference.exact_reference``):

* ``lq:d=D[,seed=K]``: a seeded random linear-quadratic system (stable A = −I + skew + small
  random part, k = max(1, D//2) actuators, full σ, a linear-Gaussian policy); V^π in closed form;
* ``sepwell:d=D[,seed=K]``: D independent 1-D problems (a tilted double well and a
  state-dependent diffusion, alternating) rotated by a seeded orthogonal Q; V^π = Σ V_i((Qᵀs)_i)
  from one 1-D FEM solve per factor.

Their ``spec(name).sample_states(m, seed)`` draws held-out states from the policy's stationary law.
Errors are one line (ValueError): an unknown family, d not an integer ≥ 1, a d too big for memory
(estimated before anything is allocated, naming the largest d that fits), an unknown parameter.

Your own problems (docs/your-own-sde.md): a *factory* ``make(**overrides)`` returning a
:class:`FixedPolicyProblem` (or a :class:`LinearQuadraticProblem`, whose closed form then is the
ground truth) reaches every caller of :func:`spec`/:func:`get` — and so every command and study —
in two ways:

* ``register("mine", make, description=...)`` (or ``@register("mine")`` above ``make``) in the
  same process: the name is then listed by :func:`names`;
* a *reference* ``"package.module:make"`` or ``"path/to/file.py:make"`` in place of a name, e.g.
  ``hjbtk solve examples/your_own_sde.py:make``. The module is imported on first use; this form
  also works in worker processes (Ray), where a name registered in the parent is unknown.

Factories and the modules of references run under ``jax.enable_x64(True)``, so constants built
inside them with ``jnp.asarray`` are float64 (built at float32, 0.16 is 0.1600000113 — what the
ground truth then solves for). Constants a script builds with ``jnp`` *before* calling
:func:`register` cannot be repaired: build them with NumPy or Python floats, or in the factory.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import inspect
import re
import sys
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit import highdim
from hjb_toolkit.domain import Box, RealSpace
from hjb_toolkit.lq import LinearQuadraticProblem
from hjb_toolkit.problem import FixedPolicyProblem
from hjb_toolkit.sde import ControlledSDE, GaussianPolicy, LinearGaussianPolicy


@dataclass(frozen=True)
class ProblemSpec:
    """A registered problem.

    Fields:
      name, description (one line), dim.
      make: ``**overrides -> FixedPolicyProblem``.
      lq: the closed-form :class:`LinearQuadraticProblem` at the default parameters, or None.
      make_lq: ``**overrides -> LinearQuadraticProblem`` (same overrides as ``make``), or None.
      sde, policy: the controlled SDE and policy the problem was averaged from, where it was
        built that way (for simulating with sampled actions), else None.
      defaults: the default values of the overridable parameters.
      domain: the box of the problem at the default parameters (RealSpace for the families).
      discount_rate: γ at the default parameters.
      separable: the :class:`hjb_toolkit.highdim.SeparableProblem` of a ``sepwell`` member, else None.
      sample_states: ``(m, seed=0) -> (m, d)`` draws from the policy's state distribution (the
        held-out test states of a family member), or None.
      noise_apply: (s, ξ) ↦ σ(s)ξ with σσᵀ = D(s), a jnp function of one state and one standard
        normal ξ, where the problem has a cheaper one than the Cholesky factor of D, else None
        (for :func:`hjb_toolkit.simulate.monte_carlo_values`).
    """

    name: str
    description: str
    dim: int
    make: Callable[..., FixedPolicyProblem]
    lq: LinearQuadraticProblem | None = None
    make_lq: Callable[..., LinearQuadraticProblem] | None = None
    sde: ControlledSDE | None = None
    policy: object | None = None
    defaults: dict = field(default_factory=dict)
    domain: Box | RealSpace | None = None
    discount_rate: float = 1.0
    separable: highdim.SeparableProblem | None = None
    sample_states: Callable[..., np.ndarray] | None = None
    noise_apply: Callable | None = None


# --- linear-quadratic problems ---------------------------------------------------------------

_OU1D = dict(A=[[0.4]], B=[[1.0]], K=[[0.5]], sigma=[[0.5]], action_cov=[[0.25]], Q=[[1.0]], R=[[1.0]])
_LQ2D = dict(A=[[0.0, 1.0], [-1.0, -0.2]], B=[[0.0], [1.0]], K=[[0.5, 1.0]], sigma=[[0.3, 0.0], [0.0, 0.5]],
             action_cov=[[0.1]], Q=np.eye(2), R=[[0.5]])
_LQ3D = dict(A=[[0.2, 1.0, 0.0], [0.0, -0.3, 0.5], [0.1, 0.0, -0.4]], B=[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]],
             K=[[0.5, 1.0, 0.0], [0.0, 0.3, 1.0]], sigma=0.4 * np.eye(3), action_cov=0.05 * np.eye(2),
             Q=np.diag([1.0, 0.5, 0.5]), R=0.5 * np.eye(2))


def _lq(params: dict, discount_rate: float) -> LinearQuadraticProblem:
    return LinearQuadraticProblem(discount_rate=discount_rate, **params)


def _ou1d_sde() -> tuple[ControlledSDE, LinearGaussianPolicy]:
    a, b, sig = _OU1D["A"][0][0], _OU1D["B"][0][0], _OU1D["sigma"][0][0]
    q, r = _OU1D["Q"][0][0], _OU1D["R"][0][0]
    sde = ControlledSDE(drift=lambda s, u: a * s + b * u,
                        diffusion=lambda s, u: jnp.full((1, 1), sig) + 0.0 * s[0],
                        reward_rate=lambda s, u: -(q * s[0] ** 2 + r * u[0] ** 2))
    return sde, LinearGaussianPolicy(_OU1D["K"], _OU1D["action_cov"])


def _make_ou1d(discount_rate: float = 1.0, n_std: float = 4.0) -> FixedPolicyProblem:
    sde, policy = _ou1d_sde()
    box = _lq(_OU1D, discount_rate).box(n_std)
    return sde.averaged(policy, discount_rate, box, method="closed_form", name="ou1d", description=_DESC["ou1d"])


def _lq_maker(name: str, params: dict):
    def make(discount_rate: float = 1.0, n_std: float = 4.0) -> FixedPolicyProblem:
        lq = _lq(params, discount_rate)
        return lq.to_fixed_policy(lq.box(n_std), name=name, description=_DESC[name])

    return make


# --- nonlinear problems ----------------------------------------------------------------------

_BOXES = {
    "doublewell1d": Box([-2.0], [2.0]),
    "doublewell2d": Box([-2.0, -1.5], [2.0, 1.5]),
    "pendulum": Box([-np.pi, -3.0], [np.pi, 3.0]),
    "statediff1d": Box([-1.0], [1.0]),
    "statediff2d": Box([-2.0, -2.0], [2.0, 2.0]),
    "merton": Box([0.25], [4.0]),
}


def _averaged_maker(name: str, make_sde: Callable[[], tuple[ControlledSDE, GaussianPolicy]], method: str):
    """The factory of problem ``name``: the controlled SDE and policy ``make_sde()`` averaged (by
    ``method``, see :meth:`ControlledSDE.averaged`) on the fixed box ``_BOXES[name]``; the one
    override is ``discount_rate``."""
    def make(discount_rate: float = 1.0) -> FixedPolicyProblem:
        sde, policy = make_sde()
        return sde.averaged(policy, discount_rate, _BOXES[name], method=method, name=name, description=_DESC[name])

    return make


def _doublewell1d_sde() -> tuple[ControlledSDE, GaussianPolicy]:
    sde = ControlledSDE(drift=lambda s, a: s - s ** 3 + a,
                        diffusion=lambda s, a: jnp.full((1, 1), 0.7) + 0.0 * s[0],
                        reward_rate=lambda s, a: -((s[0] - 1.0) ** 2 + 0.1 * a[0] ** 2))
    policy = GaussianPolicy(mean_fn=lambda s: 0.3 * (1.0 - s), std_fn=lambda s: jnp.full((1,), 0.5) + 0.0 * s)
    return sde, policy


def _make_doublewell2d(discount_rate: float = 1.0) -> FixedPolicyProblem:
    d = 0.36 * np.eye(2)
    return FixedPolicyProblem(
        _BOXES["doublewell2d"],
        drift=lambda s: jnp.stack([s[0] - s[0] ** 3, -s[1]]),
        diffusion=lambda s: jnp.asarray(d) + 0.0 * s[0],
        reward_rate=lambda s: -((s[0] - 1.0) ** 2 + s[1] ** 2),
        discount_rate=discount_rate, name="doublewell2d", description=_DESC["doublewell2d"])


def _pendulum_sde() -> tuple[ControlledSDE, GaussianPolicy]:
    sig = np.diag([0.2, 0.5])
    sde = ControlledSDE(
        drift=lambda s, a: jnp.stack([s[1], -jnp.sin(s[0]) - 0.2 * s[1] + 2.0 * jnp.tanh(0.5 * a[0])]),
        diffusion=lambda s, a: jnp.asarray(sig) + 0.0 * s[0],
        reward_rate=lambda s, a: -((1.0 - jnp.cos(s[0])) + 0.1 * s[1] ** 2 + 0.05 * a[0] ** 2))
    policy = GaussianPolicy(mean_fn=lambda s: jnp.stack([-0.5 * s[1]]),
                            std_fn=lambda s: jnp.full((1,), 0.5) + 0.0 * s[0])
    return sde, policy


MERTON_DISCOUNT_RATE = 0.5
"""β of the registered ``merton`` (the registry's moderate rates; Optimal-PhiBE's example has 0.2)."""


def _merton_sde() -> tuple[ControlledSDE, GaussianPolicy]:
    """Merton's portfolio SDE (:mod:`hjb_toolkit.merton`, the authors' market r = 0.02, μ = 0.08,
    σ = 0.2, η = 0.5) and the optimal constant fraction π* = (μ − r)/(ησ²) = 3, held deterministically."""
    from hjb_toolkit.merton import MertonProblem

    m = MertonProblem(discount_rate=MERTON_DISCOUNT_RATE)
    pi = m.optimal_fraction()
    policy = GaussianPolicy(mean_fn=lambda s: jnp.full((1,), pi) + 0.0 * s[0],
                            std_fn=lambda s: jnp.zeros((1,)) + 0.0 * s[0])
    return m.controlled_sde(), policy


def _make_merton(discount_rate: float = MERTON_DISCOUNT_RATE) -> FixedPolicyProblem:
    """The fixed fraction π* (deterministic, so averaging is evaluation at a = π*): μ̄ = x(r + π*(μ−r)),
    D = (π*σx)², ρ̄ = x^p/p, on the wealth box."""
    from hjb_toolkit.merton import MertonProblem

    m = MertonProblem(discount_rate=discount_rate)
    sde, pi = m.controlled_sde(), jnp.asarray([m.optimal_fraction()])
    return FixedPolicyProblem(
        _BOXES["merton"], drift=lambda s: sde.drift(s, pi),
        diffusion=lambda s: (lambda sg: sg @ sg.T)(sde.diffusion(s, pi)),
        reward_rate=lambda s: sde.reward_rate(s, pi), discount_rate=discount_rate, name="merton",
        description=_DESC["merton"])


def _make_statediff1d(discount_rate: float = 1.0) -> FixedPolicyProblem:
    return FixedPolicyProblem(
        _BOXES["statediff1d"],
        drift=lambda s: -0.1 * s,
        diffusion=lambda s: jnp.reshape(0.5 + 0.25 * jnp.sin(2.0 * s[0]), (1, 1)),
        reward_rate=lambda s: -s[0] ** 2 + 0.5 * jnp.cos(np.pi * s[0]),
        discount_rate=discount_rate, name="statediff1d", description=_DESC["statediff1d"])


def _statediff2d_sigma(s):
    x, y = s[0], s[1]
    return jnp.array([[1.0 + 0.3 * jnp.sin(x), 0.2],
                      [0.2 * jnp.cos(y), 0.8 + 0.2 * x ** 2 / (1.0 + x ** 2)]])


def _make_statediff2d(discount_rate: float = 1.0) -> FixedPolicyProblem:
    def diffusion(s):
        sg = _statediff2d_sigma(s)
        return 0.25 * sg @ sg.T

    return FixedPolicyProblem(
        _BOXES["statediff2d"],
        drift=lambda s: 0.5 * jnp.stack([-s[0] + 0.5 * s[1], -0.5 * s[0] - s[1]]),
        diffusion=diffusion,
        reward_rate=lambda s: -(s[0] ** 2 + 0.5 * s[1] ** 2) + 0.3 * jnp.sin(s[0]) * jnp.cos(s[1]),
        discount_rate=discount_rate, name="statediff2d", description=_DESC["statediff2d"])


# --- the registry ----------------------------------------------------------------------------

_DESC = {
    "ou1d": "1-D Ornstein-Uhlenbeck: unstable ds = (0.4s + a)dt + 0.5dB under a = -0.5s + N(0, 0.25), "
            "reward -(s^2 + a^2), +-4 std box",
    "lq2d": "2-D linear-quadratic: damped oscillator, PD policy with action noise, cost s's + 0.5a^2, +-4 std box",
    "lq3d": "3-D linear-quadratic: unstable open loop, two noisy actuators, +-4 std box",
    "doublewell1d": "1-D double well ds = (s - s^3 + a)dt + 0.7dB, Gaussian policy to the right well, on [-2, 2]",
    "doublewell2d": "2-D double well (x^2-1)^2/4 + y^2/2 gradient flow, D = 0.36 I, on [-2,2]x[-1.5,1.5]",
    "pendulum": "noisy damped pendulum (theta, omega), saturated torque 2tanh(a/2), damping policy, reflecting box",
    "statediff1d": "1-D state-dependent diffusion D = 0.5 + 0.25 sin 2s (div D != 0), weak drift, on [-1, 1]",
    "statediff2d": "2-D rotating contraction with full state-dependent D = sigma(s)sigma(s)'/4 (div D != 0), "
                   "on [-2, 2]^2",
    "merton": "Merton portfolio: wealth dX = X(r + pi(mu-r))dt + pi sigma X dB, CRRA utility x^(1-eta)/(1-eta), "
              "optimal fraction pi*, wealth box [0.25, 4] (closed form on (0, inf): hjb_toolkit.merton)",
}

_MAKERS: dict[str, Callable[..., FixedPolicyProblem]] = {
    "ou1d": _make_ou1d,
    "lq2d": _lq_maker("lq2d", _LQ2D),
    "lq3d": _lq_maker("lq3d", _LQ3D),
    "doublewell1d": _averaged_maker("doublewell1d", _doublewell1d_sde, "closed_form"),
    "doublewell2d": _make_doublewell2d,
    "pendulum": _averaged_maker("pendulum", _pendulum_sde, "auto"),
    "statediff1d": _make_statediff1d,
    "statediff2d": _make_statediff2d,
    "merton": _make_merton,
}
_LQ_PARAMS = {"ou1d": _OU1D, "lq2d": _LQ2D, "lq3d": _LQ3D}
_SDES = {"ou1d": _ou1d_sde, "doublewell1d": _doublewell1d_sde, "pendulum": _pendulum_sde, "merton": _merton_sde}


# --- the user's own problems --------------------------------------------------------------


@dataclass(frozen=True)
class _UserProblem:
    make: Callable
    description: str
    lq: Callable | LinearQuadraticProblem | None
    sde: ControlledSDE | None
    policy: object | None


_USER: dict[str, _UserProblem] = {}


def register(name: str, make: Callable | None = None, *, description: str = "",
             lq: Callable | LinearQuadraticProblem | None = None, sde: ControlledSDE | None = None,
             policy: object | None = None, replace: bool = False):
    """Register a problem under ``name``, for every caller of :func:`spec` and :func:`get`.

    ``register(name, make, ...)`` registers and returns ``make``; ``register(name, ...)`` without
    ``make`` is a decorator.

    Args:
      name: a new name (not a built-in one; no ``:``, which marks a reference).
      make: the factory ``make(**overrides)``: keyword parameters with defaults (e.g.
        ``discount_rate=1.0``) are the overrides; it returns a :class:`FixedPolicyProblem` on a
        :class:`Box`, or a :class:`LinearQuadraticProblem` (put on its ±``n_std`` box,
        ``n_std`` = 4 unless the factory takes it, with the closed form as ``spec(name).lq``).
        It is called under ``jax.enable_x64(True)``.
      description: one line (default: the first line of ``make``'s docstring).
      lq: the whole-space closed form of a linear-quadratic problem, or a factory of it taking
        the same overrides, for a ``make`` that returns a FixedPolicyProblem.
      sde, policy: the controlled SDE and policy the problem averages, where there are any
        (``hjbtk solve --method optimal``, sampled-action simulation).
      replace: allow replacing an earlier registration of ``name``.

    Raises:
      ValueError: ``name`` is built in, holds ``:``, or is registered already (without ``replace``).
      TypeError: ``make`` is not callable.
    """
    if make is None:
        return lambda fn: register(name, fn, description=description, lq=lq, sde=sde, policy=policy,
                                   replace=replace)
    if not isinstance(name, str) or not name or ":" in name or name.strip() != name:
        raise ValueError(f"problem name must be a non-empty string without ':' or surrounding spaces, got {name!r}")
    if name in _MAKERS:
        raise ValueError(f"problem name {name!r} is built in; choose another")
    if name in _USER and not replace:
        raise ValueError(f"problem {name!r} is registered already; pass replace=True to replace it")
    if not callable(make):
        raise TypeError(f"make must be a callable **overrides -> FixedPolicyProblem, got {type(make).__name__}")
    _USER[name] = _UserProblem(make=make, description=description or _first_line(make), lq=lq, sde=sde,
                               policy=policy)
    spec.cache_clear()
    return make


def unregister(name: str) -> None:
    """Remove a problem registered with :func:`register` (KeyError if there is none)."""
    del _USER[name]
    spec.cache_clear()


def _first_line(fn) -> str:
    doc = inspect.getdoc(fn) or ""
    return doc.strip().splitlines()[0] if doc.strip() else ""


def is_reference(name: str) -> bool:
    """Whether ``name`` is a ``module:function`` or ``file.py:function`` reference (not a family
    member such as ``lq:d=10``)."""
    return isinstance(name, str) and ":" in name and not is_family(name)


def is_family(name: str) -> bool:
    """Whether ``name`` names a member of a family, ``family:key=value,...`` (a known family, or
    parameters after the colon: then an unknown family is reported as one)."""
    if not isinstance(name, str) or ":" not in name:
        return False
    head, _, tail = name.partition(":")
    return head in highdim.FAMILIES or ("=" in tail and "/" not in tail and not tail.endswith(".py"))


def parse_family(name: str) -> tuple[str, int, int]:
    """(family, d, seed) of a family name ``family:d=D[,seed=K]``.

    Raises:
      ValueError (one line): an unknown family, a missing or malformed d (an integer ≥ 1), an
        unknown parameter, a seed outside [0, 2³² − 1], or a d too big for memory (the largest d
        that fits is named).
    """
    from hjb_toolkit.simulate import check_seed

    head, _, tail = name.partition(":")
    if head not in highdim.FAMILIES:
        raise ValueError(f"unknown problem family {head!r} in {name!r}; families: "
                         f"{', '.join(f + ':d=D[,seed=K]' for f in highdim.FAMILIES)}")
    params: dict[str, str] = {}
    for part in filter(None, (p.strip() for p in tail.split(","))):
        key, eq, value = part.partition("=")
        key = key.strip()
        if not eq or key not in highdim.FAMILY_PARAMS:
            raise ValueError(f"problem {name!r}: unknown parameter {part!r}; valid: d=D (an integer >= 1), "
                             f"seed=K (an integer in [0, 4294967295])")
        if key in params:
            raise ValueError(f"problem {name!r}: parameter {key!r} given twice")
        params[key] = value.strip()
    if "d" not in params:
        raise ValueError(f"problem {name!r}: the family {head!r} needs its dimension, e.g. {head}:d=10")
    try:
        d = int(params["d"])
    except ValueError:
        d = None
    if d is None or d < 1 or str(d) != params["d"].lstrip("+"):
        raise ValueError(f"problem {name!r}: d must be an integer >= 1, got {params['d']!r}")
    seed = params.get("seed", "0")
    try:
        seed_int = int(seed)
    except ValueError:
        raise ValueError(f"problem {name!r}: seed must be an integer in [0, 4294967295], got {seed!r}") from None
    seed_int = check_seed(seed_int, f"seed of problem {name!r}")
    highdim.check_family_dim(head, d, name)
    return head, d, seed_int


def file_label(name: str) -> str:
    """``name`` as a part of a file name: a registered name as it is; a reference
    ``dir/file.py:make`` or ``package.module:make`` as ``file.make`` / ``module.make`` (no ``/``
    or ``:``, so a study's figure lands in its folder, not in sub-folders named after the path)."""
    if not is_reference(name):
        return re.sub(r"[^A-Za-z0-9._-]", "_", name)
    where, _, attr = name.rpartition(":")
    stem = Path(where).stem if where.endswith(".py") or "/" in where else where.rsplit(".", 1)[-1]
    return re.sub(r"[^A-Za-z0-9._-]", "_", f"{stem}.{attr}")


def resolve(reference: str) -> Callable:
    """The factory named by ``"package.module:function"`` or ``"path/to/file.py:function"``.

    A file is imported as a module of its own (its folder is not put on ``sys.path``); a module
    from ``sys.path`` (the current directory included when run as ``python -m``). Either is
    imported under ``jax.enable_x64(True)``, so module-level ``jnp`` constants are float64.

    User code may fail, but never silently and never as a bare traceback: anything it raises while
    being imported or while the returned factory runs — ``SystemExit`` (``sys.exit(0)`` at import
    included) and ``KeyboardInterrupt`` too — becomes a ValueError of one line naming the
    reference, the exception and the user's file and line (the innermost frame of the traceback in
    that file). The original exception is its ``__cause__`` (``HJBTK_DEBUG=1`` shows it).

    Raises:
      ValueError: a malformed reference, a missing file or module, an error while importing it,
        a missing attribute or one that is not callable — each naming the reference.
    """
    where, _, attr = reference.rpartition(":")
    if not where or not attr.isidentifier():
        raise ValueError(f"problem reference {reference!r} must look like 'package.module:function' or "
                         f"'path/to/file.py:function'")
    module = _import(where, reference)
    fn = getattr(module, attr, None)
    if fn is None:
        public = sorted(k for k, v in vars(module).items() if callable(v) and not k.startswith("_"))
        raise ValueError(f"problem reference {reference!r}: {where!r} has no attribute {attr!r}; "
                         f"its callables: {', '.join(public) or 'none'}")
    if not callable(fn):
        raise ValueError(f"problem reference {reference!r}: {attr!r} is a {type(fn).__name__}, not a factory function")
    source = getattr(module, "__file__", None)

    @functools.wraps(fn)
    def factory(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except BaseException as e:  # noqa: BLE001  (user code: SystemExit and KeyboardInterrupt too)
            raise ValueError(f"problem reference {reference!r}: {attr}() raised {_user_failure(e, source)}") from e

    factory.__hjbtk_source__ = source  # the file that defines it (studies' problem fingerprints)
    return factory


def _user_failure(e: BaseException, source: str | None) -> str:
    """``"Kind: message (at file:line)"`` of an exception raised by user code, the line being the
    innermost frame of its traceback in the user's file ``source`` (else the innermost frame)."""
    import traceback

    text = " ".join(str(e).split())
    kind = type(e).__name__ + (f": {text}" if text else "")
    if isinstance(e, SystemExit):
        kind = f"SystemExit (sys.exit({e.code!r}))"
    frames = traceback.extract_tb(e.__traceback__)
    here = None
    if isinstance(e, SyntaxError) and e.filename:
        here = (e.filename, e.lineno)
    else:
        mine = [f for f in frames if source and Path(f.filename).resolve() == Path(source).resolve()]
        frame = (mine or frames or [None])[-1]
        if frame is not None:
            here = (frame.filename, frame.lineno)
    return kind if here is None else f"{kind} (at {here[0]}:{here[1]})"


def _import(where: str, reference: str):
    is_file = where.endswith(".py") or "/" in where or "\\" in where
    source = None
    try:
        with jax.enable_x64(True):
            if not is_file:
                found = importlib.util.find_spec(where)
                source = getattr(found, "origin", None)
                return importlib.import_module(where)
            path = Path(where).expanduser().resolve()
            if not path.is_file():
                raise ValueError(f"problem reference {reference!r}: no file {where!r}")
            source = str(path)
            key = f"_hjbtk_user_problem_{abs(hash(str(path)))}"
            if key in sys.modules:
                return sys.modules[key]
            module_spec = importlib.util.spec_from_file_location(key, path)
            module = importlib.util.module_from_spec(module_spec)
            sys.modules[key] = module
            try:
                module_spec.loader.exec_module(module)
            except BaseException:
                del sys.modules[key]
                raise
            return module
    except ValueError as e:
        if source is None:  # ours (no file), or a malformed module name
            if str(e).startswith("problem reference"):
                raise
            raise ValueError(f"problem reference {reference!r}: cannot import {where!r} ({e})") from None
        raise ValueError(f"problem reference {reference!r}: importing {where!r} raised "
                         f"{_user_failure(e, source)}") from e
    except ModuleNotFoundError as e:
        if source is None:  # the module itself is missing (a module it imports is the user's failure)
            raise ValueError(f"problem reference {reference!r}: cannot import {where!r} ({e})") from None
        raise ValueError(f"problem reference {reference!r}: importing {where!r} raised "
                         f"{_user_failure(e, source)}") from e
    except BaseException as e:  # noqa: BLE001  (user code: SystemExit and KeyboardInterrupt too)
        raise ValueError(f"problem reference {reference!r}: importing {where!r} raised "
                         f"{_user_failure(e, source)}") from e


def _in_x64(fn: Callable) -> Callable:
    @functools.wraps(fn)
    def call(*args, **kwargs):
        with jax.enable_x64(True):
            return fn(*args, **kwargs)

    return call


def _user_spec(name: str, entry: _UserProblem) -> ProblemSpec:
    """The ProblemSpec of a user factory: built once at the defaults to learn its dim and box."""
    params = inspect.signature(entry.make).parameters
    defaults = {k: p.default for k, p in params.items() if p.default is not inspect.Parameter.empty}
    required = [k for k, p in params.items() if p.default is inspect.Parameter.empty
                and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)]
    if required:
        raise ValueError(f"problem {name!r}: the factory's parameters {required} need defaults "
                         f"(they are the overrides, e.g. discount_rate=1.0)")
    description = entry.description
    valid = list(params)
    checked = functools.partial(_checked, name, valid)

    def as_problem(built, overrides):
        if isinstance(built, LinearQuadraticProblem):
            with jax.enable_x64(True):
                box = built.box(overrides.get("n_std", defaults.get("n_std", 4.0)))
                built = built.to_fixed_policy(box, name=name, description=description)
        if not isinstance(built, FixedPolicyProblem):
            raise TypeError(f"problem {name!r}: the factory must return a FixedPolicyProblem or a "
                            f"LinearQuadraticProblem, got {type(built).__name__}")
        if not isinstance(built.domain, Box):
            raise ValueError(f"problem {name!r}: the ground truth needs a Box domain, got {built.domain!r}")
        return built if built.name == name else built.replace(name=name)

    def make(**overrides):
        return as_problem(_in_x64(entry.make)(**overrides), overrides)

    raw = _in_x64(entry.make)()
    make_lq = None
    if isinstance(raw, LinearQuadraticProblem):
        make_lq = _in_x64(entry.make)
    elif entry.lq is not None:
        make_lq = _in_x64(entry.lq) if callable(entry.lq) else (lambda **_: entry.lq)
    problem = as_problem(raw, {})
    lq = raw if isinstance(raw, LinearQuadraticProblem) else (make_lq() if make_lq is not None else None)
    description = description or problem.description or name
    return ProblemSpec(name=name, description=description, dim=problem.dim, make=checked(make), lq=lq,
                       make_lq=checked(make_lq) if make_lq is not None else None, sde=entry.sde,
                       policy=entry.policy, defaults=defaults, domain=problem.domain,
                       discount_rate=problem.discount_rate)


def names() -> list[str]:
    """The registered problem names: the built-in ones, then those of :func:`register`."""
    return list(_MAKERS) + list(_USER)


FAMILY_DESCRIPTIONS = {
    "lq": "random LQ family in any d on R^d: A = -I + skew + 0.3 G, k = max(1, d//2) actuators, full sigma, "
          "linear-Gaussian policy; V exact (Lyapunov); e.g. lq:d=20",
    "sepwell": "d 1-D problems (tilted double well / state-dependent D, alternating) rotated by a seeded "
               "orthogonal Q, on R^d; V = sum of 1-D FEM values; e.g. sepwell:d=10",
}


def describe() -> list[tuple[str, str]]:
    """(name, one-line description) for every registered problem, then the families
    (``lq:d=D[,seed=K]``, ``sepwell:d=D[,seed=K]``)."""
    return ([(n, _DESC[n]) for n in _MAKERS] + [(n, u.description) for n, u in _USER.items()]
            + [(f"{f}:d=D[,seed=K]", FAMILY_DESCRIPTIONS[f]) for f in highdim.FAMILIES])


def _check_name(name: str) -> None:
    if name in highdim.FAMILIES:
        raise ValueError(f"problem family {name!r} needs its dimension: {name}:d=D[,seed=K], e.g. {name}:d=10")
    if name not in _MAKERS:
        raise ValueError(f"unknown problem {name!r}; valid names: {', '.join(names())}, or a reference "
                         f"'package.module:function' / 'path/to/file.py:function' to your own factory")


def _checked(name: str, valid: list[str], fn: Callable) -> Callable:
    """fn(**overrides) with overrides not in ``valid`` reported as ValueError naming the valid ones."""
    def call(**overrides):
        bad = [k for k in overrides if k not in valid]
        if bad:
            raise ValueError(f"problem {name!r} does not take override(s) {bad}; valid overrides: {valid}")
        return fn(**overrides)

    return call


@lru_cache(maxsize=None)
def spec(name: str) -> ProblemSpec:
    """The :class:`ProblemSpec` of a registered problem or of a reference ``module:function`` /
    ``file.py:function`` to a factory (ValueError listing the names if unknown)."""
    if not isinstance(name, str):
        raise TypeError(f"a problem name must be a string, got {type(name).__name__}")
    if name in _USER:
        return _user_spec(name, _USER[name])
    if is_family(name):
        return _family_spec(name)
    if is_reference(name):
        fn = resolve(name)
        return _user_spec(name, _UserProblem(make=fn, description=_first_line(fn), lq=None, sde=None, policy=None))
    _check_name(name)
    maker = _MAKERS[name]
    params = inspect.signature(maker).parameters
    defaults = {k: p.default for k, p in params.items()}
    checked = functools.partial(_checked, name, list(params))
    lq = make_lq = None
    if name in _LQ_PARAMS:
        lq_params = _LQ_PARAMS[name]

        def lq_from(discount_rate: float = 1.0, n_std: float = 4.0) -> LinearQuadraticProblem:
            return _lq(lq_params, discount_rate)

        make_lq = checked(lq_from)
        lq = make_lq()
    sde = policy = None
    if name in _SDES:
        sde, policy = _SDES[name]()
    domain = lq.box(defaults["n_std"]) if lq is not None else _BOXES[name]
    return ProblemSpec(name=name, description=_DESC[name], dim=domain.dim, make=checked(maker), lq=lq,
                       make_lq=make_lq, sde=sde, policy=policy, defaults=defaults, domain=domain,
                       discount_rate=float(defaults["discount_rate"]))


def _family_spec(name: str) -> ProblemSpec:
    """The ProblemSpec of a family member ``lq:d=D[,seed=K]`` / ``sepwell:d=D[,seed=K]``; the one
    override is ``discount_rate``."""
    family, d, seed = parse_family(name)
    description = f"{FAMILY_DESCRIPTIONS[family].split(';')[0]} (d={d}, seed={seed})"
    if family == "lq":
        def make_lq(discount_rate: float = 1.0) -> LinearQuadraticProblem:
            return highdim.random_lq(d, seed, discount_rate)

        def make(discount_rate: float = 1.0) -> FixedPolicyProblem:
            return make_lq(discount_rate).to_fixed_policy(RealSpace(d), name=name, description=description)

        checked = functools.partial(_checked, name, ["discount_rate"])
        with jax.enable_x64(True):
            lq = make_lq()
        cov = lq.stationary_cov()
        return ProblemSpec(name=name, description=description, dim=d, make=checked(_in_x64(make)), lq=lq,
                           make_lq=checked(_in_x64(make_lq)), sde=lq.controlled_sde(), policy=lq.policy(),
                           defaults={"discount_rate": 1.0}, domain=RealSpace(d), discount_rate=1.0,
                           sample_states=lambda m, seed=0: highdim.gaussian_states(cov, m, seed),
                           noise_apply=highdim.lq_noise_apply(lq))
    sep = highdim.sepwell(d, seed)

    def make(discount_rate: float = 1.0) -> FixedPolicyProblem:
        member = sep if discount_rate == sep.discount_rate else highdim.sepwell(d, seed, discount_rate)
        return member.to_fixed_policy(name=name, description=description)

    checked = functools.partial(_checked, name, ["discount_rate"])
    return ProblemSpec(name=name, description=description, dim=d, make=checked(_in_x64(make)),
                       defaults={"discount_rate": 1.0}, domain=RealSpace(d), discount_rate=1.0, separable=sep,
                       sample_states=sep.stationary_states, noise_apply=sep.noise_apply())


def get(name: str, **overrides) -> FixedPolicyProblem:
    """Construct the registered (or referenced) problem ``name`` (overrides e.g. ``discount_rate=0.5``)."""
    return spec(name).make(**overrides)


__all__ = ["FAMILY_DESCRIPTIONS", "ProblemSpec", "describe", "file_label", "get", "is_family", "is_reference", "names",
           "parse_family", "register", "resolve", "spec", "unregister"]
