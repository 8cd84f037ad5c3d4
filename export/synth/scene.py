"""Render a synthetic RGB-D scene to native frame directories: ``render_scene(out_dir, seed)``.

One seed fixes everything: the room (``room.make_room``), the map path and the query paths
(``trajectory``), and the sensor noise of every frame (one generator per frame, so an interrupted
run resumes to the same files). Output::

    out_dir/scene.json      seed, configuration, room description, path parameters (unscaled room)
    out_dir/map/            native frame directory with poses.txt (the mapping walk)
    out_dir/query/          the first query walk (query2/, query3/ ... for more)
    out_dir/query-fast/     hand-held walks of the kinds in ``query_kinds`` (loop, fast, rotation)

Named configurations (``CONFS``) are data; any field can be overridden by keyword.

``scale`` makes the room, its furniture and every walk ``scale`` times as large. It is rendered as
the unscaled room seen from poses whose translations are divided by ``scale``, the rendered depth
multiplied by ``scale`` before the sensor model: for a pinhole camera exactly the same images, and
the same per-pixel texture detail at every scale. Poses and depth are written in the scaled world.
The sensor model is not scaled with it (``DepthNoise.scaled`` gives one that is).
"""
from __future__ import annotations

import json
import tempfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from rgbd_reloc.runtime.core.camera import Intrinsics
from rgbd_reloc.runtime.io.frames import FrameWriter, open_frames

from .handheld import HandHeld, sweep_loop, turn_in_place
from .noise import DepthNoise, NoiseBank, add_color_noise, apply_depth_noise, image_motion, motion_blur
from .raster import Renderer
from .room import make_room
from .trajectory import LoopPath, map_path, query_path

FORMAT = "rgbd-reloc-synth/1"
QUERY_KINDS = ("loop", "fast", "rotation")   # walks written as query-<kind>


@dataclass(frozen=True)
class SceneConfig:
    width: int = 640
    height: int = 480
    fx: float = 525.0                 # focal lengths at width x height (about 63 x 49 degrees)
    fy: float = 525.0
    map_frames: int = 300             # frames of the mapping walk
    query_frames: int = 100           # frames of each query walk
    queries: int = 1                  # number of query walks: query, query2, ...
    query_spread: float = 1.0         # how far query walks depart from the map walk (0 = same path)
    depth_noise: DepthNoise | None = field(default_factory=DepthNoise)   # None: exact depth
    color_noise: float = 1.5          # read noise, grey levels
    motion_blur: float = 0.0          # exposure as a share of the frame interval (0 = no blur)
    color_ext: str = ".png"           # ".png" or ".jpg"
    jpeg_quality: int = 92
    png_compression: int = 3          # zlib level of the depth (and PNG colour) images, 0-9
    fps: float = 30.0
    clutter: float = 1.0              # scales how much furniture is tried along the walls
    scale: float = 1.0                # the whole room and every walk this many times as large
    query_kinds: tuple = ()           # extra query walks query-<kind>: loop, fast, rotation (handheld)
    hand: HandHeld = field(default_factory=HandHeld)   # how the fast and rotation walks move

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.width, self.height, self.fx, self.fy, (self.width - 1) / 2, (self.height - 1) / 2)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["depth_noise"] = None if self.depth_noise is None else asdict(self.depth_noise)
        # scene.json of scenes rendered before these settings existed stays valid for resuming
        if self.scale == 1.0:
            del d["scale"]
        if not self.query_kinds:
            del d["query_kinds"], d["hand"]
        else:
            d["query_kinds"] = list(self.query_kinds)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SceneConfig":
        """The configuration ``to_dict`` wrote (scene.json's "config"); fields it does not know
        are left out."""
        def tuples(x: dict) -> dict:          # JSON gives back lists where the fields hold tuples
            return {k: tuple(v) if isinstance(v, list) else v for k, v in x.items()}
        kw = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        if kw.get("depth_noise") is not None:
            kw["depth_noise"] = DepthNoise(**tuples(kw["depth_noise"]))
        if "hand" in kw:
            kw["hand"] = HandHeld(**tuples(kw["hand"]))
        kw["query_kinds"] = tuple(kw.get("query_kinds", ()))
        return cls(**kw)


