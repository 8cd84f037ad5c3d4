"""JSON files a user hands in, read with the file and line of a fault."""
from __future__ import annotations

import json
from pathlib import Path

from .errors import FrameError


def read_json(path: Path, error: type[Exception] = None) -> dict:
    """A JSON file's content; a missing file or invalid JSON raises ``error`` (default
    ``FrameError``) naming the file and, for invalid JSON, the line."""
    error = error or FrameError
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(f"{path}: missing") from None
    except json.JSONDecodeError as e:
        raise error(f"{path}:{e.lineno}: invalid JSON ({e.msg})") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file (a JSON file was expected)") from None
