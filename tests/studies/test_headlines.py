"""The demo report's headlines are sentences with their numbers (issue 32, item 5).

Every registered study has ``headline_sentence(tables)`` (in its ``tables`` module, re-exported by
its package); the demo quotes it. Here each one is made from the study's quick-preset tables where a
golden copy of them exists (tests/studies/golden: convergence, value-error, control, locomotion,
tune), else from a tiny run (sample-efficiency, dimension: closed-form methods only, seconds), and
checked by :func:`is_sentence`:

- it starts with a capital letter and ends with a full stop;
- it has a finite verb (one of :data:`VERBS`: the forms these sentences use);
- it carries at least one number;
- it is no list of ``name: value`` pairs and names no column (``snake_case``), which is what the
  report printed before (``problems: 8; discount_rates: 4; rows: 32; condition_holds: 12; …``).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import pytest

from studies.registry import STUDIES
from studies.runtime.contract import StudyResult, parse_cell

GOLDEN = Path(__file__).parent / "golden"

VERBS = (" is ", " are ", " has ", " holds ", " ran ", " reached ", " lies ")
"""The finite verbs the headline sentences are written with (one must appear)."""


def is_sentence(text: str) -> list[str]:
    """What keeps ``text`` from being a headline sentence (empty: it is one)."""
    wrong = []
    if not text[:1].isupper():
        wrong.append("does not start with a capital letter")
    if not text.endswith("."):
        wrong.append("does not end with '.'")
    if not any(v in text for v in VERBS):
        wrong.append(f"has none of the verbs {VERBS}")
    if not re.search(r"\d", text):
        wrong.append("has no number")
    if re.search(r"[\w.=-]+: [^\s;]+;", text):
        wrong.append("is a list of 'name: value;' pairs")
    if re.search(r"\b[a-z]+_[a-z]", text):
        wrong.append("names a column (snake_case)")
    return wrong


def test_the_check_rejects_the_old_headline_and_accepts_a_sentence():
    old = "problems: 8; discount_rates: 4; rows: 32; condition_holds: 12; bound_holds: 12."
    assert len(is_sentence(old)) >= 2
    assert is_sentence("The bound holds in 12 of 32 cases.") == []
    assert is_sentence("The bound holds in most cases.") == ["has no number"]


def _csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: parse_cell(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _golden_tables(name: str) -> dict[str, list[dict]]:
    """The quick preset's tables of a study with goldens (as the study's ``run`` returns them)."""
    if name == "convergence":
        return {"rates": _csv(GOLDEN / "convergence" / "rates.csv")}
    if name == "value-error":
        q = GOLDEN / "value_error" / "quick"
        return {"summary": _csv(q / "summary.csv"), "comparison": _csv(q / "comparison.csv")}
    if name == "control":
        return {"final": _csv(GOLDEN / "control" / "final.csv")}
    if name == "locomotion":
        return {"runs": _csv(GOLDEN / "locomotion" / "runs.csv")}
    if name == "tune":
        return {"trials": _csv(GOLDEN / "tune" / "trials_fevals.csv")}
    if name == "fixed-policy":  # its committed default run (no golden quick tables)
        run = Path(__file__).parents[2] / "docs" / "results" / "fixed-policy" / "run"
        return {"paired": _csv(run / "paired.csv"), "results": _csv(run / "results.csv")}
    raise KeyError(name)


def _tiny_tables(name: str, out: Path) -> dict[str, list[dict]]:
    """A tiny run of a study without goldens (closed-form methods only)."""
    study = STUDIES[name]
    if name == "sample-efficiency":
        config = study.config_class(problems=("ou1d",), methods=("lstd", "phibe2", "model-lg1"), dts=(0.01,),
                                    sizes=(1_000, 10_000), seeds=2, network_dts=(), fem_cells_1d=100,
                                    grid_points_1d=101, state_sample=512)
    elif name == "dimension":
        config = study.quick(dims=(2,), sizes=(10_000,), seeds=3, network_methods=(), network_problems=(),
                             held_out=100)
    else:
        raise KeyError(name)
    return dict(study.run(config, out).tables)


@pytest.mark.parametrize("name", list(STUDIES))
def test_every_study_headline_is_a_sentence_with_its_numbers(name, tmp_path, float64):
    try:
        tables = _golden_tables(name)
    except KeyError:
        tables = _tiny_tables(name, tmp_path / name)
    sentence = STUDIES[name].module.headline_sentence(tables)
    print(f"{name}: {sentence}")
    assert is_sentence(sentence) == [], sentence


def test_the_control_headline_reports_the_regret_not_j_over_j_star():
    tables = _golden_tables("control")
    sentence = STUDIES["control"].module.headline_sentence(tables)
    td = [r["regret"] for r in tables["final"] if r["critic"] == "td"]
    assert "regret" in sentence and "J/J*" not in sentence
    assert f"{sum(td) / len(td):.3g} with td" in sentence  # the mean over seeds, as the study's headline means


def test_the_convergence_headline_says_what_the_old_pairs_said():
    tables = _golden_tables("convergence")
    rates = tables["rates"]
    holds = sum(r["paper_condition_holds"] is True for r in rates)
    sentence = STUDIES["convergence"].module.headline_sentence(tables)
    assert f"holds in {holds} of {len(rates)} cases" in sentence


def test_the_demo_quotes_the_sentence_and_falls_back_to_the_pairs(tmp_path):
    from studies.cli import demo

    result = StudyResult("x", tmp_path, tables={"final": _golden_tables("control")["final"]},
                         headline={"answer": 42})
    part = next(p for p in demo.parts() if p.key == "control")
    assert demo.headline_line(part, result) == "- **control** — " + STUDIES["control"].module.headline_sentence(
        result.tables)
    plain = demo.Part("plain", "no sentence", "plain", part.run, "x.png")
    assert demo.headline_line(plain, result) == "- **plain** — answer: 42."
    # every part of the demo names its study's sentence
    assert all(p.sentence is not None for p in demo.parts())
