"""Figures and summary.md of the control study (`studies.control`), drawn from its tables alone.

:func:`render` takes the tables of :func:`studies.control.make_tables` (or the CSVs read back by
:func:`read_tables`) and the config, and writes

- ``figure_<problem>``: rows :data:`CURVES` (regret, critic error, action gap; log axes), columns
  Δt: PPO critics (π_k solid, their mean action μ_k dotted in the regret row) and the model-based
  learner (markers), geometric means with 95 % log-scale bands over seeds (``curves.csv``);
- ``summary.md``: the env steps to the regret threshold, the final values with each PPO critic
  against TD seed by seed (paired log-ratios of the regret and the critic error, Holm over the table's
  family: :func:`td_comparisons`, from the per-seed ``final.csv``) and the references.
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
from studies.runtime.stats import holm, paired_difference_interval, paired_log_ratio_interval

TABLES = ("curves", "final", "steps_to_threshold", "run_info", "references")
CURVES = (("regret", "regret (J* − J(π_k))/(J* − J_ref)"),
          ("critic_relative_onpolicy", "critic relative error vs V^{π_k} (on-policy)"),
          ("action_gap", "‖μ_k − a*‖ (on-policy RMS)"))
"""The quantities of the figures' rows: non-negative, drawn on log axes."""

ALPHA = 0.05
"""Family-wise level of the critics' comparisons with td (:func:`td_comparisons`)."""
COMPARED = (("regret", "regret π_k"), ("critic_relative_onpolicy", "critic rel. err"))
"""The final values compared with td (``final.csv`` columns, positive: compared as log-ratios)."""
PAIRING = ("seed k of every PPO critic shares seed k's keys with td's seed k (rl.ppo: fold_in(PRNGKey(seed), k) "
           "with the study's one seed; the sde preset differs between critics only in the critic loss and its β): "
           "the same actor and critic initialisation, the same initial env states and the same action-noise keys, "
           "and the same evaluation keys; so the seeds are paired")
"""Why the comparisons with td are paired (stated in summary.md)."""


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
            "and J/J* − 1 is the regret times a constant of the problem); ÷ td: each critic against td, paired by seed "
            "and Holm-corrected (the paragraph under the final values says how).", ""]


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


def _by_seed(final: Sequence[Mapping]) -> dict[tuple, dict[int, Mapping]]:
    """{(problem, env, critic): {seed: row}} of ``final.csv``."""
    out: dict[tuple, dict[int, Mapping]] = {}
    for r in final:
        out.setdefault((r["problem"], r["env"], r["critic"]), {})[int(r["seed"])] = r
    return out


def _pairs(mine: Mapping[int, Mapping], td: Mapping[int, Mapping], column: str) -> tuple[list[float], list[float]]:
    """The finite values of ``column`` of the seeds both runs have, paired by seed."""
    x, y = [], []
    for k in sorted(set(mine) & set(td)):
        a, b = float(mine[k][column]), float(td[k][column])
        if math.isfinite(a) and math.isfinite(b):
            x.append(a)
            y.append(b)
    return x, y


def td_comparisons(final: Sequence[Mapping], alpha: float = ALPHA) -> list[dict]:
    """Every PPO critic's run against td's on the same env, for each quantity of :data:`COMPARED`, seeds paired
    by seed (:data:`PAIRING`). A positive quantity: the ratio of geometric means over seeds,
    exp(mean_k log(x_k / td_k)), with the paired t interval of the log-ratios (``kind`` "ratio"); a quantity
    with a value ≤ 0 among the pairs (no logarithm): the paired difference mean_k(x_k − td_k) with its t
    interval (``kind`` "difference").

    The FAMILY is every comparison returned (m): intervals at Bonferroni's level 1 − α/m, ``p`` the paired
    t-test's raw p-value, ``p_holm`` Holm's adjusted one over the family. A run with fewer than 2 seeds paired
    with td's is not compared (and not in the family)."""
    runs = _by_seed(final)
    chosen = [(run, column) for run in runs if run[2] != "td" and run[2] not in LEARNERS
              and (run[0], run[1], "td") in runs for column, _ in COMPARED
              if len(_pairs(runs[run], runs[(run[0], run[1], "td")], column)[0]) >= 2]
    m = len(chosen)
    out = []
    for run, column in chosen:
        x, y = _pairs(runs[run], runs[(run[0], run[1], "td")], column)
        positive = min(x + y) > 0
        iv = (paired_log_ratio_interval if positive else paired_difference_interval)(x, y, 1 - alpha, family_size=m)
        out.append({"problem": run[0], "env": run[1], "critic": run[2], "quantity": column,
                    "kind": "ratio" if positive else "difference", "pairs": iv.n, "effect": iv.effect,
                    "low": iv.low, "high": iv.high, "level": iv.level, "p": iv.p, "family": m})
    for row, q in zip(out, holm([row["p"] for row in out])):
        row["p_holm"] = float(q)
    return out


