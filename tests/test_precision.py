"""Model precision (fp32 | fp16 | int8): chosen at map build, recorded in the header, held to at run time.

A map built with the int8 models carries "precision": "int8" and the int8 files' sha256; the
runtime opens it with the int8 models by default, and a runtime told to use fp32 refuses it with a
message that names the precision to use. reloc-run's map cache keeps one map per precision.
"""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from rgbd_reloc.runtime.cli.map import main as map_main
from rgbd_reloc.runtime.cli.run import main as run_main
from rgbd_reloc.runtime.core.errors import MismatchError
from rgbd_reloc.runtime.features.factory import make_global_descriptors, make_local_extractor
from rgbd_reloc.runtime.inference.onnx_model import default_model_path, sha256_file
from rgbd_reloc.runtime.io.frames import FrameWriter, open_frames
from rgbd_reloc.runtime.localizer import Localizer
from rgbd_reloc.runtime.map.format import load_map
from rgbd_reloc.runtime.mapping.build import build_map
from rgbd_reloc.runtime.mapping.cache import resolve_map

MAP_IDX = range(0, 40, 5)      # 8 keyframes
QUERY_IDX = (2, 17)


@pytest.fixture(scope="module")
def int8_map(kitchen_dir, tmp_path_factory):
    src = open_frames(kitchen_dir)
    path = tmp_path_factory.mktemp("prec") / "int8.map"
    build_map(src.with_indices(MAP_IDX), path, features="xfeat", global_desc="netvlad", max_features=500,
              calibrate=False, precision="int8")
    return src, path


def test_header_carries_the_precision_and_the_int8_models(int8_map):
    _, path = int8_map
    h = load_map(path).header
    assert h["precision"] == "int8" and load_map(path).precision == "int8"
    assert h["features"]["sha256"] == sha256_file(default_model_path("xfeat", "int8"))
    assert h["global"]["rgb"]["sha256"] == sha256_file(default_model_path("global-rgb", "int8"))
    assert h["global"]["depth"]["sha256"] == sha256_file(default_model_path("global-depth", "int8"))
    assert h["features"]["precision"] == h["global"]["rgb"]["precision"] == h["global"]["depth"]["precision"] == "int8"
    assert h["models"]["local"] != sha256_file(default_model_path("xfeat", "fp32"))


def test_int8_map_opens_with_int8_and_is_refused_by_fp32(int8_map):
    src, path = int8_map
    loc = Localizer.from_map(path, alpha=0.5, topk=2)              # the map's precision by default
    assert loc.precision == "int8"
    assert loc.extractor.sha256 == sha256_file(default_model_path("xfeat", "int8"))
    q = src[QUERY_IDX[0]]
    assert loc.localize(q.color(), q.depth(), q.intrinsics).ok
    assert Localizer.from_map(path, precision="int8").precision == "int8"
    with pytest.raises(MismatchError, match=r"built with the int8 models.*--precision int8"):
        Localizer.from_map(path, precision="fp32")
    with pytest.raises(ValueError, match="unknown precision"):
        Localizer.from_map(path, precision="int4")


def test_map_without_recorded_precision_is_named_from_its_hashes(int8_map, tmp_path):
    _, path = int8_map
    old = tmp_path / "old.map"
    shutil.copytree(path, old)
    h = json.loads((old / "header.json").read_text())
    del h["precision"]
    (old / "header.json").write_text(json.dumps(h))
    # Taken as fp32 (maps from before precision was recorded), its int8 hashes say what it is.
    with pytest.raises(MismatchError, match=r"--precision int8"):
        Localizer.from_map(old)


def test_reloc_run_refuses_it_clearly(int8_map, kitchen_dir, tmp_path, capsys):
    src, path = int8_map
    qdir = tmp_path / "q"
    w = FrameWriter(qdir, src.intrinsics)
    for i in QUERY_IDX:
        f = src[i]
        w.add(f.color(), f.depth(), f.timestamp, f.pose)
    rc = run_main([str(qdir), "--map", str(path), "--precision", "fp32", "--out", str(tmp_path / "fp32")])
    err = capsys.readouterr().err
    assert rc == 2 and "reloc-run: error:" in err and "--precision int8" in err, err
    assert run_main([str(qdir), "--map", str(path), "--out", str(tmp_path / "int8")]) == 0
    assert json.loads((tmp_path / "int8" / "run.json").read_text())["precision"] == "int8"


def test_factories_take_the_precision():
    a = make_local_extractor("xfeat", 100, precision="fp16")
    assert a.sha256 == sha256_file(default_model_path("xfeat", "fp16"))
    g_rgb, g_dep = make_global_descriptors("netvlad", precision="int8")
    assert g_dep.sha256 == sha256_file(default_model_path("global-depth", "int8"))
    assert make_local_extractor("orb", 100, precision="int8").sha256 is None   # OpenCV: no model
    with pytest.raises(ValueError, match="unknown precision"):
        make_global_descriptors("netvlad", precision="bf16")


def test_run_cache_keeps_one_map_per_precision(kitchen_dir, tmp_path):
    src = open_frames(kitchen_dir)
    frames = tmp_path / "frames"
    w = FrameWriter(frames, src.intrinsics)
    for i in (0, 10, 20, 30):
        f = src[i]
        w.add(f.color(), f.depth(), f.timestamp, f.pose)
    cache = tmp_path / "cache"
    p8 = resolve_map(frames, "xfeat", "thumbnail", cache, max_features=300, precision="int8", log=lambda m: None)
    p32 = resolve_map(frames, "xfeat", "thumbnail", cache, max_features=300, log=lambda m: None)
    assert p8 != p32 and "-int8-" in p8.name and "-fp32-" in p32.name
    assert load_map(p8).precision == "int8" and load_map(p32).precision == "fp32"
    assert resolve_map(frames, "xfeat", "thumbnail", cache, max_features=300, precision="int8",
                       log=lambda m: None) == p8                      # reused, not rebuilt
    assert len(list(cache.iterdir())) == 2


def test_map_cli_builds_at_a_precision(kitchen_dir, tmp_path, capsys):
    src = open_frames(kitchen_dir)
    frames = tmp_path / "frames"
    w = FrameWriter(frames, src.intrinsics)
    for i in (0, 10, 20):
        f = src[i]
        w.add(f.color(), f.depth(), f.timestamp, f.pose)
    out = tmp_path / "fp16.map"
    assert map_main(["build", str(frames), "--out", str(out), "--features", "xfeat", "--global", "thumbnail",
                     "--max-features", "200", "--no-calibrate", "--precision", "fp16"]) == 0
    assert "models fp16" in capsys.readouterr().out
    assert load_map(out).header["precision"] == "fp16"
    assert map_main(["info", str(out)]) == 0
    assert "precision       fp16" in capsys.readouterr().out
    assert np.isfinite(np.asarray(load_map(out).global_rgb)).all()
