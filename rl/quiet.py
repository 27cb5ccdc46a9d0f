"""Import MuJoCo's MJX and Brax without their two known start-up messages, and nothing else.

- ``mujoco.mjx`` prints ``Failed to import warp: …`` and ``Failed to import mujoco_warp: …`` on
  stdout at import when NVIDIA Warp is absent (it is optional, and this project does not use it).
- ``brax.io.mjcf`` warns on every model load that "Brax System, piplines and environments are not
  actively being maintained" (a ``UserWarning``).

Importing this module first (``rl.envs`` does) imports ``mujoco.mjx`` with stdout captured, prints
back every captured line that is not one of the two above, and ignores exactly that one warning.
All other output and warnings stay visible.
"""

from __future__ import annotations

import contextlib
import io
import sys
import warnings

KNOWN_STDOUT_PREFIXES = ("Failed to import warp:", "Failed to import mujoco_warp:")
KNOWN_WARNING = r"Brax System, piplines and environments are not actively being maintained"

warnings.filterwarnings("ignore", message=KNOWN_WARNING, category=UserWarning)


def _import_mjx_quietly() -> None:
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        import mujoco.mjx  # noqa: F401  (the import is the point: it prints, once per process)
    for line in captured.getvalue().splitlines():
        if not line.startswith(KNOWN_STDOUT_PREFIXES):
            print(line, file=sys.stdout)


_import_mjx_quietly()
