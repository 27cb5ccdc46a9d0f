"""The package layering of docs/DESIGN.md §1, read from the source (no import): `hjb_toolkit` is the
bottom; `pde_solvers` and `rl` build on it and not on each other; only `studies` sees all, and no
module below it imports `studies`. Imports inside functions count too."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hjb_toolkit", "pde_solvers", "rl", "studies")
ALLOWED = {"hjb_toolkit": set(), "pde_solvers": {"hjb_toolkit"}, "rl": {"hjb_toolkit"},
           "studies": {"hjb_toolkit", "pde_solvers", "rl"}}


def _imported_packages(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                 else [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
        found |= {n.split(".")[0] for n in names if n.split(".")[0] in PACKAGES}
    return found


def test_each_package_imports_only_the_layers_below_it():
    wrong = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            for other in _imported_packages(path) - {package} - ALLOWED[package]:
                wrong.append(f"{path.relative_to(ROOT)} imports {other}")
    assert not wrong, "\n".join(wrong)
