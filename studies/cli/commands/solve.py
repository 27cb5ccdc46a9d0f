"""``hjbtk solve``: the exact value function V^π of a registered problem, by FEM, FD or closed form.

Writes ``OUT/solution.json`` (problem, method, DOFs, timings, V on a coarse grid of the box) and
``OUT/value.png`` / ``OUT/value.pdf`` (a line in 1-D, a heat map in 2-D, centre slices in 3-D),
and prints a short summary.

``--method optimal`` solves for the optimal value V* and feedback a*(s) instead, by policy
iteration on the HJB (:func:`pde_solvers.optimal.policy_iteration`, FEM evaluations; the
problem's policy is the first one evaluated). For LQ problems the whole-space LQR optimum is
reported beside it. It adds ``OUT/policy.png``/``.pdf`` and the iterations to ``solution.json``.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import jax
import numpy as np

from hjb_toolkit import problems
from hjb_toolkit.io import write_json
from pde_solvers import solve_fd, solve_fem
from pde_solvers.optimal import policy_iteration
from studies.cli.configargs import add_problem_command
from studies.cli.errors import CLIError
from studies.runtime import outdir, resources
from studies.runtime.figures import plot_value

METHODS = ("fem", "fd", "lqr", "optimal")

DEFAULT_CELLS = {
    ("fem", 1): {1: 256, 2: 128, 3: 20},
    ("fem", 2): {1: 128, 2: 64, 3: 10},
    ("fd", 2): {1: 512, 2: 160, 3: 24},
    ("optimal", 1): {1: 200, 2: 48, 3: 12},
}
"""Cells per axis when ``--cells`` is not given: each solve takes a few seconds on 2 cores
(≈ 16k–26k unknowns in 2-D, ≈ 9k–15k in 3-D), with errors well below plotting resolution."""

GRID_POINTS = {1: 65, 2: 33, 3: 11}
"""Points per axis of the coarse grid on which solution.json reports V (walls included)."""


def register(subparsers) -> None:
    p = add_problem_command(
        subparsers, "solve", help="exact V^pi of a built-in problem (FEM, finite differences or LQ closed form)",
        description="Solve the fixed-policy HJB (gamma - L)V = rho on the problem's box with reflecting walls "
                    "(fem, fd), or evaluate the whole-space linear-quadratic closed form (lqr). Writes "
                    "OUT/solution.json and OUT/value.png/.pdf.")
    p.add_argument("--method", choices=METHODS, default="fem",
                   help="fem (default), fd, lqr (closed form) or optimal (V* and a* by policy iteration)")
    p.add_argument("--order", type=int, choices=(1, 2), default=1, help="FEM element order (default 1)")
    p.add_argument("--cells", type=int, default=None,
                   help="cells per axis (default: a few-second solve, depends on dimension and method)")
    p.add_argument("--solver", choices=("auto", "direct", "amg"), default="auto",
                   help="linear solver for fem/fd (default auto: sparse direct for small systems, AMG above "
                        "150k unknowns in 2-D, 10k in 3-D)")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=run)


MESH_MAX_DIM = 3
"""Tensor meshes (FEM, FD, policy iteration) stop at 3-D: (c + 1)^d unknowns; above, the mesh-free method."""


def _solve(args, spec, problem):
    order = args.order if args.method == "fem" else 2
    cells = args.cells if args.cells is not None else DEFAULT_CELLS[args.method, order][problem.dim]
    if args.method == "fem":
        sol = solve_fem(problem, cells, order=args.order, solver=args.solver)
    else:
        sol = solve_fd(problem, cells, solver=args.solver)
    meta = {"order": sol.order if args.method == "fem" else None, "cells": list(sol.cells), "dofs": sol.dofs,
            "seconds": sol.seconds, "solver": sol.info}
    return sol, meta


def _controlled(spec):
    """(sde, initial policy) of a problem built from a controlled SDE, or None."""
    if spec.sde is not None:
        return spec.sde, spec.policy
    if spec.lq is not None:
        return spec.lq.controlled_sde(), spec.lq.policy()
    return None


def _optimal(args, spec, problem):
    sde, policy = _controlled(spec)
    cells = args.cells if args.cells is not None else DEFAULT_CELLS["optimal", 1][problem.dim]
    result = policy_iteration(sde, policy, problem.domain, problem.discount_rate, cells, order=args.order,
                              progress=lambda line: print("  " + line))
    value = result.value
    meta = {"order": value.order, "cells": list(value.cells), "dofs": value.dofs,
            "seconds": {"total": sum(h["seconds"] for h in result.history)},
            "policy_iteration": {"iterations": result.iterations, "converged": result.converged,
                                 "history": result.history}}
    return result, meta


def _check_memory(args, spec) -> None:
    """Refuse a mesh that would not fit in memory (studies.runtime.resources), before assembling it."""
    if args.method == "lqr":
        return
    if args.method == "fd":
        order, solver = 1, args.solver  # FD: (cells + 1)^n nodes
        cells = args.cells if args.cells is not None else DEFAULT_CELLS["fd", 2][spec.dim]
    else:
        order, solver = args.order, args.solver if args.method == "fem" else "auto"
        key = ("fem", order) if args.method == "fem" else ("optimal", 1)
        cells = args.cells if args.cells is not None else DEFAULT_CELLS[key][spec.dim]
    resources.check_mesh(cells, spec.dim, order, solver=solver)


def _check_args(args, spec) -> None:
    """Refuse a method the problem cannot take or a mesh that does not fit, before writing anything."""
    if args.method != "lqr" and spec.dim > MESH_MAX_DIM:
        lq = " or --method lqr (its closed form)" if spec.lq is not None else ""
        raise CLIError(f"--method {args.method} meshes 1-, 2- and 3-D boxes; problem {args.problem!r} is "
                       f"{spec.dim}-D: use the mesh-free method (pde_solvers.meshfree){lq}")
    if args.method == "optimal" and _controlled(spec) is None:
        ok = [n for n in problems.names() if _controlled(problems.spec(n)) is not None]
        raise CLIError(f"problem {args.problem!r} is given in policy-averaged form only (no controlled SDE to "
                       f"optimise); --method optimal works for {', '.join(ok)}")
    if args.cells is not None and args.cells < 1:
        raise CLIError(f"--cells must be >= 1 (cells per axis), got {args.cells}")
    _check_memory(args, spec)
    if args.method == "lqr" and spec.lq is None:
        lq_names = [n for n in problems.names() if problems.spec(n).lq is not None]
        raise CLIError(f"problem {args.problem!r} has no linear-quadratic closed form; --method lqr works for "
                       f"{', '.join(lq_names)}")


def _compute(args, spec, problem):
    """(value function, meta, policy-iteration result or None, warning lines) of the chosen method."""
    t0 = time.perf_counter()
    result = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if args.method == "lqr":
            value = spec.lq.value
            meta = {"order": None, "cells": None, "dofs": None,
                    "seconds": {"total": time.perf_counter() - t0},
                    "note": "whole-space closed form V = s'Ps + c; on the box it differs from the reflecting "
                            "solution near the walls (compare in the inner half only)"}
        elif args.method == "optimal":
            result, meta = _optimal(args, spec, problem)
            value = result.value
        else:
            value, meta = _solve(args, spec, problem)
    notes = [str(w.message).splitlines()[0] for w in caught if issubclass(w.category, (RuntimeWarning, UserWarning))]
    return value, meta, result, notes


def _write_optimal(args, spec, box, value, result, record: dict, grid, out: Path):
    """solution.json with the feedback (and the LQR optimum), and the V* and a* figures."""
    feedback = jax.vmap(result.feedback())
    record["policy"] = {"points": grid, "actions": np.asarray(feedback(grid))}
    curves = {"policy iteration": value}
    if spec.lq is not None:
        lqr = spec.lq.optimal()
        curves["LQR (whole space)"] = lqr.value
        record["lqr"] = {"P": lqr.P, "c": lqr.c, "K": lqr.K,
                         "note": "whole-space optimum; on the box compare in the inner half only"}
    json_path = write_json(out / "solution.json", record)
    figs = plot_value(curves, box, out / "value", title=f"{args.problem}: $V^*$")
    figs += plot_value({f"a*_{i + 1}": (lambda pts, i=i: np.asarray(feedback(pts))[:, i])
                        for i in range(result.actions.shape[-1])}, box, out / "policy",
                       title=f"{args.problem}: optimal feedback $a^*(s)$", quantity="$a^*(s)$")
    return json_path, figs


def _print_summary(args, problem, label: str, meta: dict, notes, center, values, json_path, figs) -> None:
    for note in notes:
        print(f"hjbtk: warning: {note}")
    size = "closed form" if meta["dofs"] is None else \
        f"{'x'.join(map(str, meta['cells']))} cells, {meta['dofs']} unknowns"
    secs = meta["seconds"]
    timing = f"{secs['total']:.2f} s" + (f" (assemble {secs['assemble']:.2f} s, solve {secs['solve']:.2f} s)"
                                          if "solve" in secs else "")
    print(f"{args.problem} ({problem.domain.dim}-D, gamma={problem.discount_rate:g}): {label}, {size}, {timing}")
    print(f"  V(centre) = {center:.6g}, V on the box in [{values.min():.6g}, {values.max():.6g}]")
    print(f"  wrote {json_path} and {', '.join(str(f) for f in figs)}")


def run(args) -> int:
    spec = problems.spec(args.problem)  # ValueError listing the valid names if unknown
    _check_args(args, spec)
    outdir.hold(args.out, "solve", outdir.command_settings(args))
    problem = spec.make()
    box = problem.domain
    value, meta, result, notes = _compute(args, spec, problem)
    k = GRID_POINTS[box.dim]
    grid = box.grid(k)
    values = np.asarray(value(grid), dtype=np.float64)
    center = np.asarray(value(box.center[None]), dtype=np.float64)[0]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "problem": args.problem,
        "description": spec.description,
        "method": args.method,
        **meta,
        "discount_rate": problem.discount_rate,
        "domain": {"lower": box.lower, "upper": box.upper},
        "warnings": notes,
        "value": {"points_per_axis": k, "points": grid, "values": values, "center": center,
                  "min": float(values.min()), "max": float(values.max())},
    }
    label = args.method if args.method != "fem" else f"fem P{args.order}"
    if args.method == "optimal":
        json_path, figs = _write_optimal(args, spec, box, value, result, record, grid, out)
    else:
        json_path = write_json(out / "solution.json", record)
        figs = plot_value({label: value}, box, out / "value", title=f"{args.problem}: $V^\\pi$ ({label})")
    _print_summary(args, problem, label, meta, notes, center, values, json_path, figs)
    return 0
