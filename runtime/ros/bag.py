"""Writing ROS 2 bags (rosbag2, sqlite3 or mcap) with ``rosbags``: frames in, poses out.

- ``write_frames_bag(frames, BAG)``: a frame directory as a depthai-ros-like recording: colour
  (``rgb8``), depth registered to it (``16UC1`` millimetres), the colour's camera info, and the
  frames' poses as ``/tf`` (``map -> camera optical frame``; with ``T_body_camera``, ``map ->
  base_link`` on ``/tf`` and ``base_link -> camera`` on ``/tf_static``). ``reloc-frames to-bag``.
- ``write_poses_bag(run_dir, BAG)``: a ``reloc-run`` folder's localized frames as
  ``geometry_msgs/PoseWithCovarianceStamped`` (the camera's on ``/reloc/pose``, the robot body's
  on ``/reloc/base_pose`` when the run knew it), stamped with the frames' stamps: what
  ``evo_traj bag2 BAG /reloc/pose`` reads. ``reloc-run --out-bag``.
Reading a bag is ``io.rosbag``.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.geometry import inv_se3
from ..io.frames import open_frames
from .messages import (
    BODY_FRAME,
    MAP_FRAME,
    camera_info_msg,
    covariance_or_unknown,
    image_msg,
    pose_with_covariance_stamped,
    rosbags_types,
    tf_message,
    transform_stamped,
)

COLOR_TOPIC = "/camera/color/image_raw"
DEPTH_TOPIC = "/camera/aligned_depth_to_color/image_raw"
INFO_TOPIC = "/camera/color/camera_info"
CAMERA_FRAME = "camera_color_optical_frame"
POSE_TOPIC = "/reloc/pose"
BODY_POSE_TOPIC = "/reloc/base_pose"
STORAGES = ("sqlite3", "mcap")


class _Bag:
    """A rosbag2 writer with typed connections (serialised with the typestore's CDR)."""

    def __init__(self, out: Path, storage: str):
        try:
            from rosbags.rosbag2 import StoragePlugin, Writer
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise InputError("writing a ROS 2 bag needs the rosbags package: pip install 'rgbd-reloc[ros]'") from None
        if storage not in STORAGES:
            raise InputError(f"bag storage {storage!r}: expected one of {', '.join(STORAGES)}")
        out = Path(out)
        if out.exists():
            raise InputError(f"{out}: exists; a bag is written into a new folder")
        if not out.parent.is_dir():
            raise InputError(f"{out.parent}: no such folder")
        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self.types = rosbags_types(self.ts)
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._w = Writer(out, version=9, storage_plugin=plugin)
        self._w.open()
        self._conns: dict = {}

    def write(self, topic: str, msgtype: str, msg, seconds: float) -> None:
        c = self._conns.get(topic)
        if c is None:
            c = self._conns[topic] = self._w.add_connection(topic, msgtype, typestore=self.ts)
        self._w.write(c, int(round(seconds * 1e9)), self.ts.serialize_cdr(msg, msgtype))

    def close(self) -> None:
        self._w.close()


def write_frames_bag(frames, out, storage: str = "sqlite3", T_body_camera: np.ndarray | None = None,
                     world_frame: str = MAP_FRAME, camera_frame: str = CAMERA_FRAME, progress=None,
                     tum_camera: str | None = None) -> int:
    """Write a frame directory (path or ``FrameSource``) as a bag (module doc); returns the frames written."""
    src = open_frames(frames, tum_camera=tum_camera) if isinstance(frames, (str, Path)) else frames
    if len(src) == 0:
        raise InputError(f"{getattr(src, 'root', frames)}: no frames to write")
    bag = _Bag(Path(out), storage)
    T_cb = None if T_body_camera is None else np.asarray(T_body_camera, np.float64)
    n = 0
    try:
        it = src if progress is None else progress(src, desc="write bag", total=len(src))
        if T_cb is not None:
            t0 = float(src[0].timestamp)
            bag.write("/tf_static", "tf2_msgs/msg/TFMessage", tf_message(bag.types, [
                transform_stamped(bag.types, T_cb, t0, BODY_FRAME, camera_frame)]), t0)
        for fr in it:
            t = float(fr.timestamp)
            color = fr.color()
            if fr.depth_path is None:
                raise InputError(f"frame {fr.name}: no depth image; a bag for rgbd-reloc carries colour and depth")
            depth_mm = fr.depth_raw() if fr.depth_scale == 1000.0 and fr.invalid_values == (0,) else \
                np.clip(np.rint(fr.depth() * 1000.0), 0, 65535).astype(np.uint16)
            bag.write(INFO_TOPIC, "sensor_msgs/msg/CameraInfo",
                      camera_info_msg(bag.types, fr.intrinsics, t, camera_frame), t)
            bag.write(COLOR_TOPIC, "sensor_msgs/msg/Image",
                      image_msg(bag.types, color, t, camera_frame, encoding="rgb8"), t)
            bag.write(DEPTH_TOPIC, "sensor_msgs/msg/Image", image_msg(bag.types, depth_mm, t, camera_frame), t)
            if fr.pose is not None:
                T = np.asarray(fr.pose, np.float64)
                tr = (transform_stamped(bag.types, T, t, world_frame, camera_frame) if T_cb is None else
                      transform_stamped(bag.types, T @ inv_se3(T_cb), t, world_frame, BODY_FRAME))
                bag.write("/tf", "tf2_msgs/msg/TFMessage", tf_message(bag.types, [tr]), t)
            n += 1
    except BaseException:
        bag.close()
        shutil.rmtree(out, ignore_errors=True)
        raise
    bag.close()
    return n


def write_poses_bag(run_dir, out, storage: str = "sqlite3", map_frame: str = MAP_FRAME) -> int:
    """A ``reloc-run`` folder's localized frames as a bag of poses (module doc); returns how many."""
    res = Path(run_dir) / "results.jsonl"
    if not res.is_file():
        raise InputError(f"{run_dir}: no results.jsonl (not a reloc-run folder)")
    records = [json.loads(line) for line in res.read_text().splitlines() if line.strip()]
    records = sorted((r for r in records if r.get("ok") and r.get("pose") is not None), key=lambda r: r["timestamp"])
    bag = _Bag(Path(out), storage)
    try:
        for r in records:
            t = float(r["timestamp"])
            cov = covariance_or_unknown(r.get("covariance"))
            bag.write(POSE_TOPIC, "geometry_msgs/msg/PoseWithCovarianceStamped",
                      pose_with_covariance_stamped(bag.types, np.asarray(r["pose"]), cov, t, map_frame), t)
            if r.get("body_pose") is not None:
                bc = covariance_or_unknown(r.get("body_covariance"))
                bag.write(BODY_POSE_TOPIC, "geometry_msgs/msg/PoseWithCovarianceStamped",
                          pose_with_covariance_stamped(bag.types, np.asarray(r["body_pose"]), bc, t, map_frame), t)
    finally:
        bag.close()
    return len(records)
