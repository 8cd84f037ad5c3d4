"""A ROS 2 bag (rosbag2: sqlite3 or mcap storage) as a frame source.

``read_bag(BAG, writer)`` reads the bag once with the pure-Python ``rosbags`` package (the ``ros``
extra; no ROS installation needed) into a native frame directory in the cache, losslessly (colour
as PNG, depth as 16-bit millimetres, as every other reader gives them), and returns it;
``frames.open_frames(BAG)`` opens that, so ``reloc-map build``, ``reloc-run`` and every other tool
read a bag as they read a frame directory, and a second open of the same bag costs nothing.

- **Topics**: the colour and depth ``sensor_msgs/Image`` topics and the colour's
  ``sensor_msgs/CameraInfo``, chosen automatically when the bag has one of each (of two image
  topics the one named ``depth`` is the depth), by ``color_topic`` / ``depth_topic`` /
  ``info_topic`` otherwise. The depth must be registered to the colour image (depthai-ros:
  ``stereo`` aligned to ``rgb``), as for every other source.
- **Frames**: one per colour image, its timestamp the image header's stamp; the depth image
  nearest in stamp within ``association_s`` (``frames.TUM_ASSOCIATION_S``) is paired with it
  (frames without one are left out).
- **Poses** (optional): the transform from ``world_frame`` (default ``map``) to the colour image's
  ``header.frame_id`` (its optical frame) at each frame's stamp, through the bag's ``/tf`` (dynamic
  transforms, interpolated between the two samples around the stamp) and ``/tf_static``; for
  example ``map -> base_link`` from a motion-capture system or a SLAM, and ``base_link ->
  camera_optical_frame`` from the robot's description. A frame outside the transforms' time span
  has no pose.
"""
from __future__ import annotations

import hashlib
import json
import shutil
from collections import deque
from pathlib import Path

import numpy as np

from ..core.errors import FrameError, InputError
from ..core.geometry import interpolate_pose, inv_se3, tum_line
from ..core.paths import cache_root
from .ros_messages import (
    color_from_image,
    depth_to_millimetres,
    intrinsics_from_camera_info,
    matrix_from_transform,
    stamp_seconds,
)

BAG_CACHE_FORMAT = "rgbd-reloc-bag/1"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
# Two samples of a dynamic transform farther apart than this (seconds) give no pose between them.
TF_MAX_GAP_S = 0.2


def is_rosbag(path) -> bool:
    """Whether ``path`` is a rosbag2 folder (it holds ``metadata.yaml``)."""
    p = Path(path)
    return p.is_dir() and (p / "metadata.yaml").is_file()


def default_bag_cache() -> Path:
    return cache_root() / "bags"


def _rosbags():
    try:
        from rosbags.rosbag2 import Reader, ReaderError
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError("reading a ROS 2 bag needs the rosbags package: pip install 'rgbd-reloc[ros]'") from None
    return Reader, ReaderError, Stores, get_typestore


def _typestore(reader, Stores, get_typestore):
    """The message definitions: the bag's own where it carries them (rosbag2 does, per connection),
    over the ROS 2 Humble set."""
    from rosbags.typesys import get_types_from_msg
    ts = get_typestore(Stores.ROS2_HUMBLE)
    extra = {}
    for c in reader.connections:
        if c.msgdef and c.msgdef.data and c.msgtype not in ts.types:
            try:
                extra.update(get_types_from_msg(c.msgdef.data, c.msgtype))
            except Exception:   # noqa: BLE001 - a definition we cannot parse: the built-in set is used
                pass
    if extra:
        ts.register(extra)
    return ts


def choose_topics(topics: dict[str, str], color_topic=None, depth_topic=None, info_topic=None) -> tuple:
    """(colour, depth, camera info) topics of a bag whose topics and types are ``topics``
    (topic -> message type); ``InputError`` naming the choices where they cannot be told apart."""
    images = sorted(t for t, m in topics.items() if m == IMAGE)
    infos = sorted(t for t, m in topics.items() if m == CAMERA_INFO)
    for given, kind, pool in ((color_topic, "colour", images), (depth_topic, "depth", images),
                              (info_topic, "camera info", infos)):
        if given is not None and given not in pool:
            raise InputError(f"--{kind.replace(' ', '-').replace('colour', 'color')}-topic {given}: not a "
                             f"{'sensor_msgs/Image' if pool is images else 'sensor_msgs/CameraInfo'} topic of "
                             f"the bag ({', '.join(pool) or 'none'})")
    if depth_topic is None:
        named = [t for t in images if "depth" in t.lower() and t != color_topic]
        if len(named) == 1:
            depth_topic = named[0]
        else:
            rest = [t for t in images if t != color_topic]
            if len(rest) == 1 and color_topic is not None:
                depth_topic = rest[0]
    if color_topic is None:
        rest = [t for t in images if t != depth_topic]
        if len(rest) == 1:
            color_topic = rest[0]
    if color_topic is None or depth_topic is None:
        raise InputError(f"the bag's image topics ({', '.join(images) or 'none'}) do not name one colour and "
                         "one depth topic; give --color-topic and --depth-topic")
    if info_topic is None:
        ns = color_topic.rsplit("/", 1)[0]
        near = [t for t in infos if t.rsplit("/", 1)[0] == ns]
        if len(near) == 1:
            info_topic = near[0]
        elif len(infos) == 1:
            info_topic = infos[0]
        else:
            raise InputError(f"the bag's camera info topics ({', '.join(infos) or 'none'}) do not name the "
                             f"colour camera's; give --info-topic")
    return color_topic, depth_topic, info_topic


