"""The package layering of docs/DESIGN.md §1, read from the source (no import): `hjb_toolkit` is the
bottom; `pde_solvers` and `rl` build on it and not on each other; only `studies` sees all, and no
module below it imports `studies`. Inside `studies` (issue 31): a study's compute never imports its
render; render reads only its study's config and tables and `studies.runtime`; runtime imports
neither the command line nor a study; no study imports another or the command line. Imports inside
functions count too."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hjb_toolkit", "pde_solvers", "rl", "studies")
ALLOWED = {"hjb_toolkit": set(), "pde_solvers": {"hjb_toolkit"}, "rl": {"hjb_toolkit"},
           "studies": {"hjb_toolkit", "pde_solvers", "rl"}}
STUDIES = ROOT / "studies"
SHARED = ("runtime", "cli")
"""The sub-packages of `studies` that are not studies."""


def _imported_modules(path: Path) -> set[str]:
    """Every module ``path`` imports, as a dotted name: ``from a.b import c`` gives ``a.b.c`` when
    ``a/b/c.py`` or ``a/b/c/`` exists in this repository (a submodule), else ``a.b``."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for a in node.names:
                sub = ROOT.joinpath(*node.module.split("."), a.name)
                is_module = sub.with_suffix(".py").is_file() or sub.is_dir()
                found.add(f"{node.module}.{a.name}" if is_module else node.module)
    return found


def _imported_packages(path: Path) -> set[str]:
    return {m.split(".")[0] for m in _imported_modules(path)} & set(PACKAGES)


def _studies_modules(path: Path) -> set[str]:
    """The `studies` modules ``path`` imports, below the top package (``studies.control.render``)."""
    return {m for m in _imported_modules(path) if m.startswith("studies.")}


def _study_names() -> list[str]:
    return sorted(p.name for p in STUDIES.iterdir()
                  if p.is_dir() and (p / "__init__.py").is_file() and p.name not in SHARED)


def _part(module: str) -> str | None:
    """The sub-package of `studies` that a dotted module name belongs to (None for a top-level module)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (STUDIES / parts[1]).is_dir() else None


def test_each_package_imports_only_the_layers_below_it():
    wrong = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            for other in _imported_packages(path) - {package} - ALLOWED[package]:
                wrong.append(f"{path.relative_to(ROOT)} imports {other}")
    assert not wrong, "\n".join(wrong)


def test_the_study_packages_are_found():
    """The rules below loop over these: an empty list would make them pass vacuously."""
    assert {"control", "convergence", "locomotion", "sample_efficiency", "tune", "value_error"} <= set(_study_names())


def test_compute_never_imports_render():
    """Only the study's package (its ``__init__``: compute, then render) joins the two."""
    wrong = []
    for study in _study_names():
        for path in sorted((STUDIES / study).glob("*.py")):
            if path.name in ("__init__.py", "render.py"):
                continue
            if f"studies.{study}.render" in _studies_modules(path):
                wrong.append(f"{path.relative_to(ROOT)} imports studies.{study}.render")
    assert not wrong, "\n".join(wrong)


def test_render_reads_only_config_tables_and_runtime():
    wrong = []
    for study in _study_names():
        path = STUDIES / study / "render.py"
        if not path.is_file():
            continue
        allowed = {f"studies.{study}.config", f"studies.{study}.tables"}
        for module in _studies_modules(path):
            if module not in allowed and _part(module) != "runtime":
                wrong.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not wrong, "\n".join(wrong)


def test_runtime_imports_neither_the_cli_nor_a_study():
    wrong = [f"{path.relative_to(ROOT)} imports {module}"
             for path in sorted((STUDIES / "runtime").rglob("*.py"))
             for module in _studies_modules(path) if _part(module) != "runtime"]
    assert not wrong, "\n".join(wrong)


def test_no_study_imports_another_or_the_cli():
    """What two studies share belongs to `studies.runtime` or a lower package; compute does not
    depend on the command line."""
    wrong = []
    for study in _study_names():
        for path in sorted((STUDIES / study).rglob("*.py")):
            for module in _studies_modules(path):
                if _part(module) not in (study, "runtime"):
                    wrong.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not wrong, "\n".join(wrong)


def test_the_rules_see_imports_inside_functions(tmp_path):
    """The reader is the one the rules use: a lazy import of render inside a function is found."""
    source = tmp_path / "compute.py"
    source.write_text("def run():\n    from studies.control import render\n    return render\n")
    assert "studies.control.render" in _imported_modules(source)
