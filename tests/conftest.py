"""Shared test fixtures: the real data in ../shared, found by path (never copied into the project).

A test that needs ../shared fails under CI (CI=true) when it is missing, and skips elsewhere.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("RELOC_SHARED", ROOT.parent / "shared"))


def _need(path: Path) -> Path:
    if path.exists():
        return path
    msg = f"{path} not found: the shared data lies at ../shared (or set RELOC_SHARED)"
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(msg)
    pytest.skip(msg)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _need(SHARED)


@pytest.fixture(scope="session")
def kitchen_dir() -> Path:
    return _need(SHARED / "data" / "7scenes-redkitchen")


@pytest.fixture(scope="session")
def tum_dir() -> Path:
    return _need(SHARED / "data" / "tum-fr1-rpy-30")


@pytest.fixture(scope="session")
def xfeat_weights() -> Path:
    return _need(SHARED / "weights" / "xfeat" / "xfeat.pt")


@pytest.fixture(scope="session")
def make_split_tool() -> Path:
    return _need(SHARED / "tools" / "make_split.py")
