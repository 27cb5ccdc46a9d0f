"""``hjbtk problems``: list the registered problems (name, dim, domain, γ, description)."""

from __future__ import annotations

from hjb_toolkit import problems, theory


def register(subparsers) -> None:
    p = subparsers.add_parser("problems", help="list the built-in problems",
                              description="List the registered problems: name, dimension, box, discount rate γ, "
                                          "one-line description.")
    p.add_argument("--theory", action="store_true",
                   help="also construct each problem and print the paper's coercivity constants "
                        "(α, threshold b²/α, whether γ > b²/α holds); slower")
    p.set_defaults(func=run)


def _fmt_box(box) -> str:
    return " x ".join(f"[{lo:.3g}, {hi:.3g}]" for lo, hi in zip(box.lower, box.upper))


def run(args) -> int:
    rows = []
    for name in problems.names():
        sp = problems.spec(name)
        row = [name, str(sp.dim), _fmt_box(sp.domain), f"{sp.discount_rate:g}"]
        if args.theory:

            co = theory.coercivity(sp.make())
            row += [f"{co.alpha:.3g}", f"{co.threshold:.3g}", "yes" if co.condition_holds else "no"]
        rows.append(row + [sp.description])
    for family, description in problems.describe()[len(rows):]:
        # the families of any dimension (lq:d=D, sepwell:d=D): on R^d, no theory constants here
        rows.append([family, "any", "R^d (no walls)", "1"] + (["-", "-", "-"] if args.theory else [])
                    + [description])
    header = ["name", "dim", "domain", "gamma"] + (["alpha", "b^2/alpha", "gamma>b^2/alpha"] if args.theory else [])
    header.append("description")
    widths = [max(len(r[i]) for r in rows + [header]) for i in range(len(header) - 1)]
    for r in [header] + rows:
        print("  ".join(c.ljust(w) for c, w in zip(r[:-1], widths)) + "  " + r[-1])
    return 0
