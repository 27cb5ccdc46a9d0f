"""``hjbtk study convergence``: the paper's convergence rate against the discretised operator."""

from __future__ import annotations


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "convergence", help="paper's rate c/gamma vs measured rates of dV/dt = TV - V, problems x gamma sweep",
        description="For every registered problem and a sweep of discount rates (including some where the "
                    "paper's condition gamma > b^2/alpha fails), measure the rates of dV/dt = TV - V on a "
                    "finite-element mesh; write summary.md, rates.csv, trajectories.csv, config.json and figures.")
    p.add_argument("--quick", action="store_true", help="small meshes and four discount rates (under a minute)")
    p.add_argument("--problems", nargs="+", default=None, help="registry names (default: all)")
    p.add_argument("--discount-rates", nargs="+", type=float, default=None,
                   help="the gamma sweep (default: 0.1 ... 3000; --quick: 0.3 1 10 1000)")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=run)


def run(args) -> int:
    from studies.convergence import ConvergenceStudyConfig, run_study

    changes = {}
    if args.problems:
        changes["problems"] = tuple(args.problems)
    if args.discount_rates:
        changes["discount_rates"] = tuple(args.discount_rates)
    config = ConvergenceStudyConfig.quick(**changes) if args.quick else ConvergenceStudyConfig(**changes)
    run_study(config, args.out)
    print(f"written {args.out}/summary.md")
    return 0
