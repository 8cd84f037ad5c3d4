"""Progress bars for long work (map builds, runs over frame directories, calibration)."""
from __future__ import annotations

import os
import sys

from tqdm import tqdm


def progress(iterable, desc: str = "", total: int | None = None, unit: str = "frame"):
    """A progress bar on stderr, quiet when stderr is not a terminal unless RELOC_PROGRESS=1."""
    disable = not (sys.stderr.isatty() or os.environ.get("RELOC_PROGRESS") == "1")
    return tqdm(iterable, desc=desc, total=total, unit=unit, disable=disable, dynamic_ncols=True)
