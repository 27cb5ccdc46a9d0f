"""Figures and summary.md of the control study (`studies.control`), drawn from its tables alone.

:func:`render` takes the tables of :func:`studies.control.make_tables` (or the CSVs read back by
:func:`read_tables`) and the config, and writes

- ``figure_<problem>``: rows :data:`CURVES` (regret, critic error, action gap; log axes), columns
  Δt: PPO critics (π_k solid, their mean action μ_k dotted in the regret row) and the model-based
  learner (markers), geometric means with 95 % log-scale bands over seeds (``curves.csv``);
- ``summary.md``: the env steps to the regret threshold, the final values with Welch differences
  against TD (from the per-seed ``final.csv``) and the references.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from hjb_toolkit.io import save_figure, write_text
from rl import sde_env
from studies.control.config import BASELINE, LEARNERS
from studies.control.tables import format_log, format_ratio
from studies.runtime.contract import format_value
from studies.runtime.rungrid import FINAL_FRACTION, mean_text, read_table
from studies.runtime.stats import difference_interval

TABLES = ("curves", "final", "steps_to_threshold", "run_info", "references")
CURVES = (("regret", "regret (J* − J(π_k))/(J* − J_ref)"),
          ("critic_relative_onpolicy", "critic relative error vs V^{π_k} (on-policy)"),
          ("action_gap", "‖μ_k − a*‖ (on-policy RMS)"))
"""The quantities of the figures' rows: non-negative, drawn on log axes."""


def read_tables(out: str | Path) -> dict[str, list[dict]]:
    """The tables of a finished study folder (those it has)."""
    return {name: read_table(Path(out) / f"{name}.csv") for name in TABLES if (Path(out) / f"{name}.csv").is_file()}


def _series(rows: Sequence[Mapping], run: tuple, quantity: str) -> tuple[np.ndarray, ...]:
    pts = [r for r in rows if (r["env"], r["critic"]) == run and r["quantity"] == quantity]
    return tuple(np.asarray([float(r[k]) for r in pts]) for k in ("x", "centre", "low", "high"))


def _panel(ax, rows: Sequence[Mapping], env: str, critics: Sequence[str], colours: dict, title: str,
           quantity: str) -> None:
    for critic in critics:
        x, centre, lo, hi = _series(rows, (env, critic), quantity)
        if not x.size:
            continue
        learned = critic in LEARNERS
        ax.plot(x, centre, color=colours[critic], label=critic, **(dict(marker="o", ms=4) if learned else {}))
        ax.fill_between(x, lo, hi, color=colours[critic], alpha=0.2)
        if quantity == "regret" and not learned:
            x_mean, c_mean = _series(rows, (env, critic), "regret_mean")[:2]
            ax.plot(x_mean, c_mean, color=colours[critic], ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"{title}, Δt = {sde_env.parse_name(env)[1]:g}", fontsize=8)
        ax.set_xlabel("environment steps (per seed)")


def figure(curves: Sequence[Mapping], problem: str, threshold: float, stem: Path) -> list[Path]:
    """Rows: :data:`CURVES`; columns: Δt (module doc)."""
    rows = [r for r in curves if r["problem"] == problem]
    envs = list(dict.fromkeys(r["env"] for r in rows))
    critics = list(dict.fromkeys(r["critic"] for r in rows))
    colours = {c: f"C{j % 10}" for j, c in enumerate(critics)}
    fig = Figure(figsize=(4.4 * len(envs), 3.3 * len(CURVES)))
    axes = np.asarray(fig.subplots(len(CURVES), len(envs), squeeze=False))
    for col, env in enumerate(envs):
        for row, (name, title) in enumerate(CURVES):
            _panel(axes[row, col], rows, env, critics, colours, title, name)
        axes[0, col].axhline(threshold, color="k", lw=0.8, ls="--")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{problem}: PPO (solid: π_k; dotted: its mean action) and model-based control; geometric means, "
                 f"95 % log-scale bands over seeds; dashed: regret {format_value(threshold)}", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, stem)


# ----------------------------------------------------------------------------- summary.md

def _steps(v) -> str:
    return "> budget" if not math.isfinite(float(v)) else format_value(int(v))


