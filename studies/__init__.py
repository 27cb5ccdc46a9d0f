"""studies — the measurements of the toolkit: the registry of studies (:data:`STUDIES`), the study
contract's result (:class:`StudyResult`) and the ``hjbtk`` command line (:func:`main`).

Nothing is imported until a name is used (PEP 562), so ``hjbtk --help`` stays quick.
"""

__all__ = ["STUDIES", "Study", "StudyResult", "main"]
"""What users may rely on (docs/api/studies)."""

_LAZY_NAMES = {"STUDIES": "studies.registry", "Study": "studies.registry", "StudyResult": "studies.runtime.contract",
               "main": "studies.cli.main"}


def __getattr__(name: str):
    """The public names, imported on first use."""
    import importlib

    if name in _LAZY_NAMES:
        return getattr(importlib.import_module(_LAZY_NAMES[name]), name)
    raise AttributeError(f"module 'studies' has no attribute {name!r}")
