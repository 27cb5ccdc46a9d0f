"""Session-wide test settings (at the repository root, so that the packages, not tests/<pkg>/, are on sys.path).

JAX's persistent compilation cache is kept between test runs in one folder per jax/jaxlib version
and CPU (:func:`jax_cache_dir`), so a program that an earlier run, another test or a Ray worker
process compiled identically is loaded instead of compiled. Results do not change; only the
repeated XLA compilation of the Brax/PPO programs is saved. ``JAX_COMPILATION_CACHE_DIR`` (a
folder, or empty to disable) or ``HJBTK_TEST_CACHE`` (the parent of the keyed folders) override it.

The shared tiny configurations (:mod:`tests.tiny`) are fixtures; the PPO trainer cache
(``rl.train_loop``, 4 entries for users) is raised for the test session, so that the test modules'
PPO shapes are each compiled once per run.
"""

import hashlib
import importlib.metadata
import os
import platform
import sys
import tempfile
from pathlib import Path

import pytest

pytest_plugins = ("tests.tiny",)

TRAINER_CACHE_SIZE = 16
"""Trainer/compiled-chunk cache entries (``rl.train_loop._CACHE``) for a test session: more than the
distinct PPO compile keys of the default suite, so none is compiled twice in one run."""


def _cpu_signature() -> str:
    """The CPU model and its feature flags (/proc/cpuinfo on Linux; the platform's words elsewhere):
    what XLA:CPU compiles for, so a folder is never shared by two CPUs."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        wanted = ("model name", "flags")
        return "\n".join(sorted({ln.split(":", 1)[1].strip() for ln in lines if ln.split(":", 1)[0].strip() in wanted}))
    except OSError:
        return f"{platform.machine()} {platform.processor()}"


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "none"


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def jax_cache_dir() -> Path:
    """``<parent>/jax-<jax version>-<jaxlib version>-<12 hex digits of sha256(CPU model and flags)>``:
    parent ``$HJBTK_TEST_CACHE``, else ``$XDG_CACHE_HOME/hjbtk-tests`` (``~/.cache/hjbtk-tests``), else,
    where that cannot be written, ``<tmp>/hjbtk-tests-<uid>``. Outside the clone, so CI's fresh
    clones on one machine share it."""
    cpu = hashlib.sha256(_cpu_signature().encode()).hexdigest()[:12]
    name = f"jax-{_version('jax')}-{_version('jaxlib')}-{cpu}"
    if os.environ.get("HJBTK_TEST_CACHE"):
        return Path(os.environ["HJBTK_TEST_CACHE"]) / name
    cache_home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    for parent in (cache_home / "hjbtk-tests", Path(tempfile.gettempdir()) / f"hjbtk-tests-{os.getuid()}"):
        if _writable(parent / name):
            return parent / name
    return Path(tempfile.mkdtemp(prefix="hjbtk-jax-cache-"))


os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(jax_cache_dir()))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
# No JAX_COMPILATION_CACHE_MAX_SIZE: with it jax keeps an "-atime" file per entry and fails ("Error
# writing persistent compilation cache entry", a UserWarning) on any entry written without one, as by
# a process that had no size limit (hjbtk itself). The folder is per jax/jaxlib version: delete it freely.
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session", autouse=True)
def _large_trainer_cache():
    """Raise rl.train_loop's LRU cache for the session (the test modules import it at collection)."""
    train_loop = sys.modules.get("rl.train_loop")
    if train_loop is None:
        yield
        return
    before = train_loop._CACHE.maxsize
    train_loop._CACHE.maxsize = max(before, TRAINER_CACHE_SIZE)
    yield
    train_loop._CACHE.maxsize = before


@pytest.fixture(scope="module")
def float64():
    """float64 JAX for one test module's tests, restored after them: a module that needs it says
    ``pytestmark = pytest.mark.usefixtures("float64")``. A module-level
    ``jax.config.update("jax_enable_x64", True)`` runs at collection and so switches every test of the
    session to float64, which broke the float32 simulator and environment tests that ran after it."""
    import jax

    with jax.enable_x64(True):
        yield


HEAVY_LIST = Path(__file__).parent / "tests" / "heavy.txt"
"""Test functions that run in .ci/run's heavy stage (``-m heavy``), not in the default suite (issue 31:
the default suite under 15 minutes on 2 cores, and nothing it caught lost: CI runs both). One
``file::function`` a line; written by tests/make_heavy_list.py from measured durations."""


def heavy_functions() -> set[str]:
    lines = HEAVY_LIST.read_text().splitlines() if HEAVY_LIST.is_file() else []
    return {ln.split("#", 1)[0].strip() for ln in lines if ln.split("#", 1)[0].strip()}


@pytest.hookimpl(tryfirst=True)  # before the mark plugin applies -m
def pytest_collection_modifyitems(config, items):
    heavy = heavy_functions()
    for item in items:
        if item.nodeid.split("[", 1)[0] in heavy:
            item.add_marker(pytest.mark.heavy)
