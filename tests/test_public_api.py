"""The stated public API (issue 33): each package's ``__all__`` lists what users may rely on, every
name in it exists and has a docstring, and so does every class and function in the ``__all__`` of a
module listed there (docs/api/ documents exactly these: docs/_ext/api_reference.py).

A data name (``studies.STUDIES``) has no docstring of its own: its attribute docstring, the string
right after its assignment in the module that defines it, is what the reference shows and what is
checked.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hjb_toolkit", "pde_solvers", "rl", "studies")


def attribute_docstring(module_name: str, name: str) -> str | None:
    """The string literal right after ``name = ...`` (or ``name: T = ...``) at the top of a module."""
    module = importlib.import_module(module_name)
    body = ast.parse(Path(module.__file__).read_text()).body
    for stmt, following in zip(body, body[1:]):
        targets = stmt.targets if isinstance(stmt, ast.Assign) else [stmt.target] if isinstance(stmt, ast.AnnAssign) else []
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            if isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant) \
                    and isinstance(following.value.value, str):
                return following.value.value
    return None


def docstring(package: str, name: str) -> str | None:
    """What the reference shows for ``package.name``."""
    obj = getattr(importlib.import_module(package), name)
    if inspect.ismodule(obj) or inspect.isclass(obj) or inspect.isroutine(obj):
        doc = obj.__doc__
        if inspect.isclass(obj) and doc and (doc == obj.__init__.__doc__ or doc.startswith(f"{obj.__name__}(")):
            return None  # inherited from __init__, or the signature a dataclass writes when it has none
        return doc
    home = getattr(importlib.import_module(package), "_LAZY_NAMES", {}).get(name, package)
    return attribute_docstring(home, name)


def public_names() -> list[tuple[str, str]]:
    return [(p, n) for p in PACKAGES for n in importlib.import_module(p).__all__]


@pytest.mark.parametrize("package", PACKAGES)
def test_all_is_a_list_of_existing_unique_names(package):
    module = importlib.import_module(package)
    names = module.__all__
    assert names and len(names) == len(set(names)), f"{package}.__all__ repeats a name"
    missing = [n for n in names if not hasattr(module, n)]
    assert not missing, f"{package}.__all__ names what {package} does not have: {missing}"


def test_every_public_name_has_a_docstring():
    undocumented = [f"{p}.{n}" for p, n in public_names() if not (docstring(p, n) or "").strip()]
    assert not undocumented, f"public names without a docstring: {undocumented}"


def test_every_function_and_class_of_a_listed_module_has_a_docstring():
    undocumented = []
    for package, name in public_names():
        module = getattr(importlib.import_module(package), name)
        if not inspect.ismodule(module):
            continue
        for member in getattr(module, "__all__", ()):
            obj = getattr(module, member)
            if (inspect.isclass(obj) or inspect.isfunction(obj)) and not (obj.__doc__ or "").strip():
                undocumented.append(f"{module.__name__}.{member}")
    assert not undocumented, f"public functions/classes without a docstring: {undocumented}"


def test_the_check_catches_a_missing_docstring(monkeypatch):
    """The checks above can fail: a public function whose docstring is removed is reported."""
    import rl

    def bare(x):
        return x

    monkeypatch.setattr(rl, "fit_value", bare)
    assert not (docstring("rl", "fit_value") or "").strip()
    monkeypatch.setattr(rl, "__all__", [*rl.__all__, "no_such_name"])
    with pytest.raises(AttributeError):
        getattr(rl, "no_such_name")


def test_lazy_names_stay_lazy():
    """``import rl`` and ``import studies`` do not import Brax or the command line (hjbtk --help stays quick)."""
    import subprocess

    code = ("import rl, studies, hjb_toolkit, sys; "
            "print(sorted(m for m in ('brax', 'rl.ppo', 'studies.cli.main', 'hjb_toolkit.identify') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]", out.stdout
