"""``hjbtk demo``: the quick convergence and value-error studies and a short hopper run per critic.

A part that fails is reported in ``report.md`` and the others still run; the exit status is then 1.
"""

from __future__ import annotations

import sys

from studies.cli.demo import run_demo


def register(sub) -> None:
    p = sub.add_parser("demo", help="the main job on a small default: three quick studies and report.md")
    p.add_argument("--out", default="demo", help="output folder (default: ./demo)")
    p.set_defaults(func=run)


def run(args) -> int:
    result = run_demo(args.out)
    print(f"report: {result.report}")
    for key, why in result.failures.items():
        print(f"hjbtk: error: demo part {key!r} failed: {why} (run `hjbtk doctor` to check the installation)",
              file=sys.stderr)
    return 1 if result.failures else 0
