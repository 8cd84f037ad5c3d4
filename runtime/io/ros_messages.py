"""ROS 2 messages in, our arrays out: images, camera info, stamps and transforms.

Duck-typed on the messages' fields, so the same functions read the classes of rclpy (a live node)
and of the pure-Python ``rosbags`` typestore (a recorded bag); nothing here imports either. The
other direction, our results as ROS messages, is ``runtime.ros.messages``.

Images (``sensor_msgs/Image``): colour as ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8`` or ``mono8``
comes back as HxWx3 uint8 BGR; depth as ``16UC1`` / ``mono16`` (millimetres, the convention of
REP 118) or ``32FC1`` (metres, NaN or 0 where there is no measurement) comes back as HxW float32
metres with 0 for invalid. Rows may be padded (``step``) and big-endian.
"""
from __future__ import annotations

import numpy as np

from ..core.camera import Intrinsics
from ..core.errors import FrameError
from ..core.geometry import R_from_quat, se3

COLOR_ENCODINGS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
DEPTH_ENCODINGS = {"16uc1": np.uint16, "mono16": np.uint16, "32fc1": np.float32}

# Millimetres per metre of a 16-bit depth image (REP 118).
DEPTH_MM = 1000.0


def stamp_seconds(stamp) -> float:
    """A ``builtin_interfaces/Time`` as seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def stamp_nanoseconds(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _pixels(msg, dtype, channels: int) -> np.ndarray:
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize
    buf = np.frombuffer(msg.data, np.uint8)         # bytes, array.array (rclpy) or a uint8 array (rosbags)
    row = w * channels * item
    if h == 0 or w == 0:
        raise FrameError(f"{msg.encoding} image of {w}x{h} pixels: empty")
    if step < row or len(buf) < step * (h - 1) + row:
        raise FrameError(f"{msg.encoding} image of {w}x{h}: {len(buf)} bytes with step {step}, need "
                         f"{row} per row")
    rows = np.lib.stride_tricks.as_strided(buf, (h, row), (step, 1))
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    a = np.ascontiguousarray(rows).view(dt).reshape(h, w, channels) if channels > 1 else \
        np.ascontiguousarray(rows).view(dt).reshape(h, w)
    return a.astype(np.dtype(dtype).newbyteorder("="), copy=False)


def color_from_image(msg) -> np.ndarray:
    """A colour ``sensor_msgs/Image`` as HxWx3 uint8 BGR."""
    enc = str(msg.encoding).lower()
    if enc not in COLOR_ENCODINGS:
        raise FrameError(f"colour image encoding {msg.encoding!r}: expected one of {', '.join(COLOR_ENCODINGS)}")
    a = _pixels(msg, np.uint8, COLOR_ENCODINGS[enc])
    if enc == "bgr8":
        return a
    if enc == "rgb8":
        return np.ascontiguousarray(a[:, :, ::-1])
    if enc == "bgra8":
        return np.ascontiguousarray(a[:, :, :3])
    if enc == "rgba8":
        return np.ascontiguousarray(a[:, :, 2::-1])
    return np.repeat(a[:, :, None], 3, axis=2)


def depth_from_image(msg) -> np.ndarray:
    """A depth ``sensor_msgs/Image`` as HxW float32 metres, 0 where invalid (NaN, inf, <= 0)."""
    enc = str(msg.encoding).lower()
    if enc not in DEPTH_ENCODINGS:
        raise FrameError(f"depth image encoding {msg.encoding!r}: expected 16UC1 (millimetres) or 32FC1 (metres)")
    a = _pixels(msg, DEPTH_ENCODINGS[enc], 1)
    if a.dtype == np.uint16:
        return a.astype(np.float32) / np.float32(DEPTH_MM)
    d = a.astype(np.float32)
    bad = ~np.isfinite(d) | (d < 0)
    d[bad] = 0.0
    return d


def depth_to_millimetres(msg) -> np.ndarray:
    """A depth ``sensor_msgs/Image`` as the uint16 millimetres a native frame directory stores
    (16UC1 as it is; 32FC1 rounded to the millimetre, 0 where invalid or beyond 65.5 m)."""
    if str(msg.encoding).lower() in ("16uc1", "mono16"):
        return _pixels(msg, np.uint16, 1)
    d = depth_from_image(msg) * DEPTH_MM
    d[d >= 65535.0] = 0.0
    return np.rint(d).astype(np.uint16)


def intrinsics_from_camera_info(msg) -> Intrinsics:
    """``sensor_msgs/CameraInfo`` -> ``Intrinsics`` (fx, fy, cx, cy of ``k``, at ``width`` x ``height``).
    Distortion is not applied: the images must be rectified (``d`` all zero, or a driver's
    ``image_rect``); a camera info with non-zero distortion is refused with that reason."""
    k = np.asarray(msg.k, np.float64).ravel()
    if k.size != 9 or not k[0] > 0 or not k[4] > 0:
        raise FrameError(f"camera info: K must hold fx, fy > 0 (got {k.tolist()})")
    d = np.asarray(getattr(msg, "d", ()), np.float64).ravel()
    if d.size and np.any(np.abs(d) > 1e-9):
        raise FrameError(f"camera info: distortion {np.round(d, 5).tolist()} is not zero; give the rectified "
                         "images (e.g. depthai-ros' image_rect topics) and their camera info")
    return Intrinsics(width=int(msg.width), height=int(msg.height), fx=float(k[0]), fy=float(k[4]),
                      cx=float(k[2]), cy=float(k[5]))


def matrix_from_transform(tf) -> np.ndarray:
    """A ``geometry_msgs/Transform`` as 4x4."""
    q = tf.rotation
    t = tf.translation
    return se3(R_from_quat(np.array([q.x, q.y, q.z, q.w], np.float64)), np.array([t.x, t.y, t.z], np.float64))


def matrix_from_pose(pose) -> np.ndarray:
    """A ``geometry_msgs/Pose`` as 4x4."""
    q = pose.orientation
    p = pose.position
    return se3(R_from_quat(np.array([q.x, q.y, q.z, q.w], np.float64)), np.array([p.x, p.y, p.z], np.float64))
