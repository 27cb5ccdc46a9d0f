"""Command-line flags of the between-chunk checks of a PPO run: evaluation episodes and critic accuracy.

``hjbtk train`` (and any command that trains) gets

    --eval-every K [--eval-episodes N] [--eval-stochastic]
    --critic-accuracy-every K [--critic-accuracy-states M] [--critic-accuracy-rollouts R]
                              [--critic-accuracy-horizon H]

and :func:`from_args` turns them into one ``on_chunk`` hook of `rl.train_loop.run_training`
(`rl.eval_episodes.EvalEpisodes`, `rl.critic_accuracy.CriticAccuracy`, merged by
`rl.eval_episodes.combine`), or None when both are off (K = 0, the default).
"""

from __future__ import annotations

from rl.critic_accuracy import CriticAccuracy, CriticAccuracyConfig
from rl.eval_episodes import EvalConfig, EvalEpisodes, combine

_EVAL = EvalConfig()
_CA = CriticAccuracyConfig()


def add_arguments(parser) -> None:
    """Add the flags (module doc) to ``parser``."""
    g = parser.add_argument_group("between-chunk checks (rl.eval_episodes, rl.critic_accuracy)")
    g.add_argument("--eval-every", type=int, default=0,
                   help="evaluation episodes every K chunks on separate environments (deterministic policy); 0: off")
    g.add_argument("--eval-episodes", type=int, default=_EVAL.episodes,
                   help=f"episodes per seed and evaluation (default {_EVAL.episodes})")
    g.add_argument("--eval-stochastic", action="store_true", help="also evaluate the stochastic policy")
    g.add_argument("--critic-accuracy-every", type=int, default=0,
                   help="the critic against Monte-Carlo values of the policy every K chunks; 0: off")
    g.add_argument("--critic-accuracy-states", type=int, default=_CA.states,
                   help=f"M: snapshot states per seed (<= num_envs; default {_CA.states})")
    g.add_argument("--critic-accuracy-rollouts", type=int, default=_CA.rollouts,
                   help=f"R: Monte-Carlo rollouts per state (default {_CA.rollouts})")
    g.add_argument("--critic-accuracy-horizon", type=int, default=_CA.horizon,
                   help=f"H: steps per rollout; 0: the smallest H with γ_d^H <= {_CA.tail:g} (default)")


def configs(args) -> tuple[EvalConfig, CriticAccuracyConfig]:
    """The two configurations of the flags; a ValueError naming the flag for a bad value (one line and
    exit status 2 on the command line, as every user error)."""
    checks = (("--eval-every", args.eval_every, 0), ("--eval-episodes", args.eval_episodes, 1),
              ("--critic-accuracy-every", args.critic_accuracy_every, 0),
              ("--critic-accuracy-states", args.critic_accuracy_states, 2),
              ("--critic-accuracy-rollouts", args.critic_accuracy_rollouts, 2),
              ("--critic-accuracy-horizon", args.critic_accuracy_horizon, 0))
    for flag, value, low in checks:
        if value < low:
            raise ValueError(f"{flag} must be an integer >= {low}, got {value}")
    return (EvalConfig(every=args.eval_every, episodes=args.eval_episodes, stochastic=args.eval_stochastic),
            CriticAccuracyConfig(every=args.critic_accuracy_every, states=args.critic_accuracy_states,
                                 rollouts=args.critic_accuracy_rollouts, horizon=args.critic_accuracy_horizon))


def make_hook(evaluation: EvalConfig, accuracy: CriticAccuracyConfig, num_envs: int | None = None):
    """The ``on_chunk`` hook of the two checks, or None when both are off."""
    if accuracy.every and num_envs is not None and accuracy.states > num_envs:
        raise ValueError(f"--critic-accuracy-states must be <= num_envs ({num_envs}), got {accuracy.states}")
    return combine(EvalEpisodes(evaluation) if evaluation.every else None,
                   CriticAccuracy(accuracy) if accuracy.every else None)


def from_args(args, num_envs: int | None = None):
    """:func:`make_hook` of the parsed flags."""
    return make_hook(*configs(args), num_envs=num_envs)


__all__ = ["add_arguments", "configs", "from_args", "make_hook"]
