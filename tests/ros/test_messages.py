"""The ROS 2 adapter on the real message classes of the rosbags typestore, CDR-serialised both
ways: images (every encoding, padded rows, big-endian), camera info, poses with covariance, TF,
and the reloc-ros handler's decisions on the embedded demo scene."""
from __future__ import annotations

import json

import numpy as np
import pytest
from rgbd_reloc.runtime.core.errors import FrameError, InputError
from rgbd_reloc.runtime.core.geometry import R_from_quat, quat_from_R, se3
from rgbd_reloc.runtime.io.demo import demo_dir
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.io.ros_messages import (
    color_from_image,
    depth_from_image,
    depth_to_millimetres,
    intrinsics_from_camera_info,
    matrix_from_pose,
    matrix_from_transform,
)
from rgbd_reloc.runtime.io.rosbag import TransformTree, choose_topics
from rgbd_reloc.runtime.localizer import Localizer
from rgbd_reloc.runtime.mapping.build import build_map
from rgbd_reloc.runtime.ros.handler import RelocHandler
from rgbd_reloc.runtime.ros.messages import (
    camera_info_msg,
    image_msg,
    pose_with_covariance_stamped,
    rosbags_types,
    tf_message,
    transform_stamped,
)



@pytest.fixture(scope="module")
def store():
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_HUMBLE)
    return ts, rosbags_types(ts)


def _cdr(ts, msg):
    """The message through CDR and back, as it would cross a bag or the wire."""
    return ts.deserialize_cdr(ts.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)


def test_colour_encodings_round_trip(store):
    ts, types = store
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (7, 9, 3), dtype=np.uint8)
    for enc in ("bgr8", "rgb8"):
        m = _cdr(ts, image_msg(types, bgr, 1.5, "cam", encoding=enc))
        assert m.encoding == enc and m.step == 27
        assert np.array_equal(color_from_image(m), bgr)
    Image = types("sensor_msgs/msg/Image")
    hdr = types("std_msgs/msg/Header")(stamp=types("builtin_interfaces/msg/Time")(sec=1, nanosec=0), frame_id="c")
    # rgba8 with rows padded to 40 bytes
    rgba = np.concatenate([bgr[:, :, ::-1], np.full((7, 9, 1), 255, np.uint8)], 2)
    padded = np.zeros((7, 40), np.uint8)
    padded[:, :36] = rgba.reshape(7, 36)
    m = Image(header=hdr, height=7, width=9, encoding="rgba8", is_bigendian=0, step=40, data=padded.ravel())
    assert np.array_equal(color_from_image(_cdr(ts, m)), bgr)
    mono = Image(header=hdr, height=7, width=9, encoding="mono8", is_bigendian=0, step=9, data=bgr[:, :, 0].ravel())
    assert np.array_equal(color_from_image(mono), np.repeat(bgr[:, :, :1], 3, 2))
    with pytest.raises(FrameError, match="encoding 'yuv422'"):
        color_from_image(Image(header=hdr, height=7, width=9, encoding="yuv422", is_bigendian=0, step=18,
                               data=np.zeros(126, np.uint8)))
    with pytest.raises(FrameError, match="bytes with step"):
        color_from_image(Image(header=hdr, height=7, width=9, encoding="bgr8", is_bigendian=0, step=27,
                               data=np.zeros(100, np.uint8)))


