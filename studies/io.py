"""Atomic result files: JSON, CSV and text.

Every writer puts the bytes into a temporary file in the destination's directory and then
``os.replace``-s it onto the destination, so a reader (or a crash) never sees half a file.
Parent directories are created as needed.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable

import numpy as np


def _default_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


_FILE_MODE = _default_mode()


def _atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, _FILE_MODE)  # mkstemp makes 0600; results are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def to_jsonable(obj: Any) -> Any:
    """Recursively convert NumPy (and JAX) scalars/arrays, tuples, sets and Paths to JSON types."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return _float(float(obj))
    if isinstance(obj, float):
        return _float(obj)
    if isinstance(obj, np.ndarray) or hasattr(obj, "__array__") and not isinstance(obj, (str, bytes)):
        return to_jsonable(np.asarray(obj).tolist())
    return obj


def _float(x: float):
    # JSON has no NaN/inf; write them as strings rather than produce invalid JSON.
    return x if np.isfinite(x) else str(x)


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON (NumPy scalars/arrays converted), atomically."""
    text = json.dumps(to_jsonable(obj), indent=2, sort_keys=False) + "\n"
    return _atomic_write_bytes(path, text.encode("utf-8"))


def write_csv(path: str | os.PathLike, rows: Iterable[dict]) -> Path:
    """Write a list of dicts as CSV (columns: union of keys in first-seen order), atomically."""
    rows = [to_jsonable(r) for r in rows]
    fields: list[str] = []
    for r in rows:
        for k in r:
            if k not in fields:
                fields.append(k)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return _atomic_write_bytes(path, buf.getvalue().encode("utf-8"))


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write a string (UTF-8), atomically."""
    return _atomic_write_bytes(path, text.encode("utf-8"))


__all__ = ["write_json", "write_csv", "write_text", "to_jsonable"]
