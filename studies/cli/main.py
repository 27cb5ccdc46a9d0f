"""The ``hjbtk`` command line.

Each subcommand lives in its own module under :mod:`studies.cli.commands` and defines
``register(subparsers)`` and ``run(args)``; modules named ``study_*.py`` register under
``hjbtk study``. A command's name is its module's name with ``_`` read as ``-``. Only the module
of the command being run is imported (its imports, jax and Brax included, sit at its top): the
others appear in ``--help`` with the first line of their docstring, read without importing them,
so ``hjbtk --help`` and ``hjbtk problems`` start quickly.

Errors a user can cause (bad names, bad ranges, an ``--out`` that cannot be written, a request
larger than the free memory — :mod:`studies.runtime.resources`) exit with status 2 and one line on stderr,
and so does an environment that cannot be built or stepped (a broken MuJoCo/Brax install: the
line points to ``hjbtk doctor``). ``--out`` is checked (:func:`studies.runtime.paths.check_out`) before a
command starts its work. ``HJBTK_DEBUG=1`` shows the traceback instead.

On the real command line (``main()`` without ``argv``) the two "PjRt-IFRT does not track XLA
executable versions" warnings and the "Target machine feature +prefer-no-gather is not supported"
errors that XLA's C++ logging prints whenever a program comes from the persistent compilation
cache (:data:`CPU_AOT_FEATURE_WARNING`), and MuJoCo's deprecation warning for Brax's own asset files
(``settotalmass``), are dropped from stderr (:func:`drop_stderr_lines`); every other line passes
through.
"""

from __future__ import annotations

import argparse
import ast
import atexit
import contextlib
import importlib
import os
import pkgutil
import sys
import threading
from pathlib import Path

from studies.cli import commands as _commands
from studies.cli.errors import CLIError
from studies.runtime import interrupts


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


STUDY_PREFIX = "study_"