def test_depth_encodings_round_trip(store):
    ts, types = store
    mm = np.array([[0, 1000, 1234], [65535, 500, 0]], np.uint16)
    m = _cdr(ts, image_msg(types, mm, 2.0, "cam"))
    assert m.encoding == "16UC1"
    assert np.allclose(depth_from_image(m), mm / 1000.0)
    assert np.array_equal(depth_to_millimetres(m), mm)
    metres = np.array([[0.0, 1.0, 1.2345], [2.5, np.nan, -1.0]], np.float32)
    m = _cdr(ts, image_msg(types, np.nan_to_num(metres), 2.0, "cam"))
    assert m.encoding == "32FC1"
    d = depth_from_image(m)
    assert d.dtype == np.float32 and d[0, 0] == 0 and d[1, 1] == 0 and d[1, 2] == 0   # 0 / NaN / <0: invalid
    assert np.allclose(d[0, 1:], [1.0, 1.2345]) and d[1, 0] == np.float32(2.5)
    assert np.array_equal(depth_to_millimetres(m), [[0, 1000, 1234], [2500, 0, 0]])
    # NaN holes and +inf as a driver sends them; a big-endian 16-bit image
    Image = types("sensor_msgs/msg/Image")
    hdr = types("std_msgs/msg/Header")(stamp=types("builtin_interfaces/msg/Time")(sec=0, nanosec=0), frame_id="c")
    f = np.array([[np.nan, np.inf, 0.75]], "<f4")
    m = Image(header=hdr, height=1, width=3, encoding="32FC1", is_bigendian=0, step=12,
              data=np.frombuffer(f.tobytes(), np.uint8).copy())
    assert np.array_equal(depth_from_image(m), [[0.0, 0.0, 0.75]])
    be = np.array([[1000, 2000]], ">u2")
    m = Image(header=hdr, height=1, width=2, encoding="16UC1", is_bigendian=1, step=4,
              data=np.frombuffer(be.tobytes(), np.uint8).copy())
    assert np.allclose(depth_from_image(m), [[1.0, 2.0]])


def test_camera_info(store):
    ts, types = store
    src = open_frames(demo_dir() / "query")
    m = _cdr(ts, camera_info_msg(types, src.intrinsics, 0.0, "cam"))
    assert intrinsics_from_camera_info(m) == src.intrinsics
    m.d = np.array([0.1, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(FrameError, match="distortion"):
        intrinsics_from_camera_info(m)


def test_pose_with_covariance_and_tf(store):
    ts, types = store
    rng = np.random.default_rng(2)
    q = rng.normal(size=4)
    T = se3(R_from_quat(q / np.linalg.norm(q)), rng.normal(size=3))
    cov = np.arange(36, dtype=np.float64).reshape(6, 6) * 1e-6
    m = _cdr(ts, pose_with_covariance_stamped(types, T, cov, 12.25, "map"))
    assert m.header.frame_id == "map" and m.header.stamp.sec == 12 and m.header.stamp.nanosec == 250_000_000
    assert np.allclose(matrix_from_pose(m.pose.pose), T)
    assert np.array_equal(np.asarray(m.pose.covariance).reshape(6, 6), cov)     # row-major, as ROS stores it
    tf = _cdr(ts, tf_message(types, [transform_stamped(types, T, 3.0, "map", "base_link")]))
    assert tf.transforms[0].child_frame_id == "base_link"
    assert np.allclose(matrix_from_transform(tf.transforms[0].transform), T)


def test_transform_tree_chains_and_interpolates(store):
    """map -> odom (dynamic), odom -> base_link (dynamic), base_link -> camera (static): the lookup
    composes them, interpolates each between its samples and inverts edges walked backwards."""
    _, types = store
    tree = TransformTree(max_gap=0.5)
    T_bc = se3(R_from_quat(np.array([-0.5, 0.5, -0.5, 0.5])), np.array([0.1, 0.0, 0.3]))
    tree.add(tf_message(types, [transform_stamped(types, T_bc, 0.0, "base_link", "camera")]), static=True)
    for t in (0.0, 0.2, 0.4):
        tree.add(tf_message(types, [transform_stamped(types, se3(np.eye(3), [t, 0, 0]), t, "map", "odom"),
                                    transform_stamped(types, se3(R_from_quat(quat_from_R(
                                        np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]]))),
                                        [0, t, 0]), t, "odom", "base_link")]), static=False)
    got = tree.lookup("map", "camera", 0.3)
    c, s = np.cos(0.3), np.sin(0.3)
    want = se3(np.eye(3), [0.3, 0, 0]) @ se3(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), [0, 0.3, 0]) @ T_bc
    assert np.allclose(got, want, atol=1e-3)            # slerp of 0.2 rad steps: exact; translation linear
    assert np.allclose(tree.lookup("camera", "map", 0.3), np.linalg.inv(want), atol=1e-3)
    assert tree.lookup("map", "camera", 0.5) is None     # beyond the samples
    assert tree.lookup("map", "nowhere", 0.1) is None


