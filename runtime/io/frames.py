"""Frame directories: the native format (DESIGN.md), TUM RGB-D and 7-Scenes, read lazily; native written.

``open_frames(path)`` detects the layout and returns a ``FrameSource``: a sequence of ``Frame``
whose pixels are read when asked for. Colour is HxWx3 uint8 BGR, depth HxW float32 metres with 0
for invalid, poses camera-to-world 4x4 (None where the ground truth has none).
``FrameWriter`` writes a native directory frame by frame, each frame complete before it is listed.
"""
from __future__ import annotations

import csv
import json
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np

from ..core.camera import SEVEN_SCENES_DEFAULT, TUM_CAMERAS, Intrinsics
from ..core.errors import FrameError, InputError
from ..core.geometry import (
    interpolate_pose,
    nearest_rotation,
    read_tum_trajectory,
    tum_line,
)
from ..core.jsonfile import read_json

NATIVE_FORMAT = "rgbd-reloc-frames/1"


SEVEN_SCENES_FPS = 30.0  # 7-Scenes has no timestamps: frame i is given time i / 30 s


TUM_ASSOCIATION_S = 0.02


@dataclass
class Frame:
    """One RGB-D frame; pixels are read from disk on each call of color()/depth()."""
    index: int
    timestamp: float
    color_path: Path
    depth_path: Path | None
    intrinsics: Intrinsics
    depth_scale: float                      # depth units per metre
    pose: np.ndarray | None = None          # T_wc 4x4
    invalid_values: tuple = (0,)
    name: str = field(default="")

    def __post_init__(self):
        if not self.name:
            self.name = f"{self.index:06d}"

    def color(self) -> np.ndarray:
        img = _read_color(self.color_path)
        _check_size(img, self.intrinsics, self.color_path)
        return img

    def depth_raw(self) -> np.ndarray:
        """The stored uint16 depth image (invalid values as stored)."""
        if self.depth_path is None:
            raise FrameError(f"frame {self.name}: no depth image")
        d = _read_depth_raw(self.depth_path)
        _check_size(d, self.intrinsics, self.depth_path)
        return d

    def depth(self) -> np.ndarray:
        """Depth in float32 metres, 0 where invalid."""
        raw = self.depth_raw()
        d = raw.astype(np.float32)
        d /= np.float32(self.depth_scale)
        for v in self.invalid_values:
            if v != 0:                  # a stored 0 is 0 m already
                d[raw == v] = 0.0
        return d

    def rgbd(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(colour, depth or None): the two images decoded side by side, the colour in a shared
        worker thread (OpenCV's decoders release the GIL), faster than one after the other
        (BENCHMARKS.md, "Code choices")."""
        if self.depth_path is None:
            return self.color(), None
        fut = _decoder().submit(self.color)
        depth = self.depth()
        return fut.result(), depth


_DECODER: list = []


def _decoder():
    """The one worker thread that decodes colour images for ``Frame.rgbd`` (started on first use)."""
    if not _DECODER:
        from concurrent.futures import ThreadPoolExecutor
        _DECODER.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix="reloc-decode"))
    return _DECODER[0]


def _jpeg_truncated(path: Path) -> bool:
    """Whether a JPEG file lacks its end-of-image marker (FF D9) near its end: libjpeg decodes a cut
    file into a partly grey image with only a warning on stderr, so the cut is looked for here."""
    with open(path, "rb") as f:
        if f.read(2) != b"\xff\xd8":
            return False                 # not a JPEG (whatever its name): the decoder judges it
        f.seek(0, 2)
        size = f.tell()
        f.seek(max(size - 64, 0))
        return b"\xff\xd9" not in f.read()


def _read_image(path: Path, what: str, flags: int) -> np.ndarray:
    if not Path(path).is_file():
        raise FrameError(f"{path}: {what} image not found")
    if Path(path).suffix.lower() in (".jpg", ".jpeg") and _jpeg_truncated(path):
        raise FrameError(f"{path}: truncated {what} image (the JPEG has no end-of-image marker: the file "
                         "was cut short)")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise FrameError(f"{path}: cannot decode {what} image (corrupt or not an image)")
    return img


def _read_color(path: Path) -> np.ndarray:
    return _read_image(path, "colour", cv2.IMREAD_COLOR)


def _read_depth_raw(path: Path) -> np.ndarray:
    d = _read_image(path, "depth", cv2.IMREAD_UNCHANGED)
    if d.ndim != 2 or d.dtype != np.uint16:
        raise FrameError(f"{path}: depth must be a single-channel uint16 PNG, got {d.dtype} with shape {d.shape}")
    return d


def _check_size(img: np.ndarray, intr: Intrinsics, path: Path) -> None:
    if img.shape[0] != intr.height or img.shape[1] != intr.width:
        raise FrameError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, "
                               f"intrinsics say {intr.width}x{intr.height}")


class FrameSource(Sequence):
    """A readable frame directory: len(), indexing, iteration, and what describes it."""

    def __init__(self, root: Path, layout: str, frames: list[Frame], intrinsics: Intrinsics,
                 depth_scale: float):
        self.root = Path(root)
        self.layout = layout
        self.frames = frames
        self.intrinsics = intrinsics
        self.depth_scale = depth_scale

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i):
        return self.frames[i]

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    def with_indices(self, indices) -> "FrameSource":
        """The same directory restricted to the frames whose ``index`` is in ``indices``, in that order."""
        by = {f.index: f for f in self.frames}
        missing = [i for i in indices if i not in by]
        if missing:
            raise IndexError(f"{self.root}: no frames with index {missing[:5]}")
        return FrameSource(self.root, self.layout, [by[i] for i in indices], self.intrinsics, self.depth_scale)

    @property
    def has_poses(self) -> bool:
        return any(f.pose is not None for f in self.frames)

    @property
    def pose_coverage(self) -> float:
        return sum(f.pose is not None for f in self.frames) / max(len(self.frames), 1)

    def __repr__(self) -> str:
        return f"FrameSource({str(self.root)!r}, layout={self.layout}, frames={len(self)})"


def detect_layout(root: Path) -> str:
    root = Path(root)
    if not root.is_dir():
        raise FrameError(f"{root}: not a directory")
    if (root / "frames.csv").is_file() or (root / "meta.json").is_file():
        return "native"
    if (root / "rgb.txt").is_file() and (root / "depth.txt").is_file():
        return "tum"
    if any(root.glob("frame-*.color.*")):
        return "7scenes"
    raise FrameError(f"{root}: not a frame directory (no frames.csv/meta.json, no rgb.txt+depth.txt, "
                           "no frame-*.color.* files) nor a ROS 2 bag (no metadata.yaml)")


def open_frames(path, tum_camera: str | None = None, bag: dict | None = None) -> FrameSource:
    """Open a frame directory of any supported layout (native, TUM RGB-D, 7-Scenes), or a ROS 2 bag
    folder (``rosbag.read_bag``, with the options in ``bag``: topics, frames, cache folder)."""
    root = Path(path)
    from .rosbag import is_rosbag, read_bag
    if is_rosbag(root):
        return _open_native(read_bag(root, FrameWriter, TUM_ASSOCIATION_S, **(bag or {})))
    layout = detect_layout(root)
    if layout == "native":
        return _open_native(root)
    if layout == "tum":
        return _open_tum(root, tum_camera)
    return _open_7scenes(root)


def _open_native(root: Path) -> FrameSource:
    meta = read_json(root / "meta.json")
    if meta.get("format") != NATIVE_FORMAT:
        raise FrameError(f"{root / 'meta.json'}: format is {meta.get('format')!r}, expected {NATIVE_FORMAT!r}")
    scale = float(meta.get("depth_scale", 1000))
    if not scale > 0:
        raise FrameError(f"{root / 'meta.json'}: depth_scale must be positive, got {scale}")
    try:
        intr = Intrinsics.from_dict(read_json(root / "intrinsics.json"), str(root / "intrinsics.json"))
    except ValueError as e:
        raise FrameError(str(e)) from None
    csv_path = root / "frames.csv"
    if not csv_path.is_file():
        raise FrameError(f"{csv_path}: missing")
    frames = []
    with open(csv_path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or [c.strip() for c in rows[0]][:4] != ["index", "timestamp", "color", "depth"]:
        raise FrameError(f"{csv_path}:1: header must be 'index,timestamp,color,depth'")
    for n, row in enumerate(rows[1:], 2):
        if not row or not "".join(row).strip():
            continue
        if len(row) < 4:
            raise FrameError(f"{csv_path}:{n}: expected 4 fields, got {len(row)}")
        try:
            idx, ts = int(row[0]), float(row[1])
        except ValueError:
            raise FrameError(f"{csv_path}:{n}: index and timestamp must be numbers, got {row[:2]}") from None
        if not np.isfinite(ts):
            raise FrameError(f"{csv_path}:{n}: timestamp {row[1].strip()!r} is not a finite number")
        depth = root / row[3].strip() if row[3].strip() else None
        frames.append(Frame(idx, ts, root / row[2].strip(), depth, intr, scale, name=f"{idx:06d}"))
    seen: dict[int, int] = {}
    for n, fr in enumerate(frames, 2):
        if fr.index in seen:
            raise FrameError(f"{csv_path}:{n}: index {fr.index} again (first on line {seen[fr.index]}); "
                             "each frame needs its own index")
        seen[fr.index] = n
    poses_path = root / "poses.txt"
    if poses_path.is_file():
        ts, Ts = _read_traj(poses_path)
        for fr, j in zip(frames, _match_times(np.array([fr.timestamp for fr in frames]), ts)):
            fr.pose = Ts[j] if j >= 0 else None
    return FrameSource(root, "native", frames, intr, scale)


# poses.txt and frames.csv are matched by nearest timestamp within this: both are written with six
# decimals (FrameWriter, attach_poses), so one frame's two texts parse to the same number; a
# hand-written file with fewer decimals still matches, and frames are milliseconds apart.
POSE_MATCH_S = 1e-4


def _match_times(frame_ts: np.ndarray, pose_ts: np.ndarray) -> np.ndarray:
    """For each frame timestamp, the index of the pose at the same time (within ``POSE_MATCH_S``), or -1.
    One rule for every reader: no rounding, so no tie can fall two ways."""
    out = np.full(len(frame_ts), -1, dtype=np.int64)
    if len(pose_ts) == 0 or len(frame_ts) == 0:
        return out
    order = np.argsort(pose_ts, kind="stable")
    sp = np.asarray(pose_ts, np.float64)[order]
    t = np.asarray(frame_ts, np.float64)
    hi = np.clip(np.searchsorted(sp, t), 0, len(sp) - 1)       # the pose at or after t ...
    lo = np.clip(hi - 1, 0, len(sp) - 1)                         # ... and the one before it
    best = np.where(np.abs(sp[lo] - t) <= np.abs(sp[hi] - t), lo, hi)
    hit = np.abs(sp[best] - t) <= POSE_MATCH_S
    out[hit] = order[best[hit]]
    return out


def _read_traj(path: Path):
    try:
        return read_tum_trajectory(path)
    except ValueError as e:
        raise FrameError(str(e)) from None


def _read_tum_list(path: Path) -> list[tuple[float, str]]:
    out = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            if len(parts) < 2:
                raise FrameError(f"{path}:{n}: expected 'timestamp filename'")
            try:
                t = float(parts[0])
            except ValueError:
                raise FrameError(f"{path}:{n}: timestamp {parts[0]!r} is not a number") from None
            if not np.isfinite(t):
                raise FrameError(f"{path}:{n}: timestamp {parts[0]!r} is not a finite number")
            out.append((t, parts[1]))
    return out


def _tum_intrinsics(root: Path, camera: str | None, width: int = 640, height: int = 480) -> Intrinsics:
    """intrinsics.json beside the data, else the published freiburg values (by flag or folder name)."""
    j = root / "intrinsics.json"
    if j.is_file():
        try:
            return Intrinsics.from_dict(read_json(j), str(j))
        except ValueError as e:
            raise FrameError(str(e)) from None
    if camera is None:
        m = re.search(r"(?:freiburg|fr)([123])", root.resolve().name.lower())
        if not m:
            raise FrameError(f"{root}: TUM layout without intrinsics.json; say which camera "
                                   f"(--tum-camera {'/'.join(TUM_CAMERAS)})")
        camera = f"fr{m.group(1)}"
    if camera not in TUM_CAMERAS:
        raise FrameError(f"unknown TUM camera {camera!r}; one of {', '.join(TUM_CAMERAS)}")
    fx, fy, cx, cy = TUM_CAMERAS[camera]
    return Intrinsics(width, height, fx, fy, cx, cy)


def _open_tum(root: Path, camera: str | None) -> FrameSource:
    rgb = _read_tum_list(root / "rgb.txt")
    dep = _read_tum_list(root / "depth.txt")
    intr = _tum_intrinsics(root, camera)
    dts = np.array([t for t, _ in dep])
    gt_path = root / "groundtruth.txt"
    gts, gTs = _read_traj(gt_path) if gt_path.is_file() else (np.zeros(0), np.zeros((0, 4, 4)))
    order = np.argsort(gts)
    gts, gTs = gts[order], gTs[order]
    frames = []
    for t, rel in rgb:
        if len(dts) == 0:
            break
        j = int(np.argmin(np.abs(dts - t)))
        if abs(dts[j] - t) > TUM_ASSOCIATION_S:
            continue  # no depth within 20 ms: not an RGB-D frame
        pose = interpolate_pose(gts, gTs, t) if len(gts) else None
        frames.append(Frame(len(frames), t, root / rel, root / dep[j][1], intr, 5000.0, pose,
                            name=Path(rel).stem))
    return FrameSource(root, "tum", frames, intr, 5000.0)


def _open_7scenes(root: Path) -> FrameSource:
    fx, fy, cx, cy = SEVEN_SCENES_DEFAULT
    kpath = root / "camera-intrinsics.txt"
    if kpath.is_file():
        try:
            K = np.loadtxt(kpath)
            fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        except (ValueError, IndexError) as e:
            raise FrameError(f"{kpath}: expected a 3x3 matrix ({e})") from None
    colour = {}
    for p in root.glob("frame-*.color.*"):
        m = re.fullmatch(r"frame-(\d+)\.color\.(png|jpg|jpeg)", p.name)
        if m:
            colour[int(m.group(1))] = p
    first = cv2.imread(str(colour[min(colour)]), cv2.IMREAD_COLOR) if colour else None
    h, w = first.shape[:2] if first is not None else (480, 640)
    intr = Intrinsics(w, h, float(fx), float(fy), float(cx), float(cy))
    frames = []
    for i in sorted(colour):
        pose = None
        ppath = root / f"frame-{i:06d}.pose.txt"
        if ppath.is_file():
            try:
                T = np.loadtxt(ppath).reshape(4, 4)
            except ValueError as e:
                raise FrameError(f"{ppath}: expected a 4x4 matrix ({e})") from None
            if np.isfinite(T).all():
                # 7-Scenes rotations are slightly off orthonormal (det ~0.9997): keep the nearest rotation.
                pose = T.copy()
                pose[:3, :3] = nearest_rotation(T[:3, :3])
            else:
                pose = None
        frames.append(Frame(i, i / SEVEN_SCENES_FPS, colour[i], root / f"frame-{i:06d}.depth.png", intr,
                            1000.0, pose, invalid_values=(0, 65535), name=f"frame-{i:06d}"))
    return FrameSource(root, "7scenes", frames, intr, 1000.0)


def _atomic_write_image(path: Path, img: np.ndarray) -> None:
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    if not cv2.imwrite(str(tmp), img):
        raise OSError(f"{path}: cannot write image")
    os.replace(tmp, path)


class FrameWriter:
    """Writes a native frame directory frame by frame (for recording, rendering, converting).

    A frame's images are written (atomically) before its row in frames.csv and its line in
    poses.txt, so an interrupted writer leaves only complete frames listed. With ``append=True``
    an existing directory is continued, which is how a run resumes.
    """

    def __init__(self, root, intrinsics: Intrinsics, depth_scale: float = 1000.0, color_ext: str = ".png",
                 append: bool = False, extra_meta: dict | None = None):
        self.root = Path(root)
        self.intrinsics = intrinsics
        self.depth_scale = float(depth_scale)
        self.color_ext = color_ext if color_ext.startswith(".") else "." + color_ext
        blocked = next((p for p in (self.root, *self.root.parents) if p.exists() and not p.is_dir()), None)
        if blocked is not None:
            raise InputError(f"{blocked}: exists and is not a folder, so no frame directory can be written at "
                             f"{self.root}; choose another output folder")
        (self.root / "color").mkdir(parents=True, exist_ok=True)
        (self.root / "depth").mkdir(parents=True, exist_ok=True)
        csv_path = self.root / "frames.csv"
        self.count = 0
        if append and csv_path.is_file():
            src = _open_native(self.root)
            if src.intrinsics != intrinsics or src.depth_scale != self.depth_scale:
                raise FrameError(f"{self.root}: cannot append, intrinsics or depth scale differ")
            self.count = max((f.index for f in src), default=-1) + 1
        else:
            if csv_path.exists() and any(self.root.iterdir()) and len(csv_path.read_text().splitlines()) > 1:
                raise FileExistsError(f"{self.root}: already holds frames; choose an empty folder "
                                      "(FrameWriter(..., append=True) continues one)")
            meta = {"format": NATIVE_FORMAT, "depth_scale": self._scale_json()}
            meta.update(extra_meta or {})
            (self.root / "meta.json").write_text(json.dumps(meta) + "\n")
            (self.root / "intrinsics.json").write_text(json.dumps(intrinsics.to_dict()) + "\n")
            csv_path.write_text("index,timestamp,color,depth\n")
            (self.root / "poses.txt").unlink(missing_ok=True)
        self._csv = open(csv_path, "a")
        self._poses = None

    def _scale_json(self):
        s = self.depth_scale
        return int(s) if s == int(s) else s

    def add(self, color: np.ndarray | Path | None, depth: np.ndarray | Path | None, timestamp: float | None = None,
            pose: np.ndarray | None = None, depth_is_raw: bool = False) -> int:
        """Write one frame; returns its index.

        ``color`` is a BGR uint8 image or the path of an encoded image to copy as it is; ``depth``
        is float32 metres (0 invalid), a uint16 raw image at this writer's depth scale
        (``depth_is_raw``), or the path of such a PNG to copy.
        """
        i = self.count
        t = float(i) / 30.0 if timestamp is None else float(timestamp)
        if not np.isfinite(t):
            raise InputError(f"{self.root}: frame {i}: timestamp {timestamp!r} is not a finite number")
        if isinstance(color, (str, Path)):
            crel = f"color/{i:06d}{Path(color).suffix.lower()}"
            shutil.copyfile(color, self.root / crel)
        else:
            _check_size(color, self.intrinsics, Path("colour image"))
            crel = f"color/{i:06d}{self.color_ext}"
            _atomic_write_image(self.root / crel, color)
        if isinstance(depth, (str, Path)):
            drel = f"depth/{i:06d}.png"
            shutil.copyfile(depth, self.root / drel)
        elif depth is not None:
            _check_size(depth, self.intrinsics, Path("depth image"))
            if depth_is_raw:
                raw = np.asarray(depth, dtype=np.uint16)
            else:
                d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
                raw = np.clip(np.round(d * self.depth_scale), 0, 65535).astype(np.uint16)
            drel = f"depth/{i:06d}.png"
            _atomic_write_image(self.root / drel, raw)
        else:
            drel = ""
        if pose is not None:
            if self._poses is None:
                self._poses = open(self.root / "poses.txt", "a")
            self._poses.write(tum_line(t, np.asarray(pose)) + "\n")
            self._poses.flush()
        self._csv.write(f"{i},{t:.6f},{crel},{drel}\n")
        self._csv.flush()
        self.count += 1
        return i

    def close(self) -> None:
        self._csv.close()
        if self._poses is not None:
            self._poses.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def convert(src, dst, tum_camera: str | None = None, progress=None, bag: dict | None = None) -> FrameSource:
    """Copy any readable frame directory (or ROS 2 bag) to a native one, keeping images and depth
    units exactly."""
    source = open_frames(src, tum_camera=tum_camera, bag=bag)
    it = source if progress is None else progress(source)
    with FrameWriter(dst, source.intrinsics, depth_scale=source.depth_scale) as w:
        for fr in it:
            raw = fr.depth_raw()
            if fr.invalid_values != (0,):
                for v in fr.invalid_values:
                    if v != 0:
                        raw = np.where(raw == v, 0, raw).astype(np.uint16)
                w.add(fr.color_path, raw, fr.timestamp, fr.pose, depth_is_raw=True)
            else:
                w.add(fr.color_path, fr.depth_path, fr.timestamp, fr.pose)
    return open_frames(dst)


def select(src, dst, every: int = 1, start: int = 0, stop: int | None = None,
           tum_camera: str | None = None, bag: dict | None = None) -> FrameSource:
    """A native frame directory ``dst`` listing every ``every``-th frame of ``src[start:stop]``: its
    ``frames.csv`` holds the absolute paths of the source's image files (nothing is copied) and
    ``poses.txt`` their poses, so one sequence can be split into a map and queries. A ``frames.csv``
    path may point outside its folder; an absolute one is read as it is. A 7-Scenes source (whose
    depth PNGs also mark 65535 invalid, which a native folder does not) is refused: convert it first."""
    source = open_frames(src, tum_camera=tum_camera, bag=bag)
    if int(every) < 1:
        raise InputError(f"every must be at least 1, got {every}")
    picked = list(source)[slice(int(start), None if stop is None else int(stop), int(every))]
    if not picked:
        raise InputError(f"{source.root}: no frame in {start}:{'' if stop is None else stop} every {every} "
                         f"(the source has {len(source)})")
    if any(f.invalid_values != (0,) for f in picked):
        raise InputError(f"{source.root}: its depth images mark other values than 0 invalid ({source.layout}); "
                         "reloc-frames convert it to a native folder first, then select from that")
    dst = Path(dst)
    if (dst / "frames.csv").exists():
        raise FileExistsError(f"{dst}: already holds frames; choose an empty folder")
    dst.mkdir(parents=True, exist_ok=True)
    meta = {"format": NATIVE_FORMAT, "depth_scale": source.depth_scale,
            "selected_from": {"source": str(source.root.resolve()), "start": int(start),
                              "stop": None if stop is None else int(stop), "every": int(every)}}
    (dst / "meta.json").write_text(json.dumps(meta) + "\n")
    (dst / "intrinsics.json").write_text(json.dumps(source.intrinsics.to_dict()) + "\n")
    with open(dst / "frames.csv", "w", newline="") as f, open(dst / "poses.txt", "w") as p:
        rows = csv.writer(f, lineterminator="\n")        # quotes a path that holds a comma
        rows.writerow(["index", "timestamp", "color", "depth"])
        for i, fr in enumerate(picked):
            depth = "" if fr.depth_path is None else str(Path(fr.depth_path).resolve())
            rows.writerow([i, f"{fr.timestamp:.6f}", str(Path(fr.color_path).resolve()), depth])
            if fr.pose is not None:
                p.write(tum_line(fr.timestamp, fr.pose) + "\n")
    return open_frames(dst)
