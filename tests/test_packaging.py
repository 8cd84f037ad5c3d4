"""The wheel: one namespace rgbd_reloc with runtime/export/models inside, no bare top-level modules."""
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # built from a copy of the sources, as a clean clone would be: a developer's stale build/
    # folder would otherwise put modules that no longer exist into the wheel
    src = tmp_path_factory.mktemp("src")
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in ("runtime", "export", "models"):
        shutil.copytree(ROOT / name, src / name, ignore=skip)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(out), str(src)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = out.glob("rgbd_reloc-*.whl")
    return whl


def test_wheel_holds_one_namespace(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"rgbd_reloc", next(t for t in tops if t.endswith(".dist-info"))}
    assert "rgbd_reloc/__init__.py" not in names          # a namespace: the two halves may install apart
    for mod in ("rgbd_reloc/runtime/io/frames.py", "rgbd_reloc/runtime/core/geometry.py",
                "rgbd_reloc/runtime/cli/frames.py", "rgbd_reloc/export/__init__.py",
                "rgbd_reloc/models/__init__.py"):
        assert mod in names
    # every source module and nothing else (a stale build/ folder must not leak removed modules in)
    sources = {"rgbd_reloc/" + p.relative_to(ROOT).as_posix() for side in ("runtime", "export")
               for p in (ROOT / side).rglob("*.py")}
    shipped = {n for n in names if n.endswith(".py") and n.split("/")[1] in ("runtime", "export")}
    assert shipped == sources, sorted(shipped ^ sources)
    entry = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "reloc-frames = rgbd_reloc.runtime.cli.frames:main" in entry


def test_wheel_ships_the_models_and_demo_scene_in_the_repository(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for p in list((ROOT / "models").glob("*.onnx")) + list((ROOT / "models").glob("*.json")):
        assert f"rgbd_reloc/models/{p.name}" in names, p.name
    demo = ROOT / "runtime" / "demo"
    for p in demo.rglob("*") if demo.exists() else []:
        if p.is_file():
            assert "rgbd_reloc/runtime/" + p.relative_to(ROOT / "runtime").as_posix() in names, p
