"""Atomic result files: bytes, text, JSON, CSV and figures — the one writer of the project.

Every writer puts the bytes into a temporary file in the destination's directory and then
``os.replace``-s it onto the destination, so a reader (or a crash) never sees half a file.
Parent directories are created as needed. Files get the normal mode (0666 less the umask), not
the 0600 of ``mkstemp``: results are meant to be shared.

Errors of the operating system (a full disk ``ENOSPC``, a read-only file system ``EROFS``, a
missing permission ``EACCES``/``EPERM``, a name or path too long ``ENAMETOOLONG``, a quota
``EDQUOT``, ...) while creating the folder or writing the file raise :class:`OutputError`, a
``ValueError`` whose message is one line naming the destination, the cause and what to do (the
command line prints it and exits with status 2). The temporary file is removed first, so a failed
write leaves the destination as it was (absent, or its previous content) and no partial file.

One NaN convention (valid JSON, :func:`to_jsonable`): JSON has no NaN or infinity, so a non-finite
float is written as the tagged object ``{"$float": "nan"}``, ``{"$float": "inf"}`` or
``{"$float": "-inf"}`` (:data:`FLOAT_TAG`); :func:`read_json` and :func:`from_jsonable` turn them
back into floats. A tag is unambiguous (JSON ``null`` would be: it also stands for ``None``), every
JSON reader can parse the file, and :func:`write_json` refuses to write the non-standard tokens
``NaN``/``Infinity`` (``allow_nan=False``). Files written before this convention stored the bare
strings ``"nan"``, ``"inf"``, ``"-inf"``; :func:`from_jsonable` still reads those back as floats
(results already on disk resume), but nothing writes them any more. CSV cells hold Python's
``repr`` of the float (``nan``, ``inf``), which ``float()`` reads.

It lives in ``hjb_toolkit``, below both ``rl`` and ``studies``, so that the layering stays one-way.
"""

from __future__ import annotations

import contextlib
import csv
import errno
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


class OutputError(ValueError):
    """A result file could not be written (an OS error): a user error, one line (module docstring).

    Attributes: ``path`` (the destination), ``errno`` and ``strerror`` of the OS error.
    """

    def __init__(self, path: Path, error: OSError):
        self.path, self.errno, self.strerror = Path(path), error.errno, error.strerror or str(error)
        super().__init__(_output_message(self.path, error))


_HINTS = {
    errno.ENOSPC: "the disk is full: free some space or write to another folder (--out)",
    errno.EDQUOT: "the disk quota is exceeded: free some space or write to another folder (--out)",
    errno.EROFS: "the file system is read-only: write to a writable folder (--out)",
    errno.EACCES: "permission denied: write to a folder you may write in (--out)",
    errno.EPERM: "operation not permitted: write to a folder you may write in (--out)",
    errno.ENAMETOOLONG: "a file name or the path is too long for the file system: use a shorter --out",
    errno.ENOTDIR: "a part of the path is a file, not a folder: use another --out",
    errno.EISDIR: "the destination is a folder: use another --out",
}


def _output_message(path: Path, error: OSError) -> str:
    code = errno.errorcode.get(error.errno, "") if error.errno is not None else ""
    cause = error.strerror or type(error).__name__
    cause = f"{cause} [{code}]" if code else cause
    hint = _HINTS.get(error.errno, "check the folder (--out) and try again")
    text = str(path)
    shown = text if len(text) <= 200 else f"{text[:90]}…{text[-90:]}"  # one readable line, even for ENAMETOOLONG
    return f"cannot write {shown!r}: {cause}; {hint} (that file is left as it was)"


_TEMP_STEM = 32
"""Characters of the destination's name kept in the temporary file's name, so that a name close to
the file system's limit (255 bytes) does not fail for the temporary file alone."""


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file + ``os.replace``), normal file mode.

    Raises:
      OutputError: an OS error while creating the folder or writing (module docstring); the
        temporary file is removed, the destination is untouched.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name[:_TEMP_STEM]}.", suffix=".tmp")
    except OSError as e:
        raise OutputError(path, e) from None
    try:
        try:
            f = os.fdopen(fd, "wb")
        except BaseException:
            os.close(fd)
            raise
        with f:
            f.write(data)
        os.chmod(tmp, _FILE_MODE)  # mkstemp makes 0600; results are meant to be shared
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise OutputError(path, e) from None
        raise
    return path


