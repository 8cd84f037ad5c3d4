"""Our types as ROS 2 messages, and back (``io.ros_messages`` reads images, camera info and TF).

Every builder takes ``types``: where the message classes come from, either the pure-Python
``rosbags`` typestore (``rosbags_types()``: bags, tests) or rclpy's generated modules
(``rclpy_types()``: the ``reloc-ros`` node). Nothing here imports rclpy at module level.

Frames follow REP 103/105: poses are in ``map`` (the map's world frame), the robot's body is
``base_link``, the camera's pose is its optical frame's (x right, y down, z forward). A covariance
is 36 numbers, row-major, in the order x, y, z, roll, pitch, yaw (``pose.covariance``).
"""
from __future__ import annotations

import array

import numpy as np

from ..core.geometry import quat_from_R
from ..io.ros_messages import (  # noqa: F401  (re-exported: the adapter's whole surface in one place)
    color_from_image,
    depth_from_image,
    intrinsics_from_camera_info,
    matrix_from_pose,
    matrix_from_transform,
    stamp_seconds,
)
from ..pose.covariance import UNKNOWN_VARIANCE

MAP_FRAME = "map"
BODY_FRAME = "base_link"


class MessageTypes:
    """Message classes by their ROS name (``geometry_msgs/msg/Pose``), and how the unbounded
    ``uint8[]`` and ``float64[]`` fields want their values (rosbags: NumPy arrays; rclpy:
    ``array.array``). Fixed-size arrays (a covariance) are NumPy arrays for both."""

    def __init__(self, lookup, uint8_array, float64_array):
        self._lookup = lookup
        self.uint8_array = uint8_array
        self.float64_array = float64_array

    def __call__(self, name: str):
        return self._lookup(name)


def rosbags_types(typestore=None) -> MessageTypes:
    """The classes of a ``rosbags`` typestore (None: ROS 2 Humble's)."""
    if typestore is None:
        from rosbags.typesys import Stores, get_typestore
        typestore = get_typestore(Stores.ROS2_HUMBLE)
    return MessageTypes(lambda n: typestore.types[n], lambda b: np.frombuffer(bytes(b), np.uint8).copy(),
                        lambda v: np.asarray(v, np.float64).copy())


def rclpy_types() -> MessageTypes:
    """The classes of the installed ROS 2 message packages (needs a sourced ROS installation)."""
    import importlib

    def lookup(name: str):
        pkg, kind, cls = name.split("/")
        return getattr(importlib.import_module(f"{pkg}.{kind}"), cls)
    return MessageTypes(lookup, lambda b: array.array("B", bytes(b)),
                        lambda v: array.array("d", [float(x) for x in v]))


