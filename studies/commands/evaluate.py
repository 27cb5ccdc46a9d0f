"""``hjbtk evaluate``: learn V^π of a registered problem with one critic loss and measure it.

Writes ``OUT/evaluation.json`` (problem, loss, β, Δt, seed, relative_l2_error, centred_l2_error,
the exact value's method, fit configuration, loss history, timings) and ``OUT/value.png`` /
``OUT/value.pdf`` (learned against exact V).
"""

from __future__ import annotations

import time
from pathlib import Path

LOSSES = ("td", "naive-dtd", "dtd", "beta-dtd", "beta-naive-dtd")


def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="fit a critic by TD/dTD and compare it with the exact V",
                              description="Model-free policy evaluation (Algorithm 1) of a registered problem, "
                                          "scored by relative L2 error against the exact value (LQ closed form "
                                          "on the inner half of the box, else P2 FEM).")
    p.add_argument("problem", help="a registered problem name (see `hjbtk problems`)")
    p.add_argument("--loss", required=True, choices=LOSSES, help="critic loss")
    p.add_argument("--beta", type=float, default=None, help="dTD weight in [0, 1] for the beta-* losses")
    p.add_argument("--dt", type=float, required=True, help="time step Δt > 0 of the transitions")
    p.add_argument("--seed", type=int, default=0, help="seed of the data and the network (default 0)")
    p.add_argument("--updates", type=int, default=None, help="Adam updates (default: rl.evaluation.FitConfig)")
    p.add_argument("--paths", type=int, default=None, help="simulated paths (default: FitConfig)")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=run)


def run(args) -> int:
    from hjb_toolkit import problems
    from rl.evaluation import FitConfig, fit_value
    from hjb_toolkit import io
    from studies.figures import plot_value
    from studies.value_error import _errors, _reference

    if args.loss.startswith("beta-") and args.beta is None:
        raise ValueError(f"--beta is required for loss {args.loss!r} (a number in [0, 1])")
    if not args.loss.startswith("beta-") and args.beta is not None:
        raise ValueError(f"--beta applies only to the beta-* losses, not to {args.loss!r}")
    overrides = {}
    if args.updates is not None:
        overrides["n_updates"] = args.updates
    if args.paths is not None:
        overrides["n_paths"] = args.paths
    config = FitConfig(**overrides)
    spec = problems.spec(args.problem)
    t0 = time.perf_counter()
    ref = _reference(spec, 1.0, 400, 401 if spec.dim == 1 else max(2, int(round(40000 ** (1 / spec.dim)))))
    result = fit_value(ref.problem, args.loss, args.dt, beta=args.beta, seed=args.seed, config=config)
    rel, centred = _errors(result.value, ref)
    out = Path(args.out)
    domain = ref.problem.domain.shrink(0.5) if "inner half" in ref.method else ref.problem.domain
    label = args.loss if args.beta is None else f"{args.loss} (β={args.beta:g})"
    figures = plot_value({f"exact ({ref.method})": ref.exact, label: result.value}, domain, out / "value",
                         title=f"{args.problem}: {label}, Δt={args.dt:g}, rel. L² error {rel:.3g}")
    record = dict(problem=args.problem, loss=args.loss, beta=args.beta, dt=args.dt, seed=args.seed,
                  relative_l2_error=rel, centred_l2_error=centred, exact_method=ref.method,
                  config=config.__dict__, history=result.history, seconds=time.perf_counter() - t0,
                  figures=[str(f) for f in figures])
    io.write_json(out / "evaluation.json", record)
    print(f"{args.problem} {label} dt={args.dt:g} seed={args.seed}: relative L2 error {rel:.4g} "
          f"(centred {centred:.4g}) against the {ref.method}; wrote {out / 'evaluation.json'}")
    return 0
