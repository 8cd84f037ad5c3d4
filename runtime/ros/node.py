"""The ``reloc-ros`` node: rclpy wiring around ``ros.handler.RelocHandler`` (docs/ros.md).

Subscribes (relative names, remap them to the camera's topics):
  ``color/image`` (sensor_msgs/Image), ``depth/image`` (sensor_msgs/Image, registered to the colour),
  ``color/camera_info`` (sensor_msgs/CameraInfo), synchronized by stamp (message_filters,
  ``sync_slop_s``).
Publishes: ``~/pose`` and ``~/status`` (``RelocHandler``), ``/initialpose`` (parameter
``publish_initialpose``, at most once per ``initialpose_interval_s``).
Service: ``~/relocalize`` (std_srvs/Trigger): in ``trigger`` mode, localize the next frame.

This module is imported only by ``reloc-ros``, after rclpy imported; it can run only on a machine
with ROS 2, so it holds no logic of its own beyond the wiring (the handler is tested).
"""
from __future__ import annotations

import threading

PARAMETERS = {
    # name: (default, description)
    "map": ("", "map folder (reloc-map build)"),
    "camera_in_body": ("", "the camera optical frame in base_link, 'tx ty tz qx qy qz qw' ('' : report the camera)"),
    "map_frame": ("map", "frame of the published poses"),
    "mode": ("continuous", "continuous: every frame; trigger: the next frame after ~/relocalize"),
    "publish_initialpose": (True, "publish localized poses on /initialpose too (for AMCL)"),
    "initialpose_interval_s": (5.0, "at most one /initialpose per this many seconds"),
    "alpha": ("auto", "Net-AF weight of colour in [0, 1], or auto (the map's calibration)"),
    "budget_ms": (1000.0, "time budget per frame (0: none)"),
    "sync_slop_s": (0.02, "colour/depth/camera-info stamps this close form one frame"),
}


def run_node(args=None) -> int:
    import rclpy
    from message_filters import ApproximateTimeSynchronizer, Subscriber
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data

    from ..config import LocalizerConfig
    from ..localizer import Localizer
    from .handler import RelocHandler
    from .messages import rclpy_types

    types = rclpy_types()
    Image = types("sensor_msgs/msg/Image")
    CameraInfo = types("sensor_msgs/msg/CameraInfo")
    Pose = types("geometry_msgs/msg/PoseWithCovarianceStamped")
    String = types("std_msgs/msg/String")
    Trigger = types("std_srvs/srv/Trigger")

    rclpy.init(args=args)
    node = Node("reloc")
    p = {name: node.declare_parameter(name, default).value for name, (default, _) in PARAMETERS.items()}
    if not p["map"]:
        node.get_logger().fatal("parameter 'map' is not set: reloc-ros --ros-args -p map:=/path/to/map")
        rclpy.shutdown()
        return 2
    config = LocalizerConfig(alpha=p["alpha"], budget_ms=float(p["budget_ms"]),
                             camera_in_body=p["camera_in_body"] or None)
    loc = Localizer.from_map(p["map"], config)
    node.get_logger().info(loc.describe_runtime())
    handler = RelocHandler(loc, types, map_frame=p["map_frame"], mode=p["mode"],
                           publish_initialpose=bool(p["publish_initialpose"]),
                           initialpose_interval_s=float(p["initialpose_interval_s"]))
    pubs = {"pose": node.create_publisher(Pose, "~/pose", 10), "status": node.create_publisher(String, "~/status", 10),
            "initialpose": node.create_publisher(Pose, "/initialpose", 1)}
    busy = threading.Lock()

    def on_frames(color, depth, info):
        if not busy.acquire(blocking=False):       # still on the previous frame: this one is dropped
            return
        try:
            for key, msg in handler.on_frames(color, depth, info).items():
                pubs[key].publish(msg)
        finally:
            busy.release()

    subs = [Subscriber(node, Image, "color/image", qos_profile=qos_profile_sensor_data),
            Subscriber(node, Image, "depth/image", qos_profile=qos_profile_sensor_data),
            Subscriber(node, CameraInfo, "color/camera_info", qos_profile=qos_profile_sensor_data)]
    sync = ApproximateTimeSynchronizer(subs, queue_size=5, slop=float(p["sync_slop_s"]))
    sync.registerCallback(on_frames)

    def relocalize(request, response):
        response.success = True
        response.message = handler.trigger()
        return response

    node.create_service(Trigger, "~/relocalize", relocalize)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        loc.close()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0
