"""Where the runtime keeps what it builds once and reuses (maps built from frames, bags read)."""
from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """``$RELOC_CACHE``, else ``$XDG_CACHE_HOME/rgbd-reloc`` (``~/.cache/rgbd-reloc``)."""
    base = os.environ.get("RELOC_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "rgbd-reloc")
    return Path(base)
