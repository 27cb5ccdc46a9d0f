"""Study: how close do model-free critics (TD, naive-dTD, dTD, β-dTD) get to the exact V^π?

For each problem the learned value (rl.evaluation.fit_value, Algorithm 1) is compared with the
exact value in relative L²: ‖V_θ − V^π‖/‖V^π‖ on a dense tensor grid (the trapezoid-free mean
over equally spaced points, i.e. a midpoint-type quadrature of the box),

- linear-quadratic problems (``spec.lq`` present): V^π = the whole-space closed form sᵀPs + c,
  compared on the INNER HALF of the box, where the reflecting walls do not matter (DESIGN.md §3);
- other problems: V^π = the P2 FEM solution on the box (pde_solvers.solve_fem), whole box.

Besides the relative error, the *centred* error ‖(V_θ − mean V_θ) − (V^π − mean V^π)‖/‖V^π‖ is
reported: dTD's prediction has no V(s) term, so it cannot learn the constant part of V, and the
centred error separates that from the shape.

Sweeps (each at the reference values of the others): Δt (10⁻¹ … 10⁻³), noise level c (D → c²D),
β of β-dTD, and the number of transitions (paths). Every cell is ``seeds`` independent seeds,
vmapped in one jitted program; intervals are two-sided 95 % Student-t intervals over seeds, and
dTD-vs-TD differences use Welch intervals (studies.stats).

Outputs in ``out_dir``: config.json, results.csv (one row per seed), summary.csv (one row per cell
with mean and interval), figures (PNG + PDF) error_vs_dt_<problem>, error_vs_noise_<problem>,
error_vs_beta_<problem>, error_vs_samples_<problem>, value_<problem>, and summary.md.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

LOSSES = ("td", "naive-dtd", "dtd", "beta-dtd", "beta-naive-dtd")


@dataclass(frozen=True)
class ValueErrorConfig:
    """Configuration of the value-error study (field by field)."""

    problems: tuple[str, ...] = ("ou1d", "doublewell1d")
    """Registered problem names (hjb_toolkit.problems)."""
    losses: tuple[str, ...] = ("td", "naive-dtd", "dtd", "beta-dtd")
    """Critic losses compared in every sweep but the β sweep."""
    beta: float = 0.5
    """β of the β-losses outside the β sweep."""
    dts: tuple[float, ...] = (0.1, 0.03, 0.01, 0.003, 0.001)
    """The Δt sweep."""
    dt: float = 0.01
    """Reference Δt of the noise, β and transitions sweeps."""
    noise_levels: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0)
    """Noise sweep: D → c²D on the same box (c = 1 is the registered problem)."""
    betas: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    """The β sweep (β-dTD)."""
    n_paths_sweep: tuple[int, ...] = (100, 300, 1000, 3000)
    """Transitions sweep: number of paths (× n_steps transitions each)."""
    seeds: int = 5
    """Independent seeds per cell (≥ 2 for an interval; ≥ 5 for the full study)."""
    n_paths: int = 1000
    """Paths per fit (reference)."""
    n_steps: int = 100
    """Steps per path."""
    n_updates: int = 6000
    """Adam updates per fit."""
    batch_size: int = 512
    learning_rate: float = 3e-3
    hidden: tuple[int, ...] = (64, 64)
    grid_points: int = 401
    """Evaluation points per axis (tensor grid)."""
    fem_cells: int = 400
    """FEM cells per axis for the exact value (P2)."""
    sweeps: tuple[str, ...] = ("dt", "noise", "beta", "samples")
    """Which sweeps to run."""

    def __post_init__(self):
        from hjb_toolkit import problems as _problems
        from hjb_toolkit.simulate import check_dt

        for p in self.problems:
            if p not in _problems.names():
                raise ValueError(f"unknown problem {p!r}; valid names: {', '.join(_problems.names())}")
        for l in self.losses:
            if l not in LOSSES:
                raise ValueError(f"unknown loss {l!r}; valid names: {', '.join(LOSSES)}")
        for d in (*self.dts, self.dt):
            check_dt(d)
        for b in (*self.betas, self.beta):
            if not (math.isfinite(b) and 0.0 <= b <= 1.0):
                raise ValueError(f"beta must be in [0, 1], got {b!r}")
        for c in self.noise_levels:
            if not (math.isfinite(c) and c > 0):
                raise ValueError(f"noise levels must be finite and > 0, got {c!r}")
        for name in ("seeds", "n_paths", "n_steps", "n_updates", "batch_size", "grid_points", "fem_cells"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if any((not isinstance(n, (int, np.integer))) or n < 1 for n in self.n_paths_sweep):
            raise ValueError(f"n_paths_sweep must hold integers >= 1 (number of paths), got {self.n_paths_sweep}")
        bad = set(self.sweeps) - {"dt", "noise", "beta", "samples"}
        if bad:
            raise ValueError(f"unknown sweep(s) {sorted(bad)}; valid: dt, noise, beta, samples")

    @classmethod
    def quick(cls, **overrides) -> "ValueErrorConfig":
        """A CI preset (≈ 1–2 min on 2 cores): ou1d, TD/dTD/β-dTD, two Δt, three seeds, short fits,
        no β sweep (β-dTD at β = 0.5 is in the other sweeps)."""
        kw = dict(problems=("ou1d",), losses=("td", "dtd", "beta-dtd"), dts=(0.1, 0.01), dt=0.01,
                  noise_levels=(0.5, 1.0), betas=(0.0, 1.0), n_paths_sweep=(100, 400), seeds=3,
                  n_paths=400, n_steps=50, n_updates=600, batch_size=256, learning_rate=1e-2,
                  hidden=(32, 32), grid_points=201, fem_cells=200, sweeps=("dt", "noise", "samples"))
        kw.update(overrides)
        return cls(**kw)


# ----------------------------------------------------------------------------- exact values

@dataclass
class Reference:
    """The problem at one noise level, its exact value and where the error is measured."""

    problem: object
    exact: Callable[[np.ndarray], np.ndarray]
    points: np.ndarray
    method: str  # "lq closed form (inner half)" | "fem P2 (box)"


def _reference(spec, noise: float, cells: int, grid_points: int) -> Reference:
    """The registered problem with D → c²D, and its exact value. (Training uses the registered
    problem with the simulator's noise multiplier c, which is the same dynamics.)"""
    base = spec.make()
    if spec.lq is not None:
        from hjb_toolkit import LinearQuadraticProblem

        lq = spec.lq
        lq_c = LinearQuadraticProblem(lq.A, lq.B, lq.K, noise * lq.sigma, lq.action_cov, lq.Q, lq.R, lq.discount_rate)
        return Reference(base, lq_c.value, base.domain.shrink(0.5).grid(grid_points), "lq closed form (inner half)")
    problem = base
    if noise != 1.0:
        d0 = base.diffusion
        problem = base.replace(diffusion=lambda s: noise**2 * d0(s), name=f"{spec.name}@noise{noise:g}")
    try:
        from pde_solvers import solve_fem
    except ImportError as e:  # the ground-truth package is a sibling; say what is missing
        raise RuntimeError(f"the exact value of {spec.name!r} needs pde_solvers.solve_fem: {e}") from None
    sol = solve_fem(problem, cells, order=2)
    return Reference(base, sol, base.domain.grid(grid_points), "fem P2 (box)")


def _errors(value, ref: Reference) -> tuple[float, float]:
    v = np.asarray(value(ref.points), np.float64)
    e = np.asarray(ref.exact(ref.points), np.float64)
    norm = np.sqrt(np.mean(e**2))
    rel = float(np.sqrt(np.mean((v - e) ** 2)) / norm)
    centred = float(np.sqrt(np.mean(((v - v.mean()) - (e - e.mean())) ** 2)) / norm)
    return rel, centred


# ----------------------------------------------------------------------------- the study

def _cells(config: ValueErrorConfig) -> list[dict]:
    """Every (problem, sweep, loss, β, Δt, noise, n_paths) cell, deduplicated across sweeps."""
    cells = []
    for prob in config.problems:
        base = dict(problem=prob, dt=config.dt, noise=1.0, n_paths=config.n_paths)

        def with_beta(loss):
            return config.beta if loss.startswith("beta-") else None

        if "dt" in config.sweeps:
            cells += [dict(base, sweep="dt", loss=l, beta=with_beta(l), dt=d) for d in config.dts for l in config.losses]
        if "noise" in config.sweeps:
            cells += [dict(base, sweep="noise", loss=l, beta=with_beta(l), noise=c)
                      for c in config.noise_levels for l in config.losses]
        if "beta" in config.sweeps:
            cells += [dict(base, sweep="beta", loss="beta-dtd", beta=b) for b in config.betas]
        if "samples" in config.sweeps:
            cells += [dict(base, sweep="samples", loss=l, beta=with_beta(l), n_paths=n)
                      for n in config.n_paths_sweep for l in config.losses]
    return cells


def _key(cell: dict) -> tuple:
    return (cell["problem"], cell["loss"], cell["beta"], cell["dt"], cell["noise"], cell["n_paths"])


def run_study(config: ValueErrorConfig, out_dir: str | Path, progress: Callable[[str], None] | None = print) -> dict:
    """Run the study; returns {"rows": per-seed rows, "summary": per-cell rows, "files": [...]}."""
    from hjb_toolkit import problems
    from rl.evaluation import Cell, FitConfig, fit_grid
    from hjb_toolkit import io

    from studies import outdir

    out = outdir.claim(out_dir, "value-error", asdict(config))
    t_start = time.perf_counter()
    refs: dict[tuple, Reference] = {}
    fits: dict[tuple, list] = {}
    rows: list[dict] = []
    cells = _cells(config)
    unique = list(dict.fromkeys(_key(c) for c in cells))
    groups: dict[tuple, list[tuple]] = {}
    for key in unique:  # one compiled, vmapped program per (problem, loss, β)
        groups.setdefault(key[:3], []).append(key)
    seeds = list(range(config.seeds))
    max_paths = max((config.n_paths, *config.n_paths_sweep))
    fc = FitConfig(n_paths=max_paths, n_steps=config.n_steps, n_updates=config.n_updates,
                   batch_size=config.batch_size, learning_rate=config.learning_rate, hidden=config.hidden,
                   log_every=min(200, config.n_updates))
    for g, ((prob, loss, beta), keys) in enumerate(groups.items()):
        for key in keys:
            if (prob, key[4]) not in refs:
                refs[(prob, key[4])] = _reference(problems.spec(prob), key[4], config.fem_cells, config.grid_points)
        problem = refs[(prob, keys[0][4])].problem
        grid = [Cell(dt=k[3], noise=k[4], n_paths=k[5]) for k in keys]
        t0 = time.perf_counter()
        results = fit_grid(problem, loss, grid, beta=beta, seeds=seeds, config=fc)
        seconds = time.perf_counter() - t0
        for key, res in zip(keys, results):
            fits[key] = res
            ref = refs[(prob, key[4])]
            for r in res:
                rel, centred = _errors(r.value, ref)
                rows.append(dict(problem=prob, loss=loss, beta=beta if beta is not None else "", dt=key[3],
                                 noise=key[4], n_paths=key[5], n_transitions=key[5] * config.n_steps, seed=r.seed,
                                 relative_l2_error=rel, centred_l2_error=centred,
                                 final_loss=float(r.history["loss"][-1]),
                                 seconds_per_fit=seconds / (len(keys) * len(seeds)), exact=ref.method))
        if progress:
            progress(f"[{g + 1}/{len(groups)}] {prob} {loss}{'' if beta is None else f' β={beta:g}'}: "
                     f"{len(keys)} settings × {len(seeds)} seeds in {seconds:.1f} s")
    io.write_csv(out / "results.csv", rows)
    summary = _summarise(cells, rows)
    io.write_csv(out / "summary.csv", summary)
    files = _figures(config, summary, fits, refs, out)
    text = _markdown(config, summary, rows, time.perf_counter() - t_start)
    io.write_text(out / "summary.md", text)
    return {"rows": rows, "summary": summary, "files": files}


def _summarise(cells: list[dict], rows: list[dict]) -> list[dict]:
    from studies.stats import mean_interval

    by_key: dict[tuple, list[dict]] = {}
    for r in rows:
        by_key.setdefault((r["problem"], r["loss"], r["beta"] if r["beta"] != "" else None, r["dt"], r["noise"],
                           r["n_paths"]), []).append(r)
    out = []
    for c in cells:
        rs = by_key[_key(c)]
        rel = mean_interval([r["relative_l2_error"] for r in rs])
        cen = mean_interval([r["centred_l2_error"] for r in rs])
        out.append(dict(problem=c["problem"], sweep=c["sweep"], loss=c["loss"],
                        beta=c["beta"] if c["beta"] is not None else "", dt=c["dt"], noise=c["noise"],
                        n_paths=c["n_paths"], n_transitions=rs[0]["n_transitions"], n_seeds=rel.n,
                        error_mean=rel.mean, error_low=rel.low, error_high=rel.high,
                        centred_mean=cen.mean, centred_low=cen.low, centred_high=cen.high))
    return out


def _label(row) -> str:
    return row["loss"] if row["beta"] == "" else f"{row['loss']} (β={row['beta']:g})"


_SWEEP_AXIS = {"dt": ("dt", "Δt", True), "noise": ("noise", "noise level c (D → c²D)", True),
               "beta": ("beta", "β", False), "samples": ("n_transitions", "transitions", True)}


def _figures(config, summary, fits, refs, out: Path) -> list[Path]:
    import matplotlib.pyplot as plt

    from hjb_toolkit.io import save_figure
    from studies.figures import plot_value

    written = []
    for prob in config.problems:
        for sweep in config.sweeps:
            rows = [r for r in summary if r["problem"] == prob and r["sweep"] == sweep]
            if not rows:
                continue
            xkey, xlabel, logx = _SWEEP_AXIS[sweep]
            fig, ax = plt.subplots(figsize=(5.5, 4))
            for label in dict.fromkeys(_label(r) if sweep != "beta" else r["loss"] for r in rows):
                rs = [r for r in rows if (_label(r) if sweep != "beta" else r["loss"]) == label]
                x = np.array([r[xkey] for r in rs], float)
                y = np.array([r["error_mean"] for r in rs])
                lo = np.array([r["error_low"] for r in rs])
                hi = np.array([r["error_high"] for r in rs])
                order = np.argsort(x)
                ax.errorbar(x[order], y[order], yerr=[(y - lo)[order], (hi - y)[order]], marker="o", capsize=3,
                            label=label)
            if logx:
                ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("relative L² error")
            ax.set_title(f"{prob}: error vs {xlabel} (95 % CI, {config.seeds} seeds)")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
            stem = {"dt": "error_vs_dt", "noise": "error_vs_noise", "beta": "error_vs_beta",
                    "samples": "error_vs_samples"}[sweep]
            written += save_figure(fig, out / f"{stem}_{prob}")
        # Learned against exact V at the reference cell, seed 0, one curve per loss.
        ref = refs.get((prob, 1.0))
        if ref is not None:
            fns = {f"exact ({ref.method})": ref.exact}
            for loss in config.losses:
                beta = config.beta if loss.startswith("beta-") else None
                key = (prob, loss, beta, config.dt, 1.0, config.n_paths)
                if key in fits:
                    fns[loss if beta is None else f"{loss} (β={beta:g})"] = fits[key][0].value
            domain = ref.problem.domain
            if "inner half" in ref.method:
                domain = domain.shrink(0.5)
            written += plot_value(fns, domain, out / f"value_{prob}", title=f"{prob}: learned vs exact V (Δt={config.dt:g}, seed 0)") or []
    return [Path(p) for p in written]


def _fmt(m, lo, hi) -> str:
    return f"{m:.3g} [{lo:.3g}, {hi:.3g}]"


def _markdown(config, summary, rows, seconds: float) -> str:
    from studies.stats import difference_interval

    lines = ["# Value-error study: learned critics against the exact V^π", "",
             f"Relative L² error ‖V_θ − V^π‖/‖V^π‖ (mean over {config.seeds} seeds, 95 % t-interval in brackets); "
             "LQ problems against the closed form on the inner half of the box, others against P2 FEM on the box. "
             f"Fits: {config.n_updates} Adam updates, batch {config.batch_size}, {config.n_paths} paths × "
             f"{config.n_steps} steps (reference), MLP {config.hidden} tanh. Total {seconds:.0f} s.", ""]
    for prob in config.problems:
        for sweep in config.sweeps:
            rs = [r for r in summary if r["problem"] == prob and r["sweep"] == sweep]
            if not rs:
                continue
            xkey, xlabel, _ = _SWEEP_AXIS[sweep]
            labels = list(dict.fromkeys(_label(r) for r in rs))
            xs = list(dict.fromkeys(r[xkey] for r in rs))
            lines += [f"## {prob}: {xlabel} sweep", "", "| " + xlabel + " | " + " | ".join(labels) + " |",
                      "|---:|" + "---:|" * len(labels)]
            for x in xs:
                cells = []
                for lab in labels:
                    m = [r for r in rs if r[xkey] == x and _label(r) == lab]
                    cells.append(_fmt(m[0]["error_mean"], m[0]["error_low"], m[0]["error_high"]) if m else "")
                lines.append(f"| {x:g} | " + " | ".join(cells) + " |")
            lines.append("")
            if sweep != "beta":
                lines += ["Centred error (constant part removed):", "",
                          "| " + xlabel + " | " + " | ".join(labels) + " |", "|---:|" + "---:|" * len(labels)]
                for x in xs:
                    cells = []
                    for lab in labels:
                        m = [r for r in rs if r[xkey] == x and _label(r) == lab]
                        cells.append(_fmt(m[0]["centred_mean"], m[0]["centred_low"], m[0]["centred_high"]) if m else "")
                    lines.append(f"| {x:g} | " + " | ".join(cells) + " |")
                lines.append("")
    # Where does dTD (or β-dTD, naive-dTD) beat TD? Welch intervals of the difference per cell.
    lines += ["## Where does a dTD variant beat TD?", "",
              "Difference of mean relative L² error (variant − TD), 95 % Welch interval; "
              "'better' / 'worse' when the interval excludes 0, else 'no difference resolved'.", "",
              "| problem | sweep | setting | variant | variant − TD | verdict |", "|---|---|---|---|---:|---|"]
    tally = {"better": 0, "worse": 0, "no difference resolved": 0}
    seen = set()
    for r in summary:
        if r["loss"] == "td" or r["sweep"] == "beta":
            continue
        k = (r["problem"], r["loss"], r["beta"], r["dt"], r["noise"], r["n_paths"])
        if k in seen:
            continue
        seen.add(k)

        def errs(loss, beta):
            return [x["relative_l2_error"] for x in rows if x["problem"] == r["problem"] and x["loss"] == loss
                    and x["beta"] == beta and x["dt"] == r["dt"] and x["noise"] == r["noise"]
                    and x["n_paths"] == r["n_paths"]]

        td = errs("td", "")
        if not td:
            continue
        d = difference_interval(errs(r["loss"], r["beta"]), td)
        verdict = "better" if d.high < 0 else "worse" if d.low > 0 else "no difference resolved"
        tally[verdict] += 1
        setting = f"Δt={r['dt']:g}, noise={r['noise']:g}, paths={r['n_paths']}"
        lines.append(f"| {r['problem']} | {r['sweep']} | {setting} | {_label(r)} | {_fmt(d.mean, d.low, d.high)} | {verdict} |")
    lines += ["", f"Verdicts over all compared cells: {tally['better']} better, {tally['worse']} worse, "
              f"{tally['no difference resolved']} not resolved.", ""]
    return "\n".join(lines)


__all__ = ["LOSSES", "Reference", "ValueErrorConfig", "run_study"]
