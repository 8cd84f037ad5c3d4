"""reloc-ros: the ROS 2 node (needs a ROS 2 installation with rclpy; docs/ros.md).

  reloc-ros --ros-args -p map:=/path/to/map \\
            -r color/image:=/oak/rgb/image_raw -r depth/image:=/oak/stereo/image_raw \\
            -r color/camera_info:=/oak/rgb/camera_info

Subscribes to colour, depth (registered to the colour) and the colour's camera info, synchronized by
stamp; publishes ~/pose (geometry_msgs/PoseWithCovarianceStamped in map: base_link's with
camera_in_body, else the camera optical frame's), ~/status (std_msgs/String, JSON: why a frame was
not localized) and /initialpose (rate-limited, for nav2's AMCL); offers ~/relocalize
(std_srvs/Trigger).
"""
from __future__ import annotations

import argparse
import sys

from ..core.errors import InputError
from .options import run_cli


def _parameters_help() -> str:
    from ..ros.node import PARAMETERS
    return "parameters (-p NAME:=VALUE):\n" + "\n".join(f"  {n:<24} {d} (default {v!r})"
                                                        for n, (v, d) in PARAMETERS.items())


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    ap = argparse.ArgumentParser(prog="reloc-ros", description=__doc__, epilog=_parameters_help(),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.parse_args(argv[: len(argv) - len(ros_args)])
    return run_cli("reloc-ros", lambda: _run(["reloc-ros", *ros_args]))


def _run(args) -> int:
    try:
        import message_filters  # noqa: F401
        import rclpy  # noqa: F401
    except ImportError as e:
        raise InputError(f"reloc-ros needs ROS 2 (rclpy and message_filters; {e.name} is missing): source your ROS "
                         "installation (source /opt/ros/<distro>/setup.bash) in the shell that runs it") from None
    from ..ros.node import run_node
    return run_node(args)


if __name__ == "__main__":
    sys.exit(main())
