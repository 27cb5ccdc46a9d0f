"""``hjbtk study value-error``: learned critics (every registered loss) against the exact V^π.

See :mod:`studies.value_error` for what is measured and written. Every field of
:class:`~studies.value_error.ValueErrorConfig` and of its fit (:class:`rl.evaluation.FitConfig`)
is a flag; the older spellings ``--updates`` (``--n-updates``) and ``--no-prediction``
(``--no-predict``) still work.
"""

from __future__ import annotations

from rl.evaluation import FitConfig
from studies.cli.configargs import add_config_arguments, add_executor_arguments, config_overrides
from studies.runtime.executor import make_executor
from studies.value_error import SWEEPS, ValueErrorConfig, run

#: Fields whose flags are written here: ``fit`` is a nested dataclass (its fields are flags of their
#: own), ``sweeps`` keeps argparse's choices (a bad name is a usage error, status 2).
_SKIP = ("fit", "sweeps")


def register(subparsers) -> None:
    p = subparsers.add_parser("value-error", help="relative, centred and H1 errors of learned critics vs the exact value",
                              description="Sweeps over Δt, noise level, β and transitions with seeds and 95% "
                                          "log-scale intervals, each cell next to the exact expected-dynamics "
                                          "prediction for linear features (rl.expected); writes config.json, "
                                          "results.csv, summary.csv, values.csv, predicted.csv, comparison.csv, "
                                          "figures and summary.md to --out.")
    p.add_argument("--quick", action="store_true", help="the CI preset (ou1d, four losses, two Δt, three seeds)")
    add_config_arguments(p, ValueErrorConfig, skip=_SKIP, aliases={"predict": ("--prediction",)})
    p.add_argument("--sweeps", nargs="+", default=None, choices=SWEEPS,
                   help="which sweeps to run (default: all four; quick: dt samples)")
    add_config_arguments(p, FitConfig, aliases={"n_updates": ("--updates",)})
    add_executor_arguments(p)
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=_run)


def _run(args) -> int:
    overrides = {**config_overrides(args, ValueErrorConfig, skip=_SKIP), **config_overrides(args, FitConfig)}
    if args.sweeps is not None:
        overrides["sweeps"] = tuple(args.sweeps)
    config = ValueErrorConfig.quick(**overrides) if args.quick else ValueErrorConfig.create(**overrides)
    with make_executor(args.executor, address=args.ray_address) as executor:
        result = run(config, args.out, progress=True, executor=executor)
    for line in result.headline_lines():
        print(line)
    print(f"wrote {len(result.tables['results'])} fits, summary.md and {len(result.figures)} figure files to "
          f"{args.out}")
    return 0
