"""``hjbtk tune``: DEHB over the paper's Table 2 for one environment and critic (see studies.tune).

    hjbtk tune --env hopper --critic beta-dtd [--budget-min STEPS] [--budget-max STEPS]
               [--fevals N | --brackets N] [--eta 3] [--seed S] [--seeds N] [--objective final|auc]
               [--set FIELD=VALUE ...] [--executor local|ray] [--ray-address ADDR] --out DIR

Writes DIR/incumbent.json, a preset for ``hjbtk train --env E --critic C --preset
DIR/incumbent.json``, and DIR/trials.csv, DIR/config.json, DIR/result.json.
"""

from __future__ import annotations

import dataclasses
import sys

from rl import envs as rl_envs
from rl import losses as rl_losses
from studies import tune
from studies.runtime.executor import make_executor


def register(subparsers) -> None:
    p = subparsers.add_parser("tune", help="tune PPO hyperparameters with DEHB (paper Table 2 search space)")
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p, *, required: bool = True) -> None:
    """The flags of ``hjbtk tune`` (and of ``hjbtk study tune``, where ``--quick`` makes --env and
    --critic optional: ``required=False``)."""
    p.add_argument("--env", required=required, help=f"environment: {', '.join(rl_envs.names())}")
    p.add_argument("--critic", required=required, help=f"critic loss: {', '.join(rl_losses.critic_names())}")
    p.add_argument("--budget-min", type=int, help="smallest fidelity, environment steps per seed "
                                                  "(default: budget-max / 27)")
    p.add_argument("--budget-max", type=int,
                   help=f"largest fidelity, environment steps per seed (default {tune.PAPER_BUDGET}, the paper's)")
    stop = p.add_mutually_exclusive_group()
    stop.add_argument("--fevals", type=int, help=f"number of trials (default {tune.DEFAULT_FEVALS})")
    stop.add_argument("--brackets", "--iterations", dest="brackets", type=int,
                      help="number of Hyperband brackets (DEHB 'iterations') instead of --fevals")
    defaults = tune.TuneConfig
    p.add_argument("--eta", type=int, help=f"Hyperband promotion factor (default {defaults.eta})")
    p.add_argument("--seed", type=int, help=f"DEHB seed and every trial's training seed (default {defaults.seed})")
    p.add_argument("--seeds", type=int, dest="num_seeds", metavar="N",
                   help=f"seeds per trial, vmapped (default {defaults.num_seeds})")
    p.add_argument("--objective", help=f"{' or '.join(tune.OBJECTIVES)} (default {defaults.objective}): fitness = "
                                       "-final return or -mean return over training")
    p.add_argument("--set", dest="overrides", action="append", metavar="FIELD=VALUE",
                   help="set a PPOConfig field for every trial (JSON value); a Table-2 name is then not "
                        "searched, e.g. --set num_steps=8 --set noise=0.01 (repeatable)")
    p.add_argument("--executor", default="local", help="local (default: trials in sequence) or ray")
    p.add_argument("--ray-address", help="Ray cluster address host:port, ray://host:port or auto "
                                         "(default with --executor ray: start a local Ray instance)")
    p.add_argument("--num-cpus", type=int, help="CPUs of a local Ray instance (default: all)")
    p.add_argument("--gpus-per-trial", type=float,
                   help="GPUs each trial requests on a Ray GPU cluster, e.g. 1 (default 0: no GPU reserved)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--out", required=True, help="output folder (new, empty, or an interrupted run of the same "
                                                "settings, which resumes)")


def config_of(args, base: tune.TuneConfig | None = None) -> tune.TuneConfig:
    """The TuneConfig of the flags: ``base`` (default: TuneConfig's defaults) with the flags given applied."""
    given = {name: getattr(args, name) for name in ("env", "critic", "budget_min", "budget_max", "fevals", "brackets",
                                                    "eta", "seed", "num_seeds", "objective")
             if getattr(args, name) is not None}  # the rest: TuneConfig's defaults, defined once there
    if args.overrides:
        given["overrides"] = {**(base.overrides if base is not None else {}), **tune.parse_overrides(args.overrides)}
    if base is not None:
        if "fevals" in given or "brackets" in given:  # one budget kind: the flag replaces the preset's
            given = {"fevals": None, "brackets": None, **given}
        return dataclasses.replace(base, **given)
    return tune.TuneConfig(**given)


def executor_of(args):
    """The executor of --executor, --ray-address, --num-cpus and --gpus-per-trial (to be closed)."""
    options = {}
    if args.gpus_per_trial is not None:
        if args.executor != "ray":
            raise ValueError("--gpus-per-trial needs --executor ray")
        options["gpus_per_task"] = args.gpus_per_trial
    return make_executor(args.executor, address=args.ray_address, num_cpus=args.num_cpus, **options)


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def run(args) -> int:
    config = config_of(args)
    with executor_of(args) as ex:
        result = tune.run(config, args.out, executor=ex, progress=None if args.quiet else _stderr)
    h = result.headline
    print(f"incumbent: trial {h['best trial']} (of {h['trials']} trials), fitness {h['best fitness']:.4g} "
          f"({config.objective}) at {h['best fidelity']} steps -> {result.out / 'incumbent.json'} "
          f"({h['wall seconds']:.0f} s)")
    return 0
