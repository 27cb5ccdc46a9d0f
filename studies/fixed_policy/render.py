"""The fixed-policy study's figure and summary.md, from its tables only (studies.fixed_policy.tables).

- ``error_vs_noise.png``: the geometric-mean relative L² error against the noise η, one panel per env,
  one colour per critic, solid at the critic's own Table-3 settings and dashed at TD's, with the
  log-scale t intervals over seeds as error bars (Brax: the Monte-Carlo floor as a grey line);
- ``summary.md``: the headline, the verdict per env and noise (β-dTD at its own settings), every paired
  comparison with its Holm-corrected p and Bonferroni interval, the power analysis and the references.
"""

from __future__ import annotations

import math
from pathlib import Path

from hjb_toolkit.io import save_figure
from studies.fixed_policy.config import CRITICS
from studies.fixed_policy.tables import ALPHA, headline
from studies.runtime.contract import format_value


def _plt():
    from studies.runtime.figures import pyplot

    return pyplot()


def _error_vs_noise(summary, reference, out: Path) -> list[Path]:
    if not summary:
        return []
    plt = _plt()
    envs = list(dict.fromkeys(r["env"] for r in summary))
    fig, axes = plt.subplots(1, len(envs), figsize=(4.0 * len(envs), 3.4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        rs = [r for r in summary if r["env"] == env]
        for critic in CRITICS:
            for settings, style in (("own", "-"), ("td", "--")):
                ms = sorted((r for r in rs if r["critic"] == critic and r["settings"] == settings
                             and math.isfinite(r["relative_error_gmean"])), key=lambda r: r["noise"])
                if not ms:
                    continue
                x = [r["noise"] for r in ms]
                y = [r["relative_error_gmean"] for r in ms]
                lo = [max(0.0, a - r["relative_error_low"]) for a, r in zip(y, ms)]
                hi = [max(0.0, r["relative_error_high"] - a) for a, r in zip(y, ms)]
                label = critic if critic == "td" else f"{critic} ({settings})"
                ax.errorbar(x, y, yerr=[lo, hi], ls=style, marker="o", ms=3, capsize=2, label=label,
                            color=f"C{CRITICS.index(critic)}")
        floor = sorted((r for r in reference if r["env"] == env and "mc_floor_relative" in r), key=lambda r: r["noise"])
        if floor:
            ax.plot([r["noise"] for r in floor], [r["mc_floor_relative"] for r in floor], color="0.5", lw=1,
                    label="MC floor (relative)")
        ax.set_yscale("log")
        ax.set_xlabel("process noise η")
        ax.set_title(env, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("relative L2 error vs V^π (geo mean)")
    axes[0][-1].legend(fontsize=6)
    fig.tight_layout()
    return save_figure(fig, out / "error_vs_noise")


def _table(rows, cols) -> list[str]:
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(format_value(r.get(c), 3) if not isinstance(r.get(c), str) else r[c]
                                       for c in cols) + " |")
    return lines


def _summary_md(tables, out: Path, settings: dict) -> None:
    paired = tables.get("paired", [])
    lines = ["# Critics at a fixed policy (hjbtk study fixed-policy)", ""]
    lines += [f"- {k}: {format_value(v)}" for k, v in headline(tables).items()]
    lines += ["", f"{settings.get('computed')} cells computed, {settings.get('skipped')} finished earlier, "
                  f"{format_value(settings.get('seconds'), 3)} s."]
    for c in tables.get("coverage", []):
        lines.append(f"Cells finished: {c['finished']} of {c['planned']}" +
                     (f"; not run: {c['missing']}." if c["missing"] else "."))
    lines.append("")
    lines += ["## Verdict per env and noise: β-dTD (own Table-3 settings) against TD", "",
              "Ratio of geometric means of the relative L2 error (β-dTD / TD) over paired seeds; the interval is "
              f"the paired t interval on the log-ratios at the Bonferroni level of the family; the verdict uses "
              f"Holm's adjusted p ≤ {ALPHA} over the family (every β critic × settings × noise of the env).", ""]
    main = [r for r in paired if r["critic"] == "beta-dtd" and r["settings"] == "own"]
    lines += _table(main, ["env", "noise", "pairs", "ratio", "ratio_low", "ratio_high", "p_holm", "family_size",
                           "verdict"])
    lines += ["", "## Every paired comparison", ""]
    lines += _table(paired, ["env", "noise", "critic", "settings", "ratio", "ratio_low", "ratio_high",
                             "rmse_ratio", "centred_ratio", "p", "p_holm", "verdict"])
    lines += ["", "## Errors (geometric mean over seeds)", ""]
    lines += _table(tables.get("summary", []), ["env", "noise", "critic", "settings", "seeds", "relative_error_gmean",
                                                "relative_error_low", "relative_error_high", "rmse_mean",
                                                "mc_floor_rmse"])
    lines += ["", "## Power (paired t, 10 % ratio, Bonferroni level of the family, power 0.8)", ""]
    lines += _table(tables.get("power", []), ["env", "log_ratio_sd_median", "alpha", "seeds_needed", "seeds_used"])
    lines += ["", "## References", ""]
    lines += _table(tables.get("reference", []), ["env", "noise", "reference", "states", "value_rms", "rollouts",
                                                  "horizon", "mc_floor_rmse", "mc_floor_relative", "noise_shift",
                                                  "chain_relative_gap"])
    (out / "summary.md").write_text("\n".join(lines) + "\n")


def render(tables, out, config=None, *, seconds=None, computed=None, skipped=None) -> list[Path]:
    """The figure (PNG and PDF) and summary.md into ``out`` from the tables (module docstring)."""
    out = Path(out)
    figs = _error_vs_noise(tables.get("summary", []), tables.get("reference", []), out)
    _summary_md(tables, out, dict(seconds=seconds if seconds is not None else math.nan, computed=computed,
                                  skipped=skipped))
    return [f for f in figs if str(f).endswith(".png")]


__all__ = ["render"]