def command_modules() -> dict[tuple[str, bool], str]:
    """``{(command name, is a study): module name}`` of every command module, none imported (a study
    and a command may share a name: ``hjbtk tune`` and ``hjbtk study tune``)."""
    out = {}
    for info in sorted(pkgutil.iter_modules(_commands.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            study = info.name.startswith(STUDY_PREFIX)
            name = info.name[len(STUDY_PREFIX):] if study else info.name
            out[(name.replace("_", "-"), study)] = info.name
    return out


def _summary(module: str) -> str:
    """The first line of a command module's docstring, read from its source (no import)."""
    source = Path(_commands.__path__[0], f"{module}.py").read_text()
    doc = ast.get_docstring(ast.parse(source)) or ""
    line = doc.strip().splitlines()[0] if doc.strip() else ""
    line = line.split(":", 1)[1].strip() if line.startswith("``hjbtk") and ":" in line else line
    return line.rstrip(".")


def _selected(argv: list[str]) -> tuple[str | None, str | None]:
    """The (command, study) named in ``argv``: the first one or two words that are not options."""
    words = [a for a in argv if not a.startswith("-")]
    first = words[0] if words else None
    return first, (words[1] if first == "study" and len(words) > 1 else None)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; the command that ``argv`` selects gets its full arguments (all do if ``argv`` is None)."""
    modules = command_modules()
    everything = argv is None
    command, study_name = (None, None) if everything else _selected(argv)
    parser = _Parser(prog="hjbtk", description="hjb-toolkit: differential TD against exact HJB ground truth")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")
    studies = [n for n, is_study in modules if is_study]
    study = sub.add_parser("study", help=f"run a study ({', '.join(studies)})")
    study_sub = study.add_subparsers(dest="study", required=True, parser_class=_Parser, metavar="STUDY")
    for (name, is_study), module in modules.items():
        target = study_sub if is_study else sub
        wanted = everything or (study_name == name if is_study else command == name)
        if wanted:
            importlib.import_module(f"{_commands.__name__}.{module}").register(target)
        else:
            target.add_parser(name, help=_summary(module), add_help=False)
    return parser


def _writable(folder: str) -> bool:
    """Whether ``folder`` exists or can be made, and a file can be created in it."""
    try:
        os.makedirs(folder, exist_ok=True)
        import tempfile

        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def _writable_caches() -> None:
    """Point JAX's compilation cache and Matplotlib's cache at folders that can be written.

    Defaults: ``$XDG_CACHE_HOME/hjb-toolkit/jax`` (``~/.cache/...``) and Matplotlib's own
    (``$MPLCONFIGDIR``, else ``$XDG_CONFIG_HOME/matplotlib``, else ``~/.config/matplotlib``). Where a
    default cannot be written (a read-only or missing HOME), ``<tmp>/hjb-toolkit-<uid>/`` is used
    instead and one line on stderr says so: otherwise JAX warns on every cache access and
    Matplotlib at import."""
    import tempfile

    fallback = os.path.join(tempfile.gettempdir(), f"hjb-toolkit-{os.getuid()}")
    moved = []
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        folder = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "hjb-toolkit", "jax")
        if not _writable(folder):
            moved.append((folder, os.path.join(fallback, "jax")))
            folder = moved[-1][1] if _writable(moved[-1][1]) else ""  # "": no cache at all
        os.environ["JAX_COMPILATION_CACHE_DIR"] = folder
    if "MPLCONFIGDIR" not in os.environ:
        config_home = os.environ.get("XDG_CONFIG_HOME") or os.path.expanduser("~/.config")
        if not _writable(os.path.join(config_home, "matplotlib")):
            moved.append((os.path.join(config_home, "matplotlib"), os.path.join(fallback, "matplotlib")))
            if _writable(moved[-1][1]):
                os.environ["MPLCONFIGDIR"] = moved[-1][1]
    if moved:
        print("hjbtk: note: " + "; ".join(f"{a} is not writable, cache in {b if _writable(b) else 'none'}"
                                          for a, b in moved), file=sys.stderr)


def _enable_compilation_cache() -> None:
    """Keep compiled XLA programs on disk between runs (Brax/PPO programs take a minute to compile).

    ``JAX_COMPILATION_CACHE_DIR`` overrides the folder; set it to an empty string to disable. A default
    folder that cannot be written is replaced by a temporary one (:func:`_writable_caches`).
    """
    _writable_caches()
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    jax = sys.modules.get("jax")
    if jax is not None:  # imported already (a caller in the same process): its config read the env too early
        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"] or None)
        jax.config.update("jax_persistent_cache_min_compile_time_secs",
                          float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


def environment_failure(exc: BaseException) -> BaseException | None:
    """The :class:`rl.envs.EnvironmentUnavailable` in ``exc``'s chain (a study cell's cause, a
    re-raise), or None. rl.envs is looked up, not imported: if it was never imported, no
    environment can have failed."""
    envs = sys.modules.get("rl.envs")
    kind = getattr(envs, "EnvironmentUnavailable", None)
    seen = set()
    while kind is not None and exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, kind):
            return exc
        exc = getattr(exc, "cause", None) or exc.__cause__ or exc.__context__
    return None


PJRT_VERSION_WARNING = b"PjRt-IFRT does not track XLA executable versions"
"""The text of the warning that ``xla/python/pjrt_ifrt/pjrt_executable.cc`` logs (absl LOG(WARNING),
C++, so neither Python's ``logging`` nor ``warnings`` can filter it) for every executable loaded
from the persistent compilation cache."""


MUJOCO_TOTALMASS_WARNING = b"compiler attribute 'settotalmass' is deprecated"
"""MuJoCo's compiler warning (C, on fd 2) for the ``settotalmass`` attribute of Brax's own asset
file for halfcheetah, printed at every build of that environment; nothing a user can act on."""

CPU_AOT_FEATURE_WARNING = b"Loading XLA:CPU AOT result. Target machine feature"
"""The start of the error that XLA's ``cpu_aot_loader.cc`` logs (absl LOG(ERROR),
C++, ~1.7 kB a line, "... could lead to SIGILL") for every program loaded from the persistent cache on
a CPU whose compile features include LLVM's tuning flags ``+prefer-no-gather``/``+prefer-no-scatter``
(this AMD EPYC): the host feature list never holds tuning flags, so the check fails even for a cache
written on this same host. Keying the cache by CPU (tests' conftest) cannot prevent it; the program is
the one this host compiled."""

DROPPED_LINES = (PJRT_VERSION_WARNING, MUJOCO_TOTALMASS_WARNING, CPU_AOT_FEATURE_WARNING)
"""The stderr lines :func:`main` drops (unless HJBTK_DEBUG is set)."""


def drop_stderr_lines(needles: bytes | tuple[bytes, ...] = DROPPED_LINES) -> None:
    """From now on, drop the lines of file descriptor 2 that contain any of ``needles``; pass the others.

    fd 2 becomes a pipe read by a thread that writes to the original stderr; C++ and Python writes
    both go through it. Everything but a partial line that could still become a matching absl
    warning or error (it starts with ``W`` or ``E``, up to 16 kB) is forwarded at once, so progress lines
    ending in a carriage return are not held back. At exit the original fd 2 is restored and the pipe drained.
    """
    try:
        original = os.dup(2)
        read_end, write_end = os.pipe()
    except OSError:
        return
    needles = (needles,) if isinstance(needles, bytes) else tuple(needles)
    dropped = lambda line: any(n in line for n in needles)  # noqa: E731
    sys.stderr.flush()
    os.dup2(write_end, 2)
    os.close(write_end)

    def forward(data: bytes) -> None:
        while data:
            data = data[os.write(original, data):]

    def pump() -> None:
        pending = b""
        while True:
            try:
                chunk = os.read(read_end, 65536)
            except OSError:
                break
            if not chunk:
                break
            pending += chunk
            *lines, pending = pending.split(b"\n")
            forward(b"".join(line + b"\n" for line in lines if not dropped(line)))
            if pending and not (pending[:1] in (b"W", b"E") and len(pending) < 16384):
                forward(pending)  # not an absl warning in the making (or a runaway one): pass it on
                pending = b""
        if pending and not dropped(pending):
            forward(pending)
        os.close(read_end)

    thread = threading.Thread(target=pump, name="hjbtk-stderr-filter", daemon=True)
    thread.start()

    def restore() -> None:
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        os.dup2(original, 2)  # closes our write end of the pipe: the pump sees EOF and drains
        thread.join(timeout=2.0)

    atexit.register(restore)


def _one_line(e: BaseException) -> str:
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


USER_ERRORS = (CLIError, ValueError, TypeError, OverflowError, FileNotFoundError, FileExistsError,
               PermissionError, NotADirectoryError, IsADirectoryError)
"""Exceptions reported as one line and exit status 2: what a user's arguments, files and folders cause."""


def _check_common(args) -> None:
    """The flags many commands share, checked before any work: ``--out`` (studies.runtime.paths.check_out:
    a bad folder fails now, not after the run) and ``--seed`` (hjb_toolkit.simulate.check_seed)."""
    if getattr(args, "out", None) is not None:
        from studies.runtime.paths import check_out

        check_out(args.out)
    if getattr(args, "seed", None) is not None:
        from hjb_toolkit.simulate import check_seed

        check_seed(args.seed, "--seed")


GRACEFUL = ("train",)
"""Commands that stop cleanly on SIGINT/SIGTERM (:mod:`studies.runtime.interrupts`, active from before their
imports); the others stop at once (KeyboardInterrupt, exit status 130)."""


def main(argv: list[str] | None = None) -> int:
    """Run ``hjbtk`` with ``argv`` (default ``sys.argv[1:]``) and return its exit status: 0, 1 (a command's own failure), 2 (a user error, one line on stderr) or 130 (interrupted)."""
    if argv is None and not os.environ.get("HJBTK_DEBUG"):
        drop_stderr_lines()
    argv = sys.argv[1:] if argv is None else list(argv)
    _enable_compilation_cache()
    graceful = _selected(argv)[0] in GRACEFUL
    try:
        with interrupts.StopRequest(f"hjbtk {_selected(argv)[0]}") if graceful else contextlib.nullcontext():
            return _main(argv)
    except KeyboardInterrupt:
        print("hjbtk: interrupted", file=sys.stderr)
        return 130


def _main(argv: list[str]) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        _check_common(args)
        rc = args.func(args)
    except USER_ERRORS as e:
        if os.environ.get("HJBTK_DEBUG"):  # the full traceback, for developers
            raise
        print(f"hjbtk: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except MemoryError as e:
        if os.environ.get("HJBTK_DEBUG"):
            raise
        print(f"hjbtk: error: out of memory ({_one_line(e)}); ask for a smaller problem (fewer --cells, a lower "
              f"--degree, fewer --seeds or --num-envs)", file=sys.stderr)
        return 2
    except Exception as e:
        env_error = environment_failure(e)
        if env_error is None or os.environ.get("HJBTK_DEBUG"):
            raise
        print(f"hjbtk: error: {_one_line(env_error)} (run `hjbtk doctor` to check the installation)",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hjbtk: interrupted", file=sys.stderr)
        return 130
    finally:  # the --out folder claimed by the command (studies.runtime.outdir.hold), if it took one
        held = sys.modules.get("studies.runtime.outdir")
        if held is not None:
            held.release()
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
