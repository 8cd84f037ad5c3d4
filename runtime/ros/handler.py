"""What the ``reloc-ros`` node does with one synchronized colour/depth/camera-info triple, without
rclpy: the node (``ros.node``) only subscribes, calls ``RelocHandler.on_frames`` and publishes
what it returns, so everything that decides is tested here with real message classes.

- Every frame localized (or, in ``trigger`` mode, the first frame after ``trigger()``): a
  ``status`` message (``std_msgs/String``, one JSON object: status, reason, method, confidence,
  inliers, milliseconds) always, and when the frame was localized a ``pose``
  (``PoseWithCovarianceStamped`` in ``map``: the robot body's when the localizer knows the camera's
  place on it, else the camera optical frame's).
- ``initialpose``: the same message, at most once per ``initialpose_interval_s`` of frame time,
  when ``publish_initialpose``: nav2's AMCL (and RTAB-Map) reset their estimate from it, so a
  flood would keep resetting them.
"""
from __future__ import annotations

import json

from ..core.errors import InputError, RelocError
from ..io.ros_messages import (
    color_from_image,
    depth_from_image,
    intrinsics_from_camera_info,
    stamp_seconds,
)
from .messages import MAP_FRAME, MessageTypes, result_messages

MODES = ("continuous", "trigger")


class RelocHandler:
    def __init__(self, localizer, types: MessageTypes, map_frame: str = MAP_FRAME, mode: str = "continuous",
                 publish_initialpose: bool = True, initialpose_interval_s: float = 5.0):
        if mode not in MODES:
            raise InputError(f"mode {mode!r}: expected one of {', '.join(MODES)}")
        if not float(initialpose_interval_s) >= 0:
            raise InputError(f"initialpose_interval_s must be >= 0 seconds, got {initialpose_interval_s!r}")
        self.localizer = localizer
        self.types = types
        self.map_frame = map_frame
        self.mode = mode
        self.publish_initialpose = bool(publish_initialpose)
        self.initialpose_interval_s = float(initialpose_interval_s)
        self._pending = mode == "continuous"
        self._last_initialpose: float | None = None
        self._intr_key = None
        self._intr = None
        self.last_result = None

    def trigger(self) -> str:
        """Ask for a relocalization on the next frame (the ``~/relocalize`` service)."""
        self._pending = True
        return "relocalizing on the next frame"

    def _intrinsics(self, info):
        key = (int(info.width), int(info.height), tuple(float(x) for x in info.k))
        if key != self._intr_key:
            self._intr, self._intr_key = intrinsics_from_camera_info(info), key
        return self._intr

    def on_frames(self, color_msg, depth_msg, info_msg) -> dict:
        """``{"status": String, "pose": ..., "initialpose": ...}`` to publish for one triple (module
        doc); empty in ``trigger`` mode while no relocalization is asked for."""
        if not self._pending:
            return {}
        if self.mode == "trigger":
            self._pending = False
        stamp = stamp_seconds(color_msg.header.stamp)
        try:
            res = self.localizer.localize(color_from_image(color_msg), depth_from_image(depth_msg),
                                          self._intrinsics(info_msg))
        except RelocError as e:         # a frame that cannot be used: said, and the node goes on
            self.last_result = None
            status = {"stamp": stamp, "status": "error", "reason": str(e)}
            return {"status": self.types("std_msgs/msg/String")(data=json.dumps(status))}
        self.last_result = res
        status = {"stamp": stamp, "status": res.status, "reason": res.reason, "method": res.method,
                  "confidence": round(float(res.confidence), 4), "inliers": int(res.inliers),
                  "ms": round(float(res.timings.get("total", 0.0)), 1)}
        out = {"status": self.types("std_msgs/msg/String")(data=json.dumps(status))}
        msgs = result_messages(self.types, res, stamp, self.map_frame)
        if msgs:
            pose = msgs.get("body", msgs["camera"])
            out["pose"] = pose
            due = self._last_initialpose is None or stamp - self._last_initialpose >= self.initialpose_interval_s \
                or stamp < self._last_initialpose          # the clock went back: a replayed bag
            if self.publish_initialpose and due:
                out["initialpose"] = pose
                self._last_initialpose = stamp
        return out
