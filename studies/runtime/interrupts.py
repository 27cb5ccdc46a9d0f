"""Graceful stops: SIGINT (Ctrl-C) and SIGTERM turned into a request that a run honours at its next
safe point, for the commands that can stop cleanly (``hjbtk train``).

While a :class:`StopRequest` is active, the first SIGINT or SIGTERM only records itself
(:attr:`StopRequest.requested` becomes ``"SIGINT"`` or ``"SIGTERM"``) and says on stderr that the
run will stop at the end of its current chunk, with a checkpoint; a second one raises
KeyboardInterrupt at once. ``hjbtk``'s main activates it before importing the command (imports
of jax and Brax take seconds), so an early Ctrl-C is not lost either: the run then stops after
its first chunk. The request is passed to :func:`rl.train_loop.run_training` as ``should_stop``
(it is callable). Stdlib only, so it costs nothing at start-up.
"""

from __future__ import annotations

import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""The signals that request a stop."""

_ACTIVE: list["StopRequest"] = []


class StopRequest:
    """A context manager installing the handlers of :data:`SIGNALS` (main thread only; elsewhere
    it installs nothing and never fires). Calling it returns the request (None, "SIGINT", ...)."""

    def __init__(self, what: str = "the run"):
        self.what = what
        self.requested: str | None = None
        self._previous: dict = {}

    def __call__(self) -> str | None:
        return self.requested

    def _handle(self, signum, frame) -> None:
        if self.requested is not None:
            raise KeyboardInterrupt
        self.requested = signal.Signals(signum).name
        print(f"hjbtk: {self.requested}: {self.what} stops at the end of the current chunk, with a checkpoint "
              f"(send it again to stop at once)", file=sys.stderr, flush=True)

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in SIGNALS}
        _ACTIVE.append(self)
        return self

    def __exit__(self, *exc) -> None:
        _ACTIVE.remove(self)
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}


def current() -> StopRequest | None:
    """The innermost active :class:`StopRequest`, or None."""
    return _ACTIVE[-1] if _ACTIVE else None


__all__ = ["SIGNALS", "StopRequest", "current"]
