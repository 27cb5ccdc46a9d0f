"""Checks of an output folder before any work: one line naming the flag, instead of a traceback later.

:func:`check_out` is what every command calls on ``--out`` first (and what
:func:`studies.runtime.outdir.claim` can call): it refuses an empty path (which would write into the
current folder), a path that is a file, a path below a file, and a folder that cannot be written
(probed by creating and deleting a file in the nearest existing folder, so that a read-only file
system or a missing permission is found even when running as root, where ``os.access`` says yes).
Nothing is created; the command makes the folder when it writes its first result.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from hjb_toolkit.io import read_json


def check_out(out: str | os.PathLike | None, flag: str = "--out") -> Path:
    """``out`` as a Path, if a command could create it (if needed) and write into it.

    Raises:
      ValueError: ``out`` is empty, a file, below a file, or its nearest existing folder is not
        writable — one line naming ``flag``.
    """
    if out is None or not str(out).strip():
        raise ValueError(f"{flag} must not be empty (an empty path would write into the current folder); "
                         f"give a folder name")
    path = Path(out).expanduser()
    try:
        return _check_out(out, path, flag)
    except OSError as e:  # a name longer than NAME_MAX, a path longer than PATH_MAX, a loop of links, ...
        raise ValueError(f"{flag} {str(out)[:80]!r}{'...' if len(str(out)) > 80 else ''}: "
                         f"{e.strerror or type(e).__name__}; give a shorter or other folder") from None


def _check_out(out, path: Path, flag: str) -> Path:
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {str(out)!r} is a file, not a folder; give a new or existing folder")
    existing = path
    while not existing.exists():
        if existing.is_symlink():  # a dangling link: mkdir would fail on it
            raise ValueError(f"{flag} {str(out)!r}: {str(existing)!r} is a broken symbolic link")
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{flag} {str(out)!r} lies below {str(existing)!r}, which is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(dir=existing, prefix=".hjbtk-write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ValueError(f"{flag} {str(out)!r}: cannot write in {str(existing)!r} "
                         f"({e.strerror or type(e).__name__}); give a writable folder") from None
    return path


def read_config(path: str | os.PathLike, flag: str = "--out") -> dict:
    """The JSON object in an output folder's ``config.json`` (non-finite floats restored,
    :func:`hjb_toolkit.io.read_json`).

    Raises:
      ValueError: the file cannot be read, is not JSON, or holds something other than an object —
        one line naming ``flag`` and the folder.
    """
    path = Path(path)
    folder = str(path.parent)
    try:
        config = read_json(path)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{flag} {folder!r} has an unreadable config.json ({e}); use another folder") from None
    if not isinstance(config, dict):
        raise ValueError(f"{flag} {folder!r} has a config.json that holds a JSON {type(config).__name__}, not an "
                         f"object of settings; use another folder (nothing was overwritten)")
    return config


__all__ = ["check_out", "read_config"]
