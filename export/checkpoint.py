"""Reading and writing the export side's torch files: plain dicts (tensors, numbers, strings),
loaded with ``weights_only=True``, written through a temporary file so that an interrupted save
never leaves half a checkpoint."""
from __future__ import annotations

from pathlib import Path

import torch


def write_state(path, state: dict) -> Path:
    path = Path(path)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)
    return path


def read_state(path, what: str = "checkpoint", fmt: str | None = None, writer: str = ""):
    """The object in a torch file; with ``fmt``, a dict whose ``format`` is ``fmt`` (else a
    ValueError naming ``what`` and, when given, the ``writer`` command that makes them)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{path}: not a loadable {what} ({e})") from e
    if fmt is not None and (not isinstance(state, dict) or state.get("format") != fmt):
        raise ValueError(f"{path}: not an rgbd-reloc {what}" + (f" ({writer} writes them)" if writer else ""))
    return state
