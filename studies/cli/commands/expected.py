"""``hjbtk expected PROBLEM --loss NAME --dt DT``: a critic loss's exact expected fixed point and rate.

Prints, for linear features (polynomials, or the FEM basis of a mesh with ``--fem-cells``) and
ν = the states ``fit_value`` trains on: the fixed point's errors against V^π (P2 FEM), the rate
of the expected flow, its stability and largest stable step, the null space (dTD's level), and
the fixed point's coefficients; writes ``DIR/expected.json`` with ``--out``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np

from hjb_toolkit import problems
from hjb_toolkit.io import write_json
from rl import expected as E
from rl import losses as L
from studies.cli.configargs import add_problem_command
from studies.convergence import dynamics
from studies.runtime import outdir, resources


def register(subparsers) -> None:
    p = add_problem_command(
        subparsers, "expected",
        help="a critic loss's exact expected fixed point, bias and rate for one problem (rl.expected)",
        description="Compute the expected semi-gradient A theta - b of a registered critic loss exactly "
                    "(Gauss-Hermite in the increment, through the simulator's reflection) for linear features "
                    "and the states fit_value trains on; print the fixed point, its errors against V^pi, the "
                    "spectrum's rate, stability and largest stable step.")
    p.add_argument("--loss", required=True, help="a registered critic loss (see rl.losses.LOSSES)")
    p.add_argument("--dt", type=float, required=True, help="time step dt > 0")
    p.add_argument("--beta", type=float, default=None, help="dTD weight of the beta-losses (default 0.5 for them)")
    p.add_argument("--degree", type=int, default=None,
                   help="polynomial degree >= 1 (default: the dynamics study's by dimension, 6, 4, 2); refused when "
                        "its features would not fit in memory or --max-minutes")
    p.add_argument("--fem-cells", type=int, default=None,
                   help="use the FEM basis of a tensor mesh with this many cells per axis instead of polynomials")
    p.add_argument("--order", type=int, default=1, choices=(1, 2), help="FEM basis order with --fem-cells (default 1)")
    p.add_argument("--max-points", type=int, default=1000, help="states of nu (thinned from fit_value's; default 1000)")
    p.add_argument("--seed", type=int, default=0, help="fit_value seed whose states are nu")
    p.add_argument("--max-minutes", type=float, default=60.0,
                   help="refuse a request whose estimated time (studies.runtime.resources) exceeds this (default 60)")
    p.add_argument("--out", default=None, help="optional output directory for expected.json")
    p.set_defaults(func=run)


def _degree(args, problem, defaults) -> int:
    return args.degree if args.degree is not None else defaults.degree_for(problem.dim)


def _check_cost(args, problem, spec, defaults) -> None:
    """Refuse bad sizes, and features whose analysis would not fit in memory or --max-minutes."""
    for flag, value in (("--degree", args.degree), ("--fem-cells", args.fem_cells), ("--max-points", args.max_points)):
        if value is not None and value < 1:
            raise ValueError(f"{flag} must be an integer >= 1, got {value}")
    if not (args.max_minutes > 0):
        raise ValueError(f"--max-minutes must be > 0, got {args.max_minutes}")
    n = problem.dim
    rows = args.max_points * E._nodes(n, None) ** (n * E.increments_per_row(spec.needs))
    if args.fem_cells is not None:
        flag, value = "--fem-cells", args.fem_cells
        count = lambda c: resources.mesh_dofs(c, n, args.order)  # noqa: E731
    else:
        flag, value = "--degree", _degree(args, problem, defaults)
        count = lambda d: resources.polynomial_count(n, d)  # noqa: E731
    memory, seconds = resources.check_features(count(value), rows, n, flag=flag, value=value, count=count,
                                               max_seconds=60.0 * args.max_minutes)
    # the quadrature rows themselves (rl.expected.build_rows holds them all): --max-points
    memory = max(memory, resources.check_analyser(args.max_points, n, spec.needs, count(value), flag="--max-points"))
    if seconds > 60:
        print(f"hjbtk: estimated cost: {count(value)} features, {rows} rows, about {resources.fmt_bytes(memory)} "
              f"and {resources.fmt_seconds(seconds)}", file=sys.stderr)


def run(args) -> int:
    with jax.enable_x64(True):  # ground truth and the analyser in float64, without a global switch
        return _run(args)


def _run(args) -> int:
    defaults = dynamics.DynamicsConfig()
    problem = problems.get(args.problem)
    spec = L.spec(args.loss)
    beta = (0.5 if args.beta is None else args.beta) if spec.takes_beta else args.beta
    L.check_beta_for(args.loss, beta)
    if problem.dim > 3:  # the exact value and FEM features mesh the box
        raise ValueError(f"hjbtk expected meshes 1- to 3-D boxes (its exact value is a FEM solution); problem "
                         f"{args.problem!r} is {problem.dim}-D: use the mesh-free method (pde_solvers.meshfree)")
    _check_cost(args, problem, spec, defaults)
    if args.fem_cells is not None:
        features = dynamics.fem_features(problem.domain, args.fem_cells, args.order)
    else:
        features = E.polynomial_features(problem.domain, _degree(args, problem, defaults))
    if args.out:
        outdir.hold(args.out, "expected", outdir.command_settings(args))
    states = E.fit_states(problem, args.dt, seed=args.seed, max_points=args.max_points)
    ref = dynamics.truth(problem, defaults.truth_cells_for(problem.dim))
    r = E.analyse(problem, args.loss, args.dt, features, beta=beta, states=states, exact=ref.exact,
                  exact_grad=ref.exact_grad)
    summary = r.summary()
    for key, value in summary.items():
        print(f"{key:18s} {value}")
    print(f"{'states':18s} {r.states.source}")
    print(f"{'theta':18s} {np.array2string(r.theta, precision=5, max_line_width=120)}")
    if args.out:
        out = Path(args.out)
        write_json(out / "expected.json", {**summary, "theta": r.theta, "eigenvalues": {
            "real": r.eigenvalues.real, "imag": r.eigenvalues.imag}, "flow_eigenvalues": {
            "real": r.flow_eigenvalues.real, "imag": r.flow_eigenvalues.imag}, "null_space": r.null_space,
            "states": r.states.source})
        print(f"{'written':18s} {out / 'expected.json'}")
    return 0
