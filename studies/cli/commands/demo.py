"""``hjbtk demo``: six quick studies (`studies.cli.demo`), side by side in worker processes, and report.md.

A part that fails is reported in ``report.md`` and the others still run; the exit status is then 1.
"""

from __future__ import annotations

import sys

from studies.cli.demo import run_demo


def register(sub) -> None:
    p = sub.add_parser("demo", help="the main job on a small default: three quick studies and report.md")
    p.add_argument("--out", default="demo", help="output folder (default: ./demo)")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes running the parts at once, 1 to 6 (default: one per usable core; "
                        "1: in this process, in order)")
    p.set_defaults(func=run)


def run(args) -> int:
    result = run_demo(args.out, jobs=args.jobs)
    print(f"report: {result.report}")
    for key, why in result.failures.items():
        print(f"hjbtk: error: demo part {key!r} failed: {why} (run `hjbtk doctor` to check the installation)",
              file=sys.stderr)
    return 1 if result.failures else 0
