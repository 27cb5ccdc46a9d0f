"""``hjbtk study locomotion``: the paper's Figure-1 grid (see studies.locomotion)."""

from __future__ import annotations

import dataclasses

from studies import locomotion


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.replace(",", " ").split())


def _names(text: str) -> tuple[str, ...]:
    return tuple(x for x in text.replace(",", " ").split())


def register(sub) -> None:
    p = sub.add_parser("locomotion", help="PPO critics × process noise × environments grid (paper Figure 1)")
    p.add_argument("--quick", action="store_true", help="a tiny grid (hopper, 2 seeds, a few thousand steps) for CI")
    p.add_argument("--envs", nargs="+", help="environments (default: hopper halfcheetah ant humanoid)")
    p.add_argument("--noise", nargs="+", help="noise coefficients (default: 0 0.01 0.05)")
    p.add_argument("--critics", nargs="+", help="critics (default: td beta-naive-dtd beta-dtd)")
    p.add_argument("--seeds", type=int, help="seeds per cell (default 5)")
    p.add_argument("--timesteps", type=int, help="environment steps per seed at budget 1 (default 2.5M)")
    p.add_argument("--budget", type=float, help="factor on --timesteps (default 1)")
    p.add_argument("--preset", help="'paper' or a preset JSON file (e.g. from hjbtk tune)")
    p.add_argument("--noise-targets", nargs="+", help="ablation: state and/or obs (default: state)")
    p.add_argument("--dtd-targets", nargs="+", help="ablation: next and/or current (default: next)")
    p.add_argument("--executor", default="local", help="local (default) or ray")
    p.add_argument("--ray-address", help="Ray head address host:port (default: start a local Ray instance)")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def run(args) -> int:
    base = locomotion.QUICK if args.quick else locomotion.LocomotionConfig()
    changes = {}
    for name, flag, value, conv in (("envs", "--envs", args.envs, _names),
                                    ("noise_levels", "--noise", args.noise, _floats),
                                    ("critics", "--critics", args.critics, _names),
                                    ("noise_targets", "--noise-targets", args.noise_targets, _names),
                                    ("dtd_targets", "--dtd-targets", args.dtd_targets, _names)):
        if value is not None:
            try:
                changes[name] = conv(" ".join(value))
            except ValueError:
                raise ValueError(f"{flag}: expected numbers, got {' '.join(value)!r}") from None
    for name in ("seeds", "timesteps", "budget", "preset"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    config = dataclasses.replace(base, **changes)
    summary = locomotion.run_study(config, args.out, executor=args.executor, ray_address=args.ray_address)
    print(f"wrote {summary}")
    return 0
