"""reloc-run: relocalize every frame of a query directory in a map, and score it when it has ground truth.

  reloc-run QUERIES --map MAP_OR_FRAMES [--out DIR] [--features NAME] [--alpha auto|0.5] [--topk 5]
                                       [--precision fp32|fp16|int8] [--camera-in-body POSE] [--out-bag BAG]
  reloc-run --demo                 the embedded demo scene: build its map, localize its queries, print the table
  reloc-run --live --map MAP       an OAK camera (depthai), frame by frame

MAP_OR_FRAMES is a map folder (reloc-map build) or a frame directory with poses, which is built into
a map on first use and cached (--cache-dir). QUERIES and MAP_OR_FRAMES may also be ROS 2 bags
(rosbag2 folders; docs/ros.md). DIR receives poses.txt (TUM lines of the localized
frames), results.jsonl (one line per frame as it is done; a rerun skips frames already there),
summary.json and, with --viz, match pictures and a top-down trajectory plot.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from ..eval.metrics import format_table
from ..mapping.cache import default_cache_dir, resolve_map
from ..runner import run_queries
from .options import (
    cache_options,
    config_from_args,
    localizer_options,
    models_options,
    positive_int,
    run_cli,
    source_kwargs,
    source_options,
)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="reloc-run", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 parents=[models_options(), localizer_options(), source_options(), cache_options()])
    ap.add_argument("queries", nargs="?", help="query frame directory (native, TUM RGB-D or 7-Scenes)")
    ap.add_argument("--map", help="map folder, or a frame directory with poses to build (and cache) a map from")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default: reloc-run-<queries folder name>; --demo: a temporary folder)")
    ap.add_argument("--limit", type=positive_int, default=None, help="only the first N query frames")
    ap.add_argument("--viz", type=Path, default=None, help="write match pictures and trajectory.png here")
    ap.add_argument("--out-bag", type=Path, default=None, metavar="BAG",
                    help="also write the localized poses as a ROS 2 bag (PoseWithCovarianceStamped on /reloc/pose, "
                         "and /reloc/base_pose with --camera-in-body): evo_traj bag2 BAG /reloc/pose reads it")
    ap.add_argument("--bag-storage", choices=["sqlite3", "mcap"], default="sqlite3",
                    help="storage of --out-bag (default sqlite3)")
    ap.add_argument("--demo", action="store_true", help="run the embedded demo scene (no other input needed)")
    ap.add_argument("--live", action="store_true", help="localize an OAK camera's frames live (needs depthai)")
    ap.add_argument("--record", type=Path, default=None, help="with --live: also record the frames here")
    ap.add_argument("--replay", type=Path, default=None,
                    help="with --live: play this frame directory as if it were the camera (no device needed)")
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    return run_cli("reloc-run", lambda: _main(ap, ap.parse_args(argv)))


def _main(ap: argparse.ArgumentParser, a: argparse.Namespace) -> int:
    config = config_from_args(a)
    if a.out_bag is not None and (a.live or a.demo):
        ap.error("--out-bag writes the poses of a run over QUERIES; not with --live or --demo")
    if a.live:
        if not a.map:
            ap.error("--live needs --map")
        from ..device.live import run_live
        if a.replay is None:  # no camera: say so within seconds, before building a map from frames
            from ..device.oak import require_device
            require_device()
        mpath = resolve_map(a.map, config.features, config.global_desc, Path(a.cache_dir or default_cache_dir()),
                            threads=config.threads, precision=config.precision)
        return run_live(mpath, config, out_dir=a.out, record_dir=a.record, replay=a.replay, max_frames=a.limit)
    if a.demo:
        from ..io.demo import demo_dir
        root = Path(demo_dir())
        queries, map_arg = root / "query", root / "map"
        if a.out is None:           # nothing left behind: the table is the result (--out keeps the files)
            with tempfile.TemporaryDirectory(prefix="reloc-demo-") as tmp:
                return _report(run_queries(queries, map_arg, Path(tmp) / "run", config, viz_dir=a.viz,
                                           limit=a.limit, cache_dir=a.cache_dir),
                               queries, "a temporary folder, removed (--out DIR keeps the files)")
        out = a.out
    else:
        if not a.queries or not a.map:
            ap.error("give QUERIES and --map (or --demo, or --live --map)")
        queries, map_arg = Path(a.queries), a.map
        out = a.out or Path(f"reloc-run-{Path(queries).resolve().name}")
    if a.out_bag is not None and a.out_bag.exists():
        ap.error(f"--out-bag {a.out_bag}: exists; a bag is written into a new folder")
    s = run_queries(queries, map_arg, out, config, viz_dir=a.viz, limit=a.limit, cache_dir=a.cache_dir,
                    **source_kwargs(a))
    rc = _report(s, queries, str(out))
    if a.out_bag is not None:
        from ..ros.bag import write_poses_bag
        n = write_poses_bag(out, a.out_bag, storage=a.bag_storage)
        print(f"wrote {a.out_bag}: {n} poses ({a.bag_storage})")
    return rc


def _report(s: dict, queries, where: str) -> int:
    """Print a run's summary; exit status 2 when every frame errored (nothing was read)."""
    print(f"{s['localized']} of {s['frames']} frames localized; results in {where}")
    if s.get("errors"):
        print(f"{s['errors']} frames errored (first: {s.get('first_error')}); a rerun tries them again",
              file=sys.stderr)
    if s.get("stopped"):
        print("stopped before the end; the same command resumes", file=sys.stderr)
    t = s.get("timings_ms", {}).get("total")
    if t:
        wall = s.get("wall_ms_per_frame")
        loop = f"; wall clock {wall:.0f} ms per frame of this run (reading and writing included)" if wall else ""
        print(f"time per frame: median {t['median']:.0f} ms, mean {t['mean']:.0f} ms, p90 {t['p90']:.0f} ms, "
              f"max {t['max']:.0f} ms{loop}")
    if "metrics" in s:
        label = (f"{Path(queries).resolve().parent.name}/{Path(queries).name} {s['features']} {s['precision']} "
                 f"alpha={s['alpha']}")
        print(format_table([(label, s["metrics"])]))
    if s["frames"] and s.get("errors") == s["frames"]:
        print("reloc-run: error: every frame errored", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
