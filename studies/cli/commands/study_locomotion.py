"""``hjbtk study locomotion``: the paper's Figure-1 grid (see studies.locomotion).

Every field of :class:`~studies.locomotion.LocomotionConfig` but ``overrides`` is a flag generated from
the dataclass (`studies.cli.configargs`); ``--noise`` (also ``--noise-levels``) is written below so that
"0,0.01" keeps working. List flags take "a b" or "a,b".
"""

from __future__ import annotations

import dataclasses

from studies import locomotion
from studies.cli.configargs import add_config_arguments, config_overrides, split_words
from studies.cli.errors import CLIError
from studies.locomotion import plan as locomotion_plan
from studies.runtime.executor import make_executor

DEFAULTS = locomotion.LocomotionConfig()
#: The fields without a generated flag (--noise is written below).
_SKIP = ("noise_levels", "overrides")
_LISTS = ("envs", "critics", "noise_targets", "dtd_targets", "ppo_settings", "ablation_critics")


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.replace(",", " ").split())


def register(sub) -> None:
    p = sub.add_parser("locomotion", help="PPO critics × process noise × environments grid (paper Figure 1)")
    p.add_argument("--quick", action="store_true", help="a tiny grid (hopper, 2 seeds, a few thousand steps) for CI")
    add_config_arguments(p, locomotion.LocomotionConfig, skip=_SKIP)
    p.add_argument("--noise", "--noise-levels", dest="noise", nargs="+",
                   help=f"noise coefficients (default: {' '.join(f'{x:g}' for x in DEFAULTS.noise_levels)})")
    p.add_argument("--executor", default="local", help="local (default) or ray")
    p.add_argument("--ray-address", help="Ray head address host:port (default: start a local Ray instance)")
    p.add_argument("--plan", action="store_true", help="print the grid's env steps, memory and time; run nothing")
    p.add_argument("--out", help="output folder (required unless --plan)")
    p.set_defaults(func=run)


def config_of(args) -> locomotion.LocomotionConfig:
    """The config the flags ask for: the quick preset or the defaults, with the flags given applied."""
    base = locomotion.LocomotionConfig.quick() if args.quick else DEFAULTS
    changes = config_overrides(args, locomotion.LocomotionConfig, skip=_SKIP)
    for name in _LISTS:
        if name in changes:
            changes[name] = split_words(changes[name])
    if args.noise is not None:
        try:
            changes["noise_levels"] = _floats(" ".join(args.noise))
        except ValueError:
            raise ValueError(f"--noise: expected numbers, got {' '.join(args.noise)!r}") from None
    return dataclasses.replace(base, **changes)


def run(args) -> int:
    config = config_of(args)
    if args.plan:
        print(locomotion_plan.plan(config))
        return 0
    if args.out is None:
        raise CLIError("--out is required (unless --plan)")
    with make_executor(args.executor, address=args.ray_address) as executor:
        result = locomotion.run(config, args.out, progress=True, executor=executor)
    for line in result.headline_lines():
        print(line)
    print(f"wrote {result.summary}")
    return 0


__all__ = ["config_of", "register", "run"]
