"""reloc-map export and info on the embedded demo scene: the cloud lies where the scene is, the
PLY reads back, the TUM poses are the keyframes'; the library's messages go to logging."""
from __future__ import annotations

import logging

import numpy as np
import pytest
from rgbd_reloc.runtime.cli.map import main as map_main
from rgbd_reloc.runtime.core.errors import InputError
from rgbd_reloc.runtime.core.geometry import read_tum_trajectory, transform
from rgbd_reloc.runtime.io.demo import demo_dir
from rgbd_reloc.runtime.map.export import map_cloud, read_ply, write_ply
from rgbd_reloc.runtime.map.format import load_map
from rgbd_reloc.runtime.mapping.build import build_map


@pytest.fixture(scope="module")
def demo_map(tmp_path_factory):
    path = build_map(demo_dir() / "map", tmp_path_factory.mktemp("exp") / "demo.map", features="sift",
                     global_desc="thumbnail", calibrate=False)
    return load_map(path)


def test_cloud_is_the_scene(demo_map):
    P, C = map_cloud(demo_map)
    assert P.dtype == np.float32 and C.dtype == np.uint8 and len(P) == len(C) > 5000
    # every keyframe's own 3D keypoints (from the full-resolution depth) lie on the cloud: the
    # nearest cloud point within a few voxels
    voxel = 0.005 * demo_map.median_depth()
    pts, valid = demo_map.points(0)
    sample = pts[valid][::25]
    d = np.min(np.linalg.norm(sample[:, None, :] - P[None, :, :], axis=2), axis=1)
    assert np.median(d) < 2 * voxel and np.percentile(d, 90) < 6 * voxel, (np.median(d), voxel)
    # a coarser grid gives fewer points over the same extent
    P2, _ = map_cloud(demo_map, voxel=8 * voxel)
    assert len(P2) < len(P) / 8
    assert np.allclose(P2.min(0), P.min(0), atol=16 * voxel) and np.allclose(P2.max(0), P.max(0), atol=16 * voxel)
    with pytest.raises(InputError, match="voxel"):
        map_cloud(demo_map, voxel=0.0)
    # the points come from the map's camera frames: in front of the keyframe that saw them
    T = np.asarray(demo_map.T_wc[0])
    cam = transform(np.linalg.inv(T), P)
    assert (cam[:, 2] > 0).mean() > 0.2


def test_ply_round_trip_and_cli(demo_map, tmp_path, capsys):
    P, C = map_cloud(demo_map)
    write_ply(tmp_path / "c.ply", P, C)
    head = (tmp_path / "c.ply").read_bytes()[:400].decode("ascii", "replace")
    assert head.startswith("ply\nformat binary_little_endian 1.0\n") and f"element vertex {len(P)}\n" in head
    P2, C2 = read_ply(tmp_path / "c.ply")
    assert np.array_equal(P, P2) and np.array_equal(C, C2)
    assert map_main(["export", str(demo_map.path), "--ply", str(tmp_path / "d.ply"), "--tum",
                     str(tmp_path / "kf.txt")]) == 0
    out = capsys.readouterr().out
    assert f"{len(P)} points" in out and f"{len(demo_map)} keyframe poses" in out
    ts, Ts = read_tum_trajectory(tmp_path / "kf.txt")
    assert np.allclose(ts, demo_map.timestamps) and np.allclose(Ts, demo_map.T_wc, atol=1e-8)
    assert map_main(["export", str(demo_map.path)]) == 2
    assert "--ply and/or --tum" in capsys.readouterr().err
    assert map_main(["info", str(demo_map.path)]) == 0
    info = capsys.readouterr().out
    for what in ("extent", "points", "size on disk", "covariance"):
        assert what in info


def test_library_logs_instead_of_printing(demo_map, tmp_path, caplog, capsys, monkeypatch):
    from rgbd_reloc.runtime.core.log import LOGGER
    from rgbd_reloc.runtime.runner import run_queries
    monkeypatch.setattr(LOGGER, "handlers", [])        # as in a program that never ran a CLI
    caplog.set_level(logging.INFO, logger="rgbd_reloc")
    run_queries(demo_dir() / "query", demo_map.path, tmp_path / "run", limit=1)
    said = [(r.name, r.getMessage()) for r in caplog.records]
    assert any(n == "rgbd_reloc.runner" and m.startswith("engine ") for n, m in said), said
    # a map of too few keyframes to calibrate says so through the logger too
    build_map(demo_dir() / "map", tmp_path / "few.map", features="sift", global_desc="thumbnail",
              keyframe_motion=(10.0, 360.0))
    said = [(r.name, r.getMessage()) for r in caplog.records]
    assert any(n == "rgbd_reloc.mapping" and "not calibrated" in m for n, m in said), said
    out = capsys.readouterr()
    assert "map:" not in out.out + out.err and "engine" not in out.out + out.err
