"""Ctrl-C in a long run: the first one stops the run at its next checkpoint, a second one stops it at once.

A ``KeyboardInterrupt`` raised wherever Python happens to be can land in a callback that swallows it
(JAX's garbage-collection hook does, and the run then trains on to the end), or between an update and
its checkpoint (and the message then names an update that was never saved).  :class:`StopRequest` turns
the first SIGINT into a flag that the training loop reads after each checkpoint; the second restores the
previous handler and raises as usual.  It takes over SIGINT only from Python's default handler, in the
main thread, and only where asked (a multi-process run keeps the default: its processes must stop at the
same update).
"""

from __future__ import annotations

import signal
import sys
import threading


class StopRequest:
    """Context manager: ``requested`` becomes True at the first Ctrl-C, after printing ``notice``."""

    def __init__(self, notice: str, enabled: bool = True):
        self.requested = False
        self.notice = notice
        self.enabled = enabled
        self._previous = None

    def _handle(self, signum, frame):
        if self.requested:  # the second Ctrl-C: stop now
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
            raise KeyboardInterrupt
        self.requested = True
        print(self.notice, file=sys.stderr, flush=True)

    def __enter__(self) -> StopRequest:
        if (self.enabled and threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc) -> bool:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
        return False
