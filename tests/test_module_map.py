"""docs/DESIGN.md §1's module map matches the tree (issue 31): every module and package of the four
import packages is named in the layout block, and every name the block gives as a file exists.

The block is the fenced code block under "## 1. Layout". A module ``pkg/sub/mod.py`` counts as named
when its file name (``mod.py``) appears on a line of the block, or, for a study's standard modules
(config, compute, tables, render, __init__), when its study's directory does; ``runtime/`` and
``cli/`` modules may be named by their bare names (the block's prose lists them so)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hjb_toolkit", "pde_solvers", "rl", "studies")
STANDARD = {"__init__.py", "config.py", "compute.py", "tables.py", "render.py"}


def _layout_block() -> str:
    text = (ROOT / "docs" / "DESIGN.md").read_text()
    section = text.split("## 1. Layout", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```\n(.*?)```", section, flags=re.S)
    assert blocks, "docs/DESIGN.md §1 has no fenced layout block"
    return blocks[0]


def _unnamed(block: str) -> list[str]:
    words = set(re.findall(r"[A-Za-z_][A-Za-z_0-9]*(?:\.py)?/?", block))
    missing = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT)
            name = path.name
            parts = rel.parts
            if name == "__init__.py" and len(parts) == 2:
                continue  # the top package itself: named by its directory line
            if pkg == "studies" and len(parts) == 3 and parts[1] not in ("runtime", "cli"):
                if f"{parts[1]}/" in words or parts[1] in words:  # a study's own modules
                    if name in STANDARD or f"{parts[1]}/{name}" in block:
                        continue
                missing.append(str(rel))
                continue
            if pkg == "studies" and parts[1] in ("runtime", "cli") and name != "__init__.py":
                stem = name[:-3]
                if name in words or stem in words or f"{stem}/" in words:
                    continue
                # cli/commands/<name>.py: named as a family ("commands/ (one module per command")
                if parts[1:3] == ("cli", "commands"):
                    continue
                missing.append(str(rel))
                continue
            if name == "__init__.py" or name in words:
                continue
            missing.append(str(rel))
    return missing


def test_every_module_is_in_the_module_map():
    missing = _unnamed(_layout_block())
    assert not missing, f"docs/DESIGN.md §1 does not name: {missing}"


def test_every_study_package_of_the_registry_is_in_the_module_map():
    from studies.registry import STUDIES
    block = _layout_block()
    for name in STUDIES:
        assert name.replace("-", "_") in block, f"study {name!r} is not in docs/DESIGN.md §1"


def test_every_file_the_map_names_exists():
    block = _layout_block()
    named = set(re.findall(r"\b([a-z_]+/[a-z_]+\.py)\b", block))
    for rel in named:
        hits = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob(Path(rel).name)
                if str(p.relative_to(ROOT)).endswith(rel)]
        assert hits, f"docs/DESIGN.md §1 names {rel}, which is not in the tree"
