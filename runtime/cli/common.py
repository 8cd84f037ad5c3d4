"""Helpers shared by the command-line tools."""
from __future__ import annotations

import sys

from tqdm import tqdm


def progress(iterable, desc: str = "", total: int | None = None, unit: str = "frame"):
    """A progress bar on stderr, quiet when stderr is not a terminal unless RELOC_PROGRESS=1."""
    import os
    disable = not (sys.stderr.isatty() or os.environ.get("RELOC_PROGRESS") == "1")
    return tqdm(iterable, desc=desc, total=total, unit=unit, disable=disable, dynamic_ncols=True)
