"""What every benchmark script does with its markdown report: the command line it quotes, and the
tail that prints the report, writes it (atomically) and returns the exit status.

The scripts run as ``python benchmarks/bench_*.py``, so this folder is ``sys.path[0]`` and they
import it as ``_report``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Sequence

from hjb_toolkit.io import write_text


def command_line(script: str | os.PathLike, argv: Sequence[str] | None) -> str:
    """``python benchmarks/<script's file name> <arguments>``, as the report's "Command:" line quotes it
    (``argv`` None: this process's arguments)."""
    args = argv if argv is not None else sys.argv[1:]
    return ("python benchmarks/" + Path(script).name + " " + " ".join(args)).strip()


def emit(text: str, out: str | os.PathLike | None) -> int:
    """Print the report ``text`` and write it to ``out`` (UTF-8, atomically; not written when ``out``
    is None or empty). Returns 0, the script's exit status."""
    print(text)
    if out:
        write_text(Path(out), text)
    return 0
