"""``hjbtk study fixed-policy``: each PPO critic fitted at a fixed policy, against exact V^π on lq:d
chains of locomotion dimension and Monte-Carlo V^π on Brax.

See :mod:`studies.fixed_policy` for what is measured and written; every field of
:class:`~studies.fixed_policy.FixedPolicyConfig` is a flag.
"""

from __future__ import annotations

from studies.cli.configargs import add_config_arguments, config_overrides
from studies.cli.errors import CLIError
from studies.fixed_policy import FixedPolicyConfig
from studies.fixed_policy import run as run_study
from studies.fixed_policy import tables_only
from studies.runtime.executor import make_executor


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fixed-policy", help="PPO critics at a fixed policy against exact (lq:d) and Monte-Carlo (Brax) V^pi",
        description="Fits td, beta-dtd, beta-iv-dtd and beta-naive-dtd critics with PPO's own critic update on "
                    "rollouts of a fixed policy (the lq:d family's own policy; a TD-PPO checkpoint on Brax), at their "
                    "Table-3 settings and at TD's, at process-noise levels, over vmapped paired seeds; writes "
                    "config.json, cells/, results.csv, summary.csv, paired.csv (log-ratios vs td, Holm within each "
                    "env), power.csv, reference.csv, error_vs_noise.png and summary.md to --out (a rerun resumes "
                    "per cell).")
    p.add_argument("--quick", action="store_true", help="the demo preset (lq:d=11, td and beta-dtd, a few minutes)")
    p.add_argument("--plan", action="store_true",
                   help="print the grid and the commands for the larger runs (halfcheetah, ant, Table-3 widths); "
                        "run nothing")
    p.add_argument("--tables-only", action="store_true",
                   help="compute nothing: tables, figure and summary.md of the cells finished so far in --out")
    add_config_arguments(p, FixedPolicyConfig)
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="where the cells run (default local)")
    p.add_argument("--out", help="output folder (required unless --plan)")
    p.set_defaults(func=run)


def run(args) -> int:
    overrides = config_overrides(args, FixedPolicyConfig)
    config = FixedPolicyConfig.quick(**overrides) if args.quick else FixedPolicyConfig(**overrides)
    if args.plan:
        from studies.fixed_policy.plan import plan

        print(plan(config))
        return 0
    if args.out is None:
        raise CLIError("--out is required (unless --plan)")
    if args.tables_only:
        result = tables_only(config, args.out, progress=True)
    else:
        with make_executor(args.executor) as executor:
            result = run_study(config, args.out, progress=True, executor=executor)
    for line in result.headline_lines():
        print(line)
    print(f"wrote {result.summary} and {len(result.figures)} figure files")
    return 0
