"""``hjbtk evaluate``: learn V^π of a registered problem with one critic loss and measure it.

``--method model-based`` instead fits the SDE from the same kind of transitions (paths started
uniformly in the box, ``--paths`` × FitConfig.n_steps, or ``--transitions`` N in all, at Δt) on
``--model-class``/``--degree``/``--order`` and solves the fitted HJB by FEM
(studies.sample_efficiency.model_based); ``--degree auto`` (the default) chooses the polynomial
degree from the data (hjb_toolkit.identify.select_degree: the smallest held-out error of the drift
target over degrees 1–6, the last 20 % of the paths held out) and prints it. evaluation.json then
carries the same error fields plus the coefficient errors, the clipping report, the rows kept at
the walls and the degree's held-out scores.

Any registered loss (rl.losses.LOSSES) can be chosen; what it needs besides transitions (the
previous state, a second successor, the model's μ̄ and D) is simulated with it
(rl.evaluation.fit_value). Writes ``OUT/evaluation.json`` (problem, loss, β, Δt, seed, every error
of hjb_toolkit.errors on the evaluation grid and weighted by the training states — ``errors`` —
with ``relative_l2_error`` and ``centred_l2_error`` the grid values, the exact value's method, the
fit configuration, loss history, timings, and ``diverged``/``warning``: whether fit_value's divergence
guard stopped the fit, and its one-line message, also printed on stderr) and ``OUT/value.png`` / ``OUT/value.pdf`` (learned
against exact V).
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict
from pathlib import Path

from hjb_toolkit import io, problems
from hjb_toolkit.identify import MODEL_CLASSES, ORDERS
from rl import losses as L
from rl.evaluation import FitConfig, check_fit_dt, fit_value
from studies.cli.configargs import add_problem_command
from studies.runtime import outdir, resources
from studies.runtime.figures import plot_value
from studies.runtime.values import reference, value_metrics
from studies.sample_efficiency.model_based import evaluate_model_based

DEGREES = range(0, 9)  # the polynomial class's total degree on the command line


def register(subparsers) -> None:
    p = add_problem_command(subparsers, "evaluate", help="fit a critic by TD/dTD and compare it with the exact V",
                            description="Model-free policy evaluation (Algorithm 1) of a registered problem, "
                                        "scored by relative, centred and H1 errors against the exact value (LQ "
                                        "closed form on the inner half of the box, else P2 FEM), on the grid and "
                                        "weighted by the training states.")
    p.add_argument("--method", choices=("model-free", "model-based"), default="model-free",
                   help="model-free: a critic loss (--loss); model-based: fit the SDE from the transitions and "
                        "solve its HJB by FEM (studies.sample_efficiency.model_based)")
    p.add_argument("--model-class", choices=MODEL_CLASSES, default="polynomial",
                   help="model-based: the class of the fitted drift and diffusion (default polynomial)")
    p.add_argument("--degree", default="auto", help="model-based: total degree of the polynomial class, "
                                                     f"{DEGREES[0]}..{DEGREES[-1]}, or auto (default): chosen from "
                                                     "the data by held-out increments (printed)")
    p.add_argument("--order", type=int, default=1, help="model-based: order of the estimator in Δt, 1 or 2")
    p.add_argument("--loss", default=None, choices=L.loss_names(),
                   help="critic loss: " + "; ".join(f"{n}: {s.summary}" for n, s in L.LOSSES.items()))
    p.add_argument("--beta", type=float, default=None,
                   help=f"dTD weight in [0, 1] for the β-losses ({', '.join(L.beta_names())})")
    p.add_argument("--dt", type=float, required=True, help="time step Δt > 0 of the transitions")
    p.add_argument("--seed", type=int, default=0, help="seed of the data and the network (default 0)")
    p.add_argument("--updates", type=int, default=None, help="Adam updates (default: rl.evaluation.FitConfig)")
    p.add_argument("--paths", type=int, default=None, help="simulated paths (default: FitConfig)")
    p.add_argument("--transitions", type=int, default=None,
                   help="simulated transitions N in all (a multiple of the fit's steps per path, "
                        f"{FitConfig().n_steps}); instead of --paths")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=run)


REFERENCE_CELLS = 400
"""P2 FEM cells per axis of the exact value of a problem without a closed form."""


def _check_memory(args, spec, config: FitConfig) -> None:
    """Refuse, before the folder is claimed, what would not fit in memory (studies.runtime.resources):
    the exact value's P2 FEM mesh of a problem without a closed form (none above 3-D: the mesh-free
    method) and the simulated transitions (``--paths`` × the fit's steps)."""
    if spec.lq is None:
        if spec.dim > 3:
            raise ValueError(f"problem {args.problem!r} is {spec.dim}-D and has no closed form: its exact value "
                             f"(P2 FEM) meshes 1- to 3-D boxes; use the mesh-free method (pde_solvers.meshfree)")
        need = resources.solve_bytes(resources.mesh_dofs(REFERENCE_CELLS, spec.dim, 2), spec.dim)
        if need > resources.budget():
            raise resources.ResourceError(
                f"problem {args.problem!r} ({spec.dim}-D, no closed form): its exact value on {REFERENCE_CELLS} P2 "
                f"cells per axis needs about {resources.fmt_bytes(need)} of memory, over the limit "
                f"{resources.fmt_bytes(resources.budget())}; `hjbtk study value-error --fem-cells N` takes a coarser "
                f"mesh")
    resources.check_count(config.n_paths, lambda k: resources.transitions_bytes(k * config.n_steps, spec.dim),
                          flag="--paths", what=f"{config.n_paths} paths x {config.n_steps} steps of transitions")


def _paths(args) -> int | None:
    """--paths, or --transitions / steps per path (one of the two, or neither: FitConfig's default)."""
    n_steps = FitConfig().n_steps
    if args.transitions is None:
        return args.paths
    if args.paths is not None:
        raise ValueError("give --paths or --transitions, not both")
    if isinstance(args.transitions, bool) or args.transitions < n_steps or args.transitions % n_steps:
        raise ValueError(f"--transitions must be a positive multiple of {n_steps} (the fit's steps per path), "
                         f"got {args.transitions}")
    return args.transitions // n_steps


def _degree(text):
    """--degree: "auto" or an integer in DEGREES."""
    if text == "auto":
        return "auto"
    try:
        value = int(text)
    except (TypeError, ValueError):
        value = None
    if value is None or value not in DEGREES:
        raise ValueError(f"--degree must be auto or an integer in {DEGREES[0]}..{DEGREES[-1]}, got {text!r}")
    return value


def run(args) -> int:
    args.paths = _paths(args)
    if args.method == "model-based":
        return run_model_based(args)
    if args.loss is None:
        raise ValueError("--loss is required for --method model-free (see --help for the names)")
    if args.beta is None and L.spec(args.loss).takes_beta:
        raise ValueError(f"--beta is required for loss {args.loss!r} (a number in [0, 1])")
    if args.beta is not None and not L.spec(args.loss).takes_beta:
        raise ValueError(f"--beta applies only to the β-losses ({', '.join(L.beta_names())}), not to {args.loss!r}")
    overrides = {}
    if args.updates is not None:
        overrides["n_updates"] = args.updates
    if args.paths is not None:
        overrides["n_paths"] = args.paths
    config = FitConfig(**overrides)
    spec = problems.spec(args.problem)
    check_fit_dt(args.dt, spec.discount_rate)  # before the exact value is computed
    _check_memory(args, spec, config)
    outdir.hold(args.out, "evaluate", outdir.command_settings(args))
    t0 = time.perf_counter()
    ref = reference(spec, 1.0, REFERENCE_CELLS, 401 if spec.dim == 1 else max(2, int(round(40000 ** (1 / spec.dim)))))
    result = fit_value(ref.problem, args.loss, args.dt, beta=args.beta, seed=args.seed, config=config)
    if result.diverged:  # the guard stopped it and kept the best iterate (rl.evaluation.FitResult)
        print(f"warning: {result.message}", file=sys.stderr)
    errors = value_metrics(result, ref)
    rel, centred = errors["relative_grid"], errors["centred_grid"]
    out = Path(args.out)
    label = args.loss if args.beta is None else f"{args.loss} (β={args.beta:g})"
    figures = plot_value({f"exact ({ref.method})": ref.exact, label: result.value}, ref.region, out / "value",
                         title=f"{args.problem}: {label}, Δt={args.dt:g}, rel. L² error {rel:.3g}")
    record = dict(problem=args.problem, loss=args.loss, beta=args.beta, dt=args.dt, seed=args.seed,
                  relative_l2_error=rel, centred_l2_error=centred, errors=errors, exact_method=ref.method,
                  n_transitions=config.n_transitions, config=asdict(config), history=result.history,
                  seconds=time.perf_counter() - t0, figures=[str(f) for f in figures],
                  diverged=result.diverged, warning=result.message)
    io.write_json(out / "evaluation.json", record)
    print(f"{args.problem} {label} dt={args.dt:g} seed={args.seed}: relative L2 error {rel:.4g}, centred {centred:.4g}, "
          f"H1 {errors['h1_grid']:.4g} on the grid (training-weighted: {errors['relative_train']:.4g}, "
          f"{errors['centred_train']:.4g}, {errors['h1_train']:.4g}) against the {ref.method}; "
          f"wrote {out / 'evaluation.json'}")
    return 0


def run_model_based(args) -> int:
    """``--method model-based``: simulate as fit_value does, fit, solve by FEM, score; writes the same
    error fields as the model-free method plus the coefficient errors, clipping and dropped rows."""
    degree = _degree(args.degree)
    if args.order not in ORDERS:
        raise ValueError(f"--order must be 1 or 2, got {args.order}")
    if args.loss is not None or args.beta is not None or args.updates is not None:
        raise ValueError("--loss, --beta and --updates apply to --method model-free only")
    config = FitConfig(**({} if args.paths is None else {"n_paths": args.paths}))
    spec = problems.spec(args.problem)
    check_fit_dt(args.dt, spec.discount_rate)
    _check_memory(args, spec, config)
    outdir.hold(args.out, "evaluate", outdir.command_settings(args))
    t0 = time.perf_counter()
    ref = reference(spec, 1.0, REFERENCE_CELLS, 401 if spec.dim == 1 else max(2, int(round(40000 ** (1 / spec.dim)))))
    rec = evaluate_model_based(ref, args.dt, n_paths=config.n_paths, n_steps=config.n_steps, seed=args.seed,
                               model_class=args.model_class, degree=degree, order=args.order)
    chosen = rec["degree"]
    if degree == "auto" and args.model_class == "polynomial":
        scores = ", ".join(f"{d}: {v:.4g}" for d, v in rec["degree_scores"].items())
        print(f"degree {chosen} chosen from the data (held-out mean squared drift-target error by degree: {scores})")
    errors = {k: v for k, v in rec["metrics"].items() if k != "coefficients"}
    rel, centred = errors["relative_grid"], errors["centred_grid"]
    out = Path(args.out)
    label = f"model-based ({args.model_class}, degree {chosen}, order {args.order})"
    figures = plot_value({f"exact ({ref.method})": ref.exact, label: rec["solution"]}, ref.region, out / "value",
                         title=f"{args.problem}: {label}, Δt={args.dt:g}, rel. L² error {rel:.3g}")
    model = rec["model"]
    record = dict(problem=args.problem, method="model-based", model_class=args.model_class, degree=chosen,
                  degree_chosen=degree == "auto", degree_scores=rec["degree_scores"],
                  order=args.order, dt=args.dt, seed=args.seed, relative_l2_error=rel, centred_l2_error=centred,
                  errors=errors, coefficient_errors=rec["metrics"]["coefficients"], clipping=model["clipping"],
                  n_rows_used=model["n_rows_used"], n_dropped=model["n_dropped"],
                  n_reflected_dropped=model["n_reflected_dropped"], wall_margin=model["wall_margin"],
                  walls=model["walls"], n_unmirrored=model["n_unmirrored"],
                  model=model, exact_method=ref.method, n_transitions=rec["n_transitions"], cells=rec["cells"],
                  fem_order=rec["fem_order"], timings=rec["seconds"], seconds=time.perf_counter() - t0,
                  figures=[str(f) for f in figures])
    io.write_json(out / "evaluation.json", record)
    c = record["coefficient_errors"]
    print(f"{args.problem} {label} dt={args.dt:g} seed={args.seed}: relative L2 error {rel:.4g}, centred "
          f"{centred:.4g}, H1 {errors['h1_grid']:.4g} on the grid (training-weighted: {errors['relative_train']:.4g}, "
          f"{errors['centred_train']:.4g}, {errors['h1_train']:.4g}) against the {ref.method}; coefficient errors "
          f"drift {c['drift']:.3g}, diffusion {c['diffusion']:.3g}; {model['n_dropped']} of {model['n_rows_total']} "
          f"rows dropped, {model['n_unmirrored']} mirrored back at the walls; D clipped on {model['clipping']['fraction']:.1%} of the box; wrote {out / 'evaluation.json'}")
    return 0
