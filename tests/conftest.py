"""Shared test fixtures: the real data in ../shared, found by path (never copied into the project).

Two tiers. A test that uses one of the ``SHARED_FIXTURES`` (directly or through another fixture) is
marked ``shared``: it runs on the real data and fails under CI (CI=true) when ../shared is missing,
skipping elsewhere. Every other test runs on the embedded demo scene and on scenes and arrays the
tests generate, so ``pytest -m "not shared"`` is the tier that needs nothing beside the project.
Tolerances shared by several tests live in tests/tolerances.py.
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


SHARED_FIXTURES = ("shared_dir", "kitchen_dir", "tum_dir", "xfeat_weights", "make_split_tool")


def pytest_configure(config):
    config.addinivalue_line("markers", "shared: needs the real data in ../shared (see tests/conftest.py)")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if any(f in SHARED_FIXTURES for f in getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.shared)
