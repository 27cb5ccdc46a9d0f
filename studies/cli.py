"""The ``hjbtk`` command line.

Each subcommand lives in its own module under :mod:`studies.commands` and defines
``register(subparsers)``; modules named ``study_*.py`` register under ``hjbtk study``. Heavy
imports (jax, brax, scikit-fem) happen inside each command's ``run`` so that ``hjbtk --help``
and ``hjbtk problems`` start quickly.

Errors a user can cause (bad names, bad ranges) exit with status 2 and one line on stderr
(``HJBTK_DEBUG=1`` shows the traceback instead).
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

from studies import commands as _commands


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _modules():
    for info in sorted(pkgutil.iter_modules(_commands.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            yield info.name, importlib.import_module(f"studies.commands.{info.name}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hjbtk", description="hjb-toolkit: differential TD against exact HJB ground truth")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")
    study = sub.add_parser("study", help="run a study (convergence, value-error, locomotion)")
    study_sub = study.add_subparsers(dest="study", required=True, parser_class=_Parser, metavar="STUDY")
    for name, mod in _modules():
        mod.register(study_sub if name.startswith("study_") else sub)
    return parser


def _enable_compilation_cache() -> None:
    """Keep compiled XLA programs on disk between runs (Brax/PPO programs take a minute to compile).

    ``JAX_COMPILATION_CACHE_DIR`` overrides the folder; set it to an empty string to disable.
    """
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "hjb-toolkit", "jax"))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    if "jax" in sys.modules:  # a command module imported jax already: its config read the env too early
        import jax

        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"] or None)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def main(argv: list[str] | None = None) -> int:
    _enable_compilation_cache()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except (CLIError, ValueError, TypeError, FileNotFoundError) as e:
        if os.environ.get("HJBTK_DEBUG"):  # the full traceback, for developers
            raise
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"hjbtk: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hjbtk: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
