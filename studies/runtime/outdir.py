"""Output folders: one run's settings per folder, one writer at a time, results kept cell by cell.

Every command that writes an ``--out`` folder (the studies, ``solve``, ``train``, ``evaluate``,
``rates``, ``expected``, ``tune``, ``demo``) claims it first (a study with :func:`claim`, a
one-shot command's ``run(args)`` with :func:`hold`, after validating its arguments)::

    with outdir.claim(out, "value-error", settings) as out:   # out: a Path
        cells = outdir.Cells(out)
        for key in grid:
            if key in cells:                # finished by an earlier, interrupted run
                row = cells.read(key)
            else:
                row = compute(key)
                cells.write(key, row)       # atomic: a kill -9 leaves it whole or absent
        write_tables(out, ...)

What a claim guarantees:

- **One writer.** The claim holds an exclusive ``fcntl.flock`` on ``out/.hjbtk.lock`` (which
  records the holder's PID) until the ``with`` block ends, then removes the file (still holding
  the lock; a waiter checks after its flock that it holds the file now at the path); the lock dies
  with the process, so a killed run never holds the folder, and a run that ends — finished or
  failed (a full disk) — leaves no lock file. Folders a failed claim created and left empty are
  removed. A second writer is refused at once with
  :class:`FolderInUse` naming the holder's PID (the CLI prints it as one line, exit status 2).
- **One kind.** ``config.json`` records the kind (``"study"``: the study or command name) and
  the settings. A folder of another kind is refused; so is a non-empty folder without
  ``config.json`` (someone else's files).
- **One grid (the "refuse" rule).** A rerun with the *same* settings is a resume: finished cells
  are kept and skipped. A rerun with *different* settings — another grid (e.g. ``--problems
  lq2d`` into a folder of ``--problems ou1d``) or other shared settings — is refused before
  anything is written, naming the first differing setting. Rows are therefore never dropped or
  mixed: the tables of a folder are always those of the one grid its ``config.json`` describes.
  To compare two grids, write them to two folders. (Joining grids was the alternative; it was
  not chosen because a union of two grids' lists describes cells that neither run computed.)
- ``info`` (machine, start time, ...) is recorded in ``config.json`` under ``"run_info"`` and is
  not compared.

Errors (all :class:`ValueError`, one line, nothing written): an empty ``--out``, a path that is a
file or lies under a file, a folder that cannot be created or written, another kind, another
grid, a foreign non-empty folder, a folder in use.

Per-cell results: :class:`Cells` keeps one file per finished cell in ``out/cells/``, written
atomically (:mod:`hjb_toolkit.io`), named by the cell's key. JSON (:meth:`Cells.write`, the NaN
convention of hjb_toolkit.io) for rows; :meth:`Cells.write_object` (pickle) for results with
arrays that the final tables and figures are drawn from. A study's final tables are built from
the cells in the order of its grid, so a resumed run writes the same tables as an uninterrupted
one.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import pickle
import re
from pathlib import Path
from typing import Any, Iterator

from hjb_toolkit.io import read_json, to_jsonable, write_bytes, write_json
from studies.runtime import fingerprint as _fp
from studies.runtime.paths import check_out, read_config

LOCK_NAME = ".hjbtk.lock"
"""The lock file inside a claimed folder (it records the holder's PID)."""
CELLS_NAME = "cells"
"""The per-cell results folder inside a claimed folder."""
INFO_KEY = "run_info"
"""The key of config.json holding what describes a run but does not define its results."""


class FolderInUse(ValueError):
    """Another process holds the folder's lock."""


def _name(out: Path) -> str:
    return repr(str(out))


def _json_form(obj: Any) -> Any:
    return json.loads(json.dumps(to_jsonable(obj)))


def check(out: str | os.PathLike, kind: str, settings: dict, *, free: tuple[str, ...] = (),
          fingerprints: dict | None = None) -> Path:
    """Raise ValueError if ``out`` cannot be claimed for ``kind`` with ``settings``; create nothing.

    Use it to refuse a wrong folder before costly work (e.g. building an executor) that precedes
    :func:`claim`. :func:`claim` checks again under the lock. ``free``: settings recorded but not
    compared (nothing kept per cell depends on them). ``fingerprints``: the problems'
    (:mod:`studies.runtime.fingerprint`), compared with those of the folder's config.json when it
    has them; None: computed from ``settings``.
    """
    out = check_out(out)  # empty, a file, below a file, not writable (studies.runtime.paths)
    cfg_path = out / "config.json"
    if cfg_path.exists():
        old = read_config(cfg_path)  # unreadable or not a JSON object
        old_kind = old.get("study")
        if old_kind != kind:
            raise ValueError(f"--out {_name(out)} holds results of study {old_kind!r}, not {kind!r}; "
                             f"use another folder (nothing was overwritten)")
        old_prints = old.get(_fp.KEY)
        old = {k: v for k, v in old.items() if k not in ("study", INFO_KEY, _fp.KEY, *free)}
        new = {k: v for k, v in _json_form(settings).items() if k not in free}
        for key in dict.fromkeys([*new, *old]):
            if _json_form(old.get(key)) != new.get(key):
                raise ValueError(f"--out {_name(out)} holds a {kind} run with {key}={old.get(key)!r}, this run has "
                                 f"{key}={new.get(key)!r}; a folder holds one grid: rerun with its settings to "
                                 f"resume, or use another folder (nothing was overwritten)")
        if isinstance(old_prints, dict):
            changed = _fp.changes(old_prints, _fp.fingerprints(settings) if fingerprints is None else fingerprints)
            if changed:
                raise ValueError(f"--out {_name(out)} holds a {kind} run of another problem: {'; '.join(changed)} "
                                 f"since that run; its cells would mix two problems: use another folder, or "
                                 f"restore the problem to resume (nothing was overwritten)")
    elif out.is_dir():
        try:
            foreign = [p.name for p in out.iterdir() if p.name != LOCK_NAME]
        except OSError as e:
            raise ValueError(f"--out {_name(out)} cannot be read ({e.strerror})") from None
        if foreign:
            raise ValueError(f"--out {_name(out)} is not empty and holds no hjbtk results (no config.json); "
                             f"use an empty or new folder")
    return out


@contextlib.contextmanager
def lock(out: str | os.PathLike) -> Iterator[Path]:
    """Hold an exclusive lock on the folder ``out`` (created) for the ``with`` block.

    Raises:
      FolderInUse: another process holds it (the message names its PID).
      ValueError: the folder cannot be created or its lock file written.
    """
    out = Path(out)
    created = _missing_parents(out)
    for _attempt in range(10):
        fd = _open_lock(out, created)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise ValueError(f"--out {_name(out)} cannot be locked ({e.strerror})") from None
            raise FolderInUse(f"--out {_name(out)} is in use by another hjbtk run (PID {pid}); wait for it to "
                              f"finish or use another folder") from None
        if _same_file(fd, out / LOCK_NAME):
            break
        os.close(fd)  # the holder removed the file between our open and flock: lock the new one
    else:
        raise ValueError(f"--out {_name(out)} cannot be locked (its lock file keeps changing)")
    try:
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError as e:
            raise ValueError(f"--out {_name(out)} cannot be written ({e.strerror})") from None
        yield out
    finally:
        # Remove the lock file while still holding the lock (a waiter that opened it sees, after its
        # flock, that the path is no longer its file, and retries): no stale .hjbtk.lock, ever.
        with contextlib.suppress(OSError):
            os.unlink(out / LOCK_NAME)
        os.close(fd)  # releases the lock
        _remove_if_empty(created)


def _missing_parents(out: Path) -> list[Path]:
    """``out`` and its parents that do not exist yet, deepest first (what creating it makes)."""
    missing, p = [], out
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    return missing


def _open_lock(out: Path, created: list[Path]) -> int:
    try:
        out.mkdir(parents=True, exist_ok=True)
        return os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as e:
        _remove_if_empty(created)
        raise ValueError(f"--out {_name(out)} cannot be created or written ({e.strerror})") from None


def _same_file(fd: int, path: Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _remove_if_empty(created: list[Path]) -> None:
    """Remove the folders a claim created that are still empty (a run that failed before writing)."""
    for folder in created:
        try:
            folder.rmdir()
        except OSError:
            return


def holder(out: str | os.PathLike) -> int | None:
    """The PID of the process that holds ``out``'s lock, or None if nobody holds it."""
    path = Path(out) / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            text = os.pread(fd, 32, 0).decode(errors="replace").strip()
            return int(text) if text.isdigit() else None
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


@contextlib.contextmanager
def claim(out: str | os.PathLike, kind: str, settings: dict, *, info: dict | None = None,
          free: tuple[str, ...] = ()) -> Iterator[Path]:
    """Claim the folder ``out`` for a run of ``kind`` with ``settings`` for the ``with`` block.

    Checks (:func:`check`) before creating anything, takes the lock (:func:`lock`), checks again
    under it, then writes ``out/config.json`` = ``{"study": kind, **settings, "run_info": info}``.

    Args:
      out: the output folder (created if missing).
      kind: the study or command name (``config["study"]``).
      settings: JSON-able settings that define the results (the grid included); a rerun must give
        the same ones (module docstring: the "refuse" rule).
      info: JSON-able facts about this run that are recorded, not compared.
      free: settings recorded that a rerun may change (nothing kept per cell depends on them).

    config.json also records the fingerprint of every problem the settings name
    (:mod:`studies.runtime.fingerprint`: the factory's source and its coefficients at probe points);
    a rerun whose problems changed is refused, naming what changed.

    Yields:
      ``out`` as a Path.

    Raises:
      ValueError: refused (module docstring); FolderInUse if another process holds it.
    """
    prints = _fp.fingerprints(settings)
    out = check(out, kind, settings, free=free, fingerprints=prints)
    with lock(out):
        check(out, kind, settings, free=free, fingerprints=prints)  # another writer may have claimed it meanwhile
        record = {"study": kind, **_json_form(settings)}
        if prints:
            record[_fp.KEY] = prints
        if info is not None:
            record[INFO_KEY] = info
        try:
            write_json(out / "config.json", record)
        except OSError as e:
            raise ValueError(f"--out {_name(out)} cannot be written ({e.strerror or e})") from None
        yield out


_HELD = contextlib.ExitStack()


def hold(out: str | os.PathLike, kind: str, settings: dict, *, info: dict | None = None) -> Path:
    """:func:`claim` without a ``with`` block, for a command's ``run(args)``: the claim is held
    until :func:`release` (which ``hjbtk``'s main calls when the command returns) or the process
    ends. Returns ``out`` as a Path."""
    return _HELD.enter_context(claim(out, kind, settings, info=info))


def release() -> None:
    """Release every claim taken by :func:`hold` in this process."""
    _HELD.close()


def command_settings(args, skip: tuple[str, ...] = ()) -> dict:
    """The settings of a command's parsed ``args`` for :func:`claim`: every argument except
    ``out``, ``func``, ``command``, ``quiet`` and ``skip``, JSON-able (paths as strings)."""
    drop = {"out", "func", "command", "quiet", *skip}
    return {k: _json_form(v) for k, v in vars(args).items() if k not in drop}


def cell_name(key: Any) -> str:
    """The file stem of a cell: its key, readable and file-safe, plus a short hash of the key."""
    text = json.dumps(to_jsonable(key), sort_keys=True)
    readable = re.sub(r"[^A-Za-z0-9.=+-]+", "_", "_".join(map(str, key)) if isinstance(key, (list, tuple))
                      else str(key)).strip("_")[:80]
    return f"{readable}-{hashlib.sha1(text.encode()).hexdigest()[:10]}"


class Cells:
    """The finished cells of a claimed folder: one atomically written file per cell in ``out/cells``.

    A key is anything JSON-able (a tuple of the cell's grid values, a dict, a string); equal keys
    name the same file. ``key in cells`` says whether it finished.
    """

    def __init__(self, out: str | os.PathLike):
        self.dir = Path(out) / CELLS_NAME

    def _path(self, key: Any, suffix: str) -> Path:
        return self.dir / f"{cell_name(key)}{suffix}"

    def __contains__(self, key: Any) -> bool:
        return self._path(key, ".json").exists() or self._path(key, ".pkl").exists()

    def path(self, key: Any) -> Path | None:
        """The file of a finished cell, or None."""
        for suffix in (".json", ".pkl"):
            if self._path(key, suffix).exists():
                return self._path(key, suffix)
        return None

    def write(self, key: Any, value: Any) -> Path:
        """Record a finished cell's JSON-able ``value`` (rows, a dict), atomically."""
        return write_json(self._path(key, ".json"), {"key": key, "value": value})

    def write_object(self, key: Any, value: Any) -> Path:
        """Record a finished cell's ``value`` of any picklable type (arrays, dataclasses), atomically."""
        return write_bytes(self._path(key, ".pkl"), pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL))

    def read(self, key: Any) -> Any:
        """The value recorded for ``key`` (KeyError if the cell has not finished)."""
        path = self.path(key)
        if path is None:
            raise KeyError(key)
        if path.suffix == ".pkl":
            return pickle.loads(path.read_bytes())
        return read_json(path)["value"]


__all__ = ["CELLS_NAME", "Cells", "FolderInUse", "INFO_KEY", "LOCK_NAME", "cell_name", "check", "claim",
           "command_settings", "hold", "holder", "lock", "release"]
