"""Relocalize an OAK camera live: the recorder's depthai pipeline feeding the Localizer frame by frame.

``run_live(map_path, config=None, out_dir=None, record_dir=None, **changes) -> int`` is what
``reloc-run --live --map MAP`` calls. It looks for a device first (``oak.require_device``: one clear
message within about 2 s when none is attached, before the map is loaded), then loads the map once and
prints one line per frame as its pose is estimated. ``out_dir`` receives ``results.jsonl`` (one line
per frame, the fields of reloc-run's) and ``poses.txt`` (TUM lines of the localized frames), both
written as they come; ``record_dir`` also receives the frames as a native frame directory.
Timestamps are the device capture times on the Unix clock, as ``reloc-record`` writes them.
``replay=DIR`` runs the same loop on a recorded frame directory through depthai's host-only pipeline
(no device), which is how it is tested here.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np

from ..config import LocalizerConfig, localizer_config
from ..core.errors import DeviceError, RelocError
from ..core.geometry import tum_line
from ..core.log import emitter
from .oak import OakConfig

LIVE_FORMAT = "rgbd-reloc-live/1"


def _format_result(sequence: int, timestamp: float, rec: dict) -> str:
    """The line printed for one frame."""
    head = f"{sequence:6d} t={timestamp:.3f}"
    ms = rec.get("timings_ms", {}).get("total")
    tail = f"  {ms:.0f} ms" if ms is not None else ""
    if rec.get("ok"):
        T = np.asarray(rec["pose"])
        x, y, z = T[:3, 3]
        parts = tum_line(0.0, T).split()[4:]
        return (f"{head}  ok  xyz=({x:+.3f}, {y:+.3f}, {z:+.3f}) m  q=({', '.join(parts)})  "
                f"conf={rec.get('confidence', 0):.2f} inliers={rec.get('inliers', 0)}{tail}")
    return f"{head}  {rec.get('status', 'not_localized')}: {rec.get('reason', '')}{tail}"


def _open_map(map_path, config: LocalizerConfig, log):
    """A Localizer for a map folder, or for a frame directory with poses (built once and cached, as reloc-run)."""
    from ..localizer import Localizer
    from ..mapping.cache import default_cache_dir, resolve_map
    p = resolve_map(map_path, config.features, config.global_desc, default_cache_dir(),
                    max_features=config.max_features or 2000, threads=config.threads, log=log,
                    precision=config.precision)
    return Localizer.from_map(p, config)


def run_live(map_path, config: LocalizerConfig | None = None, out_dir=None, record_dir=None, *,
             conf: OakConfig | None = None,
             device_id: str | None = None, timeout: float = 2.0, replay=None, replay_fps: float | None = None,
             max_frames: int | None = None, color_ext: str = ".png", stop: Callable[[], bool] | None = None,
             out=None, **changes) -> int:
    """Localize camera frames as they arrive; returns the exit code (0, or 2 with one message on stderr).

    ``config`` (None: ``LocalizerConfig()``) with ``changes`` applied is the localizer's, as
    ``Localizer.from_map`` takes it (``run_live(map, alpha="auto", topk=3)``). ``conf`` is the
    camera configuration (default 640x480 at 15 fps), ``replay`` a frame directory to use instead of a
    camera, ``max_frames`` a frame budget (default: until Ctrl-C).
    """
    from ..core.stop import StopFlag
    from ..io.frames import FrameWriter
    from .recorder import check_out_dir, open_stream
    out = out or sys.stdout
    log = emitter(None, "live")
    conf = conf or OakConfig(queue_size=1)   # localizing is slower than the camera: always the newest frame
    config = localizer_config(config, **changes)
    n = n_ok = 0
    t_start = time.monotonic()
    with StopFlag() as flag:
        stopped = (lambda: flag() or stop()) if stop is not None else flag
        try:
            conf.check()
            if record_dir is not None:
                check_out_dir(record_dir)
            stream, info = open_stream(conf, stopped, device_id, timeout, replay, replay_fps)  # device first
            loc = _open_map(map_path, config, log)
            res_f = poses_f = writer = None
            if out_dir is not None:
                od = Path(out_dir)
                od.mkdir(parents=True, exist_ok=True)
                settings = {"format": LIVE_FORMAT, "map": str(Path(map_path).resolve()), "camera": info,
                            "config": asdict(conf), "localizer": _settings(config)}
                (od / "run.json").write_text(json.dumps(settings, indent=1, default=str) + "\n")
                res_f = open(od / "results.jsonl", "a")
                poses_f = open(od / "poses.txt", "a")
            # Timestamps on the Unix clock, as reloc-record writes them (a replay keeps its own).
            offset = info.get("unix_minus_clock_s", 0.0) if replay is None else 0.0
            try:
                with stream:
                    frames = stream.frames(stopped)
                    try:
                        for fr in frames:
                            if record_dir is not None and writer is None:
                                writer = FrameWriter(record_dir, fr.intrinsics, depth_scale=1000, color_ext=color_ext,
                                                     extra_meta={"recording": dict(info, intrinsics_source=fr.intrinsics_source)})
                            t = fr.timestamp + offset
                            if writer is not None:
                                writer.add(fr.color, fr.depth_raw, timestamp=t, depth_is_raw=True)
                            rec = {"name": f"{fr.sequence:06d}", "index": n, "timestamp": round(t, 6)}
                            try:
                                rec.update(loc.localize(fr.color, fr.depth, fr.intrinsics).to_dict())
                            except RelocError as e:  # a frame the localizer refuses: recorded, and we go on
                                rec.update({"ok": False, "status": "error", "reason": str(e), "pose": None,
                                            "retrieved": []})
                            print(_format_result(fr.sequence, t, rec), file=out, flush=True)
                            if res_f is not None:
                                res_f.write(json.dumps(rec) + "\n")
                                res_f.flush()
                                if rec.get("ok"):
                                    poses_f.write(tum_line(t, np.asarray(rec["pose"])) + "\n")
                                    poses_f.flush()
                            n += 1
                            n_ok += bool(rec.get("ok"))
                            if max_frames is not None and n >= max_frames:
                                break
                    finally:
                        frames.close()
            finally:
                for f in (res_f, poses_f, writer):
                    if f is not None:
                        f.close()
        except (DeviceError, FileExistsError) as e:
            print(f"reloc-run --live: error: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("reloc-run --live: aborted", file=sys.stderr)
            return 130
    dt = time.monotonic() - t_start
    log(f"{n_ok} of {n} frames localized in {dt:.1f} s" + (" (stopped by Ctrl-C)" if flag.set else "")
        + (f"; results in {out_dir}" if out_dir is not None else ""))
    return 0


__all__ = ["run_live", "_format_result"]


def _settings(config: LocalizerConfig) -> dict:
    """What run.json records of the localizer's configuration."""
    d = {k: v for k, v in asdict(config).items() if k != "pose"}
    d["pose"] = config.pose_name
    d["refine"] = config.pose.refine
    return d
