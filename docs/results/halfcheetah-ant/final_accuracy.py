"""Critic accuracy of every run's final checkpoint, the same check for every critic.

The grid ran its check every 20 chunks, and the critics' presets differ in chunk size (at 250k
steps: TD 49 chunks on ant and 25 on halfcheetah, beta-dTD 13), so the beta-dTD runs were never
checked during training (`hjbtk study locomotion` now refuses such an interval). This script runs
the same check, `rl.critic_accuracy.CriticAccuracy`, once on each run's last checkpoint (the policy
and critic at the end of training, the rollout states where training left them): M = 16 states
per seed, R = 8 rollouts each, horizon 688 (gamma_d = 0.99, tail 1e-3).

    python docs/results/halfcheetah-ant/final_accuracy.py OUT [OUT ...]

reads OUT/runs/*/ (the study folders), writes final_accuracy.csv (one row per run and seed) and
prints the README's table (:func:`table`); ``final_accuracy.py --table`` prints it again from the
CSV.

The committed CSV was made before issue 28: its Monte-Carlo keys came from the fixed base seed 1
(now each seed's own key, `rl.critic_accuracy.check_keys`), so a rerun draws other Monte-Carlo
noise, and it has no RMSE columns (a rerun records them). The table was re-rendered after issue 28
from the committed CSV: paired log-ratios with Holm over its 8 comparisons, and the corrected
beyond-noise estimate.
"""

import csv
import json
import math
import sys
import time
from pathlib import Path

import jax

from rl import checkpoints, train_loop
from rl.critic_accuracy import CriticAccuracy, CriticAccuracyConfig, accuracy_metrics
from rl.critic_accuracy import beyond_noise as critic_beyond_noise
from studies.locomotion import run_config
from studies.runtime.stats import holm, log_interval, paired_log_ratio_interval

CHECK = CriticAccuracyConfig(every=1, states=16, rollouts=8)
HERE = Path(__file__).parent


def final_accuracy(study: Path, run_dir: Path) -> list[dict]:
    config = json.loads((study / "config.json").read_text())
    summary = json.loads((run_dir / "run.json").read_text())
    task = {**summary["run"], "seeds": config["seeds"], "steps": config["steps"], "preset": config["preset"],
            "overrides": [tuple(kv) for kv in config["overrides"]]}
    cfg = run_config(task)
    trainer = train_loop.get_trainer(cfg)
    state, _ = checkpoints.restore(run_dir, jax.eval_shape(trainer.init, trainer.seed_keys()))
    t0 = time.perf_counter()
    v = CriticAccuracy(CHECK).values(trainer, state, cfg.num_chunks)
    seconds = time.perf_counter() - t0
    rows = []
    for k in range(cfg.num_seeds):
        m = accuracy_metrics(v["critic"][k], v["mc"][k], v["se"][k])
        # critic_mc_value / critic_mc_critic: the mean V_MC and the mean critic V over the M states
        rows.append({"env": task["env"], "noise": task["noise"], "critic": task["critic"], "seed": k,
                     **{name.replace("critic_mc_", "mean_" if name.endswith(("_value", "_critic")) else ""): float(x)
                        for name, x in m.items()},
                     "seconds": seconds})
    return rows


def beyond_noise(row: dict) -> float:
    """‖V − V^π‖/‖V^π‖ estimated from the row's relative error and floor (`rl.critic_accuracy.beyond_noise`:
    sqrt((rel² − floor²)/(1 − floor²)), since E‖V − V_MC‖² = ‖V − V^π‖² + ‖se‖² and E‖V_MC‖² = ‖V^π‖² +
    ‖se‖²); NaN for a seed inside its floor."""
    return float(critic_beyond_noise(row["relative"], row["relative_se"]))


CRITICS = ("td", "beta-dtd")
ALPHA = 0.05


def table(rows: list[dict]) -> str:
    """The markdown table of the README: per env and noise, each critic's geometric mean [95 %
    log-scale interval] of the relative error and of the error beyond noise, the noise floor, and the
    beta-dTD/TD ratios of both: paired log-ratios (seed k of both critics shares seed k's keys), the
    family being the table's 2 × cells comparisons (Bonferroni intervals at 1 − 0.05/m, Holm-adjusted
    p-values). A seed inside its floor is NaN beyond noise: out of the geometric mean and, pairwise,
    out of the ratio, in every column alike."""
    cells = [(env, noise) for env in dict.fromkeys(r["env"] for r in rows)
             for noise in dict.fromkeys(r["noise"] for r in rows if r["env"] == env)]
    m = 2 * len(cells)
    out, ratios = [], []
    for env, noise in cells:
        by = {c: sorted((r for r in rows if (r["env"], r["noise"], r["critic"]) == (env, noise, c)),
                        key=lambda r: r["seed"]) for c in CRITICS}
        rel = {c: [r["relative"] for r in rs] for c, rs in by.items()}
        net = {c: [beyond_noise(r) for r in rs] for c, rs in by.items()}
        floor = [r["relative_se"] for rs in by.values() for r in rs]
        pair = [paired_log_ratio_interval(rel["beta-dtd"], rel["td"], 1 - ALPHA, family_size=m),
                paired_log_ratio_interval(net["beta-dtd"], net["td"], 1 - ALPHA, family_size=m)]
        ratios += pair
        out.append((env, noise, rel, net, floor, pair))
    adjusted = iter(holm([iv.p for iv in ratios]))
    gm = lambda x: f"{(i := log_interval(x)).mean:.3g} [{i.low:.2g}, {i.high:.2g}]"  # noqa: E731
    inside = lambda x: sum(not math.isfinite(v) for v in x)  # noqa: E731
    lines = ["| env | noise | TD: error | β-dTD: error | noise floor (range) | TD: beyond noise | "
             "β-dTD: beyond noise | β-dTD/TD: error | β-dTD/TD: beyond noise |",
             "|---|---|---|---|---|---|---|---|---|"]
    for env, noise, rel, net, floor, pair in out:
        ratio = [f"{iv.effect:.2f} [{iv.low:.2f}, {iv.high:.2f}], p_Holm {next(adjusted):.2g}"
                 + (f" (n={iv.n})" if iv.n != len(rel["td"]) else "") for iv in pair]
        net_txt = {c: gm(net[c]) + (f" ({inside(net[c])} inside floor)" if inside(net[c]) else "") for c in CRITICS}
        lines.append(f"| {env} | {float(noise):g} | {gm(rel['td'])} | {gm(rel['beta-dtd'])} | "
                     f"{min(floor):.2f}–{max(floor):.2f} | {net_txt['td']} | {net_txt['beta-dtd']} | "
                     f"{ratio[0]} | {ratio[1]} |")
    return "\n".join(lines)


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: (v if k in ("env", "critic") else float(v)) for k, v in r.items()} for r in csv.DictReader(f)]


def main(args: list[str]) -> None:
    if args == ["--table"]:  # the table again from the committed CSV, nothing rerun
        print(table(read_rows(HERE / "final_accuracy.csv")))
        return
    rows = []
    for study in map(Path, args):
        for run_dir in sorted((study / "runs").iterdir()):
            got = final_accuracy(study, run_dir)
            print(f"{run_dir.name}: relative {[round(r['relative'], 3) for r in got]} "
                  f"({got[0]['seconds']:.0f} s)", flush=True)
            rows += got
    with open(HERE / "final_accuracy.csv", "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print("\n" + table(rows))


if __name__ == "__main__":
    main(sys.argv[1:])
