"""Ctrl-C as a request to stop after the current frame, for loops over many frames."""
from __future__ import annotations

import signal
import threading

from .log import get_logger


class StopFlag:
    """Set by the first Ctrl-C (SIGINT); a second one raises KeyboardInterrupt as usual."""

    def __init__(self):
        self.set = False
        self._old = None

    def __call__(self) -> bool:
        return self.set

    def _handler(self, signum, frame):
        if self.set:
            raise KeyboardInterrupt
        self.set = True
        get_logger("stop").warning("stopping after the current frame (Ctrl-C again to abort)")

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