def test_topic_choice():
    img, info = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"
    topics = {"/oak/rgb/image_raw": img, "/oak/stereo/depth": img, "/oak/rgb/camera_info": info,
              "/oak/stereo/camera_info": info, "/tf": "tf2_msgs/msg/TFMessage"}
    assert choose_topics(topics) == ("/oak/rgb/image_raw", "/oak/stereo/depth", "/oak/rgb/camera_info")
    three = dict(topics, **{"/oak/left/image_raw": img})
    with pytest.raises(InputError, match="--color-topic"):
        choose_topics(three)
    assert choose_topics(three, color_topic="/oak/rgb/image_raw")[1] == "/oak/stereo/depth"
    with pytest.raises(InputError, match="not a sensor_msgs/Image topic"):
        choose_topics(topics, depth_topic="/tf")


@pytest.fixture(scope="module")
def demo_localizer(tmp_path_factory):
    root = demo_dir()
    out = tmp_path_factory.mktemp("ros") / "demo.map"
    build_map(root / "map", out, features="xfeat")
    loc = Localizer.from_map(out, camera_in_body="0.1 0.0 0.2 -0.5 0.5 -0.5 0.5")
    yield loc, open_frames(root / "query")
    loc.close()


def _triple(types, fr):
    c, d = fr.rgbd()
    t = fr.timestamp
    return (image_msg(types, c, t, "cam", encoding="rgb8"), image_msg(types, fr.depth_raw(), t, "cam"),
            camera_info_msg(types, fr.intrinsics, t, "cam"))


def test_handler_publishes_the_robot_pose_and_rate_limits_initialpose(store, demo_localizer):
    ts, types = store
    loc, queries = demo_localizer
    h = RelocHandler(loc, types, initialpose_interval_s=0.1)
    out = [h.on_frames(*_triple(types, fr)) for fr in queries]
    assert all("status" in o for o in out)
    posed = [(fr, o) for fr, o in zip(queries, out) if "pose" in o]
    assert len(posed) >= 12, [json.loads(o["status"].data)["reason"] for o in out]
    fr, o = posed[0]
    msg = _cdr(ts, o["pose"])
    T_body = matrix_from_pose(msg.pose.pose)
    # the robot body's pose: the camera's times the body's place in the camera frame
    direct = loc.localize(fr.color(), fr.depth(), fr.intrinsics)
    assert np.allclose(T_body, direct.pose @ loc.T_cam_body, atol=1e-6)
    cov = np.asarray(msg.pose.covariance).reshape(6, 6)
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert msg.header.frame_id == "map" and abs(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                                                - fr.timestamp) < 1e-6
    # /initialpose: at most one per 0.1 s of frame time (frames are 1/30 s apart)
    stamps = [json.loads(o["status"].data)["stamp"] for o in out if "initialpose" in o]
    assert len(stamps) >= 3 and np.all(np.diff(stamps) >= 0.1 - 1e-9)
    assert len(stamps) < len(posed)
    s = json.loads(out[0]["status"].data)
    assert {"status", "reason", "method", "confidence", "inliers", "ms"} <= set(s)


def test_handler_trigger_mode_and_bad_frames(store, demo_localizer):
    ts, types = store
    loc, queries = demo_localizer
    h = RelocHandler(loc, types, mode="trigger", publish_initialpose=False)
    tri = _triple(types, queries[3])
    assert h.on_frames(*tri) == {}
    assert "next frame" in h.trigger()
    o = h.on_frames(*tri)
    assert "pose" in o and "initialpose" not in o
    assert h.on_frames(*tri) == {}                      # one trigger, one frame
    # a depth image of another size than the colour: an error status, and the handler goes on
    h.trigger()
    small = image_msg(types, queries[3].depth_raw()[::2, ::2].copy(), queries[3].timestamp, "cam")
    o = h.on_frames(tri[0], small, tri[2])
    assert json.loads(o["status"].data)["status"] == "error" and "pose" not in o
    with pytest.raises(InputError):
        RelocHandler(loc, types, mode="sometimes")
