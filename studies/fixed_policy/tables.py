"""The fixed-policy study's tables (docs/DESIGN.md §4.4): from the per-seed rows of the cells.

- ``results``: one row per (env, noise, critic, settings, seed): relative L² error, RMSE (reward
  units), and on Brax the Monte-Carlo floor and the RMSE beyond it;
- ``summary``: per (env, noise, critic, settings): the geometric mean of the relative error over
  seeds (with its t interval on the logs), the mean RMSE, the seeds;
- ``paired``: per (env, noise, β critic, settings): the ratio of geometric means of the relative
  error, β critic / td, over the seeds (paired: seed k of both shares its transitions and its
  initialisation key), with its t interval on the log-ratios
  (``studies.runtime.stats.paired_log_ratio_interval``) at the Bonferroni level of the family, the
  raw p-value and Holm's adjusted one (``holm``) over the FAMILY: every comparison of the same env
  (β critics × settings × noise levels, on the relative error). ``verdict``: "β closer" / "TD
  closer" where Holm's p ≤ 0.05, else "not distinguished". Beside it, the same paired ratio (Bonferroni
  interval, not Holm-tested) of the RMSE and of the centred relative error (the shape of V, its level
  removed);
- ``power``: per env, the seeds a paired test needs (``seeds_for_power``) to detect a 10 % ratio
  at the family's Bonferroni level with power 0.8, from the median SD of the log-ratios;
- ``reference``: per (env, noise), what V^π is (exact or Monte Carlo, its floor).
"""

from __future__ import annotations

import math

import numpy as np

from studies.fixed_policy.config import FixedPolicyConfig

ALPHA = 0.05
"""Family-wise error rate of the verdicts (Holm)."""
EFFECT = 0.10
"""The ratio difference the power analysis is sized for (10 %: log 1.1)."""


def _key(r):
    return (r["env"], r["noise"], r["critic"], r["settings"])


def _groups(rows):
    out: dict = {}
    for r in rows:
        out.setdefault(_key(r), []).append(r)
    return out


def summary_rows(rows) -> list[dict]:
    from studies.runtime.stats import log_interval

    out = []
    for (env, noise, critic, settings), rs in _groups(rows).items():
        rel = np.array([r["relative_error"] for r in rs], np.float64)
        ok = rel[np.isfinite(rel) & (rel > 0)]
        iv = log_interval(ok) if ok.size else None
        out.append(dict(env=env, noise=noise, critic=critic, settings=settings, seeds=int(ok.size),
                        relative_error_gmean=iv.mean if iv else math.nan,
                        relative_error_low=iv.low if iv else math.nan, relative_error_high=iv.high if iv else math.nan,
                        rmse_mean=float(np.nanmean([r["rmse"] for r in rs])),
                        mc_floor_rmse=float(np.nanmean([r.get("mc_floor_rmse", math.nan) for r in rs])),
                        rmse_beyond_floor_mean=float(np.nanmean([r.get("rmse_beyond_floor", math.nan) for r in rs]))))
    return out


def family_name(env: str) -> str:
    return f"{env}: every β critic × settings × noise vs td (relative L2 error)"


def _ratio_or_nan(pairs, family_size: int):
    """paired_log_ratio_interval of the finite positive pairs, or NaNs where fewer than 2 are."""
    from studies.runtime.stats import Interval, paired_log_ratio_interval

    ok = [(a, b) for a, b in pairs if np.isfinite(a) and np.isfinite(b) and a > 0 and b > 0]
    if len(ok) < 2:
        return Interval(math.nan, math.nan, math.nan, len(ok))
    return paired_log_ratio_interval(*zip(*ok), family_size=family_size)


def paired_rows(rows) -> list[dict]:
    """The paired β-critic-vs-td comparisons (module doc), Holm-corrected within each env."""
    from studies.runtime.stats import holm, paired_log_ratio_interval

    groups = _groups(rows)
    comparisons = []
    for (env, noise, critic, settings), rs in groups.items():
        if critic == "td":
            continue
        ref = groups.get((env, noise, "td", "own"))
        if not ref:
            continue
        by_seed = {r["seed"]: r for r in ref}
        pairs = [(r["relative_error"], by_seed[r["seed"]]["relative_error"]) for r in rs if r["seed"] in by_seed]
        pairs_rmse = [(r["rmse"], by_seed[r["seed"]]["rmse"]) for r in rs if r["seed"] in by_seed]
        pairs_centred = [(r.get("relative_error_centred", math.nan),
                          by_seed[r["seed"]].get("relative_error_centred", math.nan)) for r in rs if r["seed"] in by_seed]
        comparisons.append(dict(env=env, noise=noise, critic=critic, settings=settings, pairs=pairs,
                                pairs_rmse=pairs_rmse, pairs_centred=pairs_centred))
    out = []
    for env in dict.fromkeys(c["env"] for c in comparisons):
        fam = [c for c in comparisons if c["env"] == env]
        m = len(fam)
        ivs = [paired_log_ratio_interval(*zip(*c["pairs"]), family_size=m) for c in fam]
        rmse_ivs = [paired_log_ratio_interval(*zip(*c["pairs_rmse"]), family_size=m) for c in fam]
        centred_ivs = [_ratio_or_nan(c["pairs_centred"], m) for c in fam]
        adjusted = holm([iv.p for iv in ivs])
        for c, iv, riv, civ, ph in zip(fam, ivs, rmse_ivs, centred_ivs, adjusted):
            a, b = (np.array(x, np.float64) for x in zip(*c["pairs"]))
            sd = float(np.nanstd(np.log(a) - np.log(b), ddof=1)) if len(a) > 1 else math.nan
            if ph <= ALPHA:
                verdict = "β closer" if iv.mean < 1 else "TD closer"
            else:
                verdict = "not distinguished"
            out.append(dict(env=env, noise=c["noise"], critic=c["critic"], settings=c["settings"], pairs=iv.n,
                            ratio=iv.mean, ratio_low=iv.low, ratio_high=iv.high, interval_level=iv.level,
                            p=iv.p, p_holm=float(ph), family=family_name(env), family_size=m,
                            log_ratio_sd=sd, rmse_ratio=riv.mean, rmse_ratio_low=riv.low, rmse_ratio_high=riv.high,
                            centred_ratio=civ.mean, centred_ratio_low=civ.low, centred_ratio_high=civ.high,
                            verdict=verdict))
    return out


