"""``hjbtk doctor``: package versions against the lock, known incompatibilities, and smoke checks.

    hjbtk doctor [--full] [--all-packages]

One line per package and per check, ok / WARN / FAIL, and for a FAIL its cause and the fix.
Exit status 1 on any FAIL. ``--full`` steps every Brax environment, not only Hopper.
"""

from __future__ import annotations

from studies.cli.doctor import doctor


def register(subparsers) -> None:
    p = subparsers.add_parser("doctor", help="check the installation: versions vs the lock, smoke checks",
                              description=__doc__.split("\n\n", 1)[0].split(": ", 1)[1])
    p.add_argument("--full", action="store_true", help="reset and step every Brax environment (slower)")
    p.add_argument("--all-packages", action="store_true",
                   help="also list every installed dependency, transitive ones too, that differs from the lock")
    p.set_defaults(func=run)


def run(args) -> int:
    return doctor(full=args.full, all_packages=args.all_packages)