def to_jsonable(obj: Any) -> Any:
    """Recursively convert NumPy (and JAX) scalars/arrays, tuples, sets and Paths to JSON types;
    non-finite floats to the tagged form ``{"$float": ...}`` (module docstring)."""
    return _convert(obj, _float)


def _convert(obj: Any, real) -> Any:
    """:func:`to_jsonable` with ``real`` applied to every float (the tag for JSON, identity for CSV)."""
    if isinstance(obj, dict):
        return {str(k): _convert(v, real) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [_convert(v, real) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return real(float(obj))
    if isinstance(obj, float):
        return real(obj)
    if isinstance(obj, np.ndarray) or hasattr(obj, "__array__") and not isinstance(obj, (str, bytes)):
        return _convert(np.asarray(obj).tolist(), real)
    return obj


FLOAT_TAG = "$float"
"""The key of the tagged form of a non-finite float: ``{"$float": "nan" | "inf" | "-inf"}``."""

_NON_FINITE = {"nan": float("nan"), "inf": float("inf"), "-inf": float("-inf")}


def _float(x: float):
    # JSON has no NaN/inf: write the tagged form (module docstring), valid JSON that reads back.
    if np.isfinite(x):
        return x
    return {FLOAT_TAG: "nan" if np.isnan(x) else ("inf" if x > 0 else "-inf")}


def from_jsonable(obj: Any) -> Any:
    """Inverse of the NaN convention of :func:`to_jsonable`: ``{"$float": "nan"|"inf"|"-inf"}`` → float
    (and the bare strings ``"nan"``/``"inf"``/``"-inf"`` of files written before it, module docstring)."""
    if isinstance(obj, dict):
        if len(obj) == 1 and isinstance(obj.get(FLOAT_TAG), str) and obj[FLOAT_TAG] in _NON_FINITE:
            return _NON_FINITE[obj[FLOAT_TAG]]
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
    text = json.dumps(to_jsonable(obj), indent=2, sort_keys=False, allow_nan=False) + "\n"
    return write_bytes(path, text.encode("utf-8"))


def write_csv(path: str | os.PathLike, rows: Iterable[dict | Sequence], header: Sequence[str] | None = None) -> Path:
    """Write rows as CSV, atomically.

    Rows are dicts (columns: ``header`` if given, else the union of keys in first-seen order) or,
    with ``header`` given, sequences in the order of ``header``.
    """
    rows = [_convert(r, float) for r in rows]  # floats stay floats: the cell is their repr (nan, inf)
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


_FIGURE_FORMATS: list[tuple[str, ...]] = [("png", "pdf")]
"""The formats :func:`save_figure` writes when its caller names none (the last entry; see :func:`figure_formats`)."""


@contextlib.contextmanager
def figure_formats(formats: Sequence[str]):
    """Within the block, :func:`save_figure` called without ``formats`` writes these instead of PNG
    and PDF (``hjbtk demo``: PNG only, the report links no PDF and each PDF costs about as much CPU
    as its PNG)."""
    _FIGURE_FORMATS.append(tuple(formats))
    try:
        yield
    finally:
        _FIGURE_FORMATS.pop()


def save_figure(fig, path_stem: str | os.PathLike, formats: Sequence[str] | None = None, *,
                close: bool = True, dpi: int = 150) -> list[Path]:
    """Save a matplotlib figure as ``path_stem.<fmt>`` for each format (default PNG and PDF, or what
    :func:`figure_formats` set), atomically, then close it.

    Returns the written paths, in the order of ``formats``.
    """
    formats = _FIGURE_FORMATS[-1] if formats is None else formats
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


__all__ = ["FLOAT_TAG", "OutputError", "figure_formats", "from_jsonable", "read_json", "save_figure", "to_jsonable", "write_bytes", "write_csv", "write_json",
           "write_text"]
