"""``hjbtk demo``: the quick convergence and value-error studies and a short hopper run per critic."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("demo", help="the main job on a small default: three quick studies and report.md")
    p.add_argument("--out", default="demo", help="output folder (default: ./demo)")
    p.set_defaults(func=run)


def run(args) -> int:
    from studies.demo import run_demo

    path = run_demo(args.out)
    print(f"report: {path}")
    return 0