CONFS = {
    # a full scene: 300 map frames, one 100-frame query walk, 640x480 PNG with sensor noise
    "default": SceneConfig(),
    # training scenes for the global descriptors: two query walks per room, JPEG colour (a PNG
    # 640x480 noisy colour frame is ~0.55 MB, a JPEG at quality 95 ~0.1 MB)
    "train": SceneConfig(map_frames=300, query_frames=100, queries=2, color_ext=".jpg", jpeg_quality=95),
    # the embedded demo (runtime/demo/scene): small, JPEG colour, query walks close to the map
    "demo": SceneConfig(width=320, height=240, fx=262.5, fy=262.5, map_frames=40, query_frames=16,
                        query_spread=0.5, color_ext=".jpg", jpeg_quality=90, png_compression=9),
    # tiny and exact, for tests
    "test": SceneConfig(width=160, height=120, fx=131.25, fy=131.25, map_frames=12, query_frames=6,
                        depth_noise=None, color_noise=0.0),
}


def make_config(conf: str | SceneConfig = "default", **overrides) -> SceneConfig:
    """A named configuration (or one given), with fields overridden by keyword."""
    if isinstance(conf, str):
        if conf not in CONFS:
            raise KeyError(f"unknown scene configuration {conf!r}; one of {', '.join(CONFS)}")
        conf = CONFS[conf]
    unknown = set(overrides) - set(SceneConfig.__dataclass_fields__)
    if unknown:
        raise TypeError(f"unknown scene setting(s): {', '.join(sorted(unknown))}")
    conf = replace(conf, **overrides)
    if conf.width < 16 or conf.height < 16 or conf.map_frames < 1 or conf.query_frames < 0 or conf.queries < 0:
        raise ValueError(f"invalid scene configuration: {conf}")
    if conf.color_ext not in (".png", ".jpg"):
        raise ValueError(f"color_ext must be .png or .jpg, got {conf.color_ext!r}")
    if not conf.scale > 0:
        raise ValueError(f"scale must be positive, got {conf.scale}")
    conf = replace(conf, query_kinds=tuple(conf.query_kinds))
    bad = [k for k in conf.query_kinds if k not in QUERY_KINDS]
    if bad or len(set(conf.query_kinds)) != len(conf.query_kinds):
        raise ValueError(f"query_kinds must be distinct kinds of {', '.join(QUERY_KINDS)}, got {conf.query_kinds}")
    return conf


