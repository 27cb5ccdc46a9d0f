"""Every Python block of README.md and docs/*.md runs (issue 31 item 4, issue 33).

A ```` ```python ```` block is executed in a fresh namespace, from a temporary folder; a block
that defines a problem factory ``make`` must build a problem with it. A block that cannot run
as it stands is marked by an HTML comment on the line before it, ``<!-- not-run: the reason -->``,
and the reason must be given. (Shell blocks are commands, not Python: they are not run here.)
"""

from __future__ import annotations

import re
import sys
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_BLOCK = re.compile(r"(?:^<!--\s*not-run:(?P<reason>[^>]*)-->\s*\n)?^```python\n(?P<code>.*?)^```", re.M | re.S)


def blocks() -> list[tuple[str, str, str | None]]:
    """``(id, code, reason or None)`` for every Python block of the pages."""
    out = []
    for page in PAGES:
        for k, m in enumerate(_BLOCK.finditer(page.read_text())):
            line = page.read_text()[:m.start("code")].count("\n") + 1
            out.append((f"{page.relative_to(ROOT)}:{line}", m.group("code"),
                        None if m.group("reason") is None else m.group("reason").strip()))
    return out


BLOCKS = blocks()


def test_the_pages_have_python_blocks():
    assert len(BLOCKS) >= 2  # docs/your-own-sde.md's factory and DESIGN.md's study at least
    assert all(reason != "" for _, _, reason in BLOCKS), "a not-run mark needs its reason"


@pytest.mark.parametrize("where, code, reason", BLOCKS, ids=[b[0] for b in BLOCKS])
def test_python_block_runs(where, code, reason, monkeypatch, tmp_path):
    if reason is not None:
        pytest.skip(f"{where}: not runnable: {reason}")
    monkeypatch.chdir(tmp_path)
    module = types.ModuleType("docs_block")  # a real module: dataclasses look their module up
    monkeypatch.setitem(sys.modules, module.__name__, module)
    namespace = module.__dict__
    exec(compile(code, where, "exec"), namespace)
    if callable(namespace.get("make")):
        from hjb_toolkit import FixedPolicyProblem, LinearQuadraticProblem

        assert isinstance(namespace["make"](), (FixedPolicyProblem, LinearQuadraticProblem)), where
