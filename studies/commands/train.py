"""``hjbtk train``: PPO with a TD / β-naive-dTD / β-dTD critic on a Brax environment.

    hjbtk train --env hopper --critic beta-dtd [--beta B] [--noise X] [--noise-target state|obs]
                [--seeds N] [--timesteps T] [--preset paper|FILE.json] [--resume] --out DIR

The preset (default: the paper's Table 3 for the env and critic, `rl.presets`) sets every
hyperparameter; the flags override it. ``--resume`` continues the run checkpointed in DIR (its
configuration is read from the checkpoint; flags given with it must agree).
"""

from __future__ import annotations

ENVS = ("hopper", "halfcheetah", "ant", "humanoid")
CRITICS = ("td", "beta-naive-dtd", "beta-dtd")


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train PPO (TD / beta-naive-dtd / beta-dtd critic) on Brax")
    p.add_argument("--env", help=f"environment: {', '.join(ENVS)}")
    p.add_argument("--critic", help=f"critic loss: {', '.join(CRITICS)}")
    p.add_argument("--beta", type=float, help="dTD weight β in [0, 1] (beta-* critics; default: preset)")
    p.add_argument("--noise", type=float, help="process-noise coefficient >= 0 (default 0)")
    p.add_argument("--noise-target", dest="noise_target", help="state (default) or obs")
    p.add_argument("--seeds", type=int, help="number of seeds, vmapped (default 1)")
    p.add_argument("--seed", type=int, help="base seed (default 0)")
    p.add_argument("--timesteps", type=int, help="environment steps per seed (default: preset, 2.5M)")
    p.add_argument("--backend", help="Brax backend: generalized (default), positional, spring, mjx")
    p.add_argument("--preset", default="paper", help="'paper' (Table 3) or a JSON file of PPOConfig fields")
    p.add_argument("--resume", action="store_true", help="continue the run checkpointed in --out")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def _overrides(args) -> dict:
    return {"beta": args.beta, "noise": args.noise, "noise_target": args.noise_target,
            "num_seeds": args.seeds, "seed": args.seed, "total_timesteps": args.timesteps,
            "backend": args.backend}


def _check_names(args) -> None:
    from studies.cli import CLIError

    if args.env is not None and args.env not in ENVS:
        raise CLIError(f"unknown env {args.env!r}; valid: {', '.join(ENVS)}")
    if args.critic is not None and args.critic not in CRITICS:
        raise CLIError(f"unknown critic {args.critic!r}; valid: {', '.join(CRITICS)}")
    for name, flag in (("seeds", "--seeds"), ("timesteps", "--timesteps")):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise CLIError(f"{flag} must be >= 1, got {value}")


def _config(args):
    from studies.cli import CLIError

    from rl.ppo import PPOConfig

    if args.resume:
        from rl.train_loop import load_config

        config = load_config(args.out)
        given = {"env": args.env, "critic": args.critic, **_overrides(args)}
        fields = config.to_dict()
        clash = [k for k, v in given.items() if v is not None and fields.get(k) != v]
        if clash:
            raise CLIError(f"--resume: flag(s) {', '.join(clash)} differ from the checkpointed run in {args.out}")
        return config
    if args.preset != "paper" and (args.env is None or args.critic is None):
        # A preset file (e.g. hjbtk tune's incumbent.json) names its env and critic.
        from rl.presets import load_preset

        fields = load_preset(args.preset)
        args.env = args.env if args.env is not None else fields.get("env")
        args.critic = args.critic if args.critic is not None else fields.get("critic")
    if args.env is None or args.critic is None:
        raise CLIError("--env and --critic are required (unless --resume, or a --preset file that names them)")
    return PPOConfig.from_preset(args.preset, env=args.env, critic=args.critic, **_overrides(args))


def run(args) -> int:
    import sys

    _check_names(args)
    config = _config(args)
    from rl.train_loop import run_training

    result = run_training(config, args.out, resume=args.resume, progress=not args.quiet)
    if result.diverged:
        print(f"hjbtk: {result.diverged}", file=sys.stderr)
        return 1
    state = "done" if result.completed else "stopped"
    print(f"{state}: final return {result.final_return:.1f}, {result.steps_per_second:.0f} steps/s, "
          f"wall {result.wall_seconds:.0f} s (compile {result.compile_seconds:.0f} s) -> {args.out}")
    return 0
