"""Recording an OAK camera (or a replayed frame directory) into a native frame directory."""
from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..core.errors import DeviceError
from ..core.log import get_logger
from ..core.progress import progress
from ..core.stop import StopFlag
from ..io.frames import FrameWriter
from .oak import (
    OakCamera,
    OakConfig,
    describe_device,
    dropped_between,
    import_depthai,
    replay_frames,
    require_device,
)


def _unix_minus_dai_clock(dai) -> float:
    """time.time() - dai.Clock.now() (depthai's host clock is the monotonic clock), best of 5 readings."""
    best = None
    for _ in range(5):
        a = time.time()
        c = dai.Clock.now().total_seconds()
        b = time.time()
        if best is None or b - a < best[0]:
            best = (b - a, (a + b) / 2 - c)
    return best[1]


def open_stream(conf: OakConfig, stop, device_id: str | None = None, timeout: float = 2.0, replay=None,
                replay_fps: float | None = None):
    """(stream, description dict) for a device or a replayed directory; ``with stream:`` runs it and
    ``stream.frames(stop)`` yields ``RgbdFrame``s.

    Without ``replay`` the device is looked for first (``require_device``), so that a missing camera is
    reported within ``timeout`` seconds, before anything is created on disk or loaded.
    """
    dai = import_depthai()
    if replay is not None:
        info = {"source": "replay", "replay_of": str(replay), "depthai": dai.__version__,
                "clock": "the replayed frames' timestamps"}

        class _Replay:
            def __enter__(self):
                return self

            def __exit__(self, *exc):
                return None

            def frames(self, stop=stop):
                return replay_frames(replay, color_type=conf.color_type or "NV12", fps=replay_fps, stop=stop)

        return _Replay(), info
    dev = require_device(timeout, device_id)
    cam = OakCamera(conf, dev)
    info = {"source": "oak", "device": describe_device(dev), "depthai": dai.__version__,
            "clock": "depthai host-synchronised capture time (dai.Clock = host CLOCK_MONOTONIC), seconds",
            "unix_minus_clock_s": _unix_minus_dai_clock(dai)}
    return cam, info


def check_out_dir(out_dir, append: bool = False) -> None:
    """Refuse, before any camera is opened, a folder that already holds recorded frames (unless appending)."""
    csv_path = Path(out_dir) / "frames.csv"
    if not append and csv_path.is_file() and len(csv_path.read_text().splitlines()) > 1:
        raise FileExistsError(f"{out_dir}: already holds frames (use --append or another folder)")


def record(out_dir, conf: OakConfig = OakConfig(), max_frames: int | None = None, color_ext: str = ".png",
           device_id: str | None = None, timeout: float = 2.0, replay=None, replay_fps: float | None = None,
           append: bool = False, clock: str = "unix") -> Path:
    """Record synchronised colour+depth frames into the native frame directory ``out_dir``; returns it.

    ``clock``: ``unix`` writes each frame's device capture time on the Unix clock (depthai's
    host-synchronised capture time plus the Unix-minus-monotonic offset measured when recording starts),
    which is what a robot's logs use; ``monotonic`` writes depthai's time as it is. A replay keeps the
    replayed frames' timestamps.
    """
    out_dir = Path(out_dir)
    if max_frames is not None and max_frames <= 0:
        raise DeviceError(f"--max-frames must be positive, got {max_frames}")
    if clock not in ("unix", "monotonic"):
        raise DeviceError(f"--clock must be unix or monotonic, got {clock!r}")
    conf.check()
    check_out_dir(out_dir, append)
    writer = None
    dropped, last_seq = 0, None
    t0 = time.monotonic()
    with StopFlag() as stop:
        stream, info = open_stream(conf, stop, device_id, timeout, replay, replay_fps)
        try:
            with stream:
                if getattr(stream, "info", None):
                    info.update(stream.info)
                offset = 0.0
                if replay is None and clock == "unix":
                    offset = info["unix_minus_clock_s"]
                    info["clock"] = ("Unix time of the device capture (depthai's host-synchronised capture time "
                                     "+ unix_minus_clock_s)")
                frames = stream.frames(stop)
                try:
                    for fr in progress(frames, desc=f"record {out_dir.name}", total=max_frames):
                        if writer is None:
                            if "alignment_warning" in fr.extra:
                                info["alignment_warning"] = fr.extra["alignment_warning"]
                                get_logger("device").warning(f"reloc-record: warning: {fr.extra['alignment_warning']}")
                            writer = _open_writer(out_dir, fr, info, conf, stream, color_ext, append)
                        dropped += dropped_between(last_seq, fr.sequence)
                        last_seq = fr.sequence
                        if fr.color.shape[:2] != (writer.intrinsics.height, writer.intrinsics.width):
                            raise DeviceError(f"frame {fr.sequence}: resolution changed to {fr.color.shape[1]}x"
                                           f"{fr.color.shape[0]} during the recording")
                        writer.add(fr.color, fr.depth_raw, timestamp=fr.timestamp + offset, depth_is_raw=True)
                        if max_frames is not None and writer.count >= max_frames:
                            break
                finally:
                    frames.close()
        finally:
            if writer is not None:
                writer.close()
    n = 0 if writer is None else writer.count
    dt = time.monotonic() - t0
    get_logger("device").info(f"wrote {n} frames to {out_dir} in {dt:.1f} s ({n / dt if dt > 0 else 0:.1f} frames/s"
                              + (f", {dropped} dropped: the disk or the host was slower than the camera"
                                 if dropped else "") + ")" + (" (stopped by Ctrl-C)" if stop.set else ""))
    if writer is None:
        raise DeviceError("no frame was recorded")
    return out_dir


