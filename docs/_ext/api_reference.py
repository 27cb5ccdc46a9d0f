"""Write one API page per package (``docs/api/<package>.rst``) from the package's ``__all__``.

Every name a package lists in ``__all__`` gets exactly one autodoc entry, chosen by what the object
is (a module, a class, a function, anything else as data); nothing else is documented. The pages are
written when the build starts, so the reference is the current ``__all__`` by construction;
tests/test_public_api.py checks that each of those names has a docstring.
"""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path

PACKAGES = {
    "hjb_toolkit": "the model side: problems, policies, the generator and HJB operator, theory, LQ closed forms, the simulator",
    "pde_solvers": "ground truth: FEM and FD solves of the fixed-policy HJB, rates, the optimal control, mesh-free solves",
    "rl": "model-free learning: critic losses, policy evaluation on SDE samples, least squares, PPO",
    "studies": "the studies' registry, their shared contract and the ``hjbtk`` command line",
}
"""The four import packages, with the one-line summary of their page."""


def directive(package: str, name: str) -> list[str]:
    """The autodoc directive lines that document ``package.name``."""
    obj = getattr(importlib.import_module(package), name)
    target = f"{package}.{name}"
    if inspect.ismodule(obj):
        lines = [f".. automodule:: {obj.__name__}"]
        if getattr(obj, "__all__", None):
            lines.append("   :members:")
        return lines
    if inspect.isclass(obj):
        return [f".. autoclass:: {target}", "   :members:"]
    if callable(obj):
        return [f".. autofunction:: {target}"]
    # data: document it where it is defined, where autodoc finds its attribute docstring
    home = getattr(importlib.import_module(package), "_LAZY_NAMES", {}).get(name, package)
    return [f".. autodata:: {home}.{name}", "   :annotation:"]


def page(package: str) -> str:
    """The reST source of ``package``'s API page."""
    module = importlib.import_module(package)
    title = f"``{package}``"
    lines = [title, "=" * len(title), "", f"{PACKAGES[package][0].upper()}{PACKAGES[package][1:]}.", "",
             f"This page documents exactly ``{package}.__all__``: what users may rely on. Import the names "
             f"from ``{package}`` itself.", ""]
    for name in module.__all__:
        heading = f"``{name}``"
        lines += [heading, "-" * len(heading), "", *directive(package, name), ""]
    return "\n".join(lines)


def write_pages(app) -> None:
    folder = Path(app.srcdir) / "api"
    folder.mkdir(exist_ok=True)
    for package in PACKAGES:
        path = folder / f"{package}.rst"
        text = page(package)
        if not path.is_file() or path.read_text() != text:  # unchanged pages keep their mtime: no rebuild
            path.write_text(text)


def setup(app):
    app.connect("builder-inited", write_pages)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
