"""``hjbtk study tune``: the tune study (DEHB over the paper's Table 2) on the study contract.

The flags of ``hjbtk tune`` (`studies.cli.commands.tune`), plus ``--quick`` (`TuneConfig.quick`: a
tiny hopper search, about a minute); progress on stdout as every study, the headline, and
``summary.md`` beside ``trials.csv`` and ``incumbent.json``. A rerun into the same folder resumes.
"""

from __future__ import annotations

from studies import tune
from studies.cli.commands import tune as tune_command
from studies.cli.errors import CLIError


def register(subparsers) -> None:
    p = subparsers.add_parser("tune", help="DEHB over Table 2 for one env and critic (the tune study)",
                              description="Tune PPO hyperparameters with DEHB; writes config.json, trials.csv, "
                                          "incumbent.json (a preset for hjbtk train), result.json and summary.md.")
    p.add_argument("--quick", action="store_true", help="the CI preset (hopper, beta-dtd, 3 tiny trials)")
    tune_command.add_arguments(p, required=False)
    p.set_defaults(func=run)


def run(args) -> int:
    if not args.quick and (args.env is None or args.critic is None):
        raise CLIError("--env and --critic are required (unless --quick)")
    config = tune_command.config_of(args, tune.TuneConfig.quick() if args.quick else None)
    with tune_command.executor_of(args) as executor:
        result = tune.run(config, args.out, progress=None if args.quiet else True, executor=executor)
    for line in result.headline_lines():
        print(line)
    print(f"wrote {result.summary}")
    return 0


__all__ = ["register", "run"]
