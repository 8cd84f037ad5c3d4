"""reloc-synth: synthetic RGB-D rooms with exact depth and poses.

  reloc-synth scene OUT [--seed N] [--conf default|train|demo|test]   map + query walks of one room
  reloc-synth scenes OUT --seeds 0-9                                  one room per seed, OUT/seed-000 ...
  reloc-synth suite OUT [--size ci|full] [--seed N]   the generalization suite: desk, room and hall
                                    scales x loop, fast and rotation queries (+ the TUM sample)
  reloc-synth demo [OUT]            regenerate the embedded demo scene (runtime/demo/scene)
  reloc-synth figure OUT.png        the README picture (frames, depth, illumination-modified versions)
  reloc-synth bench                 render speed at 640x480 on one core (frames/s, wall and CPU time)
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from rgbd_reloc.runtime.core.progress import progress

from .scene import CONFS, build_scene, make_config, render_scene

DEMO_SEED = 0


def _seeds(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def _overrides(a) -> dict:
    o = {}
    for k in ("width", "height", "map_frames", "query_frames", "queries", "query_spread", "motion_blur"):
        v = getattr(a, k)
        if v is not None:
            o[k] = v
    if a.width is not None and a.fx is None:
        o["fx"] = o["fy"] = 525.0 * a.width / 640
    if a.fx is not None:
        o["fx"] = o["fy"] = a.fx
    if a.exact_depth:
        o["depth_noise"] = None
    if a.jpg:
        o["color_ext"] = ".jpg"
    return o


def cmd_scene(a) -> int:
    out = render_scene(a.out, seed=a.seed, conf=a.conf, progress=progress, **_overrides(a))
    for name, p in out.items():
        print(f"{name:8s} {p}")
    return 0


def cmd_scenes(a) -> int:
    for s in _seeds(a.seeds):
        render_scene(Path(a.out) / f"seed-{s:03d}", seed=s, conf=a.conf, progress=progress, **_overrides(a))
        print(f"seed {s}: {Path(a.out) / f'seed-{s:03d}'}")
    return 0


def cmd_suite(a) -> int:
    from .suite import SUITE_SEED, render_suite
    tum = {"auto": "auto", "none": None}.get(a.tum, a.tum)
    info = render_suite(a.out, size=a.size, seed=SUITE_SEED if a.seed is None else a.seed,
                        scales=a.scales.split(",") if a.scales else None, walks=a.walks.split(","), tum=tum,
                        progress=progress, log=lambda m: print(m, file=sys.stderr))
    for p in info["protocols"]:
        print(f"{p['name']:16s} map {p['map']:14s} query {p['query']}")
    print(f"{len(info['protocols'])} protocols in {Path(a.out) / 'suite.json'}; "
          f"run them with reloc-bench suite {a.out}")
    return 0


def cmd_demo(a) -> int:
    out = Path(a.out) if a.out else Path(__file__).resolve().parents[2] / "runtime" / "demo" / "scene"
    if out.exists():
        if not a.force and any(out.iterdir()):
            print(f"reloc-synth: error: {out} exists; pass --force to replace it", file=sys.stderr)
            return 2
        shutil.rmtree(out)
    render_scene(out, seed=a.seed, conf="demo", progress=progress)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"demo scene (seed {a.seed}) in {out}: {size / 1e6:.2f} MB")
    return 0


def cmd_figure(a) -> int:
    from .figure import make_figure
    print(make_figure(a.out, seeds=_seeds(a.seeds)))
    return 0


def cmd_bench(a) -> int:
    import cv2
    cv2.setNumThreads(1)
    conf = make_config("default", width=a.width, height=a.height, fx=525.0 * a.width / 640,
                       fy=525.0 * a.width / 640, map_frames=a.frames)
    print(f"render speed, {a.width}x{a.height}, OpenCV on 1 thread, {a.frames} frames per seed")
    total_wall = total_cpu = 0.0
    n = 0
    for s in _seeds(a.seeds):
        sc = build_scene(s, conf)
        poses = sc.poses("map")
        sc.renderer.render(poses[0])           # builds the texture pyramids
        w0, c0 = time.perf_counter(), time.process_time()
        for T in progress(poses, desc=f"seed {s}"):
            sc.renderer.render(T)
        w1, c1 = time.perf_counter(), time.process_time()
        for i in range(len(poses)):
            sc.frame("map", i, poses)
        w2, c2 = time.perf_counter(), time.process_time()
        k = len(poses)
        print(f"  seed {s}: {len(sc.renderer.scene.rects)} rectangles; render {k / (w1 - w0):.1f} frames/s wall, "
              f"{k / (c1 - c0):.1f} frames/s CPU; with sensor noise {k / (w2 - w1):.1f} wall, {k / (c2 - c1):.1f} CPU")
        total_wall += w1 - w0
        total_cpu += c1 - c0
        n += k
    print(f"  all: render {n / total_wall:.1f} frames/s wall, {n / total_cpu:.1f} frames/s CPU time")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="reloc-synth", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    def scene_opts(p):
        p.add_argument("--conf", default="default", choices=sorted(CONFS),
                       help="named configuration (default: 640x480, 300 map + 100 query frames, sensor noise)")
        p.add_argument("--width", type=int, help="image width (focal length scales with it unless --fx)")
        p.add_argument("--height", type=int)
        p.add_argument("--fx", type=float, help="focal length in pixels (fx = fy)")
        p.add_argument("--map-frames", type=int)
        p.add_argument("--query-frames", type=int)
        p.add_argument("--queries", type=int, help="number of query walks (query, query2, ...)")
        p.add_argument("--query-spread", type=float, help="how far query walks depart from the map walk (1 = default)")
        p.add_argument("--motion-blur", type=float, help="exposure as a share of the frame interval (0 = off)")
        p.add_argument("--exact-depth", action="store_true", help="no depth noise, holes or range limits")
        p.add_argument("--jpg", action="store_true", help="write colour as JPEG instead of PNG")

    p = sub.add_parser("scene", help="render one room: OUT/map, OUT/query (native frame directories)")
    p.add_argument("out")
    p.add_argument("--seed", type=int, default=0)
    scene_opts(p)
    p.set_defaults(fn=cmd_scene)
    p = sub.add_parser("scenes", help="render one room per seed into OUT/seed-NNN")
    p.add_argument("out")
    p.add_argument("--seeds", default="0-4", help="e.g. 0-9 or 1,3,5 (default 0-4)")
    scene_opts(p)
    p.set_defaults(fn=cmd_scenes)
    p = sub.add_parser("suite", help="the generalization suite: one room at three scales, three kinds of query walk")
    p.add_argument("out")
    p.add_argument("--size", default="full", choices=["full", "ci"],
                   help="full: 640x480, 120 map frames and 60 queries per walk; ci: 320x240, 30 and 8 (for tests)")
    p.add_argument("--seed", type=int, default=None, help="room seed (default: the suite's room)")
    p.add_argument("--scales", default=None, help="subset of desk,room,hall (default: all)")
    p.add_argument("--walks", default="loop,fast,rotation", help="query walks (default %(default)s)")
    p.add_argument("--tum", default="auto",
                   help="TUM folder split into the tum-rpy protocol: auto (../shared/data/tum-fr1-rpy-30 or "
                        "$RELOC_SHARED when it is there), none, or a path")
    p.set_defaults(fn=cmd_suite)
    p = sub.add_parser("demo", help="regenerate the embedded demo scene")
    p.add_argument("out", nargs="?", help="default: runtime/demo/scene in this source tree")
    p.add_argument("--seed", type=int, default=DEMO_SEED)
    p.add_argument("--force", action="store_true", help="replace an existing folder")
    p.set_defaults(fn=cmd_demo)
    p = sub.add_parser("figure", help="write the README picture")
    p.add_argument("out", nargs="?", default="docs/images/synth.png")
    p.add_argument("--seeds", default="0,1,2", help="one row per scene seed (default 0,1,2)")
    p.set_defaults(fn=cmd_figure)
    p = sub.add_parser("bench", help="measure render speed on one core")
    p.add_argument("--seeds", default="0-3")
    p.add_argument("--frames", type=int, default=100, help="frames per seed (default 100)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.set_defaults(fn=cmd_bench)
    return ap


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    try:
        return a.fn(a)
    except (FileExistsError, ValueError, OSError) as e:
        print(f"reloc-synth: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