def _log_text(values) -> str:
    return format_log(np.asarray(values, float))


def _learner_text(config) -> str:
    if config.learner is None:
        return ""
    facts = {"model-based": "data from the registry's hand-tuned PD controller plus N(0, "
                            f"{format_value(config.learner.behaviour_std)}²) exploration noise, the reward rate "
                            "given exactly",
             "model-based-ppo-data": f"data = PPO's own first N env steps (the {config.learner.ppo_critic} run's "
                                     "rollouts, replayed with its keys), the reward rate given exactly",
             "model-based-fitted-reward": "the PD-plus-noise data, the reward rate fitted from the data "
                                          f"(polynomial of degree {config.learner.reward_degree} in (s, u))"}
    return (f"Model-based learners (fit μ̂, D̂ from N env steps, solve the fitted HJB, run the feedback): budgets "
            f"{', '.join(str(b) for b in config.learner.budgets)} env steps, nested (one data stream per seed, "
            "budget N its first N steps); "
            + "; ".join(f"{name}: {facts.get(name, name)}" for name in config.learner.variants if name in LEARNERS)
            + ". ")


def _intro(config) -> list[str]:
    return ["# Model-free against model-based control (hjbtk study control)", "",
            f"{config.seeds} seeds per run; PPO: {config.timesteps} environment steps per seed, exact evaluation "
            f"every {config.eval_every} PPO updates (FEM P1, {config.evaluation.cells} cells per axis). "
            + _learner_text(config)
            + "J* is the optimum of the problem the env poses (policy iteration on its box with its action "
            f"clipping); regret = (J* − J)/(J* − J_ref), J_ref the {BASELINE} policy (0 = optimal, 1 = no better "
            f"than no control). Final values: the last {int(100 * FINAL_FRACTION)} % of PPO's steps, the "
            "model-based learner's largest budget. Regrets, errors and gaps: geometric means with 95 % log-scale "
            "intervals over seeds; J/J*: 1 + the geometric mean of J/J* − 1 with its log-scale interval (J/J* ≥ 1, "
            "and J/J* − 1 is the regret times a constant of the problem); Δ vs td: Welch 95 % intervals.", ""]


