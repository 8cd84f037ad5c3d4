"""The map cache: a map built by other build rules is rebuilt, not reused; a map of older rules is
used with the Localizer's warning that says how to rebuild it."""
from __future__ import annotations

import json
import logging
import shutil

from rgbd_reloc.runtime.io.frames import FrameWriter, open_frames
from rgbd_reloc.runtime.localizer import Localizer
from rgbd_reloc.runtime.map.format import BUILD_RULES, load_map
from rgbd_reloc.runtime.mapping import cache as map_cache
from rgbd_reloc.runtime.mapping.cache import resolve_map


def _frames(kitchen_dir, out):
    src = open_frames(kitchen_dir)
    w = FrameWriter(out, src.intrinsics)
    for i in (0, 10, 20, 30):
        f = src[i]
        w.add(f.color(), f.depth(), f.timestamp, f.pose)
    return out


def test_a_map_of_other_build_rules_is_rebuilt_once(kitchen_dir, tmp_path, monkeypatch):
    frames = _frames(kitchen_dir, tmp_path / "frames")
    cache = tmp_path / "cache"
    logs = []
    first = resolve_map(frames, "xfeat", "thumbnail", cache, max_features=300, log=logs.append)
    assert first.name.endswith(f"-r{BUILD_RULES}") and load_map(first).header["build_rules"] == BUILD_RULES
    assert resolve_map(frames, "xfeat", "thumbnail", cache, max_features=300, log=logs.append) == first
    assert sum("map: building" in m for m in logs) == 1
    # the next rules version: the cached map is not taken, a new one is built beside it
    monkeypatch.setattr(map_cache, "BUILD_RULES", BUILD_RULES + 1)
    newer = resolve_map(frames, "xfeat", "thumbnail", cache, max_features=300, log=logs.append)
    assert newer != first and newer.name.endswith(f"-r{BUILD_RULES + 1}")
    assert sum("map: building" in m for m in logs) == 2 and len(list(cache.iterdir())) == 2


def test_a_map_of_older_rules_is_used_with_a_warning(kitchen_dir, tmp_path, caplog):
    frames = _frames(kitchen_dir, tmp_path / "frames")
    built = resolve_map(frames, "xfeat", "thumbnail", tmp_path / "cache", max_features=300, log=lambda m: None)
    with caplog.at_level(logging.WARNING):
        Localizer.from_map(built).close()
    assert not any("older rgbd-reloc" in r.getMessage() for r in caplog.records)
    old = tmp_path / "old-map"
    shutil.copytree(built, old)
    header = json.loads((old / "header.json").read_text())
    del header["build_rules"]                      # as every map built before the field existed
    (old / "header.json").write_text(json.dumps(header))
    assert resolve_map(old, None, None, tmp_path / "cache", log=lambda m: None) == old     # used as it is
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        loc = Localizer.from_map(old)
    warned = [r.getMessage() for r in caplog.records if "older rgbd-reloc" in r.getMessage()]
    assert len(warned) == 1 and f"build rules 1 < {BUILD_RULES}" in warned[0] and "reloc-map build" in warned[0]
    assert loc.map.header.get("build_rules") is None                  # still a map that localizes
    loc.close()


def test_a_bf16_engine_has_maps_of_its_own_and_the_header_names_the_engine(kitchen_dir, tmp_path):
    """bf16 rounds the keyframes' descriptors otherwise than f32 (BENCHMARKS.md "Session 21"), so a
    map built by a bf16 engine is cached apart; the f32 engines share theirs, and a map without ONNX
    models is the same for every engine. The header records the engine that built the map."""
    frames = _frames(kitchen_dir, tmp_path / "frames")
    key = lambda f, g, e: map_cache.cache_key(frames, f, g, 300, "fp32", e)  # noqa: E731
    assert key("xfeat", "thumbnail", "openvino-bf16") != key("xfeat", "thumbnail", "openvino")
    assert key("sift", "hybrid", "openvino-bf16").split("-fp32")[1].startswith("-bf16")
    assert key("xfeat", "hybrid", "openvino") == key("xfeat", "hybrid", "onnxruntime")
    assert key("sift", "thumbnail", "openvino-bf16") == key("sift", "thumbnail", "onnxruntime")
    cache = tmp_path / "cache"
    built = resolve_map(frames, "xfeat", "thumbnail", cache, max_features=300, engine="onnxruntime")
    assert load_map(built).header["engine"] == "onnxruntime"
    assert built.name == key("xfeat", "thumbnail", "onnxruntime")
