"""
The paper's Figure-1 grid: plan it, then run it on one GPU
==========================================================

Figure 1 of the paper is 4 Brax environments × 3 noise levels × 3 critics, 5 seeds of 2.5M
environment steps each. ``hjbtk study locomotion --plan`` prints what such a grid costs (env
steps, memory, hours at the committed CPU and GPU rates) and runs nothing. Here we run the plan,
check its cell count against the grid's definition, and draw the hours per environment. The
command that runs the grid on one GPU follows (docs/locomotion-gpu.md has the install).
"""

# %%
# The plan, from the command line
# -------------------------------
import contextlib
import io
import re

import matplotlib.pyplot as plt

from studies.cli.main import main as hjbtk

GRID = ["--envs", "hopper", "halfcheetah", "ant", "humanoid", "--noise", "0", "0.01", "0.05",
        "--critics", "td", "beta-naive-dtd", "beta-dtd", "--seeds", "5", "--timesteps", "2500000"]

text = io.StringIO()
with contextlib.redirect_stdout(text):
    status = hjbtk(["study", "locomotion", "--plan", *GRID])
plan = text.getvalue()
assert status == 0
print("\n".join(plan.splitlines()[:4]))
print("...")
print("\n".join(plan.splitlines()[-4:]))

# %%
# Check the plan's cell count
# ---------------------------
# The header says ``4 envs × 3 noise levels × 3 critics → N runs``; N must be the product, and the
# number of run rows printed below it.
cells = int(re.search(r"→ (\d+) runs", plan).group(1))
run_line = re.compile(r"^(hopper|halfcheetah|ant|humanoid)-noise")
run_rows = [line for line in plan.splitlines() if run_line.match(line)]
print("cells:", cells, "rows:", len(run_rows))
assert cells == 4 * 3 * 3 == len(run_rows) == 36

# Every run trains 5 seeds × (2.5M steps rounded up to whole chunks): the total is their sum.
steps = [int(line.split()[1]) for line in run_rows]
total = int(re.search(r"total: ([\d,]+) env steps", plan).group(1).replace(",", ""))
assert total == sum(steps) and all(s >= 5 * 2_500_000 for s in steps)
print(f"total env steps: {total:,}")

# %%
# Hours per environment at the committed CPU rate
# -----------------------------------------------
hours: dict[str, float] = {}
for line in run_rows:
    env, cpu_h = line.split("-noise")[0], line.split()[4]
    hours[env] = hours.get(env, 0.0) + (float(cpu_h) if cpu_h != "?" else float("nan"))
fig, ax = plt.subplots(figsize=(6, 3.5))
ax.bar(list(hours), list(hours.values()))
ax.set(ylabel="CPU hours (runs one after another)",
       title="Figure-1 grid on this project's 2-core CPU")
fig.tight_layout()
plt.show()

# %%
# Run it on one GPU
# -----------------
# The same grid, into a resumable folder (finished runs are skipped on a rerun); install with
# ``pip install -c requirements/lock-cuda.txt -e ".[cuda,test]"`` and check with ``hjbtk doctor``:
checks = ["--critic-accuracy-every", "25", "--eval-every", "25"]
print(" ".join(["hjbtk", "study", "locomotion", *GRID, *checks, "--out", "results/figure1"]))
