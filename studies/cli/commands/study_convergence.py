"""``hjbtk study convergence``: the paper's convergence rate against the discretised operator, and
what each critic loss's expected dynamics do (rl.expected).

See :mod:`studies.convergence` for what is measured and written; every field of
:class:`~studies.convergence.ConvergenceStudyConfig` but ``dynamics`` is a flag, and the dynamics
sweep has its own (``--losses``, ``--dts``, ``--no-dynamics``).
"""

from __future__ import annotations

import dataclasses

from studies.cli.configargs import add_config_arguments, add_executor_arguments, config_overrides
from studies.convergence import run as run_study
from studies.convergence import ConvergenceStudyConfig
from studies.runtime.executor import make_executor

_SKIP = ("dynamics",)  # a nested config: the flags below set its parts


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "convergence", help="paper's rate c/gamma vs the numerical abscissa of dV/dt = TV - V (verdict per row), "
                            "and each critic loss's expected dynamics",
        description="For every registered problem and a sweep of discount rates (including some where the "
                    "paper's condition gamma > b^2/alpha fails), measure the rates of dV/dt = TV - V on a "
                    "finite-element mesh and judge the paper's bound by the numerical abscissa (verdict, "
                    "tightness, worst-case decay curve); then the exact expected dynamics of every registered "
                    "critic loss against dt (rate, largest stable step, bias). Writes summary.md, rates.csv, "
                    "dynamics.csv, worst_case.csv, trajectories.csv, config.json and figures (a rerun resumes "
                    "per cell).")
    p.add_argument("--quick", action="store_true",
                   help="the demo preset: small meshes, four discount rates, per-loss dynamics on ou1d only")
    add_config_arguments(p, ConvergenceStudyConfig, skip=_SKIP)
    p.add_argument("--losses", nargs="+", default=None,
                   help="critic losses of the dynamics sweep (default: every registered loss)")
    p.add_argument("--dts", nargs="+", type=float, default=None, help="dt sweep of the dynamics (default 0.1 0.01 0.001)")
    p.add_argument("--no-dynamics", action="store_true", help="skip the per-loss expected dynamics")
    add_executor_arguments(p)
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=run)


def _with_dynamics(config: ConvergenceStudyConfig, args) -> ConvergenceStudyConfig:
    """The config with the dynamics sweep the flags ask for (on --problems too, when given)."""
    if args.no_dynamics:
        return dataclasses.replace(config, dynamics=None)
    dyn = {}
    if args.problems:
        dyn["problems"] = tuple(args.problems)
    if args.losses:
        dyn["losses"] = tuple(args.losses)
    if args.dts:
        dyn["dts"] = tuple(args.dts)
    if not dyn:
        return config
    return dataclasses.replace(config, dynamics=dataclasses.replace(config.dynamics, **dyn))


def run(args) -> int:
    overrides = config_overrides(args, ConvergenceStudyConfig, skip=_SKIP)
    config = ConvergenceStudyConfig.quick(**overrides) if args.quick else ConvergenceStudyConfig(**overrides)
    with make_executor(args.executor, address=args.ray_address) as executor:
        result = run_study(_with_dynamics(config, args), args.out, progress=True, executor=executor)
    for line in result.headline_lines():
        print(line)
    print(f"written {result.summary}")
    return 0
