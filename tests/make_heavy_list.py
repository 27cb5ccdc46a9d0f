"""Write tests/heavy.txt: the test functions that run in .ci/run's "heavy" stage, not in the default suite.

    python tests/make_heavy_list.py DURATIONS.log FIXTURES.txt [--seconds T] > tests/heavy.txt

DURATIONS.log is the output of ``pytest --durations=0`` over the default suite; FIXTURES.txt that of
``pytest --fixtures-per-test tests``. A test function is heavy when its items (setup, call and teardown
of every parametrization) took at least T seconds together; a test that shares an expensive
module-level fixture with a heavy one (its setup ≥ 5 s) goes with it, or that fixture's cost would move
to the next test of the module. Not run by the tests; the list it wrote is checked by
tests/test_heavy_list.py (every entry names a test function that exists).
"""

import argparse
import collections
import re


def durations(path: str) -> tuple[collections.Counter, collections.Counter]:
    total, setup = collections.Counter(), collections.Counter()
    for line in open(path):
        m = re.match(r"([\d.]+)s (setup|call|teardown)\s+(\S+)", line)
        if m:
            func = m.group(3).split("[")[0]
            total[func] += float(m.group(1))
            if m.group(2) == "setup":
                setup[func] = max(setup[func], float(m.group(1)))
    return total, setup


def fixtures(path: str) -> dict[str, set[str]]:
    """test function → the fixtures it uses that a test module defines ("name@file")."""
    uses, name, cur = collections.defaultdict(set), None, None
    for line in open(path):
        if m := re.match(r"-+ fixtures used by (\S+) -+", line):
            name, cur = m.group(1).split("[")[0], None
        elif m := re.match(r"-+ \((tests/\S+?):\d+\) -+", line):
            cur = f"{m.group(1)}::{name}"
        elif (m := re.match(r"(\w+) -- (tests/\S+):\d+", line)) and cur:
            uses[cur].add(f"{m.group(1)}@{m.group(2)}")
    return uses


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("durations")
    ap.add_argument("fixtures")
    ap.add_argument("--seconds", type=float, default=25.0)
    a = ap.parse_args()
    total, setup = durations(a.durations)
    uses = fixtures(a.fixtures)
    heavy = {f for f, t in total.items() if t >= a.seconds}
    shared = {x for f in heavy if setup[f] >= 5 for x in uses.get(f, ()) if x.split("@")[1] == f.split("::")[0]}
    heavy |= {f for f, fx in uses.items() if fx & shared}
    print(f"# Made by tests/make_heavy_list.py --seconds {a.seconds:g} from one default-suite run's --durations=0;")
    print("# seconds: that run's (setup + call + teardown, all parametrizations).")
    for f in sorted(heavy):
        print(f"{f}  # {total[f]:.0f} s")


if __name__ == "__main__":
    main()