def _open_writer(out_dir: Path, fr, info: dict, conf: OakConfig, stream, color_ext: str, append: bool) -> FrameWriter:
    meta = dict(info, intrinsics_source=fr.intrinsics_source, config=asdict(conf))
    calib = getattr(stream, "calibration_intrinsics", None)
    if calib is not None:
        meta["calibration_intrinsics"] = calib.to_dict()
    return FrameWriter(out_dir, fr.intrinsics, depth_scale=1000, color_ext=color_ext, append=append,
                       extra_meta={"recording": meta})


def parse_pose7(text: str):
    """'tx ty tz qx qy qz qw' (spaces or commas) -> 4x4 (``DeviceError`` otherwise)."""
    from ..core.errors import InputError
    from ..core.geometry import parse_pose7 as parse
    try:
        return parse(text, "--camera-in-body")
    except InputError as e:
        raise DeviceError(str(e)) from None


def attach_poses(frames_dir, trajectory, time_offset: float = 0.0, T_body_camera=None,
                 max_gap: float = 0.1) -> tuple[int, int]:
    """Write ``frames_dir/poses.txt`` from a TUM trajectory (``timestamp tx ty tz qx qy qz qw``).

    Each frame gets the trajectory's pose at its timestamp + ``time_offset`` (linear/slerp between the
    two samples around it; none when they are more than ``max_gap`` s apart or the frame lies outside
    the trajectory), times ``T_body_camera`` (the camera's optical frame in the trajectory's body
    frame) when the trajectory is of a robot body rather than of the camera. Returns (posed, frames).
    """
    from ..core.geometry import interpolate_pose, read_tum_trajectory, tum_line
    from ..io.frames import open_frames
    src = open_frames(frames_dir)
    if src.layout != "native":
        raise DeviceError(f"{frames_dir}: poses are attached to a native frame directory (reloc-record's), "
                       f"this one is {src.layout}")
    try:
        ts, Ts = read_tum_trajectory(trajectory)
    except FileNotFoundError:
        raise DeviceError(f"{trajectory}: trajectory file not found") from None
    except ValueError as e:
        raise DeviceError(str(e)) from None
    if len(ts) < 2:
        raise DeviceError(f"{trajectory}: a trajectory needs at least two poses, it has {len(ts)}")
    order = np.argsort(ts)
    ts, Ts = ts[order], Ts[order]
    lines = []
    for fr in src:
        T = interpolate_pose(ts, Ts, fr.timestamp + time_offset, max_gap=max_gap)
        if T is not None:
            lines.append(tum_line(fr.timestamp, T if T_body_camera is None else T @ T_body_camera))
    if not lines:
        first, last = src[0].timestamp + time_offset, src[len(src) - 1].timestamp + time_offset
        raise DeviceError(f"{trajectory}: covers {ts[0]:.3f}..{ts[-1]:.3f} s, the frames {first:.3f}..{last:.3f} s "
                       "(with the offset): no frame falls inside it; check the clock (--poses-offset)")
    out = Path(frames_dir) / "poses.txt"
    tmp = out.with_name(".poses.txt.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(out)
    return len(lines), len(src)
