"""ROS 2 bags in and out, on the embedded demo scene: a bag written from a frame directory reads
back as the same frames, builds the same map and localizes to the same poses; the robot body's
frame from /tf_static; reloc-run --out-bag as evo reads it (rosbags' AnyReader)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rgbd_reloc.runtime.cli.frames import main as frames_main
from rgbd_reloc.runtime.cli.run import main as run_main
from rgbd_reloc.runtime.core.geometry import (
    R_from_quat,
    inv_se3,
    read_tum_trajectory,
    se3,
)
from rgbd_reloc.runtime.io.demo import demo_dir
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.map.format import ARRAYS, load_map
from rgbd_reloc.runtime.ros.bag import write_frames_bag

CAMERA_IN_BODY = "0.12 -0.03 0.25 -0.5 0.5 -0.5 0.5"        # an optical frame on a robot: z forward = body x


def _T(text: str) -> np.ndarray:
    v = [float(x) for x in text.split()]
    return se3(R_from_quat(np.array(v[3:])), np.array(v[:3]))


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    demo = demo_dir()
    write_frames_bag(demo / "map", root / "map-bag", storage="sqlite3")
    write_frames_bag(demo / "query", root / "query-bag", storage="mcap", T_body_camera=_T(CAMERA_IN_BODY))
    return root


def _same_frames(a, b):
    assert len(a) == len(b) and a.intrinsics == b.intrinsics
    for fa, fb in zip(a, b):
        ca, da = fa.rgbd()
        cb, db = fb.rgbd()
        assert np.array_equal(ca, cb) and np.array_equal(da, db), fa.name
        assert abs(fa.timestamp - fb.timestamp) < 1e-6
        assert np.allclose(fa.pose, fb.pose, atol=1e-7)


def test_bags_read_back_as_the_frames(bags, tmp_path):
    demo = demo_dir()
    cache = {"cache_dir": tmp_path / "c"}
    _same_frames(open_frames(demo / "map"), open_frames(bags / "map-bag", bag=cache))
    # the query bag carries map -> base_link on /tf and base_link -> camera on /tf_static
    q = open_frames(bags / "query-bag", bag={**cache, "body_frame": "base_link"})
    _same_frames(open_frames(demo / "query"), q)
    info = json.loads((q.root / "bag.json").read_text())
    assert np.allclose(_T(" ".join(info["camera_in_body"])), _T(CAMERA_IN_BODY), atol=1e-8)
    assert info["topics"]["depth"] == "/camera/aligned_depth_to_color/image_raw" and info["posed"] == len(q)
    # read once: a second open is the cached folder
    assert open_frames(bags / "query-bag", bag={**cache, "body_frame": "base_link"}).root == q.root
    # a world frame the bag does not have: frames without poses
    assert not open_frames(bags / "query-bag", bag={**cache, "world_frame": "odom"}).has_poses


@pytest.fixture(scope="module")
def runs(bags, tmp_path_factory):
    """reloc-run on the frame directories and on their bags, each map built from its source into
    one cache: (root, the map built from frames, the map built from the bag)."""
    demo = demo_dir()
    root = tmp_path_factory.mktemp("runs")
    cache = ["--cache-dir", str(root / "maps")]
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RELOC_CACHE", str(root / "cache"))       # where the bags are read into
        assert run_main([str(demo / "query"), "--map", str(demo / "map"), "--out", str(root / "dir"),
                         "--camera-in-body", CAMERA_IN_BODY, *cache]) == 0
        assert run_main([str(bags / "query-bag"), "--map", str(bags / "map-bag"), "--out", str(root / "bag"),
                         "--pose-frames", "map:base_link", "--out-bag", str(root / "poses-bag"),
                         "--bag-storage", "mcap", *cache]) == 0
    maps = {json.loads((root / r / "run.json").read_text())["map"] for r in ("dir", "bag")}
    assert len(maps) == 2
    by_source = {str(load_map(m).header["source"]["path"]).startswith(str(root / "cache")): m for m in maps}
    return root, load_map(by_source[False]), load_map(by_source[True])


def test_a_bag_builds_the_same_map(runs):
    _, a, b = runs
    for name in ARRAYS:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        if name == "names":
            assert len(x) == len(y)
            continue
        assert np.array_equal(x, y), name
    for key in ("pose_reference", "pose_gate", "pose_covariance", "fusion", "features"):
        assert a.header[key] == b.header[key], key


def test_reloc_run_on_bags_gives_the_frames_poses_and_writes_a_pose_bag(runs):
    root, _, _ = runs
    ta, Pa = read_tum_trajectory(root / "dir" / "poses.txt")
    tb, Pb = read_tum_trajectory(root / "bag" / "poses.txt")
    assert len(ta) >= 12 and np.allclose(ta, tb) and np.allclose(Pa, Pb, atol=1e-6)
    sa = json.loads((root / "dir" / "summary.json").read_text())
    sb = json.loads((root / "bag" / "summary.json").read_text())
    assert sa["metrics"]["success_5cm_5deg"] == sb["metrics"]["success_5cm_5deg"]
    # the robot's poses, the camera's place on it taken from the bag's /tf_static: the camera's
    # times the body's place in the camera frame, and the same as the frame run's given by flag
    _, Bb = read_tum_trajectory(root / "bag" / "body_poses.txt")
    _, Ba = read_tum_trajectory(root / "dir" / "body_poses.txt")
    T_cb = inv_se3(_T(CAMERA_IN_BODY))
    assert np.allclose(Bb, Pb @ T_cb, atol=1e-6) and np.allclose(Ba, Bb, atol=1e-6)
    # the pose bag, read the way evo_traj bag2 reads it
    from rosbags.highlevel import AnyReader
    recs = {r["timestamp"]: r for r in map(json.loads, (root / "bag" / "results.jsonl").read_text().split("\n")[:-1])
            if r["ok"]}
    with AnyReader([root / "poses-bag"]) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert {c.msgtype for c in conns.values()} == {"geometry_msgs/msg/PoseWithCovarianceStamped"}
        assert conns["/reloc/pose"].msgcount == conns["/reloc/base_pose"].msgcount == len(recs)
        seen = 0
        for c, _, raw in reader.messages(connections=[conns["/reloc/pose"]]):
            m = reader.deserialize(raw, c.msgtype)
            t = m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
            r = recs[min(recs, key=lambda k: abs(k - t))]
            assert abs(r["timestamp"] - t) < 1e-6 and m.header.frame_id == "map"
            p = m.pose.pose.position
            assert np.allclose([p.x, p.y, p.z], np.asarray(r["pose"])[:3, 3], atol=1e-9)
            assert np.allclose(m.pose.covariance, r["covariance"])
            seen += 1
        assert seen == len(recs)


def test_cli_to_bag_and_refusals(bags, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RELOC_CACHE", str(tmp_path / "cache"))
    demo = demo_dir()
    assert frames_main(["to-bag", str(demo / "query"), str(tmp_path / "b"), "--storage", "mcap"]) == 0
    assert "16 frames (mcap)" in capsys.readouterr().out
    assert frames_main(["to-bag", str(demo / "query"), str(tmp_path / "b")]) == 2
    assert "exists" in capsys.readouterr().err
    assert frames_main(["info", str(tmp_path / "b"), "--pose-frames", "map"]) == 0
    out = capsys.readouterr().out
    assert "frames        16" in out and "ROS 2 bag" in out and "/camera/color/image_raw" in out
    assert "poses in 'map' for 16 of 16 frames" in out
    # a bag whose image topics cannot be told apart, and a topic that is not there
    assert frames_main(["info", str(bags / "query-bag"), "--depth-topic", "/nope"]) == 2
    assert "--depth-topic /nope: not a sensor_msgs/Image topic" in capsys.readouterr().err
    assert frames_main(["info", str(bags / "query-bag"), "--pose-frames", "map:gripper"]) == 2
    assert "no transform from 'gripper'" in capsys.readouterr().err
    Path(tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    assert frames_main(["info", str(tmp_path / "empty")]) == 2
    assert "cannot read the bag" in capsys.readouterr().err