def _threshold_section(config, hits: Sequence[Mapping]) -> list[str]:
    lines = [f"## Environment steps to reach a regret of {format_value(config.threshold)}", "",
             "Steps: the first evaluation after which the regret stays at or below the threshold at every later "
             "evaluation to the end of the run; first touch: the first evaluation at or below it (the curve may "
             "bounce back above). Median over seeds, percentile-bootstrap 95 % interval; '> budget': not reached "
             "within the run (censored). PPO: its stochastic policy π_k and its mean action μ_k run "
             "deterministically.", "",
             "| problem | env | learner | policy | steps (median) | 95 % interval | reached | per seed | first touch "
             "(median) | first touch per seed |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for h in hits:
        policy = "learned feedback" if h["critic"] in LEARNERS else ("π_k" if h["quantity"] == "regret" else "μ_k")
        touch = h.get("first_touch_median", math.nan)
        lines.append(f"| {h['problem']} | {h['env']} | {h['critic']} | {policy} | {_steps(h['median'])} | "
                     f"[{_steps(h['low'])}, {_steps(h['high'])}] | {h['reached']}/{h['seeds']} | {h['per_seed']} | "
                     f"{_steps(touch)} | {h.get('first_touch_per_seed', '')} |")
    return lines


def _per_seed(final: Sequence[Mapping]) -> dict[tuple, dict[str, list[float]]]:
    """{(problem, env, critic): {column: values over seeds}} of ``final.csv``."""
    out: dict[tuple, dict[str, list[float]]] = {}
    for r in final:
        cols = out.setdefault((r["problem"], r["env"], r["critic"]), {})
        for k, v in r.items():
            if k not in ("problem", "env", "critic", "seed"):
                cols.setdefault(k, []).append(float(v))
    return out


def _signed(v: float) -> str:
    return ("+" if v >= 0 else "") + format_value(float(v), 3)


def _delta(s: Mapping, td: Mapping | None, column: str) -> str:
    """The Welch interval of the run's per-seed ``column`` minus TD's ("—" without a TD run)."""
    if td is None:
        return "—"
    d = difference_interval(s[column], td[column])
    return f"{_signed(d.mean)} [{_signed(d.low)}, {_signed(d.high)}]"


def _final_line(run: tuple, s: Mapping, td: Mapping | None, info: Mapping) -> str:
    problem, env, critic = run
    if critic in LEARNERS:
        return (f"| {problem} | {env} | {critic} | {format_ratio(s['J_ratio'])} | {_log_text(s['regret'])} | "
                "— | — | — | — | — | — | — | — | — | — |")
    overhead = float(info.get("evaluation_overhead", math.nan))
    cells = [format_ratio(s["J_ratio"]), _log_text(s["regret"]), _log_text(s["regret_mean"]),
             format_value(float(info.get("exploration_regret", math.nan)), 3)]
    cells += [_log_text(s[c]) for c in ("critic_relative_onpolicy", "critic_centred_onpolicy", "critic_h1_onpolicy",
                                        "action_gap")]
    cells += [mean_text(s["dt_gap"]), f"{format_value(round(100 * overhead)) if math.isfinite(overhead) else 'nan'} %"]
    cells += [_delta(s, td, c) for c in ("J_ratio", "critic_relative_onpolicy")]
    return f"| {problem} | {env} | {critic} | " + " | ".join(cells) + " |"


def _final_section(tables: Mapping) -> list[str]:
    lines = ["", "## Final values", "",
             "| problem | env | learner | J/J* | regret π_k | regret μ_k | exploration regret | critic rel. err "
             "(on-policy) | centred | H¹ | action gap | (J_env − J)/|J| | eval. overhead | Δ J/J* vs td | "
             "Δ rel. err vs td |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    per_seed = _per_seed(tables["final"])
    info = {(r["problem"], r["env"], r["critic"]): r for r in tables.get("run_info", ())}
    for run, s in per_seed.items():
        td = per_seed.get((run[0], run[1], "td")) if run[2] != "td" else None
        lines.append(_final_line(run, s, td, info.get(run, {})))
    return lines


def _reference_section(tables: Mapping) -> list[str]:
    lines = ["", "## References", ""]
    for r in tables.get("references", ()):
        j_star, j_lqr = float(r["J_star"]), float(r["J_lqr"])
        lqr = (f"; whole-space LQR J {format_value(j_lqr, 5)} ({100 * (j_star / j_lqr - 1):+.3f} %), max |V* − V_LQR| "
               f"/ max |V_LQR| on the inner third {format_value(float(r['lqr_interior_gap']), 2)}"
               if math.isfinite(j_lqr) else "")
        lines.append(f"- {r['problem']}: J* {format_value(j_star, 5)} ({r['method']}), J_ref "
                     f"{format_value(float(r['J_ref']), 5)} ({r['baseline']}){lqr}.")
    return lines + ["", "(J_env − J)/|J| is the value of the chain the env runs at its Δt (Monte Carlo with a "
                    "martingale control variate, standard error in final.csv) against the continuous-time FEM value: "
                    "the Δt sweep shows it shrinking with Δt.", ""]


def markdown(tables: Mapping[str, Sequence[Mapping]], config) -> str:
    """summary.md from the tables and the config."""
    lines = (_intro(config) + _threshold_section(config, tables["steps_to_threshold"]) + _final_section(tables)
             + _reference_section(tables))
    return "\n".join(lines) + "\n"


def render(tables: Mapping[str, Sequence[Mapping]], out: str | Path, config, *, seconds: float | None = None,
           computed: int | None = None, skipped: int | None = None) -> list[Path]:
    """Write the figures and ``summary.md`` into ``out``; returns the figure paths. The contract's
    render signature (`studies.runtime.contract.Render`); the run's wall time and counts are not
    shown here (``run_info.csv`` has each run's)."""
    out = Path(out)
    figures: list[Path] = []
    for problem in config.problems:
        figures += figure(tables["curves"], problem, config.threshold, out / f"figure_{problem}")
    write_text(out / "summary.md", markdown(tables, config))
    return figures


__all__ = ["CURVES", "TABLES", "figure", "markdown", "read_tables", "render"]
