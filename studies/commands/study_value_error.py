"""``hjbtk study value-error``: learned critics (every registered loss) against the exact V^π.

See :mod:`studies.value_error` for what is measured and written.
"""

from __future__ import annotations

from studies.value_error import ValueErrorConfig, run_study


def register(subparsers) -> None:
    p = subparsers.add_parser("value-error", help="relative, centred and H1 errors of learned critics vs the exact value",
                              description="Sweeps over Δt, noise level, β and transitions with seeds and 95% "
                                          "log-scale intervals; writes config.json, results.csv, summary.csv, figures "
                                          "and summary.md to --out.")
    p.add_argument("--quick", action="store_true", help="the CI preset (≈ 1.5 min on 2 cores)")
    p.add_argument("--problems", nargs="+", default=None, help="registered problem names (default: ou1d doublewell1d)")
    p.add_argument("--losses", nargs="+", default=None, help="registered loss names (default: see ValueErrorConfig)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per cell (default 5; quick 3)")
    p.add_argument("--updates", type=int, default=None, help="Adam updates per fit")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=run)


def run(args) -> int:
    overrides = {}
    if args.problems is not None:
        overrides["problems"] = tuple(args.problems)
    if args.losses is not None:
        overrides["losses"] = tuple(args.losses)
    if args.seeds is not None:
        overrides["seeds"] = args.seeds
    if args.updates is not None:
        overrides["n_updates"] = args.updates
    config = ValueErrorConfig.quick(**overrides) if args.quick else ValueErrorConfig.create(**overrides)
    result = run_study(config, args.out)
    print(f"wrote {len(result['rows'])} fits, summary.md and {len(result['files'])} figure files to {args.out}")
    return 0
