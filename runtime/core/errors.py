"""The runtime's one error hierarchy: what a user's input, files or hardware can get wrong.

Every error a user can cause (a malformed frame directory or map, a model or map that does not fit,
a query frame or option the API refuses, a camera that cannot be opened) is a ``RelocError`` whose
message names the file (and line) or the value at fault. The command-line tools turn a
``RelocError`` into one line on stderr and exit status 2; anything else is a bug and surfaces as a
traceback. ``RelocError`` is a ``ValueError`` so that code written against the earlier ``ValueError``
contract keeps working.
"""
from __future__ import annotations


class RelocError(ValueError):
    """Base class: the message says what is wrong and where."""


class FrameError(RelocError):
    """A frame directory or one of its files is malformed; the message names the file (and line)."""


class MapError(RelocError):
    """A map folder is malformed or missing; the message names the file."""


class MismatchError(RelocError):
    """A map was built with other models or settings than the runtime has; the message says which."""


class ModelError(RelocError):
    """An ONNX model is missing, unreadable or does not describe itself as the runtime needs."""


class InputError(RelocError):
    """A query frame, its intrinsics or an option value that the API refuses."""


class DeviceError(RelocError):
    """Anything wrong with depthai, the device, its frames or its calibration."""
