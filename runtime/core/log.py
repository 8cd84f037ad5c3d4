"""The library's messages go to the ``rgbd_reloc`` logger (``logging``), never to print.

A function that reports progress in words takes ``log`` (a callable of one string), None by
default: ``emitter(log, name)`` then gives the ``rgbd_reloc.<name>`` logger's ``info``. An
application configures ``logging`` as it likes (a ROS node routes it to rosout); the command-line
tools call ``cli_logging()``, which prints the messages to stderr as they always were printed.
"""
from __future__ import annotations

import logging
import sys

LOGGER = logging.getLogger("rgbd_reloc")


def get_logger(name: str) -> logging.Logger:
    return logging.getLogger(f"rgbd_reloc.{name}")


def emitter(log, name: str):
    """``log`` when given, else the ``rgbd_reloc.<name>`` logger's ``info``."""
    return log if log is not None else get_logger(name).info


class _CliHandler(logging.StreamHandler):
    """Messages as bare lines on the stderr of the moment (a test's captured one included)."""

    def __init__(self):
        super().__init__()
        self.setFormatter(logging.Formatter("%(message)s"))

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def cli_logging(level: int = logging.INFO) -> None:
    """Print the library's messages of ``level`` and above to stderr, one bare line each (once)."""
    if not any(isinstance(h, _CliHandler) for h in LOGGER.handlers):
        LOGGER.addHandler(_CliHandler())
    LOGGER.setLevel(level)
