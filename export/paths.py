"""Where the export side finds its inputs and puts its outputs: one place for every default path.

``shared_dir()`` is the folder of real data and weights beside the project (``../shared``, or
``$RELOC_SHARED``); ``default_models_dir()`` is the runtime's models folder (``$RELOC_MODELS``
overrides it, as it does for the runtime).
"""
from __future__ import annotations

import os
from pathlib import Path


def shared_dir() -> Path:
    """../shared beside the project (or $RELOC_SHARED)."""
    return Path(os.environ.get("RELOC_SHARED", Path(__file__).resolve().parents[2] / "shared"))


def default_models_dir() -> Path:
    from rgbd_reloc.runtime.inference.onnx_model import models_dir
    return models_dir()


def xfeat_weights() -> Path:
    """The real XFeat checkpoint in shared/."""
    return shared_dir() / "weights" / "xfeat" / "xfeat.pt"


def kitchen_frames() -> Path:
    """The 7-Scenes kitchen in shared/ (parity frames of the exports)."""
    return shared_dir() / "data" / "7scenes-redkitchen"
