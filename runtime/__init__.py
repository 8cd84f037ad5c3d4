"""rgbd_reloc.runtime: the edge half of rgbd-reloc (NumPy + onnxruntime + OpenCV, never torch).

What a robot's code needs, importable from here::

    from rgbd_reloc.runtime import Localizer, LocalizerConfig, Intrinsics, RelocError

    loc = Localizer.from_map("kitchen.map", alpha="auto")
    res = loc.localize(color_bgr, depth_m, Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5))

The layers below (``core``, ``io``, ``inference``, ``features``, ``map``, ``retrieval``, ``pose``,
``mapping``, ``eval``, ``device``, ``bench``, ``cli``) are the implementation; docs/INTERFACES.md
lists this API and the file formats. Names are imported on first use, so ``import
rgbd_reloc.runtime`` stays light (no onnxruntime until a ``Localizer`` is asked for).
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "Localizer": "localizer",
    "LocalizationResult": "localizer",
    "LocalizerConfig": "config",
    "PoseConfig": "pose.config",
    "pose_preset": "pose.config",
    "Intrinsics": "core.camera",
    "open_frames": "io.frames",
    "FrameWriter": "io.frames",
    "build_map": "mapping.build",
    "load_map": "map.format",
    "RelocError": "core.errors",
    "FrameError": "core.errors",
    "MapError": "core.errors",
    "MismatchError": "core.errors",
    "ModelError": "core.errors",
    "InputError": "core.errors",
    "DeviceError": "core.errors",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
