"""The N = 10⁶ winners of this folder's winners.csv, corrected for their family of 15 (issue 28, DESIGN §4.4).

    python docs/results/sample-efficiency/corrected_winners.py > docs/results/sample-efficiency/corrected_winners.txt

For each (problem, Δt): the winner against the runner-up of winners.csv, paired by seed (seed k is the same
transitions for every method) from results.csv's per-seed relative errors on the whole box: the ratio of
geometric means with its Bonferroni interval at 1 − 0.05/15 (`studies.runtime.stats.paired_log_ratio_interval`)
and Holm's adjusted p over the 15 comparisons. The study's own summary quotes uncorrected 95 % intervals.
"""

import csv
from pathlib import Path

import numpy as np

from studies.runtime.stats import holm, paired_log_ratio_interval

HERE = Path(__file__).resolve().parent
N = "1000000"
rows = [r for r in csv.DictReader(open(HERE / "results.csv")) if r["n_transitions"] == N]
winners = [w for w in csv.DictReader(open(HERE / "winners.csv")) if w["metric"] == "relative_grid" and w["n_transitions"] == N]


def errors(problem, dt, method):
    rs = sorted((r for r in rows if (r["problem"], r["dt"], r["method"]) == (problem, dt, method)), key=lambda r: int(r["seed"]))
    return np.array([float(r["relative_grid"]) for r in rs])


ivs = [paired_log_ratio_interval(errors(w["problem"], w["dt"], w["runner_up"]), errors(w["problem"], w["dt"], w["winner"]),
                                 0.95, family_size=len(winners)) for w in winners]
adjusted = holm([iv.p for iv in ivs])
print(f"| problem | Δt | winner | runner-up | ratio runner-up/winner | Bonferroni interval (m = {len(winners)}) | Holm p |")
print("|---|---:|---|---|---:|---|---:|")
for w, iv, p in zip(winners, ivs, adjusted):
    print(f"| {w['problem']} | {w['dt']} | {w['winner']} | {w['runner_up']} | {iv.mean:.3g} | [{iv.low:.3g}, {iv.high:.3g}] | {p:.2g} |")
