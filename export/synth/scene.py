"""Render a synthetic RGB-D scene to native frame directories: ``render_scene(out_dir, seed)``.

One seed fixes everything: the room (``room.make_room``), the map path and the query paths
(``trajectory``), and the sensor noise of every frame (one generator per frame, so an interrupted
run resumes to the same files). Output::

    out_dir/scene.json      seed, configuration, room description, path parameters
    out_dir/map/            native frame directory with poses.txt (the mapping walk)
    out_dir/query/          the first query walk (query2/, query3/ ... for more)

Named configurations (``CONFS``) are data; any field can be overridden by keyword.
"""
from __future__ import annotations

import json
import tempfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from rgbd_reloc.runtime.camera import Intrinsics
from rgbd_reloc.runtime.frames import FrameWriter, open_frames

from .noise import DepthNoise, NoiseBank, add_color_noise, apply_depth_noise, image_motion, motion_blur
from .raster import Renderer
from .room import make_room
from .trajectory import LoopPath, map_path, query_path

FORMAT = "rgbd-reloc-synth/1"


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

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.width, self.height, self.fx, self.fy, (self.width - 1) / 2, (self.height - 1) / 2)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["depth_noise"] = None if self.depth_noise is None else asdict(self.depth_noise)
        return d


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
    return conf


@dataclass
class SynthScene:
    """A generated room with its renderer and camera walks (nothing written yet)."""
    seed: int
    conf: SceneConfig
    renderer: Renderer
    paths: dict            # name ("map", "query", "query2", ...) -> LoopPath
    _bank: NoiseBank | None = None

    @property
    def intrinsics(self) -> Intrinsics:
        return self.renderer.intr

    def poses(self, name: str) -> np.ndarray:
        n = self.conf.map_frames if name == "map" else self.conf.query_frames
        return self.paths[name].poses(n)

    def frame(self, name: str, i: int, poses: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame i of a walk: (colour BGR uint8, depth float32 metres, T_wc), sensor effects applied."""
        poses = self.poses(name) if poses is None else poses
        T = poses[i]
        out = self.renderer.render(T)
        rng = np.random.default_rng([self.seed, 7, _stream(name), i])
        color = out.color
        if self.conf.motion_blur > 0 and len(poses) > 1:
            # the pose one frame later (for the last frame: its previous step repeated)
            T_next = poses[i + 1] if i + 1 < len(poses) else T @ np.linalg.inv(poses[i - 1]) @ T
            motion = image_motion(out.depth, T, T_next, self.renderer.K) * self.conf.motion_blur
            color = motion_blur(color, motion)
        if self._bank is None:
            self._bank = NoiseBank([self.seed, 9], color.shape)
        color = add_color_noise(color, rng, self.conf.color_noise, self._bank)
        depth = out.depth if self.conf.depth_noise is None else \
            apply_depth_noise(out.depth, out.cos_incidence, rng, self.conf.depth_noise, self._bank)
        return color, depth, T

    def frames(self, name: str = "map") -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        poses = self.poses(name)
        for i in range(len(poses)):
            yield self.frame(name, i, poses)


def _stream(name: str) -> int:
    return 0 if name == "map" else int(name[5:] or 1)


def query_names(n: int) -> list[str]:
    return [("query" if k == 0 else f"query{k + 1}") for k in range(n)]


def build_scene(seed: int = 0, conf: str | SceneConfig = "default", **overrides) -> SynthScene:
    """The room, renderer and camera walks of a seed, without writing anything."""
    conf = make_config(conf, **overrides)
    room = make_room(seed, clutter=conf.clutter)
    rng = np.random.default_rng([seed, 1])
    base = map_path(room, rng)
    paths: dict[str, LoopPath] = {"map": base}
    for name in query_names(conf.queries):
        paths[name] = query_path(base, rng, conf.query_spread)
    return SynthScene(int(seed), conf, Renderer(room, conf.intrinsics), paths)


def render_scene(out_dir, seed: int = 0, conf: str | SceneConfig = "default", progress=None,
                 **overrides) -> dict[str, Path]:
    """Generate a room from ``seed`` and write its map and query walks as native frame directories.

    ``conf`` names a configuration in ``CONFS`` (or is a ``SceneConfig``); keywords override its
    fields, e.g. ``render_scene(out, seed=3, map_frames=200, queries=2, depth_noise=None)``.
    ``progress`` wraps the frame iterator (e.g. ``rgbd_reloc.runtime.cli.common.progress``).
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
    for name in ["map"] + query_names(conf.queries):
        written[name] = _write_walk(sc, name, out / name, progress)
    return written


def _write_walk(sc: SynthScene, name: str, root: Path, progress) -> Path:
    conf = sc.conf
    poses = sc.poses(name)
    done = 0
    if (root / "frames.csv").is_file():
        done = len(open_frames(root))
    if done >= len(poses):
        return root
    meta = {"synthetic": {"format": FORMAT, "seed": sc.seed, "walk": name}}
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
            w.add(color, depth, i / conf.fps, T)
    return root


def _encode(path: Path, img: np.ndarray, params: list) -> Path:
    if not cv2.imwrite(str(path), img, params):
        raise OSError(f"{path}: cannot encode image")
    return path
