"""The registry of studies (docs/DESIGN.md §5): ``STUDIES``, study name → :class:`Study`.

The command line (``hjbtk study <name>``), the demo and the contract test read it, so a study is
added in one place. An entry names its package and config class; nothing is imported until a
study is used (``hjbtk --help`` stays quick), and each package follows the same layout
(``studies/<study>/``: config, compute, tables, render, and its ``run``).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType


@dataclass(frozen=True)
class Study:
    """One registered study.

    Fields:
      name: the study's name: ``hjbtk study <name>`` and the ``study`` of its ``config.json``.
      package: the package holding it (``studies.<package>``).
      config: the name of its frozen config dataclass in that package (with a ``quick()`` preset).
      quick_seconds: the wall time its quick preset must stay within on this project's 2-core CI
        machine (checked by tests/studies/test_contract.py, a slow test): about ten times the
        time measured where one is (BENCHMARKS.md, ``hjbtk demo``: convergence 55 s, value-error
        34 s; tune's docstring: about a minute), room for a machine shared by several jobs and a
        cold compilation cache, not for a preset that grew tenfold.
    """

    name: str
    package: str
    config: str
    quick_seconds: float

    @property
    def module(self) -> ModuleType:
        """The study's package, imported on first use."""
        return importlib.import_module(f"studies.{self.package}")

    @property
    def config_class(self) -> type:
        return getattr(self.module, self.config)

    @property
    def command_module(self) -> str:
        """The module of its ``hjbtk study <name>`` command (`studies.cli.commands`)."""
        return f"study_{self.package}"

    def quick(self, **changes):
        """The study's quick preset (``config.quick(**changes)``)."""
        return self.config_class.quick(**changes)

    def run(self, config, out, *, progress=None, executor=None):
        """The study contract's ``run(config, out, *, progress, executor) -> StudyResult``."""
        return self.module.run(config, out, progress=progress, executor=executor)


STUDIES: dict[str, Study] = {s.name: s for s in (
    Study("convergence", "convergence", "ConvergenceStudyConfig", quick_seconds=600),
    Study("value-error", "value_error", "ValueErrorConfig", quick_seconds=300),
    Study("control", "control", "ControlConfig", quick_seconds=900),
    Study("locomotion", "locomotion", "LocomotionConfig", quick_seconds=900),
    Study("sample-efficiency", "sample_efficiency", "SampleEfficiencyConfig", quick_seconds=600),
    Study("tune", "tune", "TuneConfig", quick_seconds=300),
    Study("dimension", "dimension", "DimensionConfig", quick_seconds=900),
    Study("fixed-policy", "fixed_policy", "FixedPolicyConfig", quick_seconds=900),
)}
"""Every study, in the order of the demo and the README."""


__all__ = ["STUDIES", "Study"]
