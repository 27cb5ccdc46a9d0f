"""Atomic result files: bytes, text, JSON, CSV and figures — the one writer of the project.

Every writer puts the bytes into a temporary file in the destination's directory and then
``os.replace``-s it onto the destination, so a reader (or a crash) never sees half a file.
Parent directories are created as needed. Files get the normal mode (0666 less the umask), not
the 0600 of ``mkstemp``: results are meant to be shared.

One NaN convention: JSON has no NaN or infinity, so a non-finite float is written as the string
``"nan"``, ``"inf"`` or ``"-inf"`` (:func:`to_jsonable`); :func:`read_json` turns them back into
floats. CSV cells hold Python's ``repr`` of the float (``nan``, ``inf``), which ``float()`` reads.

It lives in ``hjb_toolkit``, below both ``rl`` and ``studies``, so that the layering stays one-way.
"""

from __future__ import annotations

import csv
import io
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np


def _default_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


_FILE_MODE = _default_mode()


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file + ``os.replace``), normal file mode."""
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


_NON_FINITE = {"nan": float("nan"), "inf": float("inf"), "-inf": float("-inf")}


def from_jsonable(obj: Any) -> Any:
    """Inverse of the NaN convention of :func:`to_jsonable`: ``"nan"``/``"inf"``/``"-inf"`` → float."""
    if isinstance(obj, dict):
        return {k: from_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [from_jsonable(v) for v in obj]
    if isinstance(obj, str) and obj in _NON_FINITE:
        return _NON_FINITE[obj]
    return obj


def read_json(path: str | os.PathLike) -> Any:
    """Read a JSON file written by :func:`write_json` (non-finite floats restored)."""
    return from_jsonable(json.loads(Path(path).read_text()))


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON (NumPy scalars/arrays converted), atomically."""
    text = json.dumps(to_jsonable(obj), indent=2, sort_keys=False) + "\n"
    return write_bytes(path, text.encode("utf-8"))


def write_csv(path: str | os.PathLike, rows: Iterable[dict | Sequence], header: Sequence[str] | None = None) -> Path:
    """Write rows as CSV, atomically.

    Rows are dicts (columns: ``header`` if given, else the union of keys in first-seen order) or,
    with ``header`` given, sequences in the order of ``header``.
    """
    rows = [to_jsonable(r) for r in rows]
    if header is not None:
        rows = [r if isinstance(r, dict) else dict(zip(header, r, strict=True)) for r in rows]
    fields: list[str] = list(header) if header is not None else []
    for r in rows:
        for k in r:
            if k not in fields:
                fields.append(k)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n", restval="")
    writer.writeheader()
    writer.writerows(rows)
    return write_bytes(path, buf.getvalue().encode("utf-8"))


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write a string (UTF-8), atomically."""
    return write_bytes(path, text.encode("utf-8"))


def save_figure(fig, path_stem: str | os.PathLike, formats: Sequence[str] = ("png", "pdf"), *,
                close: bool = True, dpi: int = 150) -> list[Path]:
    """Save a matplotlib figure as ``path_stem.<fmt>`` for each format, atomically, then close it.

    Returns the written paths, in the order of ``formats``.
    """
    stem = Path(path_stem)
    written = []
    try:
        for fmt in formats:
            fmt = fmt.lstrip(".").lower()
            buf = io.BytesIO()
            fig.savefig(buf, format=fmt, dpi=dpi, bbox_inches="tight")
            written.append(write_bytes(stem.parent / f"{stem.name}.{fmt}", buf.getvalue()))
    finally:
        pyplot = sys.modules.get("matplotlib.pyplot")  # a figure made through pyplot is registered there
        if close and pyplot is not None:
            pyplot.close(fig)
    return written


__all__ = ["from_jsonable", "read_json", "save_figure", "to_jsonable", "write_bytes", "write_csv", "write_json",
           "write_text"]
