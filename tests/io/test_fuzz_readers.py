"""Fuzzing the readers a user hands files to (hypothesis, a bounded number of cases): a frame
directory's frames.csv, poses.txt and intrinsics.json, a TUM folder's lists, a map header and a run's
results.jsonl. Whatever the bytes, each either reads or raises the one error type of its kind,
naming the file: never another exception. Needs nothing beside the project."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rgbd_reloc.runtime import FrameError, FrameWriter, Intrinsics, RelocError, open_frames

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
TINY = Intrinsics(8, 6, 10.0, 10.0, 4.0, 3.0)
# text made of what these files are made of, and some of what breaks them
TOKENS = st.sampled_from(["0", "1", "-1", "12", "0.5", "1e9", "nan", "inf", "-inf", ",", " ", "\t", "#", "\"",
                          "color/000000.png", "depth/000000.png", "../x.png", "abc", "é", "\x00", ".", "-", "1,2"])
LINES = st.lists(st.lists(TOKENS, max_size=10).map("".join), max_size=8).map("\n".join)
JSON = st.recursive(st.none() | st.booleans() | st.integers(-10, 10**6) | st.floats(allow_nan=True) | st.text(max_size=5),
                    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=4),
                    max_leaves=8)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("fz") / "f"
    with FrameWriter(root, TINY) as w:
        for i in range(3):
            w.add(np.zeros((6, 8, 3), np.uint8), np.ones((6, 8), np.float32), i * 0.1, np.eye(4))
    return root


def _read_all(root):
    """open and read every frame, the way a run would"""
    for fr in open_frames(root):
        fr.rgbd()
        _ = fr.pose


def _variant(folder, tmp_path, name, text) -> Path:
    root = tmp_path / "v"
    if root.exists():
        shutil.rmtree(root)
    shutil.copytree(folder, root)
    (root / name).write_text(text)
    return root


@FUZZ
@given(body=LINES)
def test_frames_csv(folder, tmp_path, body):
    root = _variant(folder, tmp_path, "frames.csv", "index,timestamp,color,depth\n" + body)
    try:
        _read_all(root)
    except FrameError as e:
        assert "frames.csv" in str(e) or str(root) in str(e)


@FUZZ
@given(body=LINES)
def test_poses_txt(folder, tmp_path, body):
    root = _variant(folder, tmp_path, "poses.txt", body)
    try:
        _read_all(root)
    except FrameError as e:
        assert "poses.txt" in str(e)


@FUZZ
@given(value=JSON)
def test_intrinsics_json(folder, tmp_path, value):
    root = _variant(folder, tmp_path, "intrinsics.json", json.dumps(value))
    try:
        _read_all(root)
    except FrameError as e:
        assert "intrinsics.json" in str(e)


@FUZZ
@given(rgb=LINES, depth=LINES, gt=LINES)
def test_tum_lists(tmp_path, rgb, depth, gt):
    root = tmp_path / "rgbd_dataset_freiburg1_fz"
    root.mkdir(exist_ok=True)
    for name, text in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)):
        (root / name).write_text(text)
    try:
        open_frames(root)
    except FrameError as e:
        assert any(n in str(e) for n in ("rgb.txt", "depth.txt", "groundtruth.txt", str(root)))


@pytest.fixture(scope="module")
def demo_map(tmp_path_factory):
    from rgbd_reloc.runtime import build_map
    from rgbd_reloc.runtime.io.demo import demo_dir
    return build_map(demo_dir() / "map", tmp_path_factory.mktemp("fzm") / "m", features="sift",
                     global_desc="thumbnail", calibrate=False)


def _paths(d, prefix=()):
    for k, v in d.items():
        yield prefix + (k,)
        if isinstance(v, dict):
            yield from _paths(v, prefix + (k,))


@FUZZ
@given(data=st.data())
def test_map_header(demo_map, tmp_path, data):
    """A header with any field removed or replaced by any JSON value: loaded, or a MapError."""
    from rgbd_reloc.runtime import Localizer, load_map
    header = json.loads((demo_map / "header.json").read_text())
    keys = sorted(_paths(header))
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(keys))
        d = header
        for k in path[:-1]:
            d = d.get(k) if isinstance(d, dict) else None
        if isinstance(d, dict) and path[-1] in d:
            if data.draw(st.booleans()):
                del d[path[-1]]
            else:
                d[path[-1]] = data.draw(JSON)
    m = tmp_path / "m"
    if m.exists():
        shutil.rmtree(m)
    shutil.copytree(demo_map, m)
    (m / "header.json").write_text(json.dumps(header))
    try:
        Localizer.from_map(load_map(m).path).close()
    except RelocError:
        pass


@FUZZ
@given(body=LINES)
def test_results_jsonl_resume(tmp_path, body):
    from rgbd_reloc.runtime.runner import _read_results
    p = tmp_path / "results.jsonl"
    p.write_text(body)
    try:
        recs = _read_results(p)
    except RelocError as e:
        assert "results.jsonl" in str(e)
        return
    assert all(isinstance(r, dict) for r in recs)