def _comparison_text(c: Mapping | None) -> str:
    """``ratio [low, high], p_Holm`` (a difference: ``Δ ...``), "—" without a comparison."""
    if c is None:
        return "—"
    p = "—" if not math.isfinite(c["p_holm"]) else format_value(c["p_holm"], 2)
    if c["kind"] == "ratio":
        body = f"{format_value(c['effect'], 3)} [{format_value(c['low'], 3)}, {format_value(c['high'], 3)}]"
    else:
        body = f"Δ {_signed(c['effect'])} [{_signed(c['low'])}, {_signed(c['high'])}]"
    return f"{body}, p_Holm {p}"


def _final_line(run: tuple, s: Mapping, compared: Mapping, info: Mapping) -> str:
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
    cells += [_comparison_text(compared.get((run, c))) for c, _ in COMPARED]
    return f"| {problem} | {env} | {critic} | " + " | ".join(cells) + " |"


def _comparison_note(comparisons: Sequence[Mapping]) -> list[str]:
    """How the ÷ td columns are made, their family, and which comparisons Holm keeps."""
    if not comparisons:
        return []
    m = comparisons[0]["family"]
    critics = list(dict.fromkeys(c["critic"] for c in comparisons))
    envs = list(dict.fromkeys(c["env"] for c in comparisons))
    names = dict(COMPARED)
    kept = [c for c in comparisons if c["p_holm"] < ALPHA]
    lines = ["", f"÷ td: each PPO critic against td on the same env, paired by seed: {PAIRING}. Ratio of geometric "
             "means over seeds, critic / td (below 1: lower than td's), with the paired t interval of the "
             "log-ratios mapped back by exp (the regret ratio is also that of J/J* − 1: the same constant of the "
             "problem scales both); a quantity with a value ≤ 0 among the pairs is a paired difference instead "
             f"(Δ). Intervals at the Bonferroni level 1 − {ALPHA:g}/{m}, p-values Holm-adjusted over the family: "
             f"the {m} comparisons of this table ({len(critics)} critics ({', '.join(critics)}) × {len(envs)} envs "
             f"× {{{', '.join(names[q] for q in dict.fromkeys(c['quantity'] for c in comparisons))}}}, where td "
             f"and the critic both have seeds). p_Holm < {ALPHA:g} (family-wise) in {len(kept)} of {m}"
             + (": " + "; ".join(f"{c['critic']} on {c['env']}, {names[c['quantity']]} {_comparison_text(c)}"
                                 for c in kept) if kept else "") + "."]
    return lines


def _final_section(tables: Mapping) -> list[str]:
    lines = ["", "## Final values", "",
             "| problem | env | learner | J/J* | regret π_k | regret μ_k | exploration regret | critic rel. err "
             "(on-policy) | centred | H¹ | action gap | (J_env − J)/|J| | eval. overhead | regret π_k ÷ td | "
             "rel. err ÷ td |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    per_seed = _per_seed(tables["final"])
    comparisons = td_comparisons(tables["final"])
    compared = {((c["problem"], c["env"], c["critic"]), c["quantity"]): c for c in comparisons}
    info = {(r["problem"], r["env"], r["critic"]): r for r in tables.get("run_info", ())}
    for run, s in per_seed.items():
        lines.append(_final_line(run, s, compared, info.get(run, {})))
    return lines + _comparison_note(comparisons)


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


__all__ = ["ALPHA", "COMPARED", "CURVES", "PAIRING", "TABLES", "figure", "markdown", "read_tables", "render",
           "td_comparisons"]
