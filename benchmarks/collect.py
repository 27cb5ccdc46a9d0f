"""Gather benchmarks/results/*.md into BENCHMARKS.md (run after any benchmark script).

    python benchmarks/collect.py
"""

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SECTIONS = (("fem", "FEM ground truth: assemble + solve time against DOFs"),
            ("losses", "Critic losses: one dTD gradient step against one TD step"),
            ("update", "One PPO update on CPU: rollout, advantages, SGD"),
            ("ppo", "PPO on Brax hopper: training throughput"),
            ("critic", "The critic's gradient: TD, beta-dTD nested and fused, and PPO at TD's settings"),
            ("tune", "Tuning: per-trial overhead"),
            ("meshfree", "Mesh-free HJB solver: features and residual networks against d"),
            ("main_job", "The main job (hjbtk demo) and the test suite"))
HEADER = """# Benchmarks

Speed and scaling of hjb-toolkit on the project's development machine (2 CPU cores, "Intel(R) Xeon(R)
Processor", 24 GiB, no GPU; no GPU was lent to this task, so there are no GPU rows). The machine is
shared and noisy: every comparison is a ratio measured inside one run of one script, and each table
states the exact command that produced it and the load average during the run. This file is built
from `benchmarks/results/*.md` by `python benchmarks/collect.py`.
"""


def main() -> None:
    parts = [HEADER]
    for name, title in SECTIONS:
        path = ROOT / "benchmarks" / "results" / f"{name}.md"
        if not path.exists():
            continue
        lines = path.read_text().strip().splitlines()
        if lines and lines[0].startswith("# "):
            lines = lines[1:]  # the section title replaces the file's own
        body = "\n".join("#" + l if l.startswith("#") else l for l in lines).strip()
        parts.append(f"## {title}\n\n{body}\n")
    (ROOT / "BENCHMARKS.md").write_text("\n".join(parts))


if __name__ == "__main__":
    main()
