"""reloc-record: record RGB-D frames from a Luxonis OAK camera into a native frame directory.

  reloc-record --out walk/                       640x480 at 15 fps until Ctrl-C
  reloc-record --out walk/ --max-frames 600 --format jpg
  reloc-record --out dry/ --replay some_frames/  no camera: replay frames through the same depthai
                                                 host pipeline (a dry run of the recorder)
  reloc-record --out walk/ --poses traj.txt      attach poses: walk/poses.txt from a TUM trajectory
                                                 (your robot's SLAM/odometry), interpolated per frame

Colour is written as PNG (or JPEG), depth as uint16 millimetres registered to colour, intrinsics at the
output resolution (what depthai attaches to the frame, from the device calibration), timestamps of the
device's captures (on the Unix clock unless --clock monotonic). Frames are written as they arrive; Ctrl-C stops cleanly after the frame being written (a second
Ctrl-C aborts at once; an interrupted frame is never listed in frames.csv).
Needs the depthai extra: pip install 'rgbd-reloc[depthai]'.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..device.oak import OakConfig
from ..device.recorder import attach_poses, parse_pose7, record
from .options import run_cli


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="reloc-record", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output frame directory (created; must not hold frames unless --append)")
    ap.add_argument("--width", type=int, default=640, help="colour and depth width in pixels, a multiple of 16 (default 640)")
    ap.add_argument("--height", type=int, default=480, help="colour and depth height in pixels (default 480)")
    ap.add_argument("--fps", type=float, default=15.0, help="camera frame rate (default 15)")
    ap.add_argument("--max-frames", type=int, default=None, help="stop after this many frames (default: until Ctrl-C)")
    ap.add_argument("--format", choices=["png", "jpg"], default="png",
                    help="colour image format: png (lossless, default) or jpg (smaller)")
    ap.add_argument("--device", default=None, help="device id or name to use when several are attached (default: the first)")
    ap.add_argument("--color-type", default=None, choices=["NV12", "BGR888i", "RGB888i", "BGR888p"],
                    help="colour frame type asked of the camera (default: the device's native, NV12 on OAK-D)")
    ap.add_argument("--no-undistort", action="store_true",
                    help="keep the lens distortion (default: depthai undistorts colour; the runtime assumes a pinhole)")
    ap.add_argument("--preset", default="DEFAULT",
                    help="StereoDepth preset: DEFAULT, ROBOTICS, HIGH_DETAIL, FAST_DENSITY, ... (default DEFAULT)")
    ap.add_argument("--timeout", type=float, default=2.0, help="seconds to look for a device before giving up (default 2)")
    ap.add_argument("--append", action="store_true", help="continue an existing recording in --out")
    ap.add_argument("--replay", default=None, metavar="DIR",
                    help="no camera: replay this frame directory through the depthai host pipeline (dry run)")
    ap.add_argument("--replay-fps", type=float, default=None, help="pace --replay at this rate (default: as fast as possible)")
    ap.add_argument("--clock", choices=["unix", "monotonic"], default="unix",
                    help="timestamps written: the device capture time on the Unix clock (default, as robot logs) "
                         "or on depthai's monotonic host clock")
    g = ap.add_argument_group("attaching poses to a recording (no camera needed)")
    g.add_argument("--poses", default=None, metavar="TRAJECTORY",
                   help="do not record: write --out/poses.txt from this TUM trajectory "
                        "(timestamp tx ty tz qx qy qz qw, e.g. your robot's SLAM or odometry), interpolated "
                        "at each frame's timestamp")
    g.add_argument("--poses-offset", type=float, default=0.0,
                   help="seconds added to the frame timestamps to get trajectory time (default 0)")
    g.add_argument("--poses-max-gap", type=float, default=0.1,
                   help="no pose for a frame whose trajectory samples are further apart than this (s, default 0.1)")
    g.add_argument("--camera-in-body", default=None, metavar="'TX TY TZ QX QY QZ QW'",
                   help="the camera's optical frame (x right, y down, z forward) in the trajectory's body frame, "
                        "when the trajectory is of the robot rather than of the camera")
    return ap


def main(argv=None) -> int:
    return run_cli("reloc-record", lambda: _main(build_parser().parse_args(argv)))


def _main(a) -> int:
    if a.poses is not None:
        T_bc = parse_pose7(a.camera_in_body) if a.camera_in_body else None
        n, total = attach_poses(a.out, a.poses, a.poses_offset, T_bc, a.poses_max_gap)
        print(f"wrote {Path(a.out) / 'poses.txt'}: {n} of {total} frames posed"
              + ("" if n == total else " (build the map with reloc-map build --skip-unposed)"))
        return 0
    conf = OakConfig(width=a.width, height=a.height, fps=a.fps, color_type=a.color_type,
                     undistort=not a.no_undistort, preset=a.preset.upper())
    record(a.out, conf, max_frames=a.max_frames, color_ext="." + a.format, device_id=a.device,
           timeout=a.timeout, replay=a.replay, replay_fps=a.replay_fps, append=a.append, clock=a.clock)
    return 0


if __name__ == "__main__":
    sys.exit(main())
