"""``hjbtk study control``: PPO critics on the registry's SDEs against the exact V^{π_k} and the optimum (studies.control).

Every field of :class:`~studies.control.ControlConfig` but ``dts``, ``evaluation``, ``overrides`` and
``learner`` is a flag generated from the dataclass (`studies.cli.configargs`); ``--dts`` (numbers or
'default'), ``--cells``, ``--budgets`` and ``--no-learner`` reach the nested settings.
"""

from __future__ import annotations

import dataclasses

from studies import control
from studies.cli.configargs import add_config_arguments, config_overrides, split_words
from studies.runtime.executor import make_executor

DEFAULTS = control.ControlConfig()
#: The fields without a generated flag (their flags are written below).
_SKIP = ("dts", "evaluation", "overrides", "learner")


def _dts(values: list[str]) -> tuple[float | None, ...]:
    out = []
    for x in split_words(values):
        if x == "default":
            out.append(None)
            continue
        try:
            out.append(float(x))
        except ValueError:
            raise ValueError(f"--dts: expected numbers > 0 or 'default', got {x!r}") from None
    return tuple(out)


def register(sub) -> None:
    p = sub.add_parser("control", help="PPO critics vs the exact value of the current policy and the optimum")
    p.add_argument("--quick", action="store_true",
                   help="lq2d, td and beta-dtd, 3 seeds, 81 920 steps, no model-based learner (the demo's share)")
    add_config_arguments(p, control.ControlConfig, skip=_SKIP)
    p.add_argument("--dts", nargs="+", help="Δt values, or 'default' for each problem's "
                                            f"(default: {' '.join(str(d) for d in DEFAULTS.dts)})")
    p.add_argument("--cells", type=int, help=f"FEM cells per axis, 1-D/2-D (default {DEFAULTS.evaluation.cells})")
    p.add_argument("--budgets", nargs="+", type=int,
                   help="env steps of data per fit of the model-based learner (default: "
                        f"{' '.join(str(b) for b in DEFAULTS.learner.budgets)})")
    p.add_argument("--no-learner", action="store_true", help="PPO only (no model-based learner)")
    p.add_argument("--executor", default="local", help="local (default) or ray")
    p.add_argument("--ray-address", help="Ray head address host:port (default: start a local Ray instance)")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def config_of(args) -> control.ControlConfig:
    """The config the flags ask for: the quick preset or the defaults, with the flags given applied."""
    base = control.ControlConfig.quick() if args.quick else DEFAULTS
    changes = config_overrides(args, control.ControlConfig, skip=_SKIP)
    for name in ("problems", "critics"):  # "a,b" and "a b" both work
        if name in changes:
            changes[name] = split_words(changes[name])
    if args.dts is not None:
        changes["dts"] = _dts(args.dts)
    if args.no_learner:
        changes["learner"] = None
    elif args.budgets is not None:
        changes["learner"] = dataclasses.replace(base.learner or control.LearnerConfig(), budgets=tuple(args.budgets))
    if args.cells is not None:
        changes["evaluation"] = dataclasses.replace(base.evaluation, cells=args.cells)
    return dataclasses.replace(base, **changes)


def run(args) -> int:
    config = config_of(args)
    with make_executor(args.executor, address=args.ray_address) as executor:
        result = control.run(config, args.out, progress=True, executor=executor)
    for line in result.headline_lines():
        print(line)
    print(f"wrote {result.summary}")
    return 0


__all__ = ["config_of", "register", "run"]
