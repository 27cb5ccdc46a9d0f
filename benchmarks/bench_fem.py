"""FEM assemble + solve time against DOFs: 1-D, 2-D, 3-D, P1 and P2, up to a 1M-DOF 2-D P1 solve.

    python benchmarks/bench_fem.py                  # the full table (≈ 3–5 min on 2 cores)
    python benchmarks/bench_fem.py --quick          # small sizes only (≈ 30 s)
    python benchmarks/bench_fem.py --only 2d-p1-1m  # just the headline 1M-DOF 2-D P1 row

Problems from the registry (state-dependent coefficients, evaluated on every quadrature point):
1-D ``statediff1d`` (D(s) = 0.5 + 0.25 sin 2s), 2-D ``statediff2d`` (full state-dependent D,
div D ≠ 0, rotating drift), 3-D ``lq3d``. Each row is one ``solve_fem`` call; the first call per
problem also pays the one-off JIT compilation of the coefficient evaluator, so every problem is
warmed up on a tiny mesh first. Times are wall clock (``time.perf_counter``) plus the process CPU
time, which on a contended machine is the better guide to what a quiet machine would show.

Writes ``benchmarks/results/fem.md`` (and ``fem.json``) atomically, with the command, machine,
date and the load average before and after (other processes on the machine inflate wall times).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import sys
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hjb_toolkit import problems  # noqa: E402
from pde_solvers import solve_fem  # noqa: E402
from hjb_toolkit.io import write_json, write_text  # noqa: E402

PROBLEMS = {1: "statediff1d", 2: "statediff2d", 3: "lq3d"}

# (key, dim, order, cells per axis)
CASES = [
    ("1d-p1-1k", 1, 1, 1_000), ("1d-p1-100k", 1, 1, 100_000), ("1d-p1-1m", 1, 1, 1_000_000),
    ("1d-p2-1k", 1, 2, 500), ("1d-p2-100k", 1, 2, 50_000), ("1d-p2-1m", 1, 2, 500_000),
    ("2d-p1-10k", 2, 1, 100), ("2d-p1-66k", 2, 1, 256), ("2d-p1-263k", 2, 1, 512), ("2d-p1-1m", 2, 1, 1000),
    ("2d-p2-10k", 2, 2, 50), ("2d-p2-66k", 2, 2, 128), ("2d-p2-263k", 2, 2, 256),
    ("3d-p1-4k", 3, 1, 16), ("3d-p1-36k", 3, 1, 32), ("3d-p1-275k", 3, 1, 64),
    ("3d-p2-4k", 3, 2, 8), ("3d-p2-36k", 3, 2, 16), ("3d-p2-275k", 3, 2, 32),
]
QUICK = {"1d-p1-1k", "1d-p1-100k", "1d-p2-1k", "2d-p1-10k", "2d-p1-66k", "2d-p2-10k", "3d-p1-4k", "3d-p2-4k"}


def _machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores ({cpu}), {platform.system()} {platform.release()}, Python {platform.python_version()}"


def _load() -> str:
    try:
        return " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def run_case(key: str, dim: int, order: int, cells: int) -> dict:
    problem = problems.get(PROBLEMS[dim])
    cpu0, t0 = time.process_time(), time.perf_counter()
    sol = solve_fem(problem, cells, order=order)
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    s, info = sol.seconds, sol.info
    return {
        "case": key, "problem": PROBLEMS[dim], "dim": dim, "order": order, "cells": cells, "dofs": sol.dofs,
        "mesh_s": s["mesh"], "basis_s": s["basis"], "coefficients_s": s["coefficients"], "forms_s": s["forms"],
        "assemble_s": s["assemble"], "solve_s": s["solve"], "amg_setup_s": info.get("setup_seconds"),
        "total_s": wall, "cpu_s": cpu, "solver": info["solver"], "iterations": info.get("iterations"),
        "residual": info["residual"],
    }


def _fmt(x, digits=2):
    return "–" if x is None else f"{x:.{digits}f}"


def to_markdown(rows: list[dict], command: str, started: str, load_before: str, load_after: str) -> str:
    lines = [
        "# FEM assemble + solve time against DOFs",
        "",
        f"Command: `{command}`  ",
        f"Machine: {_machine()}  ",
        f"Date: {started}  ",
        f"Load average (1/5/15 min) before: {load_before}; after: {load_after}  ",
        "",
        "Wall-clock seconds per `solve_fem` call (coefficient evaluator already compiled). `assemble` ="
        " basis + coefficients (μ̄, D, div D, ρ̄ on every quadrature point, D checked SPD) + forms"
        " (K and F). `solve`: SuperLU (`direct`) or SA-AMG-preconditioned BiCGStab to a relative"
        " residual 1e-9 (`amg`, setup included; setup alone in its own column). `cpu` is the process"
        " CPU time (assembly uses 2 threads, so it can exceed the wall time on a quiet machine).",
        "",
        "| case | dim | P | cells/axis | DOFs | mesh | basis | coeffs | forms | assemble | solve (AMG setup) "
        "| total | cpu | solver | iters | residual |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        setup = f" ({_fmt(r['amg_setup_s'])})" if r["amg_setup_s"] is not None else ""
        lines.append(
            f"| {r['case']} | {r['dim']} | {r['order']} | {r['cells']} | {r['dofs']:,} | {_fmt(r['mesh_s'])} | "
            f"{_fmt(r['basis_s'])} | {_fmt(r['coefficients_s'])} | {_fmt(r['forms_s'])} | {_fmt(r['assemble_s'])} | "
            f"{_fmt(r['solve_s'])}{setup} | **{_fmt(r['total_s'])}** | {_fmt(r['cpu_s'])} | {r['solver']} | "
            f"{r['iterations'] if r['iterations'] is not None else '–'} | {r['residual']:.1e} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes only")
    parser.add_argument("--only", nargs="*", default=None, help="case keys to run (see CASES)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "fem.md")
    args = parser.parse_args(argv)
    cases = [c for c in CASES if (not args.quick or c[0] in QUICK) and (args.only is None or c[0] in args.only)]
    if not cases:
        parser.error(f"no case selected; keys: {', '.join(c[0] for c in CASES)}")
    command = "python benchmarks/bench_fem.py" + (" --quick" if args.quick else "") + \
        (" --only " + " ".join(args.only) if args.only else "")
    started = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    load_before = _load()
    for dim in sorted({c[1] for c in cases}):  # warm-up: JIT-compile each problem's coefficients
        for order in (1, 2):
            solve_fem(problems.get(PROBLEMS[dim]), 2, order=order)
    rows = []
    for key, dim, order, cells in cases:
        row = run_case(key, dim, order, cells)
        rows.append(row)
        print(f"{key:>12}: {row['dofs']:>9,} DOFs  assemble {row['assemble_s']:6.2f} s  solve {row['solve_s']:6.2f} s  "
              f"total {row['total_s']:6.2f} s  cpu {row['cpu_s']:6.2f} s  ({row['solver']}, "
              f"residual {row['residual']:.1e})", flush=True)
    load_after = _load()
    text = to_markdown(rows, command, started, load_before, load_after)
    write_text(args.out, text)
    write_json(args.out.with_suffix(".json"), {"command": command, "machine": _machine(), "date": started,
                                               "load_before": load_before, "load_after": load_after, "rows": rows})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