def time_msg(types: MessageTypes, seconds: float):
    ns = int(round(float(seconds) * 1e9))
    return types("builtin_interfaces/msg/Time")(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(types: MessageTypes, seconds: float, frame_id: str):
    return types("std_msgs/msg/Header")(stamp=time_msg(types, seconds), frame_id=str(frame_id))


def _xyz_quaternion(types: MessageTypes, T: np.ndarray, vector: str):
    """(``vector`` message of T's translation, Quaternion of its rotation)."""
    T = np.asarray(T, np.float64)
    q = quat_from_R(T[:3, :3])
    return (types(vector)(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            types("geometry_msgs/msg/Quaternion")(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def pose_msg(types: MessageTypes, T: np.ndarray):
    """A 4x4 as ``geometry_msgs/Pose``."""
    p, q = _xyz_quaternion(types, T, "geometry_msgs/msg/Point")
    return types("geometry_msgs/msg/Pose")(position=p, orientation=q)


def transform_msg(types: MessageTypes, T: np.ndarray):
    """A 4x4 as ``geometry_msgs/Transform``."""
    t, q = _xyz_quaternion(types, T, "geometry_msgs/msg/Vector3")
    return types("geometry_msgs/msg/Transform")(translation=t, rotation=q)


def pose_with_covariance_stamped(types: MessageTypes, T: np.ndarray, covariance, seconds: float,
                                 frame_id: str = MAP_FRAME):
    """``geometry_msgs/PoseWithCovarianceStamped`` of a pose and its 6x6 covariance (what nav2's
    AMCL takes on ``/initialpose``)."""
    cov = np.asarray(covariance, np.float64).reshape(36)
    return types("geometry_msgs/msg/PoseWithCovarianceStamped")(
        header=header(types, seconds, frame_id),
        pose=types("geometry_msgs/msg/PoseWithCovariance")(pose=pose_msg(types, T), covariance=cov.copy()))


def pose_stamped(types: MessageTypes, T: np.ndarray, seconds: float, frame_id: str = MAP_FRAME):
    return types("geometry_msgs/msg/PoseStamped")(header=header(types, seconds, frame_id), pose=pose_msg(types, T))


def transform_stamped(types: MessageTypes, T_parent_child: np.ndarray, seconds: float, parent: str, child: str):
    return types("geometry_msgs/msg/TransformStamped")(header=header(types, seconds, parent), child_frame_id=child,
                                                       transform=transform_msg(types, T_parent_child))


def tf_message(types: MessageTypes, transforms: list):
    return types("tf2_msgs/msg/TFMessage")(transforms=list(transforms))


def result_messages(types: MessageTypes, result, seconds: float, map_frame: str = MAP_FRAME) -> dict:
    """What a ``LocalizationResult`` that is ok publishes: ``{"camera": PoseWithCovarianceStamped}``,
    and ``"body"`` as well when the localizer knows the camera's place on the robot (``camera_in_body``).
    Empty when the frame was not localized."""
    if not result.ok:
        return {}
    out = {"camera": pose_with_covariance_stamped(types, result.pose, covariance_or_unknown(result.covariance),
                                                  seconds, map_frame)}
    if result.body_pose is not None:
        out["body"] = pose_with_covariance_stamped(types, result.body_pose,
                                                   covariance_or_unknown(result.body_covariance), seconds, map_frame)
    return out


def covariance_or_unknown(c) -> np.ndarray:
    """A 6x6 covariance (a 36-list too), or for a pose without one "unknown" on every axis
    (``UNKNOWN_VARIANCE``) rather than "exact"."""
    return np.eye(6) * UNKNOWN_VARIANCE if c is None else np.asarray(c, np.float64).reshape(6, 6)


def image_msg(types: MessageTypes, img: np.ndarray, seconds: float, frame_id: str, encoding: str | None = None):
    """A colour (HxWx3 uint8 BGR, sent as ``bgr8`` or ``rgb8``) or depth image (HxW uint16
    millimetres as ``16UC1``; float32 metres as ``32FC1``, 0 sent as NaN) as ``sensor_msgs/Image``."""
    a = np.asarray(img)
    if a.ndim == 3:
        encoding = encoding or "bgr8"
        if encoding not in ("bgr8", "rgb8"):
            raise ValueError(f"colour encoding {encoding!r}: bgr8 or rgb8")
        data = a if encoding == "bgr8" else a[:, :, ::-1]
        data = np.ascontiguousarray(data, np.uint8)
    elif a.dtype == np.uint16:
        encoding, data = "16UC1", np.ascontiguousarray(a).astype("<u2")
    else:
        encoding = "32FC1"
        data = np.ascontiguousarray(a, np.float32).astype("<f4")
        data[data <= 0] = np.nan
    h, w = a.shape[:2]
    return types("sensor_msgs/msg/Image")(header=header(types, seconds, frame_id), height=h, width=w,
                                          encoding=encoding, is_bigendian=0, step=data.strides[0],
                                          data=types.uint8_array(data.tobytes()))


def camera_info_msg(types: MessageTypes, intr, seconds: float, frame_id: str):
    """``sensor_msgs/CameraInfo`` of rectified ``Intrinsics`` (plumb_bob, zero distortion)."""
    k = np.array([intr.fx, 0, intr.cx, 0, intr.fy, intr.cy, 0, 0, 1], np.float64)
    p = np.array([intr.fx, 0, intr.cx, 0, 0, intr.fy, intr.cy, 0, 0, 0, 1, 0], np.float64)
    return types("sensor_msgs/msg/CameraInfo")(
        header=header(types, seconds, frame_id), height=int(intr.height), width=int(intr.width),
        distortion_model="plumb_bob", d=types.float64_array(np.zeros(5)), k=k, r=np.eye(3).ravel(), p=p, binning_x=0, binning_y=0,
        roi=types("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
