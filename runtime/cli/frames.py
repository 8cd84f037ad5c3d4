"""reloc-frames: look at and convert RGB-D frame directories.

  reloc-frames info DIR              frames, resolution, intrinsics, valid depth, pose coverage
  reloc-frames convert SRC DST       any readable layout (native, TUM RGB-D, 7-Scenes) to native
  reloc-frames illuminate SRC DST    illumination-modified copy (seed recipe, or --preset dark)
  reloc-frames select SRC DST --every N --range A:B
                                     a native folder listing some of SRC's frames (images referenced, not
                                     copied): to split one sequence into a map and queries
  reloc-frames to-bag SRC BAG        a ROS 2 bag (rosbag2, sqlite3 or mcap) of SRC's frames: colour, depth,
                                     camera info and the poses as /tf (needs the ros extra)

Wherever a frame directory is read, a ROS 2 bag folder may stand instead (docs/ros.md).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from ..core.errors import InputError
from ..core.jsonfile import read_json
from ..core.progress import progress
from ..io.frames import convert, open_frames
from .options import positive_int, run_cli, source_kwargs, source_options


def cmd_info(a) -> int:
    src = open_frames(a.dir, **source_kwargs(a))
    intr = src.intrinsics
    n = len(src)
    step = max(1, n // a.sample) if n else 1
    sample = list(range(0, n, step))
    valid = [float((src[i].depth() > 0).mean()) for i in sample]
    posed = sum(f.pose is not None for f in src)
    span = (src[n - 1].timestamp - src[0].timestamp) if n else 0.0
    print(f"{src.root}")
    bag = src.root / "bag.json"
    if bag.is_file():                   # a ROS 2 bag, read into this folder (io.rosbag)
        info = read_json(bag)
        t = info.get("topics", {})
        print(f"  ROS 2 bag     {info.get('bag')}: colour {t.get('color')}, depth {t.get('depth')}, camera info "
              f"{t.get('camera_info')}; poses in {info.get('world_frame')!r} for {info.get('posed')} of "
              f"{info.get('frames')} frames" + (f"; {info['unpaired']} colour images without depth"
                                                 if info.get("unpaired") else ""))
    print(f"  layout        {src.layout}")
    print(f"  frames        {n}")
    print(f"  time span     {span:.3f} s")
    print(f"  resolution    {intr.width}x{intr.height}")
    print(f"  intrinsics    fx={intr.fx:g} fy={intr.fy:g} cx={intr.cx:g} cy={intr.cy:g}")
    print(f"  depth scale   {src.depth_scale:g} units per metre")
    if valid:
        print(f"  valid depth   {100 * np.mean(valid):.1f} % of pixels (mean over {len(sample)} frames)")
    print(f"  poses         {posed} of {n} frames ({100 * posed / max(n, 1):.1f} %)")
    return 0


def cmd_convert(a) -> int:
    out = convert(a.src, a.dst, progress=lambda it: progress(it, desc="convert"), **source_kwargs(a))
    print(f"wrote {len(out)} frames to {out.root} (native, depth scale {out.depth_scale:g})")
    return 0


def cmd_illuminate(a) -> int:
    from ..io.illumination import illuminate_dir
    out = illuminate_dir(a.src, a.dst, seed=a.seed, preset=a.preset,
                         progress=lambda it: progress(it, desc="illuminate"))
    print(f"wrote {len(out)} frames to {out.root} (preset {a.preset}, seed {a.seed})")
    return 0


def cmd_select(a) -> int:
    from ..io.frames import select
    start, _, stop = a.range.partition(":")
    try:
        start_i = int(start) if start else 0
        stop_i = int(stop) if stop else None
    except ValueError:
        raise InputError(f"--range must be A:B (frame positions, either may be left out), got {a.range!r}") from None
    out = select(a.src, a.dst, every=a.every, start=start_i, stop=stop_i, **source_kwargs(a))
    posed = sum(f.pose is not None for f in out)
    print(f"wrote {out.root}: {len(out)} frames ({posed} posed), images referenced in {a.src}")
    return 0


def cmd_to_bag(a) -> int:
    from ..core.geometry import parse_pose7
    from ..ros.bag import write_frames_bag
    T_bc = parse_pose7(a.camera_in_body, "--camera-in-body") if a.camera_in_body else None
    n = write_frames_bag(open_frames(a.src, **source_kwargs(a)), a.bag, storage=a.storage, T_body_camera=T_bc,
                         progress=progress)
    print(f"wrote {a.bag}: {n} frames ({a.storage})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="reloc-frames", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("info", help="describe a frame directory", parents=[source_options()])
    p.add_argument("dir")
    p.add_argument("--sample", type=int, default=50, help="frames sampled for the valid-depth share (default 50)")
    p.set_defaults(fn=cmd_info)
    p = sub.add_parser("convert", help="write any readable frame directory as a native one",
                       parents=[source_options()])
    p.add_argument("src")
    p.add_argument("dst")
    p.set_defaults(fn=cmd_convert)
    p = sub.add_parser("select", help="a native folder listing some frames of another (images referenced)",
                       parents=[source_options()])
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--every", type=positive_int, default=1, help="every N-th frame (default 1)")
    p.add_argument("--range", default=":", metavar="A:B", help="frame positions A to B-1 (default all)")
    p.set_defaults(fn=cmd_select)
    p = sub.add_parser("to-bag", help="write frames as a ROS 2 bag (colour, depth, camera info, /tf)",
                       parents=[source_options()])
    p.add_argument("src")
    p.add_argument("bag", help="the bag folder to write (must not exist)")
    p.add_argument("--storage", choices=["sqlite3", "mcap"], default="sqlite3", help="rosbag2 storage (default sqlite3)")
    p.add_argument("--camera-in-body", default=None, metavar="'TX TY TZ QX QY QZ QW'",
                   help="the camera's optical frame in base_link: the poses go on /tf as map -> base_link and the "
                        "camera's place on /tf_static (default: map -> camera on /tf)")
    p.set_defaults(fn=cmd_to_bag)
    p = sub.add_parser("illuminate", help="illumination-modified copy: colour changed, depth and poses untouched")
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="seed", choices=["seed", "dark"],
                   help="seed: the seed report's recipe (40 %% unmodified); dark: brightness 0.1-0.3 with sensor noise")
    p.set_defaults(fn=cmd_illuminate)
    return ap


def main(argv=None) -> int:
    return run_cli("reloc-frames", lambda: _run(build_parser().parse_args(argv)))


def _run(a) -> int:
    return a.fn(a)


if __name__ == "__main__":
    sys.exit(main())
