"""
Reading a study's tidy CSVs with pandas
=======================================

Every study writes tidy tables: one row per measurement, one column per variable. Here we read
the committed sample-efficiency run of 2026-12-18 (``docs/results/sample-efficiency/superseded-2026-12-18/``,
complete; the issue-29 rerun in the folder above it is partial: model-free against model-based on
the same transitions), check one number against what its README reports, and draw
our own figure from the table.
"""

# %%
# Load the summary table
# ----------------------
# ``summary.csv`` has one row per problem × method × Δt × N: the geometric mean over seeds of each
# error, with its 95 % interval (``_low``, ``_high``).
import re
from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd


def repository_root() -> Path:
    """The checkout's root: the folder above examples/ (sphinx-gallery runs this file from there)."""
    here = Path(__file__).resolve().parent if "__file__" in globals() else Path.cwd()
    return next(p for p in (here, *here.parents) if (p / "pyproject.toml").is_file())


results = repository_root() / "docs" / "results" / "sample-efficiency" / "superseded-2026-12-18"
summary = pd.read_csv(results / "summary.csv")
print(summary.shape)
print(summary[["problem", "method", "dt", "n_transitions", "relative_grid_gmean"]].head())

# %%
# Check a number against the README
# ---------------------------------
# The README's table says that on ou1d at Δt = 0.01 with N = 10⁶ transitions the linear-Gaussian
# model (``model-lg1``) reaches a relative error of 0.0038 and LSTD 0.042. We read those two
# numbers from the README's text and compare them with the CSV, to the README's two significant
# figures.
readme = (results / "README.md").read_text()
row = next(line for line in readme.splitlines() if line.startswith("| ou1d | 0.01 |"))
quoted = {m: float(v) for m, v in re.findall(r"(model-lg1|lstd) ([0-9.]+)", row)}
print("README:", quoted)

at = summary[(summary.problem == "ou1d") & (summary.dt == 0.01) & (summary.n_transitions == 10**6)]
measured = at.set_index("method")["relative_grid_gmean"]
for method, value in quoted.items():
    print(f"{method}: CSV {measured[method]:.4g}, README {value}")
    assert float(f"{measured[method]:.2g}") == value, (method, measured[method], value)
# The model beats LSTD by the factor the README states (11×).
assert round(measured["lstd"] / measured["model-lg1"]) == 11

# %%
# Our own figure: error against N on ou1d at Δt = 0.01
# ----------------------------------------------------
# One line per method, with the interval over seeds as a band.
fig, ax = plt.subplots(figsize=(6, 4))
ou = summary[(summary.problem == "ou1d") & (summary.dt == 0.01)].sort_values("n_transitions")
for method, rows in ou.groupby("method"):
    ax.plot(rows.n_transitions, rows.relative_grid_gmean, marker="o", label=method)
    ax.fill_between(rows.n_transitions, rows.relative_grid_low, rows.relative_grid_high, alpha=0.15)
ax.set(xscale="log", yscale="log", xlabel="transitions N", ylabel="relative L² error on the grid",
       title="ou1d, Δt = 0.01 (docs/results/sample-efficiency, 2026-12-18)")
ax.legend(fontsize=7, ncol=2)
fig.tight_layout()
plt.show()