class TransformTree:
    """The transforms of a bag's ``/tf`` (time series per parent -> child) and ``/tf_static``;
    ``lookup(target, source, t)`` gives ``T_target_source`` at time t (None where the frames are not
    connected or t is outside a dynamic transform's samples)."""

    def __init__(self, max_gap: float = TF_MAX_GAP_S):
        self.max_gap = float(max_gap)
        self._dynamic: dict[tuple[str, str], list] = {}
        self._static: dict[tuple[str, str], np.ndarray] = {}

    def add(self, msg, static: bool) -> None:
        for tr in msg.transforms:
            parent, child = tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/")
            T = matrix_from_transform(tr.transform)
            if static:
                self._static[(parent, child)] = T
            else:
                self._dynamic.setdefault((parent, child), []).append((stamp_seconds(tr.header.stamp), T))

    @property
    def frames(self) -> set[str]:
        return {f for e in (*self._dynamic, *self._static) for f in e}

    def _edge(self, parent: str, child: str, t: float):
        if (parent, child) in self._static:
            return self._static[(parent, child)]
        samples = self._dynamic[(parent, child)]
        if not isinstance(samples, tuple):         # sorted once, on first use
            samples.sort(key=lambda s: s[0])
            samples = (np.array([s[0] for s in samples]), np.stack([s[1] for s in samples]))
            self._dynamic[(parent, child)] = samples
        return interpolate_pose(samples[0], samples[1], t, max_gap=self.max_gap)

    def path(self, target: str, source: str) -> list[tuple[str, str, bool]] | None:
        """The edges from ``target`` to ``source`` as (parent, child, forward) steps, or None."""
        adj: dict[str, list] = {}
        for (p, c) in (*self._dynamic, *self._static):
            adj.setdefault(p, []).append((c, (p, c, True)))
            adj.setdefault(c, []).append((p, (p, c, False)))
        prev = {target: None}
        todo = deque([target])
        while todo:
            f = todo.popleft()
            if f == source:
                break
            for g, step in adj.get(f, []):
                if g not in prev:
                    prev[g] = (f, step)
                    todo.append(g)
        if source not in prev:
            return None
        steps = []
        f = source
        while prev[f] is not None:
            f, step = prev[f]
            steps.append(step)
        return steps[::-1]

    def lookup(self, target: str, source: str, t: float) -> np.ndarray | None:
        steps = self.path(target, source)
        if steps is None:
            return None
        T = np.eye(4)
        for p, c, forward in steps:
            E = self._edge(p, c, t)
            if E is None:
                return None
            T = T @ (E if forward else inv_se3(E))
        return T


