"""``hjbtk study sample-efficiency``: networks, least squares with features and the learned model on the same N transitions.

See :mod:`studies.sample_efficiency` for what is measured and written; every field of
:class:`~studies.sample_efficiency.SampleEfficiencyConfig` is a flag.
"""

from __future__ import annotations

from studies.cli.configargs import add_config_arguments, add_executor_arguments, config_overrides
from studies.runtime.executor import make_executor
from studies.sample_efficiency import run as run_study
from studies.sample_efficiency import SampleEfficiencyConfig


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sample-efficiency", help="TD/dTD networks, LSTD/PhiBE and model-based FEM against N and Δt",
        description="Error against the exact V^π of networks (TD, naive-dTD, ds-dTD, iv-dTD), least squares with "
                    "polynomial features (LSTD, PhiBE-1/2) and the model-based FEM (fit μ̂, D̂, solve the HJB) on the "
                    "same transitions, swept over N, Δt and seeds; writes config.json, cells/, results.csv, "
                    "summary.csv, n_slopes.csv, dt_slopes.csv, tradeoff.csv, winners.csv, figures and summary.md to "
                    "--out (a rerun resumes per cell).")
    p.add_argument("--quick", action="store_true", help="the demo preset (ou1d, under a minute on 2 cores)")
    add_config_arguments(p, SampleEfficiencyConfig)
    add_executor_arguments(p)
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def run(args) -> int:
    overrides = config_overrides(args, SampleEfficiencyConfig)
    config = SampleEfficiencyConfig.quick(**overrides) if args.quick else SampleEfficiencyConfig(**overrides)
    with make_executor(args.executor, address=args.ray_address) as executor:
        result = run_study(config, args.out, progress=True, executor=executor)
    for line in result.headline_lines():
        print(line)
    print(f"wrote {result.summary} and {len(result.figures)} figure files")
    return 0