@dataclass
class SynthScene:
    """A generated room with its renderer and camera walks (nothing written yet).

    The renderer and the walks live in the unscaled room; ``poses``, ``frame`` and ``frames`` give
    everything in the world scaled by ``conf.scale``.
    """
    seed: int
    conf: SceneConfig
    renderer: Renderer
    paths: dict            # name ("map", "query", "query2", "query-fast", ...) -> LoopPath or a handheld walk
    _bank: NoiseBank | None = None

    @property
    def intrinsics(self) -> Intrinsics:
        return self.renderer.intr

    def frame_count(self, name: str) -> int:
        return self.conf.map_frames if name == "map" else self.conf.query_frames

    def times(self, name: str) -> np.ndarray:
        """Colour instants (seconds) of a walk's frames: the frame rate for a loop walk, the
        sampled instants of the stream for a hand-held one."""
        walk, n = self.paths[name], self.frame_count(name)
        return np.arange(n) / self.conf.fps if isinstance(walk, LoopPath) else walk.times(n)

    def _unscaled_poses(self, name: str) -> np.ndarray:
        walk, n = self.paths[name], self.frame_count(name)
        return walk.poses(n) if isinstance(walk, LoopPath) else walk.pose_at(walk.times(n))

    def poses(self, name: str) -> np.ndarray:
        """Ground truth T_wc of a walk's frames (at their colour instants), in the scaled world."""
        return _scale_poses(self._unscaled_poses(name), self.conf.scale)

    def depth_poses(self, name: str) -> np.ndarray:
        """T_wc of a walk's frames at their depth images' instants (``depth_delay`` after the
        colour's for a hand-held walk, the same as ``poses`` for a loop walk), scaled world."""
        walk = self.paths[name]
        if isinstance(walk, LoopPath):
            return self.poses(name)
        return _scale_poses(walk.pose_at(self.times(name) + self.conf.hand.depth_delay), self.conf.scale)

    def frame(self, name: str, i: int, poses: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame i of a walk: (colour BGR uint8, depth float32 metres, T_wc), sensor effects applied.

        ``poses`` (this walk's ``poses(name)``, scaled world) only saves computing them again. A
        hand-held walk's colour is blurred over its exposure and its depth rendered at the pose
        ``depth_delay`` later; T_wc is always the pose at the colour instant.
        """
        poses = self.poses(name) if poses is None else poses
        scale = self.conf.scale
        T = poses[i]
        Tu = _scale_poses(T[None], 1.0 / scale)[0] if scale != 1.0 else T
        out = self.renderer.render(Tu)
        rng = np.random.default_rng([self.seed, 7, _stream(name), i])
        color = out.color
        walk = self.paths[name]
        seen = out           # the render whose depth the sensor measures
        if isinstance(walk, LoopPath):
            if self.conf.motion_blur > 0 and len(poses) > 1:
                # the pose one frame later (for the last frame: its previous step repeated)
                T_next = poses[i + 1] if i + 1 < len(poses) else T @ np.linalg.inv(poses[i - 1]) @ T
                if scale != 1.0:
                    T_next = _scale_poses(T_next[None], 1.0 / scale)[0]
                motion = image_motion(out.depth, Tu, T_next, self.renderer.K) * self.conf.motion_blur
                color = motion_blur(color, motion)
        else:
            hand = self.conf.hand
            t = float(walk.times(self.frame_count(name))[i])
            if hand.exposure > 0:
                T_end = walk.pose_at([t + hand.exposure / self.conf.fps])[0]
                color = motion_blur(color, image_motion(out.depth, Tu, T_end, self.renderer.K))
            if hand.depth_delay != 0:
                seen = self.renderer.render(walk.pose_at([t + hand.depth_delay])[0])
        if self._bank is None:
            self._bank = NoiseBank([self.seed, 9], color.shape)
        color = add_color_noise(color, rng, self.conf.color_noise, self._bank)
        exact = seen.depth if scale == 1.0 else seen.depth * np.float32(scale)
        depth = exact if self.conf.depth_noise is None else \
            apply_depth_noise(exact, seen.cos_incidence, rng, self.conf.depth_noise, self._bank)
        return color, depth, T

    def frames(self, name: str = "map") -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        poses = self.poses(name)
        for i in range(len(poses)):
            yield self.frame(name, i, poses)


def _scale_poses(T: np.ndarray, s: float) -> np.ndarray:
    """Poses of a world scaled by s: the same rotations, translations times s."""
    if s == 1.0:
        return T
    out = np.array(T, dtype=np.float64, copy=True)
    out[..., :3, 3] *= s
    return out


def _stream(name: str) -> int:
    """The noise stream of a walk: map 0, query N, query-<kind> 100 + the kind's place."""
    if name == "map":
        return 0
    if name.startswith("query-"):
        return 100 + QUERY_KINDS.index(name[6:])
    return int(name[5:] or 1)


def query_names(n: int, kinds: tuple = ()) -> list[str]:
    return [("query" if k == 0 else f"query{k + 1}") for k in range(n)] + [f"query-{k}" for k in kinds]


def build_scene(seed: int = 0, conf: str | SceneConfig = "default", **overrides) -> SynthScene:
    """The room, renderer and camera walks of a seed, without writing anything."""
    conf = make_config(conf, **overrides)
    room = make_room(seed, clutter=conf.clutter)
    rng = np.random.default_rng([seed, 1])
    base = map_path(room, rng)
    paths: dict = {"map": base}
    for name in query_names(conf.queries):
        paths[name] = query_path(base, rng, conf.query_spread)
    for kind in conf.query_kinds:   # each kind from its own stream: adding one changes no other walk
        krng = np.random.default_rng([seed, 2, QUERY_KINDS.index(kind)])
        if kind == "loop":
            paths["query-loop"] = query_path(base, krng, conf.query_spread)
        elif kind == "fast":
            paths["query-fast"] = sweep_loop(base, krng, conf.hand, conf.fps, conf.query_spread)
        else:
            paths["query-rotation"] = turn_in_place(base, krng, conf.hand, conf.fps)
    return SynthScene(int(seed), conf, Renderer(room, conf.intrinsics), paths)


def render_scene(out_dir, seed: int = 0, conf: str | SceneConfig = "default", progress=None,
                 **overrides) -> dict[str, Path]:
    """Generate a room from ``seed`` and write its map and query walks as native frame directories.

    ``conf`` names a configuration in ``CONFS`` (or is a ``SceneConfig``); keywords override its
    fields, e.g. ``render_scene(out, seed=3, map_frames=200, queries=2, depth_noise=None)``.
    ``progress`` wraps the frame iterator (e.g. ``rgbd_reloc.runtime.core.progress.progress``).
    A directory already complete for the same seed and configuration is kept; a partial one is
    continued. Returns ``{"map": Path, "query": Path, ...}``.
    """
    out = Path(out_dir)
    sc = build_scene(seed, conf, **overrides)
    conf = sc.conf
    out.mkdir(parents=True, exist_ok=True)
    info = {"format": FORMAT, "seed": int(seed), "config": conf.to_dict(), "room": sc.renderer.scene.description,
            "paths": {k: {**asdict(p), "frames": conf.map_frames if k == "map" else conf.query_frames}
                      for k, p in sc.paths.items()}}
    info_path = out / "scene.json"
    if info_path.is_file():
        old = json.loads(info_path.read_text())
        if old.get("seed") != info["seed"] or old.get("config") != json.loads(json.dumps(info["config"])):
            raise FileExistsError(f"{out}: holds a scene of another seed or configuration "
                                  f"(seed {old.get('seed')}); choose another folder")
    info_path.write_text(json.dumps(info, indent=1) + "\n")
    written = {}
    for name in ["map"] + query_names(conf.queries, conf.query_kinds):
        written[name] = _write_walk(sc, name, out / name, progress)
    return written


def _write_walk(sc: SynthScene, name: str, root: Path, progress) -> Path:
    conf = sc.conf
    poses = sc.poses(name)
    times = sc.times(name)
    done = 0
    if (root / "frames.csv").is_file():
        done = len(open_frames(root))
    if done >= len(poses):
        return root
    meta = {"synthetic": {"format": FORMAT, "seed": sc.seed, "walk": name}}
    if conf.scale != 1.0:
        meta["synthetic"]["scale"] = conf.scale
    idx = range(done, len(poses))
    it = idx if progress is None else progress(idx, desc=f"{root.parent.name}/{name}", total=len(idx))
    with FrameWriter(root, sc.intrinsics, depth_scale=1000, color_ext=conf.color_ext, append=done > 0,
                     extra_meta=meta) as w, tempfile.TemporaryDirectory() as tmp:
        for i in it:
            color, depth, T = sc.frame(name, i, poses)
            if conf.color_ext == ".jpg":
                color = _encode(Path(tmp) / "c.jpg", color, [cv2.IMWRITE_JPEG_QUALITY, int(conf.jpeg_quality)])
            else:
                color = _encode(Path(tmp) / "c.png", color, [cv2.IMWRITE_PNG_COMPRESSION, int(conf.png_compression)])
            raw = np.clip(np.round(depth.astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16)
            depth = _encode(Path(tmp) / "d.png", raw, [cv2.IMWRITE_PNG_COMPRESSION, int(conf.png_compression)])
            w.add(color, depth, float(times[i]), T)
    return root


def _encode(path: Path, img: np.ndarray, params: list) -> Path:
    if not cv2.imwrite(str(path), img, params):
        raise OSError(f"{path}: cannot encode image")
    return path