def power_rows(paired) -> list[dict]:
    """Seeds a paired test needs per env (module doc). seeds_for_power is the two-sample t-test with
    per-arm SD σ; a paired test with SD σ_d of the differences has the noncentrality of the
    two-sample one at σ = σ_d/√2 (its 2n − 2 degrees of freedom instead of n − 1 make this a slight
    underestimate at small n)."""
    from studies.runtime.stats import seeds_for_power

    out = []
    for env in dict.fromkeys(r["env"] for r in paired):
        rs = [r for r in paired if r["env"] == env and np.isfinite(r["log_ratio_sd"]) and r["log_ratio_sd"] > 0]
        if not rs:
            continue
        sd = float(np.median([r["log_ratio_sd"] for r in rs]))
        m = rs[0]["family_size"]
        n = seeds_for_power(sd / math.sqrt(2.0), math.log1p(EFFECT), alpha=ALPHA / m)
        out.append(dict(env=env, log_ratio_sd_median=sd, effect_ratio=1 + EFFECT, alpha=ALPHA / m, power=0.8,
                        seeds_needed=int(n), seeds_used=int(rs[0]["pairs"])))
    return out


def make_tables(rows, reference, config: FixedPolicyConfig | None = None) -> dict[str, list[dict]]:
    paired = paired_rows(rows)
    return {"results": list(rows), "summary": summary_rows(rows), "paired": paired, "power": power_rows(paired),
            "reference": list(reference)}


def headline(tables) -> dict:
    """Per env at the largest noise: β-dTD (own settings) / td relative error, interval and verdict;
    the seeds the power analysis asks for."""
    out = {}
    paired = [r for r in tables["paired"] if r["critic"] == "beta-dtd" and r["settings"] == "own"]
    for env in dict.fromkeys(r["env"] for r in paired):
        rs = [r for r in paired if r["env"] == env]
        r = max(rs, key=lambda x: x["noise"])
        out[f"{env} η={r['noise']:g} β-dTD/TD error ratio"] = (
            f"{r['ratio']:.3g} [{r['ratio_low']:.3g}, {r['ratio_high']:.3g}] (Holm p {r['p_holm']:.2g}: {r['verdict']})")
    for r in tables["power"]:
        out[f"{r['env']} seeds for a 10 % ratio"] = r["seeds_needed"]
    if not out:
        out["cells"] = len(tables["results"])
    return out


def headline_sentence(tables) -> str:
    """The demo's headline: per env, at the largest noise, the β-dTD/TD ratio of relative L² errors to
    V^π (geometric mean over paired seeds) at β-dTD's own Table-3 settings and at TD's, with the
    Holm-corrected interval of the first and the verdicts (module doc of ``paired_rows``)."""
    paired = [r for r in tables.get("paired", ()) if r["critic"] == "beta-dtd"]
    if not paired:
        return f"No paired comparison is finished ({len(tables.get('results', ()))} result rows)."
    parts = []
    for env in dict.fromkeys(r["env"] for r in paired):
        rows = [r for r in paired if r["env"] == env]
        noise = max(r["noise"] for r in rows)
        at = {r["settings"]: r for r in rows if r["noise"] == noise}
        text = f"{env} at η = {noise:g}"
        if "own" in at:
            o = at["own"]
            text += (f" is {o['ratio']:.3g} [{o['ratio_low']:.3g}, {o['ratio_high']:.3g}] at β-dTD's own settings "
                     f"({o['verdict']})")
        if "td" in at:
            t = at["td"]
            text += f"{' and' if 'own' in at else ' is'} {t['ratio']:.3g} at TD's settings ({t['verdict']})"
        parts.append(text)
    n = max(int(r["pairs"]) for r in paired)
    return (f"The ratio of β-dTD's critic error to TD's at a fixed policy ({n} paired seeds, Holm-corrected "
            f"intervals) {'; '.join(parts)}.")


__all__ = ["ALPHA", "EFFECT", "family_name", "headline", "headline_sentence", "make_tables", "paired_rows", "power_rows", "summary_rows"]
