"""JSON files a user hands in, read with the file and line of a fault."""
from __future__ import annotations

import json
from pathlib import Path

from .errors import FrameError


def read_json(path: Path, error: type[Exception] = None) -> dict:
    """A JSON file's object; a missing file, invalid JSON or another value than an object raises
    ``error`` (default ``FrameError``) naming the file and, for invalid JSON, the line."""
    error = error or FrameError
    try:
        value = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(f"{path}: missing") from None
    except json.JSONDecodeError as e:
        raise error(f"{path}:{e.lineno}: invalid JSON ({e.msg})") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file (a JSON file was expected)") from None
    if not isinstance(value, dict):        # every JSON file of the project is an object
        raise error(f"{path}: expected a JSON object ({{...}}), got {type(value).__name__}")
    return value
