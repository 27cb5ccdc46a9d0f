"""``hjbtk rates PROBLEM``: the convergence rates of ∂V/∂t = TV − V for one problem (issues 3, 11).

Writes ``DIR/rates.json`` (every field of :class:`pde_solvers.rates.ConvergenceRates`: the rates,
spectra, trajectory and envelope; the verdict on the paper's bound, its tightness, the structural
and shape rates; the discrete iteration's largest stable η; the worst-case decay curve
‖exp(−tA)‖_M on a small mesh) and ``DIR/rates.png``/``.pdf`` (log error against t with each bound
as a line), and prints the scalar fields.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hjb_toolkit import problems
from hjb_toolkit.io import write_json
from pde_solvers.fem import assemble_fem
from pde_solvers.rates import _WORST_CASE_MAX_DOFS, convergence_rates, step_bound_from_matrices
from studies.cli.configargs import add_problem_command
from studies.convergence import worst_case
from studies.convergence.render import plot_error_results
from studies.runtime import outdir, resources

_DEFAULT_CELLS = {1: 128, 2: 32, 3: 12}
_DEFAULT_WORST_CELLS = {1: 48, 2: 12, 3: 5}


def register(subparsers) -> None:
    p = add_problem_command(
        subparsers, "rates", help="convergence rates of the idealised dynamics dV/dt = TV - V for one problem",
        description="Measure the rates of dV/dt = TV - V on a finite-element mesh: the paper's c/gamma, the L2 "
                    "estimate (gamma - b^2/alpha)/gamma, the numerical and spectral abscissae and the empirical "
                    "decay rate; write DIR/rates.json and a figure, print the fields.")
    p.add_argument("--cells", type=int, default=None,
                   help="cells per axis (default by dimension: 1-D 128, 2-D 32, 3-D 12)")
    p.add_argument("--order", type=int, default=1, choices=(1, 2), help="finite-element order (default 1)")
    p.add_argument("--discount-rate", type=float, default=None, help="override the problem's discount rate gamma")
    p.add_argument("--t-final", type=float, default=None,
                   help="integration window (default: long enough for the slowest mode)")
    p.add_argument("--steps", type=int, default=None, help="time steps of the L-stable SDIRK integrator (default: t_final/0.05, 200..6000)")
    p.add_argument("--n-random", type=int, default=8, help="random initial errors for the envelope (default 8)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random initial errors")
    p.add_argument("--worst-cells", type=int, default=None,
                   help="cells per axis of the small mesh of the worst-case curve (default by dimension: 48, 12, 5)")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=run)


def run(args) -> int:
    overrides = {} if args.discount_rate is None else {"discount_rate": args.discount_rate}
    problem = problems.get(args.problem, **overrides)
    if problem.dim > 3:  # tensor FEM meshes: (order·c + 1)^d unknowns
        raise ValueError(f"hjbtk rates meshes 1- to 3-D boxes (FEM); problem {args.problem!r} is {problem.dim}-D: "
                         f"use the mesh-free method (pde_solvers.meshfree)")
    cells = args.cells if args.cells is not None else _DEFAULT_CELLS[problem.dim]
    if cells < 1:
        raise ValueError(f"--cells must be >= 1, got {cells}")
    w_cells = args.worst_cells if args.worst_cells is not None else _DEFAULT_WORST_CELLS[problem.dim]
    if w_cells < 1:
        raise ValueError(f"--worst-cells must be >= 1, got {w_cells}")
    resources.check_mesh(cells, problem.dim, args.order, what="rates")
    w_dofs = resources.mesh_dofs(w_cells, problem.dim, args.order)
    if w_dofs > _WORST_CASE_MAX_DOFS:  # dense matrix exponential: checked now, not after the main run
        best = resources.largest(lambda c: resources.mesh_dofs(c, problem.dim, args.order) <= _WORST_CASE_MAX_DOFS)
        raise ValueError(f"--worst-cells {w_cells} gives {w_dofs} unknowns; the worst-case curve is dense and takes "
                         f"at most {_WORST_CASE_MAX_DOFS}: the largest --worst-cells is {best}")
    outdir.hold(args.out, "rates", outdir.command_settings(args))
    system = assemble_fem(problem, cells, args.order)
    r = convergence_rates(problem, cells, args.order, t_final=args.t_final, steps=args.steps,
                          n_random=args.n_random, seed=args.seed, system=system)
    eta = step_bound_from_matrices(system.K, system.M, problem.discount_rate).eta_max
    wc = worst_case(assemble_fem(problem, w_cells, args.order), problem, problem.discount_rate, r.paper_rate,
                    bool(r.paper_condition_holds), w_cells, np.linspace(0.0, 4.0, 41))
    out = Path(args.out)
    extra = {"eta_max_iteration": eta, "worst_cells": wc.cells, "worst_dofs": wc.dofs,
             "worst_numerical_abscissa": wc.numerical_abscissa, "worst_excess": wc.excess}
    write_json(out / "rates.json", {**r.to_dict(), **extra,
                                    "worst_case": {"t": wc.times, "curve": wc.curve}})
    plot_error_results(problem.name, [r], out / "rates")
    for key, value in {**r.summary(), **extra}.items():
        print(f"{key:26s} {value}")
    print(f"{'written':26s} {out / 'rates.json'}")
    return 0