def _fingerprint(bag: Path, options: dict) -> str:
    h = hashlib.sha256(str(bag.resolve()).encode())
    h.update(json.dumps(options, sort_keys=True).encode())
    for f in sorted(bag.iterdir()):
        if f.is_file():
            st = f.stat()
            h.update(f"{f.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def read_bag(path, writer, association_s: float, color_topic: str | None = None, depth_topic: str | None = None,
             info_topic: str | None = None, world_frame: str = "map", body_frame: str | None = None,
             cache_dir=None, progress=None, log=None) -> Path:
    """The native frame directory of a rosbag2 folder (module doc), written into ``cache_dir``
    (None: ``default_bag_cache()``) on first use with ``writer`` (``frames.FrameWriter``; passed
    in so that this module needs nothing of the one that opens frame directories). With ``body_frame`` (e.g. ``base_link``) the camera's
    optical frame in it (from the transforms at the first frame's stamp) is kept in the cache's
    ``bag.json`` as ``camera_in_body`` ('tx ty tz qx qy qz qw'), which ``reloc-run`` applies."""
    bag = Path(path)
    if not is_rosbag(bag):
        raise FrameError(f"{bag}: not a rosbag2 folder (no metadata.yaml)")
    Reader, ReaderError, Stores, get_typestore = _rosbags()
    options = {"color_topic": color_topic, "depth_topic": depth_topic, "info_topic": info_topic,
               "world_frame": world_frame, "body_frame": body_frame}
    out = Path(cache_dir or default_bag_cache()) / f"{bag.resolve().name}-{_fingerprint(bag, options)}"
    if (out / "bag.json").is_file():
        return out
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        with Reader(bag) as reader:
            topics = {c.topic: c.msgtype for c in reader.connections}
            ct, dt, it = choose_topics(topics, color_topic, depth_topic, info_topic)
            info = _extract(reader, _typestore(reader, Stores, get_typestore), ct, dt, it, tmp, progress, writer,
                            association_s)
    except InputError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except (OSError, ValueError, KeyError, ReaderError) as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise FrameError(f"{bag}: cannot read the bag ({type(e).__name__}: {e})") from None
    tree, stamps, camera_frame = info.pop("tree"), info.pop("stamps"), info["camera_frame"]
    poses = []
    if world_frame in tree.frames and camera_frame in tree.frames:
        for t in stamps:
            T = tree.lookup(world_frame, camera_frame, t)
            if T is not None:
                poses.append(tum_line(t, T))
    elif log:
        log(f"{bag.name}: no transform from {world_frame!r} to the camera's frame {camera_frame!r} in /tf: "
            "frames without poses")
    if poses:
        (tmp / "poses.txt").write_text("\n".join(poses) + "\n")
    if body_frame:
        T_bc = tree.lookup(body_frame, camera_frame, stamps[0])
        if T_bc is None:
            shutil.rmtree(tmp, ignore_errors=True)
            raise InputError(f"{bag}: no transform from {body_frame!r} to the camera's frame {camera_frame!r} in "
                             "/tf_static or /tf; check --pose-frames")
        info["camera_in_body"] = tum_line(0.0, T_bc).split()[1:]
        info["body_frame"] = body_frame
    info.update({"format": BAG_CACHE_FORMAT, "bag": str(bag.resolve()), "world_frame": world_frame,
                 "frames": len(stamps), "posed": len(poses)})
    (tmp / "bag.json").write_text(json.dumps(info, indent=1) + "\n")
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


def _extract(reader, ts, color_topic, depth_topic, info_topic, out: Path, progress, writer,
             association_s: float) -> dict:
    """One pass over the bag: colour/depth pairs written as frames, camera info, transforms."""
    want = {color_topic, depth_topic, info_topic, "/tf", "/tf_static"}
    conns = [c for c in reader.connections if c.topic in want and (c.topic not in ("/tf", "/tf_static")
                                                                    or c.msgtype == TF)]
    tree = TransformTree()
    colours: deque = deque()            # (stamp, colour message) waiting for their depth
    depths: deque = deque()             # (stamp, depth message)
    state = {"writer": None, "intr": None, "frame_id": None, "stamps": [], "unpaired": 0, "last_depth": -np.inf}

    def pair(final: bool = False):
        # a colour image is paired once no later depth can be nearer in stamp than the window
        while colours and state["writer"] is not None and (final or colours[0][0] + association_s
                                                           < state["last_depth"]):
            t, cmsg = colours.popleft()
            best = min(depths, key=lambda d: abs(d[0] - t), default=None)
            if best is None or abs(best[0] - t) > association_s:
                state["unpaired"] += 1
            else:
                state["writer"].add(color_from_image(cmsg), depth_to_millimetres(best[1]), timestamp=t,
                                    depth_is_raw=True)
                state["stamps"].append(t)
            while depths and depths[0][0] < (colours[0][0] if colours else t) - association_s:
                depths.popleft()

    total = sum(c.msgcount for c in conns)
    it = reader.messages(connections=conns)
    if progress is not None:
        it = progress(it, desc="read bag", total=total)
    for conn, _, raw in it:
        msg = ts.deserialize_cdr(raw, conn.msgtype)
        if conn.topic in ("/tf", "/tf_static"):
            tree.add(msg, static=conn.topic == "/tf_static")
        elif conn.topic == info_topic:
            if state["intr"] is None:
                state["intr"] = intrinsics_from_camera_info(msg)
                state["writer"] = writer(out, state["intr"], depth_scale=1000.0, color_ext=".png")
        elif conn.topic == color_topic:
            if state["frame_id"] is None:
                state["frame_id"] = msg.header.frame_id.lstrip("/")
            colours.append((stamp_seconds(msg.header.stamp), msg))
        else:
            t = stamp_seconds(msg.header.stamp)
            depths.append((t, msg))
            state["last_depth"] = max(state["last_depth"], t)
        pair()
    pair(final=True)
    if state["writer"] is None:
        raise InputError(f"no camera info on {info_topic}: the intrinsics are unknown")
    state["writer"].close()
    if not state["stamps"]:
        raise InputError(f"no colour image on {color_topic} has a depth image on {depth_topic} within "
                         f"{association_s * 1000:.0f} ms")
    return {"tree": tree, "stamps": state["stamps"], "camera_frame": state["frame_id"], "topics": {
        "color": color_topic, "depth": depth_topic, "camera_info": info_topic}, "unpaired": state["unpaired"]}
