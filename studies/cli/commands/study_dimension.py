"""``hjbtk study dimension``: model-free against model-based policy evaluation as the dimension d grows.

See :mod:`studies.dimension` for what is measured and written; every field of
:class:`~studies.dimension.DimensionConfig` is a flag.
"""

from __future__ import annotations

from studies.cli.configargs import add_config_arguments, config_overrides
from studies.dimension import DimensionConfig
from studies.dimension import run as run_study
from studies.dimension import tables_only


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "dimension", help="networks, LSTD/PhiBE and model-based methods against d on lq:d and sepwell:d",
        description="Relative L2 error against the exact V^pi on held-out stationary states of TD/naive-dTD/ds-dTD "
                    "networks, LSTD and PhiBE-1/2 with quadratic features, the fitted linear-Gaussian model's closed "
                    "form, the neural-drift model with the mesh-free solver and with the learned simulator, on the "
                    "same transitions, swept over d, dt, N and seeds of the lq:d and sepwell:d families; writes "
                    "config.json, cells/, results.csv, summary.csv, n_to_target.csv, cost.csv, winners.csv, "
                    "crossover.csv, figures and summary.md to --out (a rerun resumes per cell).")
    p.add_argument("--quick", action="store_true", help="the demo preset (d = 2 and 10, about a minute on 2 cores)")
    p.add_argument("--tables-only", action="store_true",
                   help="compute nothing: tables, figures and summary.md of the cells finished so far in --out "
                        "(a run stopped early; summary.md says how many cells are missing)")
    add_config_arguments(p, DimensionConfig)
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def run(args) -> int:
    overrides = config_overrides(args, DimensionConfig)
    config = DimensionConfig.quick(**overrides) if args.quick else DimensionConfig(**overrides)
    result = (tables_only(config, args.out, progress=True) if args.tables_only
              else run_study(config, args.out, progress=True))
    for line in result.headline_lines():
        print(line)
    print(f"wrote {result.summary} and {len(result.figures)} figure files")
    return 0
